"""``pipeline demo``: the whole system on a synthetic carpark, in one command and about a minute.

Synthesize the twin-deck carpark (``carpark-twin``: two identical decks joined by ramps, a loop on deck 0,
the same loop twice on deck 1 straight above it, deck 0's loop again), ingest it, run
the visual odometry once, then the rest of the system twice from the same odometry, with the learned
cells and with NeuroSLAM's CANNs (two processes, one per core), evaluate both against the ground truth,
and write everything a user wants to look at into one folder: the recordings, a side-by-side ``.rrd``,
the trajectory plot and the metrics table.
"""

from __future__ import annotations

import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

from pipeline import atomic
from pipeline.errors import PipelineError

ROUTE = "carpark-twin"
PRESET = "synth-carpark-twin"
SYSTEMS: dict[str, str] = {"learned": "ann", "neuroslam": "neuroslam"}
"""Demo run name -> backend of both hdcn and gcn."""
CELL_STAGES = ("vt", "hdcn", "gcn", "expmap")
NOVT_STAGES = ("hdcn", "gcn", "expmap")
"""Each system also runs without templates: there the map rests on the cells alone, which is where the
learned and NeuroSLAM cells differ (the learned-vs-NeuroSLAM check of metrics.md)."""
NOVT_MARGIN_PCT = 2.0
"""A map without templates may be worse than the VO by at most this much of the path (percent)."""
PI_MARGIN = (1.0, 0.1)
"""How much further than NeuroSLAM's CANNs the learned cells' decoded heading (degrees) and grid position
(cells) may stray from the odometry they integrate (RMS, runs without templates), for the check to pass."""


@dataclass(frozen=True)
class PathIntegration:
    """How far a run's decoded cell states stray from the odometry they integrate (``/hdcn/state``
    ``yaw_rad`` against ``yaw_input_rad``, ``/gcn/state`` ``*_cells`` against ``input_*_cells``), RMS over
    the frames once each ring's mean offset is removed (``stages.fidelity.ring_tracking_rms``)."""

    heading_deg: float
    """Head direction, degrees."""
    grid_cells: float
    """Grid position, x, y and z together, grid cells."""


def path_integration(path: Path) -> PathIntegration:
    """The decoded states' path-integration error of one recording (it must hold both cell channels)."""
    import numpy as np

    from pipeline import codec, topics
    from pipeline.compare import ring_periods
    from pipeline.recording import Recording
    from schemas import GcState, HdcState
    from stages.fidelity import ring_tracking_rms

    rec = Recording(path)
    for topic in (topics.HDCN_STATE, topics.GCN_STATE):
        if topic not in rec.channels:
            raise PipelineError(f"{path}: no {topic} channel to judge the cells' path integration by")
    hd = [codec.from_proto(HdcState, rec.decoder(topics.HDCN_STATE)(m.data))
          for m in rec.messages([topics.HDCN_STATE])]
    gc = [codec.from_proto(GcState, rec.decoder(topics.GCN_STATE)(m.data)) for m in rec.messages([topics.GCN_STATE])]
    yaw = np.array([(m.yaw_rad, m.yaw_input_rad) for m in hd])
    heading = math.degrees(ring_tracking_rms(yaw[:, 0], yaw[:, 1], 2 * math.pi))
    cells = ring_periods(rec, topics.GCN_STATE).get("*_cells", 36.0)
    grid = np.array([(m.x_cells, m.y_cells, m.z_cells, m.input_x_cells, m.input_y_cells, m.input_z_cells) for m in gc])
    axes = [ring_tracking_rms(grid[:, k], grid[:, k + 3], cells) for k in range(3)]
    return PathIntegration(heading, math.sqrt(sum(a * a for a in axes) / 3))


def _run(parent: Path, out: Path, names: list[str], sets: tuple[str, ...], command: str) -> tuple[str, float, int]:
    """One ``pipeline run`` (module level, so a worker process can run it)."""
    from pipeline.cli import _cv_one_thread, _resolve_params
    from pipeline.recording import Recording
    from pipeline.runner import run_stages

    _cv_one_thread()
    result = run_stages(Recording(parent), out, _resolve_params(names, PRESET, sets), command=command, force=True)
    return str(result.path), result.wall_s, result.frames


def _say(text: str) -> None:
    click.echo(text, err=True)


@click.command("demo")
@click.option("-o", "--output", type=click.Path(path_type=Path), default=Path("recordings/demo"), show_default=True,
              help="Folder for the world, recordings, .rrd, plot and metrics.")
