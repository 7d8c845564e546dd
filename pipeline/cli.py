"""``pipeline``: thin click commands over the library. Heavy imports live inside the commands so
``pipeline --help`` stays instant; every known failure is one line on stderr and a non-zero exit."""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one thread per numeric library in the hot path (2-core machines)

import shlex
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import click

from pipeline.errors import PipelineError


class _Group(click.Group):
    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except PipelineError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(1)
        except KeyboardInterrupt as exc:
            click.echo(f"interrupted{': ' + str(exc) if str(exc) else ''}", err=True)
            sys.exit(130)
        except BrokenPipeError:  # `pipeline inspect X | head`: the reader has gone, nothing to say
            sys.stderr.close()
            sys.exit(1)
        except OSError as exc:  # a read-only folder, a full disk, a file-size limit: one line, no traceback
            where = f" {exc.filename}" if exc.filename else ""
            click.echo(f"error:{where} {exc.strerror or exc}", err=True)
            sys.exit(1)


def _command_line() -> str:
    return shlex.join(["pipeline", *sys.argv[1:]])


@contextmanager
def _progress(total: int | None, label: str) -> Iterator[Callable[[int], None]]:
    """A progress bar on a terminal; silent when stderr is not one (CI, pipes)."""
    if not sys.stderr.isatty():
        yield lambda n: None
        return
    with click.progressbar(length=total, label=label, file=sys.stderr, show_pos=True) as bar:
        yield bar.update


def _cv_one_thread() -> None:
    """One OpenCV thread, and no OpenCV log lines: a bad image is reported once, by us, by name."""
    os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")
    import cv2

    cv2.setNumThreads(1)
    logging = getattr(cv2, "utils", None) and getattr(cv2.utils, "logging", None)
    if logging is not None:
        logging.setLogLevel(logging.LOG_LEVEL_SILENT)


def _warn_recovery(rec: Any) -> None:
    """Say once how the chain was found (``Recording.notes``) and what was incomplete or damaged in it
    (damage found while reading is said when this is called again after the read)."""
    if not getattr(rec, "_said_notes", False):
        for note in rec.notes:
            click.echo(f"note: {note}", err=True)
        rec._said_notes = True
    text = rec.recovery
    said = getattr(rec, "_said_recovery", None)
    if text and text != said:
        click.echo(f"warning: {text}", err=True)
        rec._said_recovery = text


@click.group(cls=_Group)
@click.version_option(package_name="pipeline")
def main() -> None:
    """Record-and-replay brain-inspired path integration on timestamped MCAP channels."""


# --- ingest -------------------------------------------------------------------------------------

@main.command()
@click.argument("source", type=click.Path(path_type=Path), required=False)
@click.option("-o", "--output", type=click.Path(path_type=Path), help="Recording to write "
              "[default: recordings/<source or odometry name>.mcap].")
@click.option("--times", type=click.Path(path_type=Path), help="KITTI times.txt or a TUM 't path' list "
              "(without SOURCE: the times of KITTI odometry poses).")
@click.option("--fps", type=float, help="Frame rate, when the source (or KITTI odometry) has no timestamps.")
@click.option("--gt", type=click.Path(path_type=Path), help="Ground-truth file.")
@click.option("--gt-format", type=click.Choice(["tum", "kitti"]), help="Format of --gt.")
@click.option("--odometry", type=click.Path(path_type=Path), help="Import odometry (wheel, IMU, another VO) as "
              "/vo/odometry + /vo/pose, which the cells and the map read; SOURCE is then optional.")
@click.option("--odometry-format", type=click.Choice(["tum", "kitti", "csv"]), help="tum: 't x y z qx qy qz qw'; "
              "kitti: 3x4 [R|t] per line; csv: header 't,x,y,z,yaw' (poses) or 't,trans,dyaw,dz' (increments).")
@click.option("--odometry-scale", type=float, default=1.0, show_default=True,
              help="Grid cells per metre (NeuroSLAM's VO moves about 0.7 per metre on KITTI, at most 0.4 a frame).")
