"""Cost of path integration: learned cells (numpy runtime) against the CANN teacher and NeuroSLAM.

Usage: python benchmarks/cells_speed.py [--frames N] [--recording REC.mcap]

Prints one table: per-frame stepping cost (HDCN for yaw and height as a batch of two, plus GCN),
whole-sequence replay throughput, the teacher's own cost (CANN1D for two rings, the separable 37^3
CANN), the NeuroSLAM Python port's HDC+GC cost from its timing.json, and, as the paper reports it, the
whole-run wall time, the cells' own stage timings and the peak resident memory of a
`pipeline run --stages vo,hdcn,gcn` on the same frames with the learned cells and with our NeuroSLAM
backends, plus the training wall times from the shipped training records.
"""

from __future__ import annotations

from _bench import SHARED, best_of  # first: sets the thread limits before numpy loads

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from models import shipped  # noqa: E402
from stages.cann import ring_encode, teacher_params  # noqa: E402
from stages.cellnet import CellNet, load_weights  # noqa: E402

TIMING = SHARED / "reference" / "openneuroslam_kitti07" / "timing.json"
KITTI = SHARED / "data" / "kitti07_f160"


def _whole_runs(backends: tuple[str, ...] = ("ann", "neuroslam")) -> dict[str, dict[str, float]]:
    """Per backend: whole-run wall time (s), the hdcn + gcn stage timings (ms/frame, the runner's own
    /timing channel) and the peak RSS (MB) of `pipeline run --stages vo,hdcn,gcn` on kitti07_f160, each in
    a child process, on the same frames."""
    if not KITTI.is_dir():
        return {}
    import time

    from pipeline.recording import Recording

    exe = Path(sys.executable).with_name("pipeline")
    out: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "k.mcap"
        subprocess.run([str(exe), "ingest", str(KITTI / "image_0_480x270"), "--times", str(KITTI / "times.txt"),
                        "-o", str(rec)], check=True, capture_output=True)
        for backend in backends:
            run = Path(tmp) / f"{backend}.mcap"
            argv = ["pipeline", "run", str(rec), "--stages", "vo,hdcn,gcn", "-o", str(run), "--viz", "none",
                    "--set", f"hdcn.backend={backend}", "--set", f"gcn.backend={backend}", "--force"]
            code = (f"import resource, sys\nfrom pipeline.cli import main\nsys.argv = {argv!r}\n"
                    "try:\n    main()\nexcept SystemExit:\n    pass\n"
                    "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
            t0 = time.perf_counter()
            res = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            out[backend] = {"wall_s": wall, "rss_mb": int(res.stdout.strip().splitlines()[-1]) / 1024,
                            **_stage_ms(Recording(run))}
    return out


def _stage_cpu_us(backend: str, frames: int = 1000) -> float:
    """CPU time (this process only, so a busy shared host inflates it far less than wall time) of the
    hdcn + gcn stages' ``step`` per frame, on a smooth synthetic drive, best of 3."""
    import time

    from pipeline import config
    from pipeline.stage import FrameInputs
    from schemas import VoOdometry
    from stages.gcn import GcnStage
    from stages.hdcn import HdcnStage

    rng = np.random.default_rng(1)
    odo = [VoOdometry(frame=i, trans_v=0.3, yaw_rot_v_rad=float(v)) for i, v in enumerate(rng.normal(0, 0.02, frames))]
    best = float("inf")
    for _ in range(3):
        stages = []
        for cls, name in ((HdcnStage, "hdcn"), (GcnStage, "gcn")):
            st = cls()
            ctx = st.setup(config.build_params(cls.Params, name, {"backend": backend}))
            stages.append((st, ctx, [st.init(ctx)]))
        t0 = time.process_time()
        for i, o in enumerate(odo):
            msgs: dict[str, object] = {"/vo/odometry": o}
            for st, ctx, state in stages:
                state[0], out = st.step(ctx, state[0], FrameInputs(i, i * 1000, msgs, "bench"))
                msgs.update(out)
        best = min(best, (time.process_time() - t0) / frames * 1e6)
    return best


def _stage_ms(rec: object) -> dict[str, float]:
    """Mean ms/frame of hdcn and gcn from a run's /timing/* channels (the runner's stage timings)."""
    from pipeline import codec
    from schemas import StageTiming

    ms: dict[str, float] = {}
    for stage in ("hdcn", "gcn"):
        topic = f"/{stage}/timing"
        dec = rec.decoder(topic)  # type: ignore[attr-defined]
        for m in rec.messages([topic]):  # type: ignore[attr-defined]
            ms.setdefault(stage, []).append(codec.from_proto(StageTiming, dec(m.data)).step_ms)  # type: ignore[arg-type]
    return {f"{k}_ms": float(np.mean(v)) for k, v in ms.items()}  # type: ignore[arg-type]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2000, help="frames per measurement")
    args = parser.parse_args(argv)
    n = args.frames
    rng = np.random.default_rng(0)
    yaw = np.cumsum(rng.normal(0, 0.03, size=(2, n)), axis=1)
    pos3 = np.cumsum(rng.normal(0, 0.03, size=(1, n, 3)), axis=1)
    hdcn, gcn = CellNet(load_weights(shipped("hdcn"))), CellNet(load_weights(shipped("gcn")))
    nh, ng = hdcn.config.input_size, gcn.config.input_size // 3
    enc_h = ring_encode(yaw.T, nh).astype(np.float32)  # (n, 2, nh)
    enc_g = ring_encode(pos3[0], ng).reshape(n, 1, 3 * ng).astype(np.float32)

    def step_all() -> None:
        sh, sg = hdcn.init_state(2), gcn.init_state(1)
        for t in range(n):
            sh, _ = hdcn.step(sh, enc_h[t])
            sg, _ = gcn.step(sg, enc_g[t])

    def run_all() -> None:
        hdcn.run(np.ascontiguousarray(enc_h.transpose(1, 0, 2)))
        gcn.run(np.ascontiguousarray(enc_g.transpose(1, 0, 2)))

    t1 = teacher_params("paper", nh).ring()
    t3 = teacher_params("paper", ng).torus(np.float32)
    steps3 = min(n, 300)

    def teacher1d() -> None:
        u = np.zeros((2, nh))
        for t in range(n):
            u = t1.step(u, t1.stimulus(yaw[:, t]))

    def teacher3d() -> None:
        u = t3.init_state()
        for t in range(steps3):
            u = t3.step(u, pos3[0, t])

    step_us = best_of(step_all, 3) / n * 1e6
    run_fps = n / best_of(run_all, 3)
    t1_us = best_of(teacher1d, 3) / n * 1e6
    t3_ms = best_of(teacher3d, 2) / steps3 * 1e3
    port_ms = json.loads(TIMING.read_text())["path_integration_hdc_plus_gc_ms_per_frame"] if TIMING.is_file() else None
    whole = _whole_runs()
    cpu = {b: _stage_cpu_us(b) for b in ("ann", "neuroslam")}
    train_s = {}
    for name in ("hdcn", "gcn"):
        rec = shipped(name).with_suffix(".train.json")
        if rec.is_file():
            data = json.loads(rec.read_text())
            # command_wall_s: the whole command (teacher data, training, fidelity); older records only
            # hold wall_s, the training loop.
            train_s[name] = data.get("command_wall_s", data["wall_s"])

    rows = [
        ("learned cells, stepping one frame (HDCN yaw+height, GCN)", f"{step_us:.1f}", "us/frame", "<= 100"),
        ("learned cells, whole-sequence replay", f"{run_fps:,.0f}", "frames/s", ">= 20,000"),
        (f"teacher CANN1D (paper), two rings of {nh}, one Euler step", f"{t1_us:.1f}", "us/frame", ""),
        (f"teacher CANN {ng}^3 (paper, separable), one Euler step", f"{t3_ms:.3f}", "ms/frame", ""),
    ]
    if port_ms is not None:
        rows.append(("NeuroSLAM port HDC + GC (timing.json)", f"{port_ms:.2f}", "ms/frame", ""))
        rows.append(("speed-up of learned cells over the port", f"{port_ms * 1e3 / step_us:,.0f}x", "", ""))
    for backend, us in cpu.items():
        rows.append((f"hdcn + gcn stage step, {backend} cells, CPU time", f"{us:.0f}", "us/frame",
                     "<= 300" if backend == "ann" else ""))
    for backend, w in whole.items():
        what = f"`pipeline run --stages vo,hdcn,gcn`, {backend} cells, kitti07_f160"
        rows.append((f"{what}: whole run", f"{w['wall_s']:.2f}", "s", ""))
        rows.append((f"{what}: hdcn + gcn stage timings", f"{w.get('hdcn_ms', 0) + w.get('gcn_ms', 0):.3f}",
                     "ms/frame", "<= 0.3" if backend == "ann" else ""))
        rows.append((f"{what}: peak RSS", f"{w['rss_mb']:.0f}", "MB", "<= 150" if backend == "ann" else ""))
    for name, s in train_s.items():
        budget = "<= 30"
        rows.append((f"training {name} (shipped training record)", f"{s / 60:.1f}", "min", budget))
    width = max(len(r[0]) for r in rows)
    print(f"path integration cost, 1 thread, {n} frames")
    for r in rows:
        print(f"{r[0]:<{width}}  {r[1]:>10}  {r[2]:<9} {r[3]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
