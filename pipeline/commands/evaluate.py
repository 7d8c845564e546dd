"""``pipeline eval``: trajectory accuracy of runs against ground truth (the paper's Table I, plus ATE/RPE).

The numbers are defined in ``pipeline.evaluate``; trajectories are read by ``pipeline.trajectories``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

from pipeline import topics
from pipeline.errors import PipelineError

ASSOCIATIONS = ("auto", "frame", "time")
TRAJECTORY_KINDS = ("vo", "expmap")
GRAPH_TOPIC = topics.EXPMAP_GRAPH
TRAJECTORY_TOPIC = topics.EXPMAP_TRAJECTORY


@dataclass(frozen=True)
class Oracle:
    """Definition 8 of ``pipeline.evaluate``: the run's VO with a ground-truth closure at every revisit frame,
    solved with the run's pose graph and noise model, against the map and the VO at the same frames."""

    nodes: int
    """Poses in the oracle graph: the frames that have VO, map and ground-truth poses."""
    closures: int
    """Ground-truth closures added (one per frame with an earlier frame at the same place)."""
    rmse_m: float
    """The solved oracle graph's RMSE over those frames, metres (Sim(3) or SE(3), as the table)."""
    map_rmse_m: float
    """The run's map at the same frames, metres."""
    vo_rmse_m: float
    """The run's VO at the same frames, metres."""
    gt_length_rmse_m: float
    """The oracle with every link's length from the ground truth (the VO's turns kept), metres."""
    gt_turn_rmse_m: float
    """The oracle with every link's turn from the ground truth (the VO's lengths kept), metres."""
    gt_length_by_class: dict[str, dict[str, float]]
    """The oracle with the ground truth's lengths on one class of link only (``pipeline.evaluate``,
    definition 8: ``climbing``, ``turning``, ``level_straight``): per class its ``share`` of the links
    and ``rmse_m``, metres."""


@dataclass(frozen=True)
class Row:
    """One line of the table: one trajectory of one run, evaluated."""

    run: str
    recording: str
    trajectory: str
    topic: str
    backends: dict[str, str]
    groundtruth: str
    align: str
    associate: str
    frames: int
    matched: int
    time_cost_s: float | None
    path_length_m: float
    mae_m: float
    rmse_m: float
    mte_m: float
    ate_rmse_m: float
    rpe_rmse_m: float
    scale: float
    closures: int | None = None
    false_closures: int | None = None
    closure_precision: float | None = None
    revisit_recall: float | None = None
    oracle: Oracle | None = None

    def percent(self, value: float) -> float:
        return 100.0 * value / self.path_length_m if self.path_length_m > 0 else math.nan

    def as_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "run": self.run, "recording": self.recording, "trajectory": self.trajectory, "topic": self.topic,
            "backends": self.backends, "groundtruth": self.groundtruth, "align": self.align,
            "associate": self.associate, "frames": self.frames, "matched": self.matched,
            "time_cost_s": self.time_cost_s, "path_length_m": self.path_length_m,
            "mae_m": self.mae_m, "rmse_m": self.rmse_m, "mte_m": self.mte_m,
            "mae_pct": self.percent(self.mae_m), "rmse_pct": self.percent(self.rmse_m),
            "mte_pct": self.percent(self.mte_m), "ate_rmse_m": self.ate_rmse_m, "rpe_rmse_m": self.rpe_rmse_m,
            "scale": self.scale, "closures": self.closures, "false_closures": self.false_closures,
            "closure_precision": self.closure_precision, "revisit_recall": self.revisit_recall,
        }
        if self.oracle is not None:
            out["oracle"] = dataclasses.asdict(self.oracle)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


def _last_message(rec: Any, topic: str, schema: type) -> Any | None:
    """The last message of ``topic`` decoded as ``schema``, or None when the channel is absent or empty."""
    from pipeline import codec

    if topic not in rec.channels or not rec.channels[topic].message_count:
        return None
    last = None
    for m in rec.messages([topic]):
        last = m
    try:
        return codec.from_proto(schema, rec.decoder(topic)(last.data))
    except codec.CodecError as exc:
        raise PipelineError(f"{rec.path}: {topic} at frame {last.frame}: {exc}") from None