@click.option("--odometry-yaw", type=click.Choice(["heading", "motion"]), default="heading", show_default=True,
              help="heading: turn with the body's orientation; motion: with the direction of travel "
              "(dead reckoning then reproduces the path exactly).")
@click.option("--odometry-axes", type=click.Choice(["robot", "camera", "zup-camera"]),
              help="robot: z up, x forward [tum default]; camera: y down, z forward, as KITTI [kitti default]; "
              "zup-camera: z up, camera z forward (TUM RGB-D ground truth).")
@click.option("--topic", help="Image channel of an MCAP source (needed when it has several).")
@click.option("--every", type=int, default=None, help="Keep every Nth frame (NeuroSLAM's frame step).")
@click.option("--skip-bad", is_flag=True, help="Leave out unreadable images (listed in the metadata).")
@click.option("--preset", help="Take --gt-format, --fps and --every defaults from a preset.")
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
def ingest(source: Path | None, output: Path | None, times: Path | None, fps: float | None, gt: Path | None,
           gt_format: str | None, odometry: Path | None, odometry_format: str | None, odometry_scale: float,
           odometry_yaw: str, odometry_axes: str | None, topic: str | None, every: int | None, skip_bad: bool,
           preset: str | None, force: bool) -> None:
    """Record an image folder, a video file or an MCAP bag as /camera/image (+ /groundtruth/pose), and/or
    odometry from another source as /vo/odometry (then `pipeline run REC --stages hdcn,gcn,expmap`)."""
    from pipeline import config
    from pipeline.ingest import NOTHING_TO_INGEST, IngestOptions
    from pipeline.ingest import ingest as do_ingest

    _cv_one_thread()
    defaults: dict[str, Any] = config.load_preset(preset).get("ingest", {}) if preset else {}
    known = {"gt_format", "fps", "every"}
    if set(defaults) - known:
        raise PipelineError(f"preset {preset}: unknown [ingest] keys {', '.join(sorted(set(defaults) - known))}")
    opts = IngestOptions(times=times, fps=fps if fps is not None else defaults.get("fps"), gt=gt,
                         gt_format=gt_format or (defaults.get("gt_format") if gt else None), topic=topic,
                         skip_bad=skip_bad, every=every if every is not None else int(defaults.get("every", 1)),
                         odometry=odometry,
                         odometry_format=odometry_format, odometry_scale=odometry_scale, odometry_yaw=odometry_yaw,
                         odometry_axes=odometry_axes)
    named = source if source is not None else odometry
    if named is None:
        raise PipelineError(NOTHING_TO_INGEST)
    output = output or Path("recordings") / f"{named.stem or named.name}.mcap"
    with _progress(None, f"ingest {named.name}") as bar:
        res = do_ingest(source, output, opts, force=force, command=_command_line(), progress=bar)
    if source is None:
        msg = f"wrote {res.path}: {res.frames} frames of odometry from {odometry} (no images)"
    else:
        msg = f"wrote {res.path}: {res.frames} frames {res.width}x{res.height}"
        if odometry:
            msg += f", odometry at {res.odometry_frames}"
    if opts.gt:
        msg += f", {res.gt_frames} ground-truth poses"
    if res.skipped:
        msg += f", skipped {len(res.skipped)} unreadable ({', '.join(str(s['name']) for s in res.skipped[:5])})"
    click.echo(msg)
    for warning in res.warnings:
        click.echo(f"warning: {warning}", err=True)


# --- run / replay -------------------------------------------------------------------------------

def _resolve_params(names: list[str], preset: str | None, sets: tuple[str, ...]) -> list[tuple[type, Any]]:
    from pipeline import config, registry

    classes = [registry.get(n) for n in names]
    preset_values = config.load_preset(preset) if preset else {}
    overrides = config.parse_sets(sets, names)
    staged = []
    for cls in classes:
        values: dict[str, Any] = {}
        table = preset_values.get(cls.name, {})
        if not isinstance(table, dict):
            raise PipelineError(f"preset {preset}: [{cls.name}] must be a table")
        values.update(table)
        values.update(overrides.get(cls.name, {}))
        staged.append((cls, config.build_params(cls.Params, cls.name, values)))
    return staged


