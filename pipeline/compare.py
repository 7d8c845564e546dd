"""What changed between two recordings' channels: max |delta| of every numeric field, frame by frame."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline import codec
from pipeline.recording import Recording


@dataclass(frozen=True)
class FieldDelta:
    topic: str
    field: str
    max_abs: float
    frames_differing: int
    frames_compared: int


@dataclass(frozen=True)
class ChannelDiff:
    topic: str
    identical_bytes: bool
    only_in_old: int
    only_in_new: int
    fields: tuple[FieldDelta, ...]


def _numeric(flat: dict[str, object]) -> dict[str, float]:
    return {k: float(v) for k, v in flat.items() if isinstance(v, (int, float))}


def _by_frame(rec: Recording, topic: str) -> dict[int, bytes]:
    return {m.frame: m.data for m in rec.messages([topic])}


def diff_channel(old: Recording, new: Recording, topic: str) -> ChannelDiff:
    a, b = _by_frame(old, topic), _by_frame(new, topic)
    common = sorted(a.keys() & b.keys())
    identical = a == b
    deltas: dict[str, list[float]] = {}
    if not identical:
        dec_a, dec_b = old.decoder(topic), new.decoder(topic)
        for frame in common:
            if a[frame] == b[frame]:
                continue
            fa = _numeric(codec.flatten(dec_a(a[frame])))
            fb = _numeric(codec.flatten(dec_b(b[frame])))
            for key in fa.keys() & fb.keys():
                d = abs(fa[key] - fb[key])
                if d > 0:
                    deltas.setdefault(key, []).append(d)
    fields = tuple(FieldDelta(topic, k, max(v), len(v), len(common)) for k, v in sorted(deltas.items()))
    return ChannelDiff(topic, identical, len(a.keys() - b.keys()), len(b.keys() - a.keys()), fields)
