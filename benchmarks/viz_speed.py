"""What seeing a run in rerun costs: painting a finished 2,000-frame recording, and streaming a run live.

Usage: python benchmarks/viz_speed.py [--frames N] [--repeat N] [--stages vo,hdcn,gcn] [--no-connect]

The recording is kitti07's 160 images (480x270 PNG, ~70 KB each) ingested over and over up to N frames
at 10 fps, with the ground truth repeated alongside. Targets: `view --save` of 2,000 frames within 10 s,
and a live run at most 30 % slower than the same run without a viewer. "connect" streams to a headless
`rerun --serve-grpc` in its own process group (ended afterwards), the closest to a real viewer without
a display; "serve" hosts the gRPC server in-process with no viewer attached; "save" writes an .rrd.
Each figure is the best of N rounds; the variants take turns within a round, so a slow spell of the
shared machine hits them all alike.
"""

from __future__ import annotations

from _bench import SHARED  # first: sets the thread limits before numpy loads

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pipeline import config, registry, viz  # noqa: E402
from pipeline.ingest import IngestOptions, ingest  # noqa: E402
from pipeline.recording import Recording  # noqa: E402
from pipeline.runner import run_stages  # noqa: E402

KITTI = SHARED / "data" / "kitti07_f160"
VIEW_TARGET_S = 10.0
LIVE_TARGET = 0.30


def make_recording(tmp: Path, frames: int) -> Path:
    images = sorted((KITTI / "image_0_480x270").glob("*.png"))
    poses = (KITTI / "poses.txt").read_text().splitlines()
    folder = tmp / "images"
    folder.mkdir()
    lines = []
    for i in range(frames):
        os.symlink(images[i % len(images)], folder / f"{i:06d}.png")
        lines.append(poses[i % len(poses)])
    (tmp / "poses.txt").write_text("\n".join(lines) + "\n")
    out = tmp / f"kitti_x{frames}.mcap"
    ingest(folder, out, IngestOptions(fps=10.0, gt=tmp / "poses.txt", gt_format="kitti"), command="benchmark")
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(tmp: Path) -> tuple[subprocess.Popen, str] | None:
    """A headless rerun gRPC server (no window), started in a new session so the whole group can be ended."""
    exe = Path(sys.executable).with_name("rerun")
    if not exe.is_file():
        return None
    port = _free_port()
    env = {**os.environ, "CI": "1", "HOME": str(tmp), "TELEMETRY_ENABLED": "false"}
    proc = subprocess.Popen([str(exe), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port),
                             "--server-memory-limit", "4GiB"], env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    for _ in range(100):
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc, url
        except OSError:
            time.sleep(0.1)
    stop_server(proc)
    return None


def stop_server(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def timed_run(rec: Path, out: Path, staged: list, viz_text: str) -> tuple[float, float]:
    """Wall time of a whole run, from making the viewer sink (the first one imports rerun, ~0.7 s, as a
    `pipeline run --viz` does) to its final flush; and the CPU time of the process, rerun's threads
    included (steadier than wall time on a shared machine)."""
    out.unlink(missing_ok=True)
    t0, c0 = time.perf_counter(), time.process_time()
    sink = viz.live_sink(viz.parse_viz(viz_text), str(out), lambda text: print(f"warning: {text}"), force=True)
    run_stages(Recording(rec), out, staged, command="benchmark", force=True, sink=sink)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if sink is not None:
        sink.shutdown()
    return wall, cpu


def timed_view(run: Path, rrd: Path) -> tuple[float, int]:
    rrd.unlink(missing_ok=True)
    t0 = time.perf_counter()
    res = viz.view_recordings([run], viz.VizSpec((viz.Target("save", str(rrd)),)), print)
    return time.perf_counter() - t0, res.messages


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--stages", default="vo,hdcn,gcn")
    ap.add_argument("--no-connect", action="store_true", help="Skip the headless-server variant.")
    args = ap.parse_args()
    if not KITTI.is_dir():
        sys.exit(f"{KITTI} is absent")
    staged = [(registry.get(n), config.build_params(registry.get(n).Params, n, {})) for n in args.stages.split(",")]
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        t0 = time.perf_counter()
        rec = make_recording(tmp, args.frames)
        print(f"ingested {args.frames} frames in {time.perf_counter() - t0:.1f} s "
              f"({rec.stat().st_size / 1e6:.0f} MB)")
        server = None if args.no_connect else start_server(tmp)
        variants = {"none": "none", "save": f"save={tmp / 'live.rrd'}", "serve": f"serve={_free_port()}"}
        if server is not None:
            variants["connect"] = f"connect={server[1]}"
        try:
            live = {k: float("inf") for k in variants}
            cpu = {k: float("inf") for k in variants}
            view_s, cli_s, messages = float("inf"), float("inf"), 0
            run = tmp / "run.mcap"
            for _ in range(args.repeat):
                for name, text in variants.items():
                    wall, used = timed_run(rec, tmp / f"run_{name}.mcap", staged, text)
                    live[name], cpu[name] = min(live[name], wall), min(cpu[name], used)
                if not run.exists():
                    os.replace(tmp / "run_none.mcap", run)
                s, messages = timed_view(run, tmp / "view.rrd")
                view_s = min(view_s, s)
                (tmp / "cli.rrd").unlink(missing_ok=True)
                t0 = time.perf_counter()
                subprocess.run([str(Path(sys.executable).with_name("pipeline")), "view", str(run), "--save",
                                str(tmp / "cli.rrd")], check=True, capture_output=True)
                cli_s = min(cli_s, time.perf_counter() - t0)
            rrd_mb = (tmp / "view.rrd").stat().st_size / 1e6
        finally:
            if server is not None:
                stop_server(server[0])

    n = args.frames
    print(f"\nstages {args.stages}, {n} frames, best of {args.repeat}")
    print(f"{'what':<42} {'wall s':>8} {'ms/frame':>9} {'vs none':>8} {'target':>10} {'cpu s':>7} {'vs none':>8}")
    base = live["none"]
    for name, wall in live.items():
        over = wall / base - 1
        verdict = "" if name == "none" else ("ok" if over <= LIVE_TARGET else "OVER")
        print(f"{'run --viz ' + name:<42} {wall:8.2f} {wall / n * 1e3:9.3f} {over:+8.1%} "
              f"{'<= +30%' if name != 'none' else '':>7} {verdict:<4} {cpu[name]:7.2f} "
              f"{cpu[name] / cpu['none'] - 1:+8.1%}")
    print(f"{'view --save (in-process, rerun loaded)':<42} {view_s:8.2f} {view_s / n * 1e3:9.3f} {'':>8} "
          f"{'<= 10 s':>7} {'ok' if view_s <= VIEW_TARGET_S else 'OVER'}")
    print(f"{'pipeline view --save (whole command)':<42} {cli_s:8.2f} {cli_s / n * 1e3:9.3f} {'':>8} "
          f"{'<= 10 s':>7} {'ok' if cli_s <= VIEW_TARGET_S else 'OVER'}")
    print(f"view painted {messages} messages into a {rrd_mb:.0f} MB .rrd")


if __name__ == "__main__":
    main()
