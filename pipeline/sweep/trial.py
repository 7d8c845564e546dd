"""The sweep's one adapter to today's replay and eval code: every call into their internals is here.

A trial is a replay: the stages it reruns start from the recording's recorded parameters, take the
trial's overrides, and read every other channel as recorded (a sweep of ``expmap.*`` never reruns
``vo``). Its metrics are those ``pipeline eval --json`` reports for one trajectory. When replay and
eval gain their own Python APIs, only this module changes.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import tempfile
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


def eval_metrics(path: Path, trajectory: str = "expmap") -> dict[str, float]:
    """Every numeric accuracy figure ``pipeline eval --json`` reports for ``trajectory``: the eval command
    itself, run in this process, so whatever eval reports (new metrics included) is a sweep's metric."""
    import click

    from pipeline.commands import evaluate

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "eval.json"
        try:
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                evaluate.command.main([str(path), "--json", str(out)], standalone_mode=False)
        except click.ClickException as exc:
            raise PipelineError(f"eval {path}: {exc.format_message()}") from None
        rows = json.loads(out.read_text())
    row = next((r for r in rows if r.get("trajectory") == trajectory), None)
    if row is None:
        raise PipelineError(f"{path} has no {trajectory} trajectory to evaluate (has: "
                            f"{', '.join(sorted(r.get('trajectory', '?') for r in rows))})")
    return {k: (float(v) if v is not None else math.nan) for k, v in row.items()
            if k not in _NOT_METRICS and (v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)))}


def aligned_trajectory(path: Path, trajectory: str = "expmap") -> tuple[np.ndarray, np.ndarray]:
    """(ground-truth xyz, Sim(3)-aligned ``trajectory`` xyz) of the paired poses, for the results plot."""
    from pipeline import evaluate as ev
    from pipeline import trajectories as tj
    from pipeline.recording import Recording

    rec = Recording(path)
    found = tj.run_trajectories(rec)
    if trajectory not in found:
        raise PipelineError(f"{path} has no {trajectory} trajectory (has: {', '.join(sorted(found))})")
    gt = tj.recording_groundtruth(rec)
    poses, topic = found[trajectory]
    try:
        result = ev.evaluate(gt.poses, poses, by="frame" if gt.by_frame else "time")
    except ValueError as exc:
        raise PipelineError(f"{path}:{topic}: {exc}") from None
    return np.asarray(result.ref_xyz), np.asarray(result.aligned_xyz)
