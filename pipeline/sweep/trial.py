"""The sweep's one adapter to replay and eval: every call into them is here.

A trial is a replay: the stages it reruns start from the recording's recorded parameters, take the
trial's overrides, and read every other channel as recorded (a sweep of ``expmap.*`` never reruns
``vo``). Its metrics are those ``pipeline eval --json`` reports for one trajectory.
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

from pipeline import topics
from pipeline.errors import PipelineError

_NOT_METRICS = {"frames", "matched", "time_cost_s", "scale"}
"""Numeric eval fields that describe the run rather than its accuracy (kept out of the table)."""


GT_TOPIC = topics.GROUNDTRUTH_POSE


def has_groundtruth(recording: Path) -> bool:
    from pipeline.recording import Recording

    return GT_TOPIC in Recording(recording).channels


def recorded_stages(recording: Path) -> dict[str, dict[str, str]]:
    from pipeline import provenance
    from pipeline.recording import Recording

    return provenance.stage_records(Recording(recording).metadata)


def plan_stages(recording: Path, swept: list[str]) -> list[str]:
    """The stages a trial reruns: the earliest swept stage and every recorded stage downstream of it,
    in run order (what ``pipeline replay`` reruns); every swept stage must be among them."""
    from pipeline import registry
    from pipeline.replay import downstream

    recorded = sorted(recorded_stages(recording))
    absent = [s for s in swept if s not in recorded]
    if absent:
        raise PipelineError(f"{recording} has no recorded stage {', '.join(absent)} to replay (recorded: "
                            f"{', '.join(recorded) or 'none'}); run it with `pipeline run --stages ...` first")
    first = registry.order([registry.get(s) for s in swept])[0].name
    names = downstream(first, recorded)
    apart = [s for s in swept if s not in names]
    if apart:
        raise PipelineError(f"{recording}: swept stage {', '.join(apart)} is not downstream of {first}, so one "
                            f"replay cannot rerun both; sweep them separately")
    return names


def run_trial(recording: Path, stages: list[str], overrides: dict[str, dict[str, Any]], out_path: Path, *,
              command: str, trajectory: str = "expmap") -> dict[str, float]:
    """Replay ``stages`` of ``recording`` with ``overrides`` into ``out_path`` (a layered child: only the
    rerun channels are written); the eval metrics of ``trajectory`` against the recording's ground truth."""
    from pipeline.replay import replay

    out_path.parent.mkdir(parents=True, exist_ok=True)
    result = replay(recording, stages[0], overrides=overrides, output=out_path, force=True, command=command)
    if result.stages != list(stages):
        raise PipelineError(f"{recording}: replay of {stages[0]} reran {', '.join(result.stages)}, the sweep "
                            f"planned {', '.join(stages)}")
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
