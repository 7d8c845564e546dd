"""Timestamp files and rules: KITTI ``times.txt``, TUM ``rgb.txt``-style lists, numeric file names."""

from __future__ import annotations

from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

from pipeline.errors import PipelineError

_NS = Decimal(1_000_000_000)


def seconds_to_ns(text: str) -> int:
    """Exact decimal seconds -> integer ns (no float rounding, so stamps survive a round trip)."""
    return int((Decimal(text) * _NS).to_integral_value())


def parse_seconds(text: str) -> int | None:
    try:
        value = Decimal(text)
    except InvalidOperation:
        return None
    if not value.is_finite():
        return None
    return int((value * _NS).to_integral_value())


@dataclass(frozen=True)
class TimesFile:
    """Times in ns, and for ``t path`` lists the image path of each line (relative to the file)."""

    path: Path
    times_ns: list[int]
    images: list[str] | None


def read_times(path: Path) -> TimesFile:
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise PipelineError(f"{path}: cannot read timestamps ({exc})") from None
    times: list[int] = []
    images: list[str] = []
    for number, line in enumerate(lines, start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.split()
        t = parse_seconds(parts[0])
        if t is None or len(parts) > 2:
            raise PipelineError(f"{path}:{number}: expected 'SECONDS' (KITTI times.txt) or "
                                f"'SECONDS PATH' (TUM rgb.txt), got {text[:60]!r}")
        times.append(t)
        if len(parts) == 2:
            images.append(parts[1])
    if not times:
        raise PipelineError(f"{path}: no timestamps in the file")
    if images and len(images) != len(times):
        raise PipelineError(f"{path}: some lines name an image and some do not")
    return TimesFile(path, times, images or None)


def times_from_names(stems: list[str]) -> list[int] | None:
    """TUM-style names (``1305031102.175304.png``): every stem a number of seconds, else None."""
    out = []
    for stem in stems:
        t = parse_seconds(stem)
        if t is None:
            return None
        out.append(t)
    return out


def times_from_fps(count: int, fps: float) -> list[int]:
    if not fps > 0:
        raise PipelineError(f"--fps must be positive, got {fps}")
    return [round(i * 1e9 / fps) for i in range(count)]
