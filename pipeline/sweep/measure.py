"""One trial, end to end: its overrides, a replay per recording, the metrics, the objective, its status.

``measure`` is what a Ray worker runs; it never raises for the trial's own failures (a bad parameter
combination, a stage error, a metric its result lacks): those become a ``failed`` outcome with a
one-line error, so one bad trial never stops a sweep.
"""

from __future__ import annotations

import shlex
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.errors import PipelineError
from pipeline.sweep.objective import Constraint, Objective, reduced_metrics
from pipeline.sweep.spec import Dimension, params_key

STATUSES = ("ok", "infeasible", "failed")


@dataclass(frozen=True)
class TrialPlan:
    """Everything a worker needs to run any trial of a sweep (paths absolute: a worker's folder differs)."""

    spec_path: str
    recordings: tuple[str, ...]
    stages: tuple[str, ...]
    space: tuple[Dimension, ...]
    objective: Objective
    constraints: tuple[Constraint, ...]
    trajectory: str
    fixed: dict[str, dict[str, Any]]
    folder: str
    """The results folder; trial ``ID`` writes its recordings to ``FOLDER/trials/ID/``."""

    keep_outputs: bool
    """Leave each trial's recordings for the driver (which keeps the best); false: delete at once."""

    cache: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Outcomes of an earlier run of this sweep by ``params_key`` (``--resume``): served, not rerun."""


def overrides(plan: TrialPlan, params: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``{stage: {param: value}}``: the spec's fixed values, then the trial's."""
    out = {stage: dict(values) for stage, values in plan.fixed.items()}
    for name, value in params.items():
        stage, _dot, param = name.partition(".")
        out.setdefault(stage, {})[param] = value
    return out


def plain_params(plan: TrialPlan, config: dict[str, Any]) -> dict[str, Any]:
    """A search library's suggestion as plain Python values, in the spec's order."""
    return {d.name: d.coerce(config[d.name]) for d in plan.space}


def one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    message = text[0] if text else ""
    return message if isinstance(exc, PipelineError) else f"{type(exc).__name__}: {message}"


def measure(plan: TrialPlan, params: dict[str, Any], trial_dir: Path) -> dict[str, Any]:
    """Run one trial: ``{"status", "objective", "score", "metrics", "error", "wall_s", "resumed"}``."""
    cached = plan.cache.get(params_key(params))
    if cached is not None:
        return {**cached, "resumed": True}
    started = time.perf_counter()
    sets = [f"{s}.{p}={v}" for s, values in overrides(plan, params).items() for p, v in values.items()]
    try:
        metrics = []
        for rec in plan.recordings:
            # What the trial is: the stages replayed from their recorded parameters, with these --set values.
            command = (f"pipeline sweep {plan.spec_path}: replay {shlex.quote(rec)} stages {','.join(plan.stages)} "
                       + shlex.join([a for s in sets for a in ("--set", s)]))
            metrics.append(_run_one(plan, Path(rec), params, trial_dir, command))
        objective = plan.objective.value(metrics)
        broken = [str(c) for c in plan.constraints if not c.holds(metrics)]
        outcome = {"status": "infeasible" if broken else "ok", "objective": objective,
                   "score": plan.objective.worst() if broken else objective, "metrics": reduced_metrics(metrics),
                   "error": f"breaks {'; '.join(broken)}" if broken else ""}
    except Exception as exc:  # the trial's failure, recorded with its error; the sweep goes on
        outcome = {"status": "failed", "objective": None, "score": plan.objective.worst(), "metrics": {},
                   "error": one_line(exc)}
    if outcome["status"] == "failed" or not plan.keep_outputs:
        shutil.rmtree(trial_dir, ignore_errors=True)
    outcome["wall_s"] = round(time.perf_counter() - started, 3)
    outcome["resumed"] = False
    return outcome


def _run_one(plan: TrialPlan, rec: Path, params: dict[str, Any], trial_dir: Path, command: str) -> dict[str, float]:
    from pipeline.sweep.trial import run_trial

    return run_trial(rec, list(plan.stages), overrides(plan, params), trial_dir / f"{rec.stem}.mcap",
                     command=command, trajectory=plan.trajectory)