def _report(result: Any) -> None:
    per = ", ".join(f"{k} {v:.3f} ms/frame" for k, v in result.stage_ms.items())
    fps = result.frames / result.wall_s if result.wall_s > 0 else float("inf")
    click.echo(f"wrote {result.path}: {result.frames} frames in {result.wall_s:.2f} s ({fps:.0f} frames/s; {per})")


_viz_option = click.option(
    "--viz", "viz_text", metavar="spawn|connect[=URL]|serve[=PORT]|save=FILE.rrd|none",
    help="Show the run live in rerun (several: comma-separated) [default: spawn on a terminal with a "
         "display, none when headless or in CI].")


def _viz_sink(viz_text: str | None, output: Path, force: bool) -> Any:
    """The live viewer sink of a run (None: nothing to show); rerun loads only when it is used."""
    from pipeline import viz

    return viz.live_sink(viz.parse_viz(viz_text), str(output.resolve()),
                         lambda text: click.echo(f"warning: {text}", err=True), force=force)


_parent_option = click.option("--parent", type=click.Path(path_type=Path),
                              help="Where the recording's parent is now, when it was moved.")
_strict_option = click.option("--strict", is_flag=True,
                              help="Refuse a damaged recording instead of reading what precedes the damage.")


@main.command()
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path),
              help="Recording to write [default: <recording>-<stages>.mcap beside it].")
@click.option("--stages", "stage_list", default="vo", show_default=True, help="Comma-separated stages.")
@click.option("--preset", help="Preset name (see `pipeline presets`) or a .toml file.")
@click.option("--set", "sets", multiple=True, metavar="STAGE.PARAM=VALUE", help="Override a parameter.")
@click.option("--flat", is_flag=True, help="Write one self-contained file (copy the parent's channels) "
              "instead of a layer over the parent.")
@_parent_option
@_strict_option
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
@_viz_option
def run(recording: Path, output: Path | None, stage_list: str, preset: str | None, sets: tuple[str, ...],
        flat: bool, parent: Path | None, strict: bool, force: bool, viz_text: str | None) -> None:
    """Run stages over a recording and write a new one layered on it (its parent)."""
    from pipeline.recording import Recording
    from pipeline.runner import run_stages

    _cv_one_thread()
    names = [s.strip() for s in stage_list.split(",") if s.strip()]
    if not names:
        raise PipelineError("--stages names no stage")
    staged = _resolve_params(names, preset, sets)
    rec = Recording(recording, parent=parent, strict=strict)
    _warn_recovery(rec)
    output = output or recording.with_name(f"{recording.stem}-{'-'.join(names)}.mcap")
    count = max((rec.channels[t].message_count for c, _ in staged for t in (p.topic for p in c.inputs)
                 if t in rec.channels), default=None)
    sink = _viz_sink(viz_text, output, force)
    with _progress(count, f"run {','.join(names)}") as bar:
        result = run_stages(rec, output, staged, command=_command_line(), force=force, progress=bar, sink=sink,
                            flat=flat)
    _report(result)
    _warn_recovery(rec)  # damage met while reading is said once more, after the run
    if sink is not None:
        sink.linger()


@main.command()
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="Self-contained file to write.")
@_parent_option
@_strict_option
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
def flatten(recording: Path, output: Path, parent: Path | None, strict: bool, force: bool) -> None:
    """Write a layered recording and its whole chain as one self-contained MCAP file."""
    from pipeline.recording import Recording
    from pipeline.recording import flatten as do_flatten

    rec = Recording(recording, parent=parent, strict=strict)
    _warn_recovery(rec)
    do_flatten(rec, output, force=force, command=_command_line())
    _warn_recovery(rec)
    click.echo(f"wrote {output}: {len(rec.channels)} channels from {len(rec.chain())} file(s), "
               f"{output.stat().st_size / 1e6:.2f} MB")


@main.command()
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("--stage", "stage_name", required=True, help="The stage to rerun.")
@click.option("--set", "sets", multiple=True, metavar="STAGE.PARAM=VALUE", help="Override a recorded parameter.")
@click.option("-o", "--output", type=click.Path(path_type=Path),
              help="Recording to write [default: <recording>-replay-<stage>.mcap beside it].")
