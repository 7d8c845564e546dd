"""Cost of NeuroSLAM's attractors here (stages/neuroslam_cells.py) against the OpenNeuroSLAM Python port.

Usage: python benchmarks/neuroslam_speed.py [--frames N] [--repeat R]

Drives the 36x36 yaw-height sheet and the 36^3 grid cells with kitti07_f160's recorded odometry (the port's
reference odometry.csv, replayed end to end until N frames; synthetic odometry of the same size when
../shared is absent), one BLAS thread, best of R passes. Prints one table: per-frame HDC and GC cost
(step + decode, as the main loop calls them), the hdcn+gcn stages' step (messages included, with and
without recording the cells every frame), the port-bug-compatible mode, and the port's own HDC+GC cost
from its timing.json with the speed-up.
"""

from __future__ import annotations

from _bench import SHARED  # first: sets the thread limits before numpy loads

import argparse
import csv
import json
import time
from collections.abc import Callable

import numpy as np

from pipeline.stage import FrameInputs  # noqa: E402
from schemas import VoOdometry  # noqa: E402
from stages.cann import limit_blas_threads  # noqa: E402
from stages.gcn import GcnParams, GcnStage  # noqa: E402
from stages.hdcn import HdcnParams, HdcnStage  # noqa: E402
from stages.neuroslam_cells import GridCells3D, PortBug, YawHeightHdc  # noqa: E402

REFERENCE = SHARED / "reference" / "openneuroslam_kitti07"
TARGET_MS = 46.4 / 20


def _odometry(frames: int) -> np.ndarray:
    """(frames, 3): trans_v, yaw_rot_v_rad, height_v per frame."""
    path = REFERENCE.parent / "openneuroslam_kitti07_no_injection" / "odometry.csv"
    if path.is_file():
        with open(path, newline="") as f:
            rows = np.array([[float(r["trans_v"]), float(r["yaw_rot_v_rad"]), float(r["height_v"])]
                             for r in csv.DictReader(f)])
    else:
        rng = np.random.default_rng(0)
        rows = np.stack([rng.uniform(0.2, 0.4, 160), rng.normal(0, 0.03, 160), np.zeros(160)], axis=1)
    return np.resize(rows, (frames, 3))


def _best_ms(fn: Callable[[], None], frames: int, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best / frames * 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=480, help="frames per pass")
    parser.add_argument("--repeat", type=int, default=5, help="passes; the best is reported")
    args = parser.parse_args(argv)
    odo = _odometry(args.frames)

    def maths(bugs: PortBug, part: str) -> Callable[[], None]:
        hdc, gc = YawHeightHdc(port_bugs=bugs), GridCells3D(port_bugs=bugs)
        # The grid cells' heading comes from the sheet; precompute it so the GC-only pass sees real headings.
        a, headings = hdc.init_state(), []
        for _v, yaw_v, height_v in odo:
            a = hdc.step(a, yaw_v, height_v)
            headings.append(gc.heading_from_yaw_cells(float(hdc.decode(a)[0][0])))

        def run() -> None:
            a, g = hdc.init_state(), gc.init_state()
            for (v, yaw_v, height_v), theta in zip(odo, headings):
                if part != "gc":
                    a = hdc.step(a, yaw_v, height_v)
                    hdc.decode(a)
                if part != "hdc":
                    g = gc.step(g, v, theta, height_v)
                    gc.decode(g)
        return run

    def stages(every: int) -> Callable[[], None]:
        hs, gs = HdcnStage(), GcnStage()
        hctx = hs.setup(HdcnParams(backend="neuroslam", activity_every=every))
        gctx = gs.setup(GcnParams(backend="neuroslam", activity_every=every))
        msgs = [VoOdometry(frame=i, trans_v=v, yaw_rot_v_rad=y, height_v=h) for i, (v, y, h) in enumerate(odo)]

        def run() -> None:
            hst, gst = hs.init(hctx), gs.init(gctx)
            for i, m in enumerate(msgs):
                hst, out = hs.step(hctx, hst, FrameInputs(i, i, {"/vo/odometry": m}, "hdcn"))
                gst, _ = gs.step(gctx, gst, FrameInputs(i, i, {"/vo/odometry": m, **out}, "gcn"))
        return run

    n, r = args.frames, args.repeat
    with limit_blas_threads(1):
        hdc_ms = _best_ms(maths(PortBug.NONE, "hdc"), n, r)
        gc_ms = _best_ms(maths(PortBug.NONE, "gc"), n, r)
        both_ms = _best_ms(maths(PortBug.NONE, "both"), n, r)
        port_mode_ms = _best_ms(maths(PortBug.ALL, "both"), n, r)
        stage_ms = _best_ms(stages(0), n, r)
        stage_rec_ms = _best_ms(stages(1), n, r)
    timing = REFERENCE / "timing.json"
    port = json.loads(timing.read_text()) if timing.is_file() else None

    rows = [
        ("HDC 36x36: step + decode", f"{hdc_ms:.3f}", "ms/frame", ""),
        ("GC 36^3: step + decode", f"{gc_ms:.3f}", "ms/frame", ""),
        ("HDC + GC (MATLAB-faithful)", f"{both_ms:.3f}", "ms/frame", f"<= {TARGET_MS:.2f} (20x the port)"),
        ("HDC + GC with PortBug.ALL (full-cube port path)", f"{port_mode_ms:.3f}", "ms/frame", ""),
        ("hdcn + gcn stages, messages, no cell recording", f"{stage_ms:.3f}", "ms/frame", ""),
        ("hdcn + gcn stages, recording cells every frame", f"{stage_rec_ms:.3f}", "ms/frame", ""),
    ]
    if port is not None:
        port_ms = port["path_integration_hdc_plus_gc_ms_per_frame"]
        comp = port["components"]
        rows += [
            ("port HDC (timing.json mean)", f"{comp['hdc']['mean_ms']:.2f}", "ms/frame", ""),
            ("port GC (timing.json mean)", f"{comp['gc']['mean_ms']:.2f}", "ms/frame", ""),
            ("port HDC + GC (timing.json)", f"{port_ms:.2f}", "ms/frame", ""),
            ("speed-up HDC + GC over the port", f"{port_ms / both_ms:.0f}x", "", ">= 20x"),
        ]
    width = max(len(row[0]) for row in rows)
    print(f"NeuroSLAM attractors, 1 BLAS thread, {n} frames of kitti07 odometry, best of {r}")
    for row in rows:
        print(f"{row[0]:<{width}}  {row[1]:>9}  {row[2]:<9} {row[3]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
