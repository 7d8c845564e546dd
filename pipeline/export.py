"""Channels as tables: CSV (frame, time, flattened fields) and TUM trajectories for evo."""

from __future__ import annotations

import csv
import json
from typing import Any, TextIO

from pipeline import codec
from pipeline.errors import PipelineError
from pipeline.recording import Recording

POSE_SCHEMAS = ("foxglove.PoseInFrame",)


def _cell(value: Any) -> Any:
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    if isinstance(value, float):
        return repr(value)
    return value


def write_csv(rec: Recording, topic: str, out: TextIO, arrays: bool = False) -> int:
    decode = rec.decoder(topic)
    rows: list[dict[str, Any]] = []
    columns: dict[str, None] = {"frame": None, "time": None}
    for m in rec.messages([topic]):
        try:
            flat = codec.flatten(decode(m.data), arrays=arrays)
        except codec.CodecError as exc:
            raise PipelineError(f"{rec.path}: {topic} at frame {m.frame}: {exc}") from None
        row = {"frame": m.frame, "time": repr(m.log_time / 1e9), **{k: _cell(v) for k, v in flat.items()}}
        columns.update(dict.fromkeys(row))
        rows.append(row)
    writer = csv.DictWriter(out, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return len(rows)


def write_tum(rec: Recording, topic: str, out: TextIO, arrays: bool = False) -> int:
    info = rec.channel(topic)
    if info.schema_name not in POSE_SCHEMAS:
        raise PipelineError(f"--format tum needs a pose channel ({', '.join(POSE_SCHEMAS)}); "
                            f"{topic} is {info.schema_name}")
    decode = rec.decoder(topic)
    count = 0
    for m in rec.messages([topic]):
        p = decode(m.data).pose
        values = (p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y,
                  p.orientation.z, p.orientation.w)
        out.write(f"{m.log_time / 1e9:.9f} " + " ".join(repr(float(v)) for v in values) + "\n")
        count += 1
    return count