@click.option("--only", is_flag=True,
              help="Rerun the stage alone; its recorded downstream stages' channels and records are dropped "
                   "(they would be stale) [default: rerun them too].")
@click.option("--downstream", is_flag=True, hidden=True, help="The default (kept for old scripts).")
@_parent_option
@_strict_option
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
@_viz_option
def replay(recording: Path, stage_name: str, sets: tuple[str, ...], output: Path | None, only: bool,
           downstream: bool, parent: Path | None, strict: bool, force: bool, viz_text: str | None) -> None:
    """Rerun a stage (and every recorded stage downstream of it) from recorded inputs; print what changed."""
    from pipeline import registry
    from pipeline.recording import Recording
    from pipeline.replay import channel_changes, default_output
    from pipeline.replay import replay as do_replay

    _cv_one_thread()
    if only and downstream:
        raise PipelineError("--only and --downstream contradict each other (downstream stages rerun by default)")
    rec = Recording(recording, parent=parent, strict=strict)
    _warn_recovery(rec)
    cls = registry.get(stage_name)
    output = output or default_output(recording, stage_name)
    count = max((rec.channels[p.topic].message_count for p in cls.inputs if p.topic in rec.channels),
                default=None)
    sink = _viz_sink(viz_text, output, force)
    with _progress(count, f"replay {stage_name}") as bar:
        result = do_replay(rec, stage_name, sets=sets, output=output, only=only, force=force,
                           command=_command_line(), progress=bar, sink=sink,
                           note=lambda text: click.echo(text, err=True))
    _report(result.run)
    _warn_recovery(rec)
    if sink is not None:
        sink.linger()
    new = Recording(result.path)
    topics = [p.topic for n in result.stages for p in registry.get(n).outputs]
    for topic, d in channel_changes(rec, new, topics):
        count_new = new.channels[topic].message_count if topic in new.channels else 0
        if d is None:
            click.echo(f"{topic}: new channel ({count_new} messages)")
            continue
        if d.identical_bytes:
            click.echo(f"{topic}: identical ({count_new} messages)")
            continue
        extra = f"; frames only in old {d.only_in_old}, only in new {d.only_in_new}" if (
            d.only_in_old or d.only_in_new) else ""
        click.echo(f"{topic}: changed{extra}")
        for f in d.fields:
            click.echo(f"  {f.field:<28} max |delta| {f.max_abs:.6g}  "
                       f"({f.frames_differing}/{f.frames_compared} frames)")
    for topic in result.dropped_topics:
        click.echo(f"{topic}: dropped (stale: its stage was not rerun)")
    _report_trajectory_change(rec, new)


def _report_trajectory_change(old: Any, new: Any) -> None:
    """Where the recording has ground truth: each trajectory's error before and after the replay."""
    from pipeline.evaluate import evaluate
    from pipeline.trajectories import recording_groundtruth, run_trajectories

    from pipeline.topics import GROUNDTRUTH_POSE

    if GROUNDTRUTH_POSE not in new.channels:
        return
    try:
        gt = recording_groundtruth(new)
        before, after = run_trajectories(old), run_trajectories(new)
    except PipelineError:
        return
    for name, (poses, _topic) in after.items():
        if name not in before:
            continue
        try:
            e_old = evaluate(gt.poses, before[name][0], by="frame")
            e_new = evaluate(gt.poses, poses, by="frame")
        except ValueError:
            continue
        click.echo(f"{name} trajectory error (Sim(3) RMSE against ground truth): {e_old.rmse:.4f} m -> "
                   f"{e_new.rmse:.4f} m ({e_new.rmse - e_old.rmse:+.4f} m, {e_new.percent(e_new.rmse):.2f}% of "
                   f"the {e_new.path_length:.1f} m path)")


# --- inspect / export / presets -----------------------------------------------------------------

def _fmt_time(ns: int) -> str:
    return f"{ns / 1e9:.6f}"


def _printable(value: Any) -> str:
    """Text from a recording, safe for a terminal: control characters (escape sequences) shown as ?."""
    return "".join(ch if ch.isprintable() else "?" for ch in str(value))