def _final_graph(rec: Any) -> Any | None:
    """The last ``/expmap/graph`` message (the final full graph; earlier ones may be partial snapshots)."""
    from schemas import ExpmapGraph

    return _last_message(rec, GRAPH_TOPIC, ExpmapGraph)


def _nodes_at_frames(rec: Any) -> tuple[Any, Any] | None:
    """(frames, active node per frame) from ``/expmap/trajectory``, or None when it is absent."""
    import numpy as np

    from schemas import Trajectory

    traj = _last_message(rec, TRAJECTORY_TOPIC, Trajectory)
    if traj is None or len(traj.node_id) != len(traj.frames):
        return None
    return np.asarray(traj.frames, dtype=np.int64), np.asarray(traj.node_id, dtype=np.int64)


def _closures(rec: Any, gt: Any, gap: int) -> Any | None:
    """Closure metrics of a run's final graph against the ground truth (pipeline.evaluate, 6-7)."""
    import numpy as np

    from pipeline import evaluate as ev

    graph = _final_graph(rec)
    active = _nodes_at_frames(rec)
    if graph is None or active is None:
        return None
    n = graph.num_nodes
    lf, lt = np.asarray(graph.link_from, dtype=np.int64), np.asarray(graph.link_to, dtype=np.int64)
    if len(graph.node_frame) != n or len(lf) != len(lt) or (len(lf) and max(lf.max(), lt.max()) >= n) \
            or (len(active[1]) and active[1].max() >= n):
        raise PipelineError(f"{rec.path}: {GRAPH_TOPIC} (final) has links or nodes out of range of its "
                            f"{n} nodes")
    frames = gt.poses.frames
    if not (frames >= 0).any():
        return None
    return ev.score_closures(np.asarray(graph.node_frame), lf, lt, active[0], active[1], frames, gt.poses.xyz,
                             gt.poses.quat_xyzw, gap=gap)


def _oracle(rec: Any, gt: Any, vo: Any, expmap: Any, gap: int, align: str) -> Oracle | None:
    """Definition 8 of ``pipeline.evaluate`` for one run (None without a VO or 3 frames it shares with the map
    and the ground truth)."""
    import numpy as np

    from pipeline import config
    from pipeline import evaluate as ev
    from stages import pose_graph as pg
    from stages.expmap import ExpmapParams

    if vo is None:
        return None
    frames = np.unique(vo.frames[vo.frames >= 0])
    for poses in (gt.poses, expmap):
        frames = frames[np.isin(frames, poses.frames)]
    if len(frames) < ev.MIN_PAIRS:
        return None

    def at(poses: Any) -> Any:
        order = np.argsort(poses.frames, kind="stable")
        return poses.take(order[np.searchsorted(poses.frames[order], frames)])

    g, v, m = at(gt.poses), at(vo), at(expmap)
    later, earlier = ev.oracle_closures(frames, g.xyz, ev.forward_axes(g.quat_xyzw), gap=gap)
    n, k = len(frames), len(later)
    recorded = rec.metadata.get("pipeline.stage.expmap", {}).get("params")
    try:
        params = config.params_from_json(ExpmapParams, "expmap", recorded) if recorded else ExpmapParams()
    except config.ConfigError as exc:
        raise PipelineError(f"{rec.path}: --oracle: {exc}") from None
    yaw, gyaw = ev.yaw_of(v.quat_xyzw), ev.yaw_of(g.quat_xyzw)
    try:
        units = 1.0 / ev.umeyama(v.xyz, g.xyz, True).scale  # VO units per metre
    except ValueError as exc:
        raise PipelineError(f"{rec.path}: --oracle: {exc}") from None
    seen = ev.relative_links(g.xyz[later], gyaw[later], g.xyz[earlier], gyaw[earlier])
    seen[:2] *= units
    link_from = np.concatenate([np.arange(n - 1), later])
    link_to = np.concatenate([np.arange(1, n), earlier])
    closure = np.arange(n - 1 + k) >= n - 1
    chain = ev.chain_links(v.xyz, yaw)
    truth = ev.chain_links(g.xyz, gyaw)
    truth[:2] *= units

    classes = ev.link_classes(g.xyz, gyaw)

    def solve(row: int | None, where: np.ndarray | None = None) -> float:
        links = chain.copy()
        if row is not None:
            links[row] = truth[row] if where is None else np.where(where, truth[row], chain[row])
        start = ev.integrate_links(v.xyz[0], yaw[0], links) if row is not None else (v.xyz, yaw)
        pose, _w, _it = pg.optimise(np.vstack([start[0].T, start[1]]), link_from, link_to,
                                    np.concatenate([links, seen], axis=1), closure, params.noise(),
                                    iterations=max(params.final_iterations, 50))
        return ev.aligned_rmse(pose[:3].T, g.xyz, align)

    try:
        return Oracle(nodes=n, closures=k, rmse_m=solve(None), map_rmse_m=ev.aligned_rmse(m.xyz, g.xyz, align),
                      vo_rmse_m=ev.aligned_rmse(v.xyz, g.xyz, align), gt_length_rmse_m=solve(0),
                      gt_turn_rmse_m=solve(3),
                      gt_length_by_class={name: {"share": float(np.mean(classes == c)),
                                                 "rmse_m": solve(0, classes == c)}
                                          for c, name in enumerate(ev.LINK_CLASSES)})
    except ValueError as exc:
        raise PipelineError(f"{rec.path}: --oracle: {exc}") from None


