"""Where a run's live view goes: the ``--viz`` values, parsed without importing rerun.

``spawn`` starts a local viewer, ``connect[=URL]`` streams to a running one, ``serve`` hosts a gRPC
server a viewer can connect to later, ``save=FILE.rrd`` writes a file, ``none`` shows nothing; several
can be combined with commas (``spawn,save=run.rrd``). Without ``--viz`` a viewer is spawned only where
one can appear: an interactive terminal with a display and not CI.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import PipelineError

DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_PORT = 9876
MODES = ("spawn", "connect", "serve", "save", "none")


@dataclass(frozen=True)
class Target:
    """One destination: ``kind`` is spawn, connect, serve or save; ``value`` the URL, port or path."""

    kind: str
    value: str = ""


@dataclass(frozen=True)
class VizSpec:
    targets: tuple[Target, ...] = ()

    @property
    def enabled(self) -> bool:
        return bool(self.targets)

    def save_paths(self) -> list[Path]:
        return [Path(t.value) for t in self.targets if t.kind == "save"]


def display_available() -> bool:
    """A window can be opened: on Linux that needs an X or Wayland display."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def has_display() -> bool:
    """A viewer should be spawned by default: not CI, stdout is a terminal, and a display exists."""
    return not os.environ.get("CI") and sys.stdout.isatty() and display_available()


def default_spec() -> VizSpec:
    return VizSpec((Target("spawn"),)) if has_display() else VizSpec()


def parse_viz(text: str | None) -> VizSpec:
    """``--viz`` value -> targets; None (option not given) means the default for this terminal."""
    if text is None:
        return default_spec()
    targets: list[Target] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        kind, sep, value = part.partition("=")
        kind = kind.strip().lower()
        value = value.strip()
        if kind not in MODES:
            raise PipelineError(f"--viz {text!r}: unknown target {kind!r} (use spawn, connect[=URL], serve[=PORT], "
                                f"save=FILE.rrd or none)")
        if kind == "none":
            if sep:
                raise PipelineError(f"--viz {text!r}: none takes no value")
            continue
        if kind == "spawn" and sep:
            raise PipelineError(f"--viz {text!r}: spawn takes no value")
        if kind == "save":
            if not value:
                raise PipelineError(f"--viz {text!r}: save needs a file, e.g. save=run.rrd")
            if not value.endswith(".rrd"):
                raise PipelineError(f"--viz {text!r}: the saved file must end in .rrd")
        if kind == "connect":
            value = value or DEFAULT_URL
            check_url(value, f"--viz {text!r}")
        if kind == "serve":
            value = value or str(DEFAULT_PORT)
            if not value.isdigit() or not 0 < int(value) < 65536:
                raise PipelineError(f"--viz {text!r}: serve takes a port number, got {value!r}")
        target = Target(kind, value)
        if target in targets:
            raise PipelineError(f"--viz {text!r}: {part} is given twice")
        targets.append(target)
    return VizSpec(tuple(targets))


def check_url(url: str, what: str) -> tuple[str, int]:
    """(host, port) of a rerun gRPC URL (``rerun+http://HOST:PORT/proxy``), or a one-line error."""
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname:
        raise PipelineError(f"{what}: {url!r} is not a rerun gRPC URL like {DEFAULT_URL}")
    try:
        port = parts.port
    except ValueError:
        raise PipelineError(f"{what}: {url!r} has a bad port") from None
    if port is None:
        port = 443 if parts.scheme in ("rerun", "rerun+https") else 80
    return parts.hostname, port