@click.option("--frames", type=int, default=None, help="Frames of the carpark route [default: the whole route].")
@click.option("--seed", type=int, default=1, show_default=True, help="Textures and noise of the synthetic world.")
@click.option("--jobs", type=click.IntRange(1, 2), default=2, show_default=True,
              help="Processes for the two systems (one per core).")
@click.option("--viz", "viz_text", metavar="spawn|none", default=None,
              help="Open the viewer on the result [default: spawn on a terminal with a display, else none]. "
                   "demo.rrd is written either way.")
@click.option("--force", is_flag=True, help="Replace an earlier demo in the folder.")
def command(output: Path, frames: int | None, seed: int, jobs: int, viz_text: str | None, force: bool) -> None:
    """Synthesize a carpark, run the learned system and NeuroSLAM's on it, evaluate, write recordings/demo."""
    from pipeline.cli import _command_line, _cv_one_thread
    from pipeline.commands import evaluate
    from pipeline.ingest import IngestOptions, ingest
    from pipeline.synth import make_sequence
    from pipeline.synth.writer import write_sequence
    from pipeline.viz import default_spec, parse_viz, view_recordings

    from pipeline.plot import check_plot_path

    started = time.perf_counter()
    command_line = _command_line()
    try:
        check_plot_path(output / "trajectories.png")  # before a minute of work, not after
    except PipelineError as exc:
        raise PipelineError(f"the demo draws its trajectories: {exc}") from None
    if output.exists() and any(output.iterdir()) and not force:
        raise PipelineError(f"{output} holds an earlier demo; pass --force to replace it")
    spec = parse_viz(viz_text) if viz_text else default_spec()
    if any(t.kind not in ("spawn", "none") for t in spec.targets):
        raise PipelineError("demo --viz takes spawn or none (demo.rrd is always written)")
    output.mkdir(parents=True, exist_ok=True)
    _cv_one_thread()

    world = output / "world"
    seq = make_sequence(ROUTE, frames, seed)
    w = write_sequence(seq, world, force=True, command=command_line)  # replaces an earlier world when done
    _say(f"[1/5] synthesized {w.frames} frames of the {ROUTE} route in {w.wall_s:.1f} s -> {world}")

    rec = output / f"{ROUTE}.mcap"
    ingest(world, rec, IngestOptions(times=world / "times.txt", gt=world / "groundtruth_tum.txt", gt_format="tum"),
           force=True, command=command_line)
    vo_rec = output / f"{ROUTE}-vo.mcap"
    _path, vo_s, n = _run(rec, vo_rec, ["vo"], (), command_line)
    _say(f"[2/5] ingested and ran the visual odometry ({n} frames, {vo_s:.1f} s)")

    runs = {name: output / f"{name}.mcap" for name in SYSTEMS}
    novt = {name: output / f"{name}-novt.mcap" for name in SYSTEMS}
    t0 = time.perf_counter()
    jobs_args = [(vo_rec, runs[name], list(CELL_STAGES), (f"hdcn.backend={b}", f"gcn.backend={b}"), command_line)
                 for name, b in SYSTEMS.items()]
    jobs_args += [(vo_rec, novt[name], list(NOVT_STAGES), (f"hdcn.backend={b}", f"gcn.backend={b}"), command_line)
                  for name, b in SYSTEMS.items()]
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            done = list(pool.map(_run, *zip(*jobs_args, strict=True)))
    else:
        done = [_run(*a) for a in jobs_args]
    walls = ", ".join(f"{name} {wall:.1f} s" for name, (_p, wall, _n) in zip(SYSTEMS, done, strict=False))
    _say(f"[3/5] ran vt,hdcn,gcn,expmap with the learned cells and with NeuroSLAM's CANNs, and each without vt "
         f"({walls}; {time.perf_counter() - t0:.1f} s wall)")

    _say("[4/5] evaluated against the ground truth:")
    metrics, plot = output / "metrics.json", output / "trajectories.png"
    ctx = click.get_current_context()
    ctx.invoke(evaluate.command, runs=tuple(runs.values()) + tuple(novt.values()), json_path=metrics,
               plot_path=plot, force=True)
    rows = json.loads(metrics.read_text())
    check = cells_check(rows, {name: path_integration(p) for name, p in novt.items()})
    _write_table(output / "metrics.md", rows, check)
    _say(check)

    rrd = output / "demo.rrd"
    viz = parse_viz(f"save={rrd}" + (",spawn" if any(t.kind == "spawn" for t in spec.targets) else ""))
    view_recordings(list(runs.values()), viz, warn=lambda m: _say(f"warning: {m}"), force=True)
    _say(f"[5/5] wrote {rrd} (open it with `rerun {rrd}`)")
    listing = ", ".join(sorted(_listing(output)))
    click.echo(f"demo done in {time.perf_counter() - started:.0f} s: {output}/ holds {listing}")


