"""Timestamp files and rules: KITTI ``times.txt``, TUM ``rgb.txt``-style lists, numeric file names."""

from __future__ import annotations

from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

from pipeline.errors import PipelineError

_NS = Decimal(1_000_000_000)
MAX_NS = (1 << 63) - 1
"""Largest time a recording holds (MCAP stores unsigned 64-bit ns; we keep to the signed range, year
2262), and the smallest is 0: a time outside is an error naming where it came from."""


def check_time_ns(t_ns: int, where: str) -> int:
    """``t_ns`` if a recording can hold it; else one line naming ``where`` (file:line, option)."""
    if t_ns < 0:
        raise PipelineError(f"{where}: time {t_ns / 1e9:.9g} s is negative; recordings hold times from 0 s")
    if t_ns > MAX_NS:
        raise PipelineError(f"{where}: time {t_ns / 1e9:.6g} s is beyond what a recording holds "
                            f"({MAX_NS / 1e9:.6g} s, the year 2262)")
    return t_ns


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
        times.append(check_time_ns(t, f"{path}:{number}"))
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
        out.append(check_time_ns(t, f"image name {stem}"))
    return out


def check_fps(fps: float) -> float:
    """A frame rate that gives every frame a distinct time a recording can hold (0 and below, NaN and
    rates so low that times overflow are refused by ``times_from_fps``)."""
    if not (fps > 0 and fps < float("inf")):
        raise PipelineError(f"--fps must be a positive number of frames per second, got {fps:g}")
    return fps


def times_from_fps(count: int, fps: float) -> list[int]:
    check_fps(fps)
    if fps > 1e9:
        raise PipelineError(f"--fps {fps:g}: more than one frame per nanosecond gives frames equal times")
    last = (count - 1) * 1e9 / fps if count else 0.0
    if last > MAX_NS:
        raise PipelineError(f"--fps {fps:g}: frame {count - 1} would be at {last / 1e9:.3g} s, beyond what a "
                            f"recording holds ({MAX_NS / 1e9:.3g} s)")
    return [round(i * 1e9 / fps) for i in range(count)]