def _unique_stems(paths: tuple[Path, ...]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for p in paths:
        stem = p.stem or p.name
        seen[stem] = seen.get(stem, 0) + 1
        out.append(stem if seen[stem] == 1 else f"{stem}-{seen[stem]}")
    return out


def _span(poses: Any, by_frame: bool) -> str:
    if by_frame:
        frames = poses.frames[poses.frames >= 0]
        return f"frames {int(frames.min())}..{int(frames.max())}" if frames.size else "no frame indices"
    return f"{poses.times_ns[0] / 1e9:.3f}..{poses.times_ns[-1] / 1e9:.3f} s"


def _check_options(gt: Path | None, gt_format: str | None, gt_times: Path | None, max_diff: float,
                   outputs: list[tuple[str, Path | None]], export_tum: Path | None, plot_path: Path | None,
                   force: bool) -> None:
    from pipeline.atomic import check_output

    if gt is None and (gt_format or gt_times):
        raise PipelineError(f"{'--gt-format' if gt_format else '--gt-times'} needs --gt FILE")
    if gt is not None and gt_format is None:
        raise PipelineError(f"--gt {gt}: say which format it is with --gt-format tum|kitti")
    if gt_times is not None and gt_format != "kitti":
        raise PipelineError("--gt-times is for KITTI ground truth; TUM lines carry their own times")
    if not (math.isfinite(max_diff) and max_diff > 0):
        raise PipelineError(f"--max-diff must be a positive number of seconds, got {max_diff}")
    for option, path in outputs:
        if path is not None:
            try:
                check_output(path, force)
            except PipelineError as exc:
                raise PipelineError(f"{option}: {exc}") from None
    if plot_path is not None:
        from pipeline.plot import check_plot_path

        check_plot_path(plot_path)
    if export_tum is not None and export_tum.exists() and not export_tum.is_dir():
        raise PipelineError(f"--export-tum {export_tum}: exists and is not a folder")


@click.command("eval")
@click.argument("runs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--gt", "gt_path", type=click.Path(path_type=Path),
              help="Ground-truth file [default: each run's /groundtruth/pose].")
@click.option("--gt-format", type=click.Choice(["tum", "kitti"]), help="Format of --gt.")
@click.option("--gt-times", type=click.Path(path_type=Path),
              help="KITTI times.txt for --gt [default: pose k is frame k of the run].")
@click.option("--gt-axes", type=click.Choice(["auto", "camera", "flu"]), default="auto", show_default=True,
              help="Body axes of the ground truth: camera optical (KITTI, TUM), or forward-left-up like ours.")
@click.option("--align", type=click.Choice(["sim3", "se3"]), default="sim3", show_default=True,
              help="Umeyama alignment of each trajectory: sim3 also fits scale (monocular VO has none).")
@click.option("--associate", "associate_by", type=click.Choice(ASSOCIATIONS), default="auto", show_default=True,
              help="Pair poses by frame index or by time [auto: frames when the ground truth is indexed by frame].")
@click.option("--max-diff", type=float, default=0.01, show_default=True,
              help="Largest time difference, in seconds, of poses paired by time.")
@click.option("--export-tum", type=click.Path(path_type=Path), help="Folder to write the trajectories to, "
              "as TUM files for evo (RUN.groundtruth.tum, RUN.vo.tum, RUN.expmap.tum).")
@click.option("--plot", "plot_path", type=click.Path(path_type=Path),
              help="Top-down plot of ground truth and aligned trajectories (.png, .pdf, .svg).")
@click.option("--json", "json_path", type=click.Path(path_type=Path), help="Write the table as JSON rows.")
@click.option("--closure-gap", type=click.IntRange(min=1), default=30, show_default=True,
              help="A map link joining nodes created more than this many frames apart is a loop closure.")
@click.option("--oracle", is_flag=True,
              help="Also solve each run's VO with a ground-truth closure at every revisit frame (the run's own "
                   "pose graph and noise model) and report its RMSE beside the map's and the VO's: what "
                   "perfect place recognition would reach over this odometry.")
@click.option("--force", is_flag=True, help="Overwrite existing outputs.")
def command(runs: tuple[Path, ...], gt_path: Path | None, gt_format: str | None, gt_times: Path | None,
            gt_axes: str, align: str, associate_by: str, max_diff: float, export_tum: Path | None,
            plot_path: Path | None, json_path: Path | None, closure_gap: int, oracle: bool, force: bool) -> None:
    """Align each run's VO and experience-map trajectories to ground truth; print MAE, RMSE, MTE, ATE, RPE.

    Every trajectory is aligned separately (Umeyama, Sim(3) by default). Columns: frames, time cost
    (the stages' summed step times), ground-truth path length over the paired poses, MAE, RMSE and
    maximum trajectory error (MTE) in metres and in % of that length, ATE and RPE (evo's, RPE over
    one-frame steps), and the alignment's scale. Experience-map rows also score loop closure: closures
    (final-graph links between nodes more than --closure-gap frames apart), false ones (ground truth more
    than 2 m or 30 degrees apart), their precision, and revisit recall (share of revisit frames on which
    the map is on a node from an earlier visit within 2 m).
    """
    from pipeline import evaluate as ev
    from pipeline import trajectories as tj
    from pipeline.recording import Recording

    _check_options(gt_path, gt_format, gt_times, max_diff,
                   [("--json", json_path), ("--plot", plot_path)], export_tum, plot_path, force)
    max_diff_ns = round(max_diff * 1e9)
    rows: list[Row] = []
    plotted: list[tuple[int, str, str, Any]] = []  # (run index, kind, label, xyz in the ground truth's frame)
    segments: list[tuple[Any, bool]] = []  # closures to draw: (2 x 3 aligned ends, true?)
    exports: list[tuple[str, Any]] = []
    for index, (path, stem) in enumerate(zip(runs, _unique_stems(runs))):
        rec = Recording(path)
        for note in rec.notes:
            click.echo(f"note: {note}", err=True)
        if rec.recovery:
            click.echo(f"warning: {rec.recovery}", err=True)
        found = tj.run_trajectories(rec)
        if gt_path is not None:
            frame_times = {int(f): int(t) for poses, _ in found.values()
                           for f, t in zip(poses.frames, poses.times_ns) if f >= 0}
            assert gt_format is not None
            gt = tj.file_groundtruth(gt_path, gt_format, times_path=gt_times, frame_times=frame_times, axes=gt_axes)
        else:
            gt = tj.recording_groundtruth(rec, gt_axes)
        by = ("frame" if gt.by_frame else "time") if associate_by == "auto" else associate_by
        if by == "frame" and not (gt.poses.frames >= 0).any():
            raise PipelineError(f"--associate frame: {gt.source} has no frame indices; pair by time "
                                f"(--associate time)")
        run_backends = tj.backends(rec)
        described = tj.describe_backends(run_backends)
        label = f"{stem} ({described})" if described else stem
        exports.append((f"{stem}.groundtruth.tum", gt.poses))
        plotted.append((index, "gt", "ground truth", gt.poses.xyz))
        for kind in TRAJECTORY_KINDS:
            if kind not in found:
                continue
            poses, topic = found[kind]
            ri, ei = ev.associate(gt.poses, poses, by, max_diff_ns)
            if len(ri) < ev.MIN_PAIRS:
                how = "same frame index" if by == "frame" else f"times within --max-diff {max_diff} s"
                raise PipelineError(
                    f"{gt.source} ({_span(gt.poses, by == 'frame')}) and {path}:{topic} "
                    f"({_span(poses, by == 'frame')}) have {len(ri)} poses with the {how}; at least "
                    f"{ev.MIN_PAIRS} are needed (does this ground truth belong to this run?)")
            try:
                result = ev.evaluate_pairs(gt.poses, poses, ri, ei, align)
            except ValueError as exc:
                raise PipelineError(f"{path}:{topic}: {exc}") from None
            cost = tj.stage_time_s(rec, ["vo"] if kind == "vo" else None)
            cl = _closures(rec, gt, closure_gap) if kind == "expmap" and by == "frame" else None
            bound = None
            if oracle and kind == "expmap" and by == "frame":
                bound = _oracle(rec, gt, found["vo"][0] if "vo" in found else None, poses, closure_gap, align)
            if cl is not None:
                segments += _closure_segments(rec, cl, poses, result)
            rows.append(Row(
                run=label, recording=str(path), trajectory=kind, topic=topic,
                backends=run_backends, groundtruth=gt.source, align=align, associate=by, frames=len(poses),
                matched=result.matched, time_cost_s=cost, path_length_m=result.path_length, mae_m=result.mae,
                rmse_m=result.rmse, mte_m=result.mte, ate_rmse_m=result.ate_rmse, rpe_rmse_m=result.rpe_rmse,
                scale=result.alignment.scale,
                closures=None if cl is None else cl.closures,
                false_closures=None if cl is None else cl.false_closures,
                closure_precision=None if cl is None else cl.closure_precision,
                revisit_recall=None if cl is None else cl.revisit_recall, oracle=bound))
            exports.append((f"{stem}.{kind}.tum", poses))
            plotted.append((index, kind, label, result.alignment.apply_points(poses.xyz)))

    _print_table(rows, align, max_diff)
    if oracle:
        _print_oracles(rows)
    if align == "se3":
        click.echo("note: --align se3 keeps each estimate's own units (VO's trans_v has no metric scale), "
                   "so its errors are in those units, not metres", err=True)
    # --json and --export-tum are written together or not at all (pipeline.atomic).
    written = [(json_path, json.dumps([r.as_json() for r in rows], indent=2, allow_nan=False) + "\n")
               ] if json_path is not None else []
    _export(export_tum, exports, force, written)
    if json_path is not None:
        click.echo(f"wrote {json_path}: {len(rows)} rows", err=True)
    if plot_path is not None:
        _plot(plot_path, plotted, align, segments)


def _fmt(value: float | None, digits: int = 3) -> str:
    if value is None or not math.isfinite(value):
        return "--"
    return f"{value:.{digits}f}"


def _count(value: int | None) -> str:
    return "--" if value is None else str(value)


def _print_table(rows: list[Row], align: str, max_diff: float) -> None:
    sources = sorted({r.groundtruth for r in rows})
    how = sorted({"frame index" if r.associate == "frame" else f"time (within {max_diff} s)" for r in rows})
    click.echo(f"ground truth: {'; '.join(sources)}")
    click.echo(f"alignment: {'Sim(3)' if align == 'sim3' else 'SE(3)'} Umeyama, each trajectory on its own; "
               f"poses paired by {', '.join(how)}")
    header = ["run", "trajectory", "frames", "matched", "time_s", "path_m", "MAE_m", "MAE_%", "RMSE_m", "RMSE_%",
              "MTE_m", "MTE_%", "ATE_m", "RPE_m", "scale", "closures", "false", "precision", "recall"]
    table = [header]
    for r in rows:
        table.append([r.run, r.trajectory, str(r.frames), str(r.matched), _fmt(r.time_cost_s), _fmt(r.path_length_m),
                      _fmt(r.mae_m), _fmt(r.percent(r.mae_m), 2), _fmt(r.rmse_m), _fmt(r.percent(r.rmse_m), 2),
                      _fmt(r.mte_m), _fmt(r.percent(r.mte_m), 2), _fmt(r.ate_rmse_m), _fmt(r.rpe_rmse_m),
                      _fmt(r.scale, 4), _count(r.closures), _count(r.false_closures),
                      _fmt(r.closure_precision), _fmt(r.revisit_recall)])
    widths = [max(len(line[i]) for line in table) for i in range(len(header))]
    for line in table:
        cells = [line[0].ljust(widths[0]), line[1].ljust(widths[1])]
        cells += [cell.rjust(w) for cell, w in zip(line[2:], widths[2:])]
        click.echo("  ".join(cells).rstrip())


def _print_oracles(rows: list[Row]) -> None:
    for r in rows:
        if r.trajectory != "expmap":
            continue
        o = r.oracle
        if o is None:
            click.echo(f"oracle {r.run}: needs the run's VO and ground truth paired by frame")
            continue
        ratio = o.rmse_m / o.vo_rmse_m if o.vo_rmse_m > 0 else math.nan
        click.echo(f"oracle {r.run}: the VO with {o.closures} ground-truth closures over {o.nodes} frames: "
                   f"RMSE {o.rmse_m:.3f} m ({ratio:.2f} x the VO's {o.vo_rmse_m:.3f} m there); the map "
                   f"{o.map_rmse_m:.3f} m; with the ground truth's link lengths {o.gt_length_rmse_m:.3f} m, "
                   f"with its turns {o.gt_turn_rmse_m:.3f} m")
        by_class = ", ".join(f"{name.replace('_', ' ')} ({c['share']:.0%} of links) {c['rmse_m']:.3f} m"
                             for name, c in o.gt_length_by_class.items())
        click.echo(f"  with the ground truth's lengths on one class of link only: {by_class}")


def _export(folder: Path | None, exports: list[tuple[str, Any]], force: bool,
            written: list[tuple[Path, str]]) -> None:
    import io

    from pipeline.atomic import write_texts
    from pipeline.trajectories import write_tum

    files = list(written)
    if folder is not None:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise PipelineError(f"--export-tum {folder}: {exc.strerror or exc}") from None
        for name, poses in exports:
            text = io.StringIO()
            write_tum(text, poses)
            files.append((folder / name, text.getvalue()))
    if not files:
        return
    try:
        write_texts(files, force=force)
    except PipelineError as exc:
        raise PipelineError(f"{'--export-tum' if folder is not None else '--json'}: {exc}") from None
    if folder is not None:
        click.echo(f"wrote {len(exports)} TUM trajectories to {folder} (evo: evo_ape tum RUN.groundtruth.tum "
                   f"RUN.vo.tum -as)", err=True)


def _closure_segments(rec: Any, cl: Any, poses: Any, result: Any) -> list[tuple[Any, bool]]:
    """Each closure as the aligned map positions at its two nodes' creation frames."""
    import numpy as np

    graph = _final_graph(rec)
    node_frame = np.asarray(graph.node_frame, dtype=np.int64)
    aligned = result.alignment.apply_points(poses.xyz)
    where = {int(f): i for i, f in enumerate(poses.frames)}
    out = []
    for a, b, ok in zip(cl.link_from, cl.link_to, cl.true, strict=True):
        ia, ib = where.get(int(node_frame[a])), where.get(int(node_frame[b]))
        if ia is not None and ib is not None:
            out.append((np.stack([aligned[ia], aligned[ib]]), bool(ok)))
    return out


def _plot(path: Path, plotted: list[tuple[int, str, str, Any]], align: str,
          segments: list[tuple[Any, bool]] | None = None) -> None:
    import numpy as np

    from pipeline.plot import Curve, plot_topdown

    curves: list[Curve] = []
    for index, kind, label, xyz in plotted:
        same = [c for c in curves if c.kind == kind and c.xyz.shape == xyz.shape and np.array_equal(c.xyz, xyz)]
        if same:  # runs of one parent share their ground truth and VO: draw each once
            if kind != "gt":
                curves[curves.index(same[0])] = Curve(f"{same[0].label}, {label}", same[0].xyz, kind, same[0].group)
            continue
        name = label if kind == "gt" else f"{'VO' if kind == 'vo' else 'experience map'} {label}"
        if kind == "gt" and any(c.kind == "gt" for c in curves):
            name = f"ground truth {index + 1}"
        curves.append(Curve(name, np.asarray(xyz), kind, index))
    plane = plot_topdown(path, curves, segments=segments or [], title="top-down view in the ground-truth frame; "
                         f"{'Sim(3)' if align == 'sim3' else 'SE(3)'} Umeyama alignment per trajectory")
    click.echo(f"wrote {path} ({plane[0]}-{plane[1]} plane)", err=True)
