"""Speed of `pipeline synth` at 480x270, single thread: world build, rendering, PNG encoding, writing.

Usage: python benchmarks/synth_speed.py [--frames N] [--repeat N]

Rendering is timed on each route's first N frames, and separately on the carpark's ramp (the tilted
floor plane is the slow path). Each figure is the best of the repeats (the least noisy estimate on a
shared machine). The target is >= 100 rendered frames/s.
"""

from __future__ import annotations

from _bench import REPO, best_of, print_table  # first: sets the thread limits before numpy loads

import argparse
import tempfile
import time
from pathlib import Path

import cv2

from pipeline.synth import ROUTE_NAMES, make_sequence
from pipeline.synth.world import build_world
from pipeline.synth.writer import PNG_COMPRESSION, write_sequence

RENDER_TARGET_FPS = 100.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200, help="frames rendered per measurement")
    parser.add_argument("--repeat", type=int, default=5, help="repeats; the best is reported")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.repeat < 1:
        parser.error("--frames and --repeat must be >= 1")
    cv2.setNumThreads(1)
    rows: list[tuple[str, str, str, str]] = []

    def ok(fps: float) -> str:
        return f">= {RENDER_TARGET_FPS:.0f} {'ok' if fps >= RENDER_TARGET_FPS else 'MISSED'}"

    for name in ROUTE_NAMES:
        t_build = best_of(lambda n=name: build_world(n, 1), max(1, args.repeat // 2))
        rows.append((f"{name}: build the textured world", f"{t_build:.3f}", "s", ""))
        t0 = time.perf_counter()
        seq = make_sequence(name, None, 1)
        t_route = time.perf_counter() - t0
        rows.append((f"{name}: route ({seq.frames} frames), views, noise schedule", f"{t_route * 1e3:.1f}", "ms", ""))
        seq.world  # noqa: B018  (build once, outside the timings)
        ren = seq.renderer()
        spans = [("", range(min(args.frames, seq.frames)))]
        for a, b, _sign in seq.route.ramp_windows[:1]:
            spans.append((" (ramp: tilted floor)", range(a, b)))
        for label, span in spans:
            poses = [(seq.pose(i), int(seq.noise_index[i])) for i in span]
            t = best_of(lambda p=poses, r=ren: [r.render(q, k) for q, k in p], args.repeat)
            fps = len(poses) / t
            rows.append((f"{name}: render{label}", f"{fps:.0f}", "frames/s", ok(fps)))
        imgs = [ren.render(seq.pose(i), int(seq.noise_index[i])) for i in spans[0][1]]
        params = [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]
        t_png = best_of(lambda im=imgs, pp=params: [cv2.imencode(".png", x, pp) for x in im], args.repeat)
        size = sum(cv2.imencode(".png", x, params)[1].size for x in imgs) / len(imgs)
        rows.append((f"{name}: PNG encode (level {PNG_COMPRESSION}, {size / 1e3:.0f} kB/frame)",
                     f"{len(imgs) / t_png:.0f}", "frames/s", ""))

    seq = make_sequence("carpark", args.frames, 1)
    with tempfile.TemporaryDirectory() as tmp:
        t_write = best_of(lambda: write_sequence(seq, Path(tmp) / "out", force=True), max(1, args.repeat // 2))
    rows.append((f"carpark: write_sequence {args.frames} frames (render, encode, files)",
                 f"{args.frames / t_write:.0f}", "frames/s", ""))

    print_table(f"pipeline synth speed: 480x270, 1 thread, best of {args.repeat} ({REPO.name})", rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
