"""Opening and closing one rerun recording stream on the targets of a ``VizSpec``.

Each recording stream is our own object (no global rerun state), without the wall-clock ``log_time``
timeline, so what a run sends depends only on its messages. A viewer that cannot be spawned or reached
costs one warning line and is dropped: the MCAP recording never depends on it. A URL is probed with a
plain TCP connect first, because rerun's gRPC client blocks ~5 s and then logs several lines when
nothing listens.
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rerun as rr

from pipeline.errors import PipelineError
from pipeline.viz.spec import DEFAULT_PORT, Target, VizSpec, check_url, display_available

APPLICATION_ID = "pipeline"
Warn = Callable[[str], None]


def recording_id(*keys: str) -> str:
    """A stable id from names, so that two paintings of the same files are one recording in the viewer."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, "pipeline:" + "|".join(keys)))


def reachable(url: str, timeout_s: float = 1.0) -> str | None:
    """None when something accepts TCP connections at the URL's host and port, else the reason."""
    host, port = check_url(url, "viewer")
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except OSError as exc:
        return exc.strerror or type(exc).__name__


def viewer_executable() -> str | None:
    """The ``rerun`` launcher of this environment (beside the interpreter), else one on PATH."""
    beside = Path(sys.executable).with_name("rerun")
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    return shutil.which("rerun")


@dataclass
class Stream:
    """A rerun recording stream and what it was opened on (``serving``: URL of a hosted server)."""

    rec: Any
    targets: list[str] = field(default_factory=list)
    serving: str = ""
    saves: list[Any] = field(default_factory=list)
    """Temporary files (``pipeline.atomic.TempFile``) the file sinks write; renamed over the
    ``save=`` names only when the painting succeeded, so a failed view never replaces a good .rrd."""
    _closed: bool = False

    def close(self, warn: Warn, timeout_s: float = 10.0, commit: bool = True) -> None:
        """Flush and disconnect; a viewer that went away meanwhile is one warning, not a failure.
        ``commit=False`` (the painting failed): saved files are discarded, the old ones kept."""
        if self._closed:
            return
        self._closed = True
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except Exception as exc:  # noqa: BLE001 - rerun raises RuntimeError for any sink trouble
            warn(f"viewer: not everything reached {', '.join(self.targets)} ({_one_line(exc)})")
        if not self.serving or self.saves:
            self.rec.disconnect()
        for tmp in self.saves:
            if commit:
                tmp.commit()
            else:
                tmp.discard()

    def linger(self, warn: Warn) -> None:
        """``serve``: keep the server (it buffers the run) until Ctrl-C, when there is a terminal to ask."""
        if not self.serving:
            return
        if not sys.stdin.isatty():
            warn(f"viewer: the server at {self.serving} stops with this command; connect during the run "
                 f"or use --viz save=FILE.rrd")
        else:
            print(f"serving the run at {self.serving} (rerun --connect {self.serving}); Ctrl-C to stop",
                  file=sys.stderr)
            try:
                while True:
                    time.sleep(3600)
            except KeyboardInterrupt:
                pass
        self.shutdown()

    def shutdown(self) -> None:
        """Stop a hosted server now (``close`` keeps it up for ``linger``)."""
        if self.serving:
            self.serving = ""
            self.rec.disconnect()


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def open_stream(spec: VizSpec, rec_id: str, warn: Warn, *, required: bool = False) -> Stream | None:
    """A recording stream with a sink per reachable target; None when none is left.

    ``required``: a target that fails is an error (``pipeline view``), not a warning (a run).
    """
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=rec_id)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    sinks: list[Any] = []
    names: list[str] = []
    saves: list[Any] = []
    serving = ""
    for target in spec.targets:
        try:
            sink, name = _sink(target, rec, saves)
        except _Unavailable as exc:
            if required:
                raise PipelineError(str(exc)) from None
            warn(f"{exc}; going on without it")
            continue
        sinks.append(sink)
        names.append(name)
        if target.kind == "serve":
            serving = name
    if not sinks:
        return None
    try:
        rec.set_sinks(*sinks)
    except Exception as exc:  # noqa: BLE001 - rerun raises RuntimeError (unwritable file, ...)
        for tmp in saves:
            tmp.discard()
        if required:
            raise PipelineError(f"viewer: {_one_line(exc)}") from None
        warn(f"viewer: {_one_line(exc)}; going on without it")
        return None
    if serving:
        print(f"viewer: serving at {serving} (open it with `rerun --connect {serving}`)", file=sys.stderr)
    return Stream(rec, names, serving, saves)


class _Unavailable(Exception):
    pass


def _sink(target: Target, rec: Any, saves: list[Any]) -> tuple[Any, str]:
    if target.kind == "save":
        from pipeline.atomic import TempFile

        # rerun writes the file it is given in place: give it an exclusive temporary file of ours.
        tmp = TempFile(Path(target.value))
        tmp.file.close()
        saves.append(tmp)
        return rr.FileSink(str(tmp.path)), target.value
    if target.kind == "connect":
        why = reachable(target.value)
        if why is not None:
            raise _Unavailable(f"viewer: cannot reach {target.value} ({why})")
        return rr.GrpcSink(target.value), target.value
    if target.kind == "serve":
        port = int(target.value or DEFAULT_PORT)
        try:
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=port)
        except Exception as exc:  # noqa: BLE001 - e.g. the port is taken
            raise _Unavailable(f"viewer: cannot serve on port {port} ({_one_line(exc)})") from None
        return server, f"rerun+http://127.0.0.1:{port}/proxy"
    if target.kind == "spawn":
        if not display_available():
            # A viewer started without a display would fail or linger headless; do not start one.
            raise _Unavailable("viewer: cannot spawn one without a display (DISPLAY/WAYLAND_DISPLAY unset); "
                               "use --viz save=FILE.rrd or serve")
        exe = viewer_executable()
        if exe is None:
            raise _Unavailable("viewer: no `rerun` executable found to spawn")
        url = f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy"
        if reachable(url, timeout_s=0.2) is not None:  # a viewer already listening is reused
            os.environ.setdefault("TELEMETRY_ENABLED", "false")
            try:
                rr.spawn(port=DEFAULT_PORT, connect=False, hide_welcome_screen=True, executable_path=exe,
                         recording=rec)
            except Exception as exc:  # noqa: BLE001 - no display, missing libraries, ...
                raise _Unavailable(f"viewer: cannot spawn {exe} ({_one_line(exc)})") from None
        return rr.GrpcSink(url), "spawned viewer"
    raise PipelineError(f"unknown viewer target {target.kind!r}")
