"""The full system side by side: per-stage cost and frames/s for every backend, with and without vt.

Usage: python benchmarks/system_speed.py [--repeat N] [--images DIR] [--backends ann,cann,neuroslam]

``--images`` may be any folder of frames; its own ``times.txt`` is used when it has one (the demo route:
``pipeline synth --route carpark-twin -o DIR``), else kitti07's.

Ingests kitti07_f160/image_0_480x270 once, then runs `vo[,vt],hdcn,gcn,expmap` with the `ann`, `cann`
and `neuroslam` backends through the same runner a `pipeline run` uses (MCAP read, PNG decode, stages,
MCAP write: "total frames/s" includes all of it). Each configuration runs ``--repeat`` times and the
fastest run is kept, because the 2-core host is shared and noisy. The NeuroSLAM Python port's figures
come from ../shared/reference/openneuroslam_kitti07*/timing.json (the same 160 frames, every frame).
"""

from __future__ import annotations

from _bench import SHARED  # first: sets the thread limits before numpy loads

import argparse
import json
import tempfile
from pathlib import Path

from pipeline import config, registry  # noqa: E402
from pipeline.ingest import IngestOptions, ingest  # noqa: E402
from pipeline.recording import Recording  # noqa: E402
from pipeline.runner import RunResult, run_stages  # noqa: E402

KITTI = SHARED / "data" / "kitti07_f160"
PORT = {"with vt": SHARED / "reference" / "openneuroslam_kitti07" / "timing.json",
        "no injection": SHARED / "reference" / "openneuroslam_kitti07_no_injection" / "timing.json"}
STAGES = ("vo", "vt", "hdcn", "gcn", "expmap")


def _run(rec: Path, out: Path, backend: str, with_vt: bool) -> RunResult:
    names = [s for s in STAGES if with_vt or s != "vt"]
    staged = []
    for name in names:
        values = {"backend": backend} if name in ("hdcn", "gcn") else {}
        cls = registry.get(name)
        staged.append((cls, config.build_params(cls.Params, name, values)))
    return run_stages(Recording(rec), out, staged, command="benchmark", force=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--images", type=Path, default=KITTI / "image_0_480x270")
    parser.add_argument("--backends", default="ann,cann,neuroslam", help="comma-separated backends")
    args = parser.parse_args(argv)
    if not args.images.is_dir():
        print(f"{args.images} is absent (the shared datasets sit beside the repo as ../shared)")
        return 1
    rows: list[tuple[str, dict[str, float], float, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "in.mcap"
        own = args.images / "times.txt"
        ingest(args.images, rec, IngestOptions(times=own if own.is_file() else KITTI / "times.txt"),
               command="benchmark")
        for backend in args.backends.split(","):
            for with_vt in (False, True):
                best: RunResult | None = None
                for _ in range(args.repeat):
                    r = _run(rec, Path(tmp) / "out.mcap", backend, with_vt)
                    if best is None or r.wall_s < best.wall_s:
                        best = r
                assert best is not None
                label = f"{backend}{' + vt' if with_vt else ''}"
                pi = best.stage_ms.get("hdcn", 0.0) + best.stage_ms.get("gcn", 0.0)
                rows.append((label, best.stage_ms, pi, best.frames / best.wall_s))
    port = {k: json.loads(p.read_text()) for k, p in PORT.items() if p.is_file()}

    cols = ("vo", "vt", "hdcn", "gcn", "expmap")
    frames = best.frames if best is not None else 0
    print(f"{args.images}, {frames} frames; ms per frame (best of {args.repeat}); "
          "PI = hdcn + gcn; total frames/s includes MCAP I/O and PNG decode\n")
    print(f"{'configuration':<24}" + "".join(f"{c:>9}" for c in cols) + f"{'PI':>9}{'frames/s':>10}")
    for label, ms, pi, fps in rows:
        cells = "".join(f"{ms[c]:9.3f}" if c in ms else f"{'-':>9}" for c in cols)
        print(f"{label:<24}{cells}{pi:9.3f}{fps:10.1f}")
    for name, t in port.items():
        comp = t["components"]
        ms = {"vo": comp["vo"]["mean_ms"], "vt": comp["vt"]["mean_ms"], "hdcn": comp["hdc"]["mean_ms"],
              "gcn": comp["gc"]["mean_ms"], "expmap": comp["em"]["mean_ms"]}
        cells = "".join(f"{ms[c]:9.3f}" for c in cols)
        print(f"{'port (' + name + ')':<24}{cells}{t['path_integration_hdc_plus_gc_ms_per_frame']:9.3f}"
              f"{1e3 / t['loop_wall_per_frame_ms']:10.1f}")
    by = {label: (pi, fps) for label, _ms, pi, fps in rows}
    if port and "neuroslam" in by and "ann" in by:
        port_pi = port.get("no injection", next(iter(port.values())))["path_integration_hdc_plus_gc_ms_per_frame"]
        print(f"\nann without vt: {by['ann'][1]:.0f} frames/s (goal >= 300)")
        print(f"our neuroslam PI vs the port's: {port_pi / by['neuroslam'][0]:.1f}x faster (goal >= 20)")
        print(f"ann PI vs our neuroslam PI: {by['neuroslam'][0] / by['ann'][0]:.1f}x faster (goal >= 20)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
