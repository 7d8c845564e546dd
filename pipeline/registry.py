"""Stage names -> stage classes, and the order to run them in.

Built-in stages are listed in ``stages.BUILTIN``; other packages add theirs through the
``pipeline.stages`` entry-point group, so adding a stage never touches the runner.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any

from pipeline.errors import PipelineError


def available() -> dict[str, type]:
    import stages

    found: dict[str, type] = {cls.name: cls for cls in stages.BUILTIN}
    for ep in entry_points(group="pipeline.stages"):
        cls = ep.load()
        found.setdefault(cls.name, cls)
    return found


def get(name: str) -> type:
    known = available()
    if name not in known:
        raise PipelineError(f"unknown stage {name!r} (stages: {', '.join(sorted(known))})")
    return known[name]


def order(stage_classes: list[type]) -> list[type]:
    """Topological order by same-frame edges; lag>=1 edges may close cycles, nothing else may."""
    producers: dict[str, Any] = {}
    for cls in stage_classes:
        for port in cls.outputs:
            if port.topic in producers:
                raise PipelineError(f"stages {producers[port.topic].name} and {cls.name} both write "
                                    f"{port.topic}")
            producers[port.topic] = cls
    deps: dict[str, set[str]] = {cls.name: set() for cls in stage_classes}
    for cls in stage_classes:
        for port in cls.inputs:
            src = producers.get(port.topic)
            if src is not None and port.lag == 0 and src is not cls:
                deps[cls.name].add(src.name)
    by_name = {cls.name: cls for cls in stage_classes}
    done: list[str] = []
    pending = [cls.name for cls in stage_classes]
    while pending:
        ready = [n for n in pending if deps[n] <= set(done)]
        if not ready:
            raise PipelineError(f"stages {', '.join(pending)} form a cycle without a lagged port")
        done.append(ready[0])
        pending.remove(ready[0])
    return [by_name[n] for n in done]
