"""The sweep's one adapter to today's replay and eval code: every call into their internals is here.

A trial is a replay: the stages it reruns start from the recording's recorded parameters, take the
trial's overrides, and read every other channel as recorded (a sweep of ``expmap.*`` never reruns
``vo``). Its metrics are those ``pipeline eval --json`` reports for one trajectory. When replay and
eval gain their own Python APIs, only this module changes.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import PipelineError

_NOT_METRICS = {"frames", "matched", "time_cost_s", "scale"}
"""Numeric eval fields that describe the run rather than its accuracy (kept out of the table)."""


GT_TOPIC = "/groundtruth/pose"


def has_groundtruth(recording: Path) -> bool:
    from pipeline.recording import Recording

    return GT_TOPIC in Recording(recording).channels


def recorded_stages(recording: Path) -> dict[str, dict[str, str]]:
    from pipeline import provenance
    from pipeline.recording import Recording

    return provenance.stage_records(Recording(recording).metadata)


def plan_stages(recording: Path, swept: list[str]) -> list[str]:
    """The stages a trial reruns: each swept stage and every recorded stage downstream of it, in run order."""
    from pipeline import registry
    from pipeline.cli import _downstream

    recorded = sorted(recorded_stages(recording))
    absent = [s for s in swept if s not in recorded]
    if absent:
        raise PipelineError(f"{recording} has no recorded stage {', '.join(absent)} to replay (recorded: "
                            f"{', '.join(recorded) or 'none'}); run it with `pipeline run --stages ...` first")
    names = {n for s in swept for n in _downstream(s, recorded)}
    return [cls.name for cls in registry.order([registry.get(n) for n in names])]


def trial_params(recording: Path, stages: list[str], overrides: dict[str, dict[str, Any]],
                 out_path: Path) -> list[tuple[type, Any]]:
    """(stage class, params) of each rerun stage: recorded parameters plus ``overrides``; weights the
    recording carries are used where the file its parameters name is gone (as replay does, extracting
    them beside ``out_path``)."""
    from pipeline import config, registry
    from pipeline.cli import _recorded_weights
    from pipeline.recording import Recording

    rec = Recording(recording)
    recorded = recorded_stages(recording)
    absent = [s for s in stages if s not in recorded]
    if absent:
        raise PipelineError(f"{recording} has no recorded stage {', '.join(absent)} (recorded: "
                            f"{', '.join(sorted(recorded)) or 'none'})")
    staged = []
    for name in stages:
        cls = registry.get(name)
        mine = overrides.get(name, {})
        params = config.params_from_json(cls.Params, name, recorded[name].get("params", "{}"), dict(mine))
        staged.append((cls, _recorded_weights(rec, name, recorded[name], params, "weights" in mine, out_path)))
    return staged


def run_trial(recording: Path, stages: list[str], overrides: dict[str, dict[str, Any]], out_path: Path, *,
              command: str, trajectory: str = "expmap") -> dict[str, float]:
    """Replay ``stages`` of ``recording`` with ``overrides`` into ``out_path``; the eval metrics of
    ``trajectory`` against the recording's ground truth."""
    from pipeline.recording import Recording
    from pipeline.runner import run_stages

    staged = trial_params(recording, stages, overrides, out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    run_stages(Recording(recording), out_path, staged, command=command, force=True)
    return eval_metrics(out_path, trajectory)


def _evaluate(path: Path, trajectory: str) -> tuple[dict[str, Any], Any, Any]:
    """(eval row as ``pipeline eval --json`` writes it, ground-truth xyz, aligned estimate xyz)."""
    from pipeline import evaluate as ev
    from pipeline import trajectories as tj
    from pipeline.commands.evaluate import Row
    from pipeline.recording import Recording

    rec = Recording(path)
    found = tj.run_trajectories(rec)
    if trajectory not in found:
        raise PipelineError(f"{path} has no {trajectory} trajectory (has: {', '.join(sorted(found))})")
    gt = tj.recording_groundtruth(rec)
    poses, topic = found[trajectory]
    by = "frame" if gt.by_frame else "time"
    ri, ei = ev.associate(gt.poses, poses, by, 10_000_000)
    try:
        result = ev.evaluate_pairs(gt.poses, poses, ri, ei, "sim3")
    except ValueError as exc:
        raise PipelineError(f"{path}:{topic}: {exc}") from None
    row = Row(run=path.stem, recording=str(path), trajectory=trajectory, topic=topic, backends=tj.backends(rec),
              groundtruth=gt.source, align="sim3", associate=by, frames=len(poses), matched=result.matched,
              time_cost_s=None, path_length_m=result.path_length, mae_m=result.mae, rmse_m=result.rmse,
              mte_m=result.mte, ate_rmse_m=result.ate_rmse, rpe_rmse_m=result.rpe_rmse, scale=result.alignment.scale)
    return row.as_json(), result.ref_xyz, result.aligned_xyz


def eval_metrics(path: Path, trajectory: str = "expmap") -> dict[str, float]:
    """Every numeric accuracy figure eval reports for ``trajectory`` (names as in ``pipeline eval --json``)."""
    row, _gt, _est = _evaluate(path, trajectory)
    return {k: (float(v) if v is not None else math.nan) for k, v in row.items()
            if k not in _NOT_METRICS and (v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)))}


def aligned_trajectory(path: Path, trajectory: str = "expmap") -> tuple[np.ndarray, np.ndarray]:
    """(ground-truth xyz, Sim(3)-aligned ``trajectory`` xyz) of the paired poses, for the results plot."""
    _row, gt, est = _evaluate(path, trajectory)
    return np.asarray(gt), np.asarray(est)
