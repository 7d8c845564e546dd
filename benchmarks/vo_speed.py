"""Speed of the scanline VO on KITTI 07 (480x270), single thread, against the NeuroSLAM port.

Usage: python benchmarks/vo_speed.py [--data DIR] [--timing FILE] [--repeat N]

The PNG files are read into memory once, so no file-system time is measured. Each figure is the best
of N repeats over all frames, which is the least noisy estimate on a shared machine.
"""

from __future__ import annotations

from _bench import SHARED, png_blobs, print_table  # first: sets the thread limits before numpy loads

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from stages.scanline_vo import ScanlineVoParams, build_kernels, init_state, step

DEFAULT_DATA = SHARED / "data" / "kitti07_f160" / "image_0_480x270"
DEFAULT_TIMING = SHARED / "reference" / "openneuroslam_kitti07" / "timing.json"

VO_TARGET_MS = 0.3
DECODE_VO_TARGET_FPS = 400.0


def _best_times(repeat: int, fns: list) -> list[float]:
    """Smallest wall time of each function over ``repeat`` rounds, seconds. The functions take
    turns within each round, so a slow spell of a shared machine hits them all alike."""
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def _runner_time(data: Path, repeat: int) -> float:
    """Best wall time of the whole ``vo`` stage through the runner, on an ingested recording."""
    import tempfile

    from pipeline import config
    from pipeline.ingest import IngestOptions, ingest
    from pipeline.recording import Recording
    from pipeline.runner import run_stages
    from stages.vo import VoStage

    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "in.mcap"
        ingest(data, rec, IngestOptions(fps=10.0))
        params = config.build_params(VoStage.Params, "vo", {})
        best = float("inf")
        for i in range(repeat):
            out = Path(tmp) / f"out{i}.mcap"
            t0 = time.perf_counter()
            run_stages(Recording(rec), out, [(VoStage, params)], command="benchmark")
            best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder of 480x270 PNG frames")
    parser.add_argument(
        "--timing", type=Path, default=DEFAULT_TIMING, help="the port's timing.json (components.vo.mean_ms)"
    )
    parser.add_argument("--repeat", type=int, default=10, help="repeats; the best is reported")
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error("--repeat must be >= 1")

    cv2.setNumThreads(1)
    blobs = png_blobs(args.data)
    if not blobs:
        print(f"no PNG files in {args.data}", file=sys.stderr)
        return 2
    n = len(blobs)

    def decode_all() -> list[np.ndarray]:
        return [cv2.imdecode(b, cv2.IMREAD_GRAYSCALE) for b in blobs]

    images = decode_all()
    params = ScanlineVoParams()
    kernels = build_kernels(params, images[0].shape)
    sink: list[float] = []

    def vo_only() -> None:
        state = init_state(kernels)
        yaw = 0.0
        for i, img in enumerate(images):
            state, res = step(kernels, state, img, i)
            yaw += res.yaw_rot_v_rad
        sink.append(yaw)

    def decode_and_vo() -> None:
        state = init_state(kernels)
        yaw = 0.0
        for i, blob in enumerate(blobs):
            state, res = step(kernels, state, cv2.imdecode(blob, cv2.IMREAD_GRAYSCALE), i)
            yaw += res.yaw_rot_v_rad
        sink.append(yaw)

    vo_only()  # warm-up: plan caches, BLAS initialisation
    t_decode, t_vo, t_both = _best_times(args.repeat, [decode_all, vo_only, decode_and_vo])
    t_runner = _runner_time(args.data, max(1, args.repeat // 3))

    decode_fps = n / t_decode
    vo_ms = t_vo / n * 1e3
    both_fps = n / t_both

    port_ms: float | None = None
    if args.timing.is_file():
        port_ms = float(json.loads(args.timing.read_text())["components"]["vo"]["mean_ms"])

    rows = [
        ("decode only (cv2.imdecode, grayscale, from bytes)", f"{decode_fps:.1f}", "frames/s", ""),
        (
            "VO arithmetic alone (step on decoded arrays)",
            f"{vo_ms:.4f}",
            "ms/frame",
            f"< {VO_TARGET_MS} {'ok' if vo_ms < VO_TARGET_MS else 'MISSED'}",
        ),
        (
            "decode + VO",
            f"{both_fps:.1f}",
            "frames/s",
            f">= {DECODE_VO_TARGET_FPS:.0f} {'ok' if both_fps >= DECODE_VO_TARGET_FPS else 'MISSED'}",
        ),
    ]
    rows.append(("`pipeline run --stages vo`: MCAP read, decode, VO, MCAP write", f"{n / t_runner:.1f}",
                 "frames/s", ""))
    if port_ms is not None:
        rows.append(
            ("NeuroSLAM port VO (timing.json components.vo.mean_ms)", f"{port_ms:.3f}", "ms/frame", "")
        )
        rows.append(("speed-up of VO arithmetic over the port", f"{port_ms / vo_ms:.0f}x", "", ""))
    else:
        rows.append((f"NeuroSLAM port VO: {args.timing} not found", "-", "", ""))

    print_table(f"scanline VO speed: {n} frames {images[0].shape[1]}x{images[0].shape[0]}, 1 thread, "
                f"best of {args.repeat}", rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