@main.command()
@click.argument("recording", type=click.Path(path_type=Path))
@_parent_option
@_strict_option
def inspect(recording: Path, parent: Path | None, strict: bool) -> None:
    """Print channels, stages, provenance and attachments of a recording (read through its chain)."""
    import json

    from pipeline import provenance
    from pipeline.recording import Recording

    rec = Recording(recording, parent=parent, strict=strict)
    ranges = rec.time_ranges()  # reads every message, so any damage is known before the status line
    _warn_recovery(rec)
    size = recording.stat().st_size
    click.echo(f"{_printable(recording)}  {size / 1e6:.2f} MB  {rec.status()}")
    click.echo(f"sha256 {rec.sha256()}")
    if rec.layered:
        click.echo("layered on: " + " <- ".join(_printable(p) for p in rec.chain_paths()[1:]))
    click.echo("\nchannels:")
    width = max((len(t) for t in rec.channels), default=10)
    for topic, info in sorted(rec.channels.items()):
        start, end = ranges.get(topic, (0, 0))
        count = info.message_count
        span = f"{_fmt_time(start)} .. {_fmt_time(end)} s" if topic in ranges else "no messages"
        where = "" if topic in rec.file.channels else "  (inherited)"
        click.echo(f"  {_printable(topic):<{width}}  {_printable(info.schema_name or '(schemaless)'):<26} "
                   f"{count:>7} msgs  {span}{where}")
    stages = provenance.stage_records(rec.metadata)
    if stages:
        click.echo("\nstages:")
        for name, data in sorted(stages.items()):
            click.echo(f"  {_printable(name)} v{_printable(data.get('version', '?'))}  params sha256 "
                       f"{_printable(data.get('params_sha256', '')[:12])}")
            try:
                params = json.loads(data.get("params", "{}"))
            except json.JSONDecodeError:
                params = {}
            if not isinstance(params, dict):
                params = {}
            for k, v in sorted(params.items()):
                click.echo(f"      {_printable(k)} = {_printable(json.dumps(v))}")
            for k, v in sorted(data.items()):
                if k not in ("name", "version", "params", "params_sha256"):
                    click.echo(f"    {_printable(k)}: {_printable(v)}")
    for title, key in (("run", provenance.RUN), ("run summary", provenance.RUN_SUMMARY),
                       ("parent", provenance.PARENT), ("source", provenance.SOURCE)):
        if key in rec.metadata:
            click.echo(f"\n{title}:")
            for k, v in rec.metadata[key].items():
                click.echo(f"  {_printable(k)}: {_printable(v)}")
    others = [k for k in rec.metadata if not k.startswith("pipeline.")]
    for k in others:
        click.echo(f"\nmetadata {_printable(k)}:")
        for key, value in rec.metadata[k].items():
            click.echo(f"  {_printable(key)}: {_printable(value)}")
    atts = rec.attachments()
    if atts:
        click.echo("\nattachments:")
        for a in atts:
            click.echo(f"  {_printable(a.name)}  {_printable(a.media_type)}  {len(a.data)} bytes")


@main.command()
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("--topic", required=True, help="Channel to export.")
@click.option("-o", "--output", type=click.Path(path_type=Path), help="File to write [default: stdout].")
@click.option("--format", "fmt", type=click.Choice(["csv", "tum"]), default="csv", show_default=True,
              help="tum: 'time x y z qx qy qz qw' for pose channels (evo reads it).")
@click.option("--arrays", is_flag=True, help="Include array fields (as JSON lists) and byte counts.")
@_parent_option
@_strict_option
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
def export(recording: Path, topic: str, output: Path | None, fmt: str, arrays: bool, parent: Path | None,
           strict: bool, force: bool) -> None:
    """Write one channel as CSV (frame, time, flattened fields) or as a TUM trajectory."""
    from pipeline.atomic import atomic_output, check_output
    from pipeline.export import write_csv, write_tum
    from pipeline.recording import Recording

    rec = Recording(recording, parent=parent, strict=strict)
    _warn_recovery(rec)
    if output is not None:
        check_output(output, force)
    writer = write_tum if fmt == "tum" else write_csv
    if output is None:
        count = writer(rec, topic, sys.stdout, arrays=arrays)
    else:
        with atomic_output(output, force=force, checked=True) as f:
            count = writer(rec, topic, f, arrays=arrays)
        click.echo(f"wrote {output}: {count} rows", err=True)
    _warn_recovery(rec)


