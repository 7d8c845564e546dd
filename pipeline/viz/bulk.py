"""``pipeline view``: paint finished recordings in bulk, channel by channel, with ``send_columns``.

Each recording gets its own entity root (``/<file stem>``) when several are shown, so two runs (say
the ``ann`` and ``neuroslam`` backends over the same images) sit side by side in one viewer and share
the 3D view and the plots. Channels whose message type has no painter (or that are not protobuf) are
skipped; what a recording lacks is simply not drawn.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import codec
from pipeline.errors import PipelineError
from pipeline.expmap_deltas import GraphReassembler
from pipeline.recording import Recording
from pipeline.viz import blueprint
from pipeline.viz.painters import PAINTERS, Canvas, Style, make_painters, time_kind
from pipeline.viz.stream import Stream
from schemas import ExpmapGraph

_SCHEMAS = {cls.PROTO_NAME: cls for cls in PAINTERS}
BATCH = 500
"""Messages per ``send_columns`` call: bounds chunk sizes (images) without costing calls."""


@dataclass
class ViewResult:
    recordings: int
    entities: int
    messages: int
    wall_s: float


def labels_for(paths: list[Path]) -> list[str]:
    """Entity-path-safe, distinct labels from the file stems (``run``, ``run_2`` when two share one)."""
    out: list[str] = []
    for p in paths:
        base = re.sub(r"[^A-Za-z0-9_-]+", "_", p.stem).strip("_") or "recording"
        label, n = base, 2
        while label in out:
            label, n = f"{base}_{n}", n + 1
        out.append(label)
    return out


def _channels(rec: Recording) -> dict[str, type]:
    return {t: _SCHEMAS[i.schema_name] for t, i in sorted(rec.channels.items())
            if i.schema_name in _SCHEMAS and i.message_encoding == codec.MESSAGE_ENCODING}


def _collect(rec: Recording, topics: dict[str, type]) -> dict[str, tuple[list[int], list[int], list[bytes]]]:
    out: dict[str, tuple[list[int], list[int], list[bytes]]] = {t: ([], [], []) for t in topics}
    for m in rec.messages(list(topics)):
        frames, times, data = out[m.topic]
        frames.append(m.frame)
        times.append(m.log_time)
        data.append(m.data)
    return out


def paint_recordings(paths: list[Path], stream: Stream, warn: Any = None) -> ViewResult:
    """Paint ``paths`` into ``stream`` and send the blueprint; messages are decoded from the files'
    own schema records."""
    started = time.perf_counter()
    opened = [Recording(p) for p in paths]
    for rec in opened:
        for note in rec.notes if warn is not None else ():
            warn(note)
        if rec.recovery and warn is not None:
            warn(rec.recovery)
    labels = labels_for(paths)
    roots = [""] if len(paths) == 1 else [f"/{label}" for label in labels]
    channels = [_channels(rec) for rec in opened]
    collected = [_collect(rec, ch) for rec, ch in zip(opened, channels, strict=True)]
    for rec in opened:  # damage found while reading (a chunk failing its CRC): painted up to it, said once
        if rec.damage is not None and warn is not None:
            warn(rec.damage.text() + "; painted what precedes it")
    firsts = [times[0] for c in collected for _f, times, _d in c.values() if times]
    kinds = {time_kind(t) for t in firsts}
    # One timeline cannot mix dates and durations: side-by-side runs fall back to durations.
    canvas = Canvas(stream.rec, kinds.pop() if len(kinds) == 1 else "duration")
    messages = 0
    for i, (rec, root) in enumerate(zip(opened, roots, strict=True)):
        style = Style(labels[i] if len(paths) > 1 else "", i)
        for topic, painter in make_painters(channels[i], style).items():
            schema = channels[i][topic]
            frames, times, data = collected[i][topic]
            if not data:
                continue
            decode = rec.decoder(topic)
            full = GraphReassembler(f"{rec.path}: {topic}").full if schema is ExpmapGraph else None
            f_all, t_all = np.array(frames, dtype=np.int64), np.array(times, dtype=np.int64)
            for start in range(0, len(data), BATCH):
                part = slice(start, start + BATCH)
                msgs = []
                for k, raw in enumerate(data[part]):
                    try:
                        msg = codec.from_proto(schema, decode(raw))
                        msgs.append(full(msg) if full is not None else msg)  # map deltas made whole
                    except codec.CodecError as exc:
                        raise PipelineError(f"{rec.path}: {topic} at frame {frames[start + k]}: {exc}") from None
                canvas.draw(root, f_all[part], t_all[part], painter.paint(f_all[part], t_all[part], msgs))
            messages += len(data)
    stream.rec.send_blueprint(blueprint.build(canvas.views, dict(zip(roots, labels, strict=True))),
                              make_active=True, make_default=True)
    entities = sum(len(e) for views in canvas.views.values() for e in views.values())
    return ViewResult(len(paths), entities, messages, time.perf_counter() - started)
