"""Seeing runs in the rerun viewer: the only package that imports rerun, and only when something is
to be shown, so that ``pipeline --help`` and runs without a viewer never load it.

- ``spec``: the ``--viz`` targets (spawn, connect, serve, save, none) and the terminal default;
- ``painters``: one painter per message type, columnar (``send_columns``), shared by live and bulk;
- ``blueprint``: the default layout, built from what was painted;
- ``live``: the sink a run streams to frame by frame (``pipeline.runner.FrameSink``);
- ``bulk``: ``pipeline view``, painting finished recordings.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline.viz.spec import DEFAULT_URL, Target, VizSpec, default_spec, has_display, parse_viz

__all__ = ["DEFAULT_URL", "Target", "VizSpec", "check_outputs", "default_spec", "has_display", "live_sink",
           "parse_viz", "view_recordings"]


def _quiet_rerun() -> None:
    """Before rerun loads: no OpenTelemetry export, and no multi-line Rust log output (a viewer
    problem is reported by us, as one line). Explicit user settings win."""
    os.environ.setdefault("TELEMETRY_ENABLED", "false")
    os.environ.setdefault("RUST_LOG", "off")


def check_outputs(spec: VizSpec, force: bool) -> None:
    """Refuse to overwrite an existing .rrd without ``--force``, before a run starts."""
    from pipeline.atomic import check_output

    for path in spec.save_paths():
        check_output(path, force)


def live_sink(spec: VizSpec, name: str, warn: Callable[[str], None], force: bool = False) -> Any:
    """The ``FrameSink`` for a run (None when nothing is to be shown); ``name`` identifies the run."""
    if not spec.enabled:
        return None
    check_outputs(spec, force)
    _quiet_rerun()
    from pipeline.viz.live import LiveSink

    return LiveSink(spec, name, warn)


def view_recordings(paths: list[Path], spec: VizSpec, warn: Callable[[str], None], force: bool = False) -> Any:
    """Paint finished recordings onto ``spec``'s targets (each must work); returns a ``ViewResult``."""
    from pipeline.errors import PipelineError

    for p in paths:
        if not Path(p).is_file():
            raise PipelineError(f"{p}: no such recording")
    check_outputs(spec, force)
    _quiet_rerun()
    from pipeline.viz.bulk import paint_recordings
    from pipeline.viz.stream import open_stream, recording_id

    stream = open_stream(spec, recording_id("view", *(str(Path(p).resolve()) for p in paths)), warn,
                         required=True)
    if stream is None:
        raise PipelineError("nothing to show the recordings on")
    painted = False
    try:
        result = paint_recordings(paths, stream, warn)
        painted = True
    finally:
        stream.close(warn, commit=painted)  # a failed view keeps the old .rrd, leaves no stub
    return result
