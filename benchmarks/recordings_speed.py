"""Recording sizes and end-to-end speed of layered recordings (issue 12's benchmark table).

Usage: python benchmarks/recordings_speed.py [--work DIR] [--baseline CHECKOUT] [--repeat N]
       [--skip demo,cells,vo,long]

- demo: ``pipeline demo`` into WORK/demo; the size of every recording it writes (target: <= 100 MB in all).
- cells: ``pipeline run <demo vo recording> --stages hdcn,gcn`` end to end (a process, best of N); with
  ``--baseline`` (a checkout of the code before layering, e.g. /work/main) the same run by that code on
  the same frames, recorded by that code (target: >= 1.5x faster).
- vo: ``pipeline run --stages vo`` on 1,600 synthetic frames (480x270 carpark), end to end
  (target: >= 400 frames/s); the image decoding runs in the runner's reader thread.
- long: a 20,000-frame odometry import run through hdcn,gcn,expmap in-process: peak RSS at frame 5,000
  and 20,000 (target: growth < 10 %), the resident memory at both (the peak keeps start-up's transients),
  and the bytes of /expmap/graph (target: < 20 MB).
"""

from __future__ import annotations

from _bench import REPO, print_table  # first: sets the thread limits before numpy loads

import argparse
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path


def _cli(args: list[str], code: Path = REPO, env_extra: dict[str, str] | None = None) -> float:
    """Run ``pipeline ARGS`` with the code of ``code``; its wall time in seconds."""
    env = {**os.environ, "PYTHONPATH": str(code), **(env_extra or {})}
    t0 = time.perf_counter()
    # cwd = the checkout: ``python -m`` puts the working folder first on sys.path.
    p = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], env=env, capture_output=True, text=True,
                       cwd=str(code))
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"pipeline {' '.join(args)} failed (code {code}):\n{p.stderr}")
    return wall


def _best(repeat: int, fn) -> float:  # noqa: ANN001
    return min(fn() for _ in range(repeat))


def demo_sizes(work: Path) -> tuple[list[tuple[str, str, str, str]], Path]:
    demo = work / "demo"
    if not (demo / "recordings").exists() and not list(demo.glob("*.mcap")):
        _cli(["demo", "-o", str(demo), "--force", "--viz", "none"])
    files = sorted(demo.rglob("*.mcap"))
    rows = [(f"demo {p.relative_to(demo)}", f"{p.stat().st_size / 1e6:.1f}", "MB", "") for p in files]
    total = sum(p.stat().st_size for p in files) / 1e6
    rows.append(("demo recordings in all", f"{total:.1f}", "MB", "<= 100 (before: 319.5)"))
    return rows, demo


def cells_speed(demo: Path, work: Path, baseline: Path | None, repeat: int) -> list[tuple[str, str, str, str]]:
    vo = next(p for p in sorted(demo.rglob("*.mcap")) if p.stem.endswith("-vo") or p.stem.endswith("vo"))
    out = work / "cells.mcap"
    new = _best(repeat, lambda: _cli(["run", str(vo), "--stages", "hdcn,gcn", "-o", str(out), "--force"]))
    rows = [("hdcn,gcn on recorded VO (layered), end to end", f"{new:.2f}", "s", "")]
    if baseline is not None:
        from pipeline.recording import Recording

        source = Path(Recording(vo).chain()[-1].metadata["pipeline.source"]["path"])
        old_rec, old_vo = work / "old-rec.mcap", work / "old-vo.mcap"
        if not old_vo.exists():
            _cli(["ingest", str(source), "--preset", "synth-carpark", "-o", str(old_rec), "--force"], baseline)
            _cli(["run", str(old_rec), "--stages", "vo", "--preset", "synth-carpark", "-o", str(old_vo), "--force"],
                 baseline)
        old_cells = str(work / "old-cells.mcap")
        old = _best(repeat, lambda: _cli(["run", str(old_vo), "--stages", "hdcn,gcn", "-o", old_cells, "--force"],
                                         baseline))
        rows.append(("hdcn,gcn on recorded VO, code before layering", f"{old:.2f}", "s", ""))
        rows.append(("speed-up", f"{old / new:.2f}", "x", ">= 1.5"))
    return rows


