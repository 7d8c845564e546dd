"""The results folder: ``trials.csv`` (one row per trial), ``trials.json`` (the same, exact, for
``--resume``), ``best.toml`` (a preset for ``pipeline run --preset``), the plots, the kept recordings.

Every file is written through ``pipeline.atomic`` (a temporary file of its own, fsync, rename), so an
interrupted sweep leaves complete files.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
from pathlib import Path
from typing import Any

from pipeline import atomic
from pipeline.errors import PipelineError
from pipeline.sweep.objective import Objective
from pipeline.sweep.spec import SweepSpec

TABLE = "trials.csv"
LOG = "trials.json"
BEST = "best.toml"
OBJECTIVE_PLOT = "objective.png"
TRAJECTORY_PLOT = "best_trajectory.png"
TRIALS_DIR = "trials"


def _atomic(path: Path, text: str) -> None:
    atomic.write_text(path, text, force=True)


def trial_folder(folder: Path, number: int) -> Path:
    return folder / TRIALS_DIR / f"{number:03d}"


def load_log(folder: Path) -> list[dict[str, Any]]:
    """The rows an earlier run of the sweep wrote (empty when there is none)."""
    path = folder / LOG
    if not path.is_file():
        return []
    try:
        rows = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise PipelineError(f"{path}: cannot read the earlier sweep's trials ({exc}); move it away to start "
                            f"anew") from None
    if not isinstance(rows, list) or not all(isinstance(r, dict) and "params" in r for r in rows):
        raise PipelineError(f"{path}: not a sweep's trial log; move it away to start anew")
    return rows


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if not math.isfinite(value) else repr(value)
    return str(value)


def write_table(folder: Path, spec: SweepSpec, rows: list[dict[str, Any]]) -> None:
    """``trials.csv`` and ``trials.json`` from the rows so far, in trial order."""
    rows = sorted(rows, key=lambda r: r["trial"])
    names = sorted({k for r in rows for k in r.get("metrics", {})})
    header = ["trial", "status", "objective", *[d.name for d in spec.space], *names, "wall_s", "resumed", "error"]
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    for r in rows:
        writer.writerow([r["trial"], r["status"], _fmt(r.get("objective")),
                         *[_fmt(r["params"].get(d.name)) for d in spec.space],
                         *[_fmt(r.get("metrics", {}).get(n)) for n in names],
                         _fmt(r.get("wall_s")), "yes" if r.get("resumed") else "", r.get("error", "")])
    _atomic(folder / TABLE, out.getvalue())
    _atomic(folder / LOG, json.dumps(rows, indent=1, sort_keys=True, allow_nan=False) + "\n")


def ranked(rows: list[dict[str, Any]], objective: Objective) -> list[dict[str, Any]]:
    """Trials that met every constraint, best first (ties: the earlier trial)."""
    good = [r for r in rows if r["status"] == "ok"]
    sign = 1.0 if objective.goal == "minimize" else -1.0
    return sorted(good, key=lambda r: (sign * r["objective"], r["trial"]))


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "inf" if value > 0 else ("-inf" if value < 0 else "nan")
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(str(value))  # a JSON string is a TOML basic string


def best_preset(spec: SweepSpec, best: dict[str, Any], stages: list[str], recorded: dict[str, dict[str, Any]],
                baseline: float | None, total: int) -> str:
    """``best.toml``: per rerun stage, the recorded values that differ from the defaults, the spec's
    fixed values and the best trial's, so ``pipeline run --preset best.toml`` reproduces that trial."""
    from pipeline import config, registry

    tables: dict[str, dict[str, Any]] = {}
    for name in stages:
        defaults = config.params_dict(registry.get(name).Params())
        table = {k: v for k, v in recorded.get(name, {}).items() if k != "weights" and defaults.get(k) != v}
        table.update(spec.fixed.get(name, {}))
        tables[name] = table
    for d in spec.space:
        tables.setdefault(d.stage, {})[d.param] = best["params"][d.name]
    obj = spec.objective
    was = f" (as recorded {baseline:.4g})" if baseline is not None else ""
    summary = (f"pipeline sweep {spec.path.name}: trial {best['trial']} of {total}, "
               f"{obj.metric} {obj.reduce} {best['objective']:.4g}{was}")
    lines = [f"description = {_toml_value(summary)}",
             f"# Reproduce on a recording with the stages' inputs: pipeline run REC --stages {','.join(stages)} "
             f"--preset best.toml"]
    for name in stages:
        if tables.get(name):
            lines.append(f"\n[{name}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in tables[name].items()]
    return "\n".join(lines) + "\n"


def write_best(folder: Path, text: str) -> Path:
    _atomic(folder / BEST, text)
    return folder / BEST


def common_recorded(records: list[dict[str, dict[str, Any]]]) -> dict[str, dict[str, Any]]:
    """Recorded parameters of each stage on which every tuning recording agrees."""
    out: dict[str, dict[str, Any]] = {}
    for stage in set(records[0]).intersection(*records[1:]) if records else ():
        first = records[0][stage]
        out[stage] = {k: v for k, v in first.items() if all(r[stage].get(k) == v for r in records[1:])}
    return out


def keep_best(folder: Path, rows: list[dict[str, Any]], objective: Objective, keep: int) -> None:
    """Keep the recordings of the ``keep`` best trials, delete every other trial's."""
    root = folder / TRIALS_DIR
    if not root.is_dir():
        return
    kept = {trial_folder(folder, r["trial"]).name for r in ranked(rows, objective)[:keep]}
    done = {trial_folder(folder, r["trial"]).name for r in rows}
    for child in root.iterdir():
        if child.name in done and child.name not in kept:
            shutil.rmtree(child, ignore_errors=True)
    if not any(root.iterdir()):
        root.rmdir()


def drop_unfinished(folder: Path) -> None:
    """Remove the staging folders (``trials/.ID``) of trials that never landed (a stopped sweep)."""
    root = folder / TRIALS_DIR
    for child in root.iterdir() if root.is_dir() else ():
        if child.name.startswith("."):
            shutil.rmtree(child, ignore_errors=True)


def plot_objective(path: Path, spec: SweepSpec, rows: list[dict[str, Any]], baseline: float | None) -> None:
    """The objective against each swept parameter (failed trials left out, infeasible ones hollow)."""
    from pipeline.plot import _matplotlib

    canvas_cls, figure_cls = _matplotlib()
    dims = list(spec.space)
    fig = figure_cls(figsize=(3.6 * len(dims), 3.4), dpi=110)
    canvas_cls(fig)
    best = ranked(rows, spec.objective)[:1]
    for i, d in enumerate(dims):
        ax = fig.add_subplot(1, len(dims), i + 1)
        for status, style in (("ok", {"color": "tab:blue"}), ("infeasible", {"facecolors": "none",
                                                                             "edgecolors": "tab:gray"})):
            pts = [(r["params"][d.name], r["objective"]) for r in rows if r["status"] == status]
            if pts:
                xs, ys = zip(*pts)
                ax.scatter(_axis_values(d, xs), ys, s=22, label=status, **style)
        if best:
            ax.scatter(_axis_values(d, [best[0]["params"][d.name]]), [best[0]["objective"]], s=90, marker="*",
                       color="tab:red", label=f"best (trial {best[0]['trial']})", zorder=3)
        if baseline is not None:
            ax.axhline(baseline, color="black", linewidth=0.8, linestyle="--", label="as recorded")
        if d.kind == "loguniform":
            from matplotlib.ticker import NullFormatter

            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())  # minor labels of a narrow log range overlap
        if d.kind == "choice":
            labels = [str(v) for v in d.values]
            ax.set_xticks(range(len(labels)), labels)
        ax.set_xlabel(d.name)
        if i == 0:
            ax.set_ylabel(f"{spec.objective.metric} ({spec.objective.reduce})")
            ax.legend(fontsize=7, loc="best")
        ax.grid(True, linewidth=0.4, alpha=0.5)
    fig.suptitle(f"{spec.path.name}: {len(rows)} trials, {spec.algorithm} search", fontsize=9)
    fig.tight_layout()
    atomic.save_figure(fig, path, format="png")


def _axis_values(d: Any, values: Any) -> list[Any]:
    if d.kind == "choice":
        return [list(d.values).index(v) for v in values]
    return list(values)


def plot_trajectory(path: Path, recording: Path, trial_rec: Path, trajectory: str, label: str) -> None:
    """The best trial's trajectory and the recording's own against the ground truth, top-down."""
    from pipeline.plot import Curve, plot_topdown
    from pipeline.sweep.trial import aligned_trajectory

    gt, before = aligned_trajectory(recording, trajectory)
    _gt, after = aligned_trajectory(trial_rec, trajectory)
    curves = [Curve("ground truth", gt, "gt"), Curve(f"{trajectory} as recorded", before, "vo", 0),
              Curve(f"{trajectory} {label}", after, "expmap", 1)]
    plot_topdown(path, curves, f"{recording.name}: best trial vs as recorded (Sim(3) aligned)")


def describe_space(spec: SweepSpec) -> str:
    parts = []
    for d in spec.space:
        if d.kind == "choice":
            parts.append(f"{d.name} in {list(d.values)}")
        else:
            parts.append(f"{d.name} {d.kind} [{d.low:g}, {d.high:g}]")
    return "; ".join(parts)

