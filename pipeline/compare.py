"""What changed between two recordings' channels: max |delta| of every numeric field, frame by frame.

Ring coordinates (the cells' decoded positions and angles) are compared on the ring: 35.9 and 0.1
cells on a 36-cell ring are 0.2 cells apart, not 35.8.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from pipeline import codec, provenance
from pipeline.errors import PipelineError
from pipeline.recording import Recording

_RING_SCHEMAS = ("pipeline.HdcState", "pipeline.GcState")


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
    out = {m.frame: m.data for m in rec.messages([topic])}
    if rec.channels[topic].schema_name == "pipeline.ExpmapGraph":
        out = _as_deltas(rec, topic, out)
    return out


def _as_deltas(rec: Recording, topic: str, by_frame: dict[int, bytes]) -> dict[int, bytes]:
    """Map snapshots as a run records them now (deltas, ``pipeline.expmap_deltas``), so that an old
    recording's whole snapshots compare with a new replay's byte for byte."""
    from pipeline.expmap_deltas import GraphDeltaEncoder
    from schemas import ExpmapGraph

    decode = rec.decoder(topic)
    try:
        msgs = {f: codec.from_proto(ExpmapGraph, decode(d)) for f, d in sorted(by_frame.items())}
    except Exception as exc:  # a corrupt message is the file's fault: one line naming it
        raise PipelineError(f"{rec.path}: {topic}: a message does not decode ({type(exc).__name__})") from None
    if all(m.delta or m.final for m in msgs.values()):
        return by_frame
    enc = GraphDeltaEncoder()
    return {f: codec.encode(enc.encode(m)) for f, m in msgs.items()}


def ring_periods(rec: Recording, topic: str) -> dict[str, float]:
    """Period of each ring-coordinate field of a cells channel: ``*_cells`` wrap at the stage's
    ``cells_per_ring`` (as recorded), ``*_rad`` angles at 2 pi."""
    info = rec.channels.get(topic)
    if info is None or info.schema_name not in _RING_SCHEMAS:
        return {}
    stage = provenance.stage_records(rec.metadata).get(info.metadata.get("stage", ""), {})
    try:
        cells = float(json.loads(stage.get("params", "{}")).get("cells_per_ring", 36.0))
    except (json.JSONDecodeError, TypeError, ValueError, AttributeError):
        cells = 36.0
    return {"*_cells": cells, "*_rad": 2 * math.pi}


def _delta(key: str, a: float, b: float, periods: dict[str, float]) -> float:
    d = abs(a - b)
    for suffix, period in (("_cells", periods.get("*_cells")), ("_rad", periods.get("*_rad"))):
        if period and key.endswith(suffix) and not key.endswith(("num", "den")) and math.isfinite(d):
            d = d % period
            return min(d, period - d)
    return d


def diff_channel(old: Recording, new: Recording, topic: str) -> ChannelDiff:
    a, b = _by_frame(old, topic), _by_frame(new, topic)
    common = sorted(a.keys() & b.keys())
    identical = a == b
    deltas: dict[str, list[float]] = {}
    periods = ring_periods(new, topic)
    if not identical:
        dec_a, dec_b = old.decoder(topic), new.decoder(topic)
        for frame in common:
            if a[frame] == b[frame]:
                continue
            try:
                fa = _numeric(codec.flatten(dec_a(a[frame])))
                fb = _numeric(codec.flatten(dec_b(b[frame])))
            except Exception as exc:  # a corrupt message is the file's fault: one line naming it
                raise PipelineError(f"{topic} at frame {frame}: a message does not decode "
                                    f"({type(exc).__name__}) in {old.path} or {new.path}") from None
            for key in fa.keys() & fb.keys():
                d = _delta(key, fa[key], fb[key], periods)
                if d > 0:
                    deltas.setdefault(key, []).append(d)
    fields = tuple(FieldDelta(topic, k, max(v), len(v), len(common)) for k, v in sorted(deltas.items()))
    return ChannelDiff(topic, identical, len(a.keys() - b.keys()), len(b.keys() - a.keys()), fields)