# --- learned cells ----------------------------------------------------------------------------

_NETWORK = click.Choice(["hdcn", "gcn"])


@main.command()
@click.argument("network", type=_NETWORK)
@click.option("--teacher", default="paper", show_default=True,
              help="Teacher: paper, brainpy-example, or a TOML file of CANN parameters.")
@click.option("--cells", type=click.IntRange(min=9), default=37, show_default=True,
              help="Neurons per ring (the paper: 25, 37, 49).")
@click.option("--sequences", type=int, default=300, show_default=True,
              help="Teacher sequences made once (80 % train, 20 % validation).")
@click.option("--epochs-input", type=int, default=20, show_default=True, help="Stage 1: input net to the stimulus.")
@click.option("--epochs", type=int, default=80, show_default=True, help="Stage 2: LSTM to the teacher's activity.")
@click.option("--epochs-joint", type=int, default=40, show_default=True, help="Stage 3: both together (0: skip).")
@click.option("--batch", "batch_size", type=int, default=4, show_default=True, help="Sequences per Adam step.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--lr", type=float, default=1e-2, show_default=True, help="OneCycle peak learning rate.")
@click.option("--fidelity-sequences", type=int, default=20, show_default=True,
              help="Fresh test sequences scored for the training record.")
@click.option("-o", "--output", type=click.Path(path_type=Path),
              help="Weights file [default: models/NETWORK.npz in the package].")
@click.option("--force", is_flag=True, help="Overwrite existing weights and record.")
def train(network: str, teacher: str, cells: int, sequences: int, epochs_input: int, epochs: int,
          epochs_joint: int, batch_size: int, seed: int, lr: float, fidelity_sequences: int,
          output: Path | None, force: bool) -> None:
    """Generate teacher data and train HDCN or GCN stage-wise (needs the train extra)."""
    from models import shipped
    from pipeline.train_cells import TrainRecipe, record_path, train_network

    if min(epochs_input, epochs) < 1 or sequences < 2 or epochs_joint < 0 or batch_size < 1:
        raise PipelineError("--epochs-input/--epochs/--batch must be at least 1, --sequences at least 2")
    out = output or shipped(network)
    recipe = TrainRecipe(network, teacher=teacher, cells=cells, sequences=sequences, epochs_input=epochs_input,
                         epochs=epochs, epochs_joint=epochs_joint, batch_size=batch_size, lr=lr, seed=seed,
                         fidelity_sequences=fidelity_sequences)
    with _progress(epochs_input + epochs + epochs_joint, f"train {network}") as bar:
        record = train_network(recipe, out, force=force, command=_command_line(), progress=bar)
    click.echo(f"wrote {out} (sha256 {record['weights_sha256'][:12]}) and {record_path(out)} "
               f"in {record['wall_s']:.0f} s; final validation loss {record['val_loss'][-1]:.3g}")
    _print_fidelity(network, record["fidelity"])


def _print_fidelity(network: str, fid: dict[str, Any]) -> None:
    rows = [("", fid)] if network == "hdcn" else [(f"{axis}: ", fid[axis]) for axis in "xyz"]
    for label, f in rows:
        click.echo(f"{network} {label}mean {f['mean_abs_deg']:.3f} deg, p99 {f['p99_abs_deg']:.3f} deg, "
                   f"max {f['max_abs_deg']:.3f} deg over {f['sequences']} sequences, {f['steps']} steps")
    corr = fid.get("activity_corr")
    click.echo(f"{network} teacher {fid.get('teacher', '?')}, {fid.get('cells', '?')} cells; activity correlation "
               + (f"{corr:.5f}" if corr is not None else "n/a (this network outputs no activity)"))