def _listing(folder: Path) -> list[str]:
    return [p.name + ("/" if p.is_dir() else "") for p in folder.iterdir() if not p.name.startswith(".")]


def _system(row: dict[str, Any]) -> str:
    """``learned``, ``neuroslam``, ``learned-novt`` ... from an eval row's run label."""
    return str(row["run"]).split()[0]


def cells_check(rows: list[dict[str, Any]], pi: dict[str, PathIntegration]) -> str:
    """The learned-vs-NeuroSLAM check, on the runs without templates, where nothing but the cells and the
    odometry moves: each system's map is at most ``NOVT_MARGIN_PCT`` % of the path worse than the VO, the
    learned map no worse than NeuroSLAM's by more than that, and the learned cells' decoded heading and
    grid position stray from the odometry they integrate no further than NeuroSLAM's CANNs' do (plus
    ``PI_MARGIN``). ``pi`` holds each system's ``path_integration`` (``learned``, ``neuroslam``). One line,
    starting PASS or FAIL."""
    by = {(_system(r), r["trajectory"]): r for r in rows}
    vo = by[("learned", "vo")]["rmse_pct"]
    learned, neuro = by[("learned-novt", "expmap")]["rmse_pct"], by[("neuroslam-novt", "expmap")]["rmse_pct"]
    maps_ok = learned <= vo + NOVT_MARGIN_PCT and neuro <= vo + NOVT_MARGIN_PCT and learned <= neuro + NOVT_MARGIN_PCT
    a, b = pi["learned"], pi["neuroslam"]
    pi_ok = a.heading_deg <= b.heading_deg + PI_MARGIN[0] and a.grid_cells <= b.grid_cells + PI_MARGIN[1]
    return (f"{'PASS' if maps_ok and pi_ok else 'FAIL'} cells check (no vt): learned map {learned:.2f} %, "
            f"NeuroSLAM map {neuro:.2f} %, VO {vo:.2f} % of the path (each map within {NOVT_MARGIN_PCT:g} % of "
            f"the VO, learned within {NOVT_MARGIN_PCT:g} % of NeuroSLAM); decoded states from their odometry, "
            f"RMS: learned {a.heading_deg:.2f} deg, {a.grid_cells:.2f} cells, NeuroSLAM {b.heading_deg:.2f} deg, "
            f"{b.grid_cells:.2f} cells (learned no further, within {PI_MARGIN[0]:g} deg and {PI_MARGIN[1]:g} cells)")


def _write_table(path: Path, rows: list[dict[str, Any]], check: str = "") -> None:
    """The metrics as a Markdown table (the README's results table is made from it), with the closure
    columns on map rows, then the map-to-VO ratio and the cells check."""
    cols = [("run", "run"), ("trajectory", "trajectory"), ("frames", "frames"), ("time_cost_s", "time (s)"),
            ("path_length_m", "path (m)"), ("mae_m", "MAE (m)"), ("mae_pct", "MAE %"), ("rmse_m", "RMSE (m)"),
            ("rmse_pct", "RMSE %"), ("mte_m", "MTE (m)"), ("mte_pct", "MTE %"), ("ate_rmse_m", "ATE (m)"),
            ("rpe_rmse_m", "RPE (m)"), ("closures", "closures"), ("false_closures", "false"),
            ("closure_precision", "precision"), ("revisit_recall", "revisit recall")]

    def cell(v: Any) -> str:
        if v is None:
            return "--"
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(h for _k, h in cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(k, "")) for k, _h in cols) + " |" for r in rows]
    vo = {_system(r): r["rmse_m"] for r in rows if r["trajectory"] == "vo"}
    ratios = [f"{_system(r)} {r['rmse_m'] / vo[_system(r)]:.2f}" for r in rows
              if r["trajectory"] == "expmap" and vo.get(_system(r))]
    lines += ["", f"Map RMSE / VO RMSE: {', '.join(ratios)}."]
    if check:
        lines += ["", check + "."]
    atomic.write_text(path, "\n".join(lines) + "\n", force=True)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(command())
