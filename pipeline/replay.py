"""Replay: rerun a recorded stage from its recorded inputs and parameters, honestly.

By default the stage and every recorded stage downstream of it (that reads what it writes, directly or
through others) rerun, so no result computed from the old outputs survives. ``only`` reruns the stage
alone and *drops* the downstream channels and stage records instead (they would be stale); the result
names them. The output is a layered child of the input and may not be any file of the input's chain.
Weights a stage was recorded with are used again: when the file its parameters name is gone or holds
other weights, the copy attached to the recording is extracted beside the output.

:func:`replay` is the Python API (a parameter sweep calls it); ``pipeline replay`` is a thin command.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import atomic, config, provenance, registry
from pipeline.compare import ChannelDiff, diff_channel
from pipeline.errors import PipelineError
from pipeline.recording import Recording, in_chain
from pipeline.runner import FrameSink, ProgressFn, RunResult, run_stages
from pipeline.topics import timing

NoteFn = Callable[[str], None]


@dataclass
class ReplayResult:
    """What a replay did: the stages rerun, the channels dropped (``only``), and the run itself."""

    run: RunResult
    stages: list[str]
    dropped_stages: list[str] = field(default_factory=list)
    dropped_topics: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def path(self) -> Path:
        return self.run.path


def downstream(stage_name: str, recorded: list[str]) -> list[str]:
    """``stage_name`` and every recorded stage that reads what it (or another of these) writes, in
    run order."""
    names = [stage_name]
    produced = {p.topic for p in registry.get(stage_name).outputs}
    grew = True
    while grew:
        grew = False
        for name in recorded:
            cls = registry.get(name)
            if name not in names and any(p.topic in produced for p in cls.inputs):
                names.append(name)
                produced |= {p.topic for p in cls.outputs}
                grew = True
    return [cls.name for cls in registry.order([registry.get(n) for n in names])]


def default_output(recording: Path, stage_name: str) -> Path:
    return Path(recording).with_name(f"{Path(recording).stem}-replay-{stage_name}.mcap")


def replay(recording: Path | Recording, stage_name: str, *, overrides: dict[str, dict[str, Any]] | None = None,
           sets: tuple[str, ...] | list[str] = (), output: Path | None = None, only: bool = False,
           force: bool = False, command: str = "pipeline replay (python)", parent: Path | None = None,
           strict: bool = False, progress: ProgressFn | None = None, sink: FrameSink | None = None,
           note: NoteFn | None = None) -> ReplayResult:
    """Rerun ``stage_name`` (and, unless ``only``, its recorded downstream stages) over ``recording``.

    ``overrides`` maps stage -> {param: value}; ``sets`` are ``STAGE.PARAM=VALUE`` strings as on the
    command line (both may be given). ``note`` receives the notes also kept in the result.
    """
    rec = recording if isinstance(recording, Recording) else Recording(Path(recording), parent=parent,
                                                                         strict=strict)
    notes: list[str] = []

    def say(text: str) -> None:
        notes.append(text)
        if note is not None:
            note(text)

    recorded = provenance.stage_records(rec.metadata)
    if stage_name not in recorded:
        raise PipelineError(f"{rec.path} has no recorded stage {stage_name!r} "
                            f"(recorded: {', '.join(sorted(recorded)) or 'none'}); use `pipeline run` instead")
    cls = registry.get(stage_name)
    if recorded[stage_name].get("version") != str(cls.VERSION):
        say(f"note: {stage_name} was recorded by version {recorded[stage_name].get('version')}; "
            f"replaying with version {cls.VERSION}")
    chain = downstream(stage_name, sorted(recorded))
    names = [stage_name] if only else chain
    dropped_stages = [n for n in chain if n not in names]
    given = config.parse_sets(tuple(sets), names)
    for stage, values in (overrides or {}).items():
        if stage not in names:
            raise PipelineError(f"override for {stage}: not a stage this replay reruns ({', '.join(names)})")
        given.setdefault(stage, {}).update(values)
    output = Path(output) if output is not None else default_output(rec.path, stage_name)
    if in_chain(output, rec):
        raise PipelineError(f"-o {output} is a file of the input chain of {rec.path}; refusing to overwrite "
                            f"it (choose another output)")
    atomic.check_output(output, force)
    staged = []
    for n in names:
        c = registry.get(n)
        params = config.params_from_json(c.Params, n, recorded[n].get("params", "{}"), given.get(n, {}))
        staged.append((c, _recorded_weights(rec, n, recorded[n], params, "weights" in given.get(n, {}),
                                            output, say)))
    rerun_topics = {p.topic for c, _ in staged for p in c.outputs}
    lagged = [p.topic for c, _ in staged for p in c.inputs if p.lag and p.topic not in rerun_topics]
    if lagged:
        say(f"note: {stage_name} reads {', '.join(lagged)} from the previous frame; replay is open "
            f"loop (recorded values)")
    dropped_topics: set[str] = set()
    for n in dropped_stages:
        dropped_topics |= {p.topic for p in registry.get(n).outputs} | {timing(n)}
    dropped_topics &= set(rec.channels)
    if dropped_stages:
        say(f"note: --only: dropped the downstream results of {', '.join(dropped_stages)} "
            f"({', '.join(sorted(dropped_topics)) or 'no channels'}), which would be stale")
    if len(names) > 1:
        say(f"replaying {', '.join(names)}")
    result = run_stages(rec, output, staged, command=command, force=force, progress=progress, sink=sink,
                        drop=dropped_topics, drop_stages=set(dropped_stages))
    return ReplayResult(result, names, dropped_stages, sorted(dropped_topics), notes)


def _recorded_weights(rec: Recording, name: str, record: dict[str, str], params: Any, overridden: bool,
                      output: Path, say: NoteFn) -> Any:
    """Replay with the weights the stage was recorded with: when the file its parameters name is gone
    or holds other weights (sha256), use the copy attached to the recording, extracted beside the output
    as ``.models/<sha256>.npz`` (the sha256 checked to be 64 hex digits before it names a file, and the
    extracted bytes checked against it)."""
    from models import shipped
    from stages.cellnet import weights_sha256

    sha = record.get("model_sha256")
    if not sha or overridden or not hasattr(params, "weights"):
        return params
    atomic.check_sha256(sha, f"{rec.path}: stage {name}'s recorded model_sha256")
    current = Path(params.weights) if params.weights else shipped(name)
    if current.is_file() and weights_sha256(current) == sha:
        return params
    att = next((a for a in rec.attachments() if a.name == provenance.model_attachment_name(sha)), None)
    if att is None:
        say(f"note: {name}'s recorded weights (sha256 {sha[:12]}) are neither at {current} nor attached; "
            f"replaying with {current}")
        return params
    folder = output.parent / ".models"
    if folder.is_symlink():
        raise PipelineError(f"{folder} is a symbolic link; refusing to extract weights through it")
    target = folder / f"{sha}.npz"
    if target.is_symlink():
        raise PipelineError(f"{target} is a symbolic link; refusing to use it as weights")
    if not target.is_file() or weights_sha256(target) != sha:
        atomic.write_bytes(target, att.data, force=True)
        if weights_sha256(target) != sha:
            target.unlink(missing_ok=True)
            raise PipelineError(f"{rec.path}: the weights attached as {att.name} do not have that sha256")
    say(f"note: {name} replays with the weights attached to the recording (sha256 {sha[:12]}), "
        f"extracted to {target}")
    return dataclasses.replace(params, weights=str(target))


def channel_changes(old: Recording, new: Recording, topics: list[str]) -> list[tuple[str, ChannelDiff | None]]:
    """Per rerun channel: its diff against the input (None: a channel the input did not have)."""
    return [(t, diff_channel(old, new, t) if t in old.channels else None) for t in topics]