def vo_speed(work: Path, repeat: int) -> list[tuple[str, str, str, str]]:
    world, rec = work / "world1600", work / "frames1600.mcap"
    if not rec.exists():
        _cli(["synth", "--route", "carpark", "--frames", "1600", "-o", str(world), "--force"])
        _cli(["ingest", str(world), "--preset", "synth-carpark", "-o", str(rec), "--force"])
    out = work / "vo1600.mcap"
    wall = _best(repeat, lambda: _cli(["run", str(rec), "--stages", "vo", "--preset", "synth-carpark",
                                       "-o", str(out), "--force"]))
    from pipeline.recording import Recording

    frames = Recording(out).channels["/vo/odometry"].message_count
    run_wall = float(Recording(out).metadata["pipeline.run.summary"]["wall_s"])
    return [(f"vo on {frames} frames, whole process", f"{frames / wall:.0f}", "frames/s", ">= 400"),
            (f"vo on {frames} frames, the run itself (no imports)", f"{frames / run_wall:.0f}", "frames/s", "")]


def _resident_mb() -> float:
    """The process's resident memory now (MB, /proc/self/statm; 0 where there is none): unlike the peak,
    it does not keep the transients of start-up (compiling modules on a fresh checkout's first run raised
    the peak at frame 5,000 from 68 to 76 MB)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, ValueError, IndexError):
        return 0.0
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def long_run(work: Path) -> list[tuple[str, str, str, str]]:
    from pipeline import config
    from pipeline.ingest import IngestOptions, ingest
    from pipeline.recording import Recording
    from pipeline.runner import run_stages
    from stages.expmap import ExpmapStage
    from stages.gcn import GcnStage
    from stages.hdcn import HdcnStage

    csv, rec, out = work / "odo20k.csv", work / "odo20k.mcap", work / "odo20k-map.mcap"
    n = 20_000
    if not rec.exists():
        # A route of loops: 0.5 units a frame, turning one full circle every 400 frames, drifting in z.
        lines = ["t,trans,dyaw,dz"] + [f"{0.1 * i:.1f},0.5,{2 * math.pi / 400:.6f},{0.001 * math.sin(i / 900):.6f}"
                                       for i in range(n)]
        csv.write_text("\n".join(lines) + "\n")
        ingest(None, rec, IngestOptions(odometry=csv, odometry_format="csv"), force=True, command="bench")
    seen = {"frames": 0}
    rss: dict[int, float] = {}
    now: dict[int, float] = {}

    def progress(k: int) -> None:
        seen["frames"] += k
        if seen["frames"] in (5_000, 20_000):
            rss[seen["frames"]] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            now[seen["frames"]] = _resident_mb()
    staged = [(cls, config.build_params(cls.Params, cls.name, {})) for cls in (HdcnStage, GcnStage, ExpmapStage)]
    t0 = time.perf_counter()
    run_stages(Recording(rec), out, staged, command="bench", force=True, progress=progress)
    wall = time.perf_counter() - t0
    graph = sum(len(m.data) for m in Recording(out).messages(["/expmap/graph"]))
    growth = (rss[20_000] - rss[5_000]) / rss[5_000] * 100
    held = (now[20_000] - now[5_000]) / now[5_000] * 100 if now[5_000] > 0 else float("nan")
    return [(f"{n}-frame odometry run (hdcn,gcn,expmap)", f"{n / wall:.0f}", "frames/s", ""),
            ("peak RSS at frame 5,000 / 20,000", f"{rss[5_000]:.0f} / {rss[20_000]:.0f}", "MB", ""),
            ("peak RSS growth 5,000 -> 20,000", f"{growth:.1f}", "%", "< 10"),
            ("resident now at frame 5,000 / 20,000", f"{now[5_000]:.1f} / {now[20_000]:.1f}", "MB", ""),
            ("resident growth 5,000 -> 20,000", f"{held:.1f}", "%", ""),
            ("/expmap/graph channel", f"{graph / 1e6:.2f}", "MB", "< 20"),
            ("file", f"{out.stat().st_size / 1e6:.2f}", "MB", "")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/pipeline-bench-recordings"))
    ap.add_argument("--baseline", type=Path, help="Checkout of the code before layered recordings.")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip", default="", help="Comma-separated parts to skip: demo,cells,vo,long.")
    args = ap.parse_args()
    skip = set(args.skip.split(","))
    args.work.mkdir(parents=True, exist_ok=True)
    rows: list[tuple[str, str, str, str]] = []
    demo = args.work / "demo"
    if "demo" not in skip:
        part, demo = demo_sizes(args.work)
        rows += part
    if "cells" not in skip:
        rows += cells_speed(demo, args.work, args.baseline, args.repeat)
    if "vo" not in skip:
        rows += vo_speed(args.work, args.repeat)
    if "long" not in skip:
        rows += long_run(args.work)
    print_table("layered recordings: sizes and end-to-end speed", rows)


if __name__ == "__main__":
    main()