@main.command()
@click.argument("network", type=_NETWORK)
@click.option("--weights", help="Weights file or shipped variant (e.g. brainpy-example, paper-25) [default: shipped].")
@click.option("--teacher", help="Teacher to compare with (paper, brainpy-example, FILE.toml) [default: the "
              "one recorded in the weights].")
@click.option("--cells", type=click.IntRange(min=9), help="Neurons per ring of --teacher [default: the weights'].")
@click.option("--sequences", type=int, default=20, show_default=True)
@click.option("--length", type=int, help="Steps per sequence [default: random in 3750-5000].")
@click.option("--seed", type=int, default=1, show_default=True)
@click.option("--json", "json_path", type=click.Path(path_type=Path), help="Write the figures as JSON.")
@click.option("--plot", "plot_dir", type=click.Path(path_type=Path),
              help="Draw the paper's Figs. 6-9 from these sequences into this folder (needs matplotlib).")
@click.option("--run", "runs", multiple=True, type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="hdcn: also report the lag of a run's decoded yaw behind its integrated input (repeatable).")
def fidelity(network: str, weights: str | None, teacher: str | None, cells: int | None, sequences: int,
             length: int | None, seed: int, json_path: Path | None, plot_dir: Path | None,
             runs: tuple[Path, ...]) -> None:
    """How closely a network replicates its teacher CANN on fresh random sequences."""
    import json

    from pipeline.train_cells import fidelity as measure
    from stages.cann import teacher_params
    from stages.fidelity import teacher_of
    from stages.learned_cells import load_net

    net, _sha = load_net(network, str(weights or ""))
    try:
        tp = teacher_params(teacher, cells) if teacher else teacher_of(net.weights).with_cells(cells)
    except ValueError as exc:
        raise PipelineError(str(exc)) from None
    keep: list | None = [] if plot_dir is not None else None
    fid = measure(network, net, seed, sequences, length, tp, keep=keep) if sequences > 0 else {}
    if fid:
        _print_fidelity(network, fid)
    if runs:
        from pipeline.train_cells import run_lags

        fid["runs"] = run_lags(runs)
        for name, r in fid["runs"].items():
            click.echo(f"{name}: {r['backend']} yaw lags its integrated input by {r['lag_frames']:.3f} frames "
                       f"(cross-correlation; {r['frames']} frames, turned {r['turned_deg']:.0f} deg); "
                       f"|decoded - input| mean {r['mean_abs_deg']:.3f} deg, max {r['max_abs_deg']:.3f} deg")
    if json_path is not None:
        from pipeline import atomic

        atomic.write_text(json_path, json.dumps(fid, indent=2) + "\n", force=True)
    if plot_dir is not None:
        from pipeline.fidelity_plots import draw

        for path in draw(network, keep or [], fid, plot_dir):
            click.echo(f"wrote {path}")


@main.command("export-onnx")
@click.argument("network", type=_NETWORK)
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True)
@click.option("--weights", type=click.Path(path_type=Path), help="Weights file [default: shipped].")
@click.option("--force", is_flag=True)
def export_onnx(network: str, output: Path, weights: Path | None, force: bool) -> None:
    """Write a single-step ONNX model (x, state in -> y, state out) for edge runtimes."""
    from pipeline.recording import check_output
    from stages.learned_cells import load_net

    check_output(output, force)
    net, _sha = load_net(network, str(weights or ""))
    try:
        from pipeline import training
    except ImportError as exc:
        raise PipelineError(f"export-onnx needs the train extra: pip install -e '.[train]' ({exc})") from None
    from pipeline.atomic import atomic_path

    with atomic_path(output, force=force, checked=True) as tmp:
        training.export_onnx(net.weights, tmp)
    click.echo(f"wrote {output}")


@main.command()
def presets() -> None:
    """List the presets of configs/."""
    from pipeline import config

    for name in config.preset_names():
        click.echo(f"{name:<16} {config.preset_description(name)}")


def _register_command_modules() -> None:
    import importlib

    from pipeline.commands import COMMAND_MODULES

    for module in COMMAND_MODULES:
        main.add_command(importlib.import_module(f"pipeline.commands.{module}").command)


_register_command_modules()

if __name__ == "__main__":
    main()
