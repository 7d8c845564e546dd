"""Channels as tables: CSV (frame, time, flattened fields) and TUM trajectories for evo."""

from __future__ import annotations

import csv
import json
from typing import Any, TextIO

from pipeline import codec
from pipeline.errors import PipelineError
from pipeline.expmap_deltas import GraphReassembler
from pipeline.recording import Recording
from schemas import ExpmapGraph


def _cell(value: Any) -> Any:
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    if isinstance(value, float):
        return repr(value)
    return value


def write_csv(rec: Recording, topic: str, out: TextIO, arrays: bool = False) -> int:
    """One row per message; map snapshots (``/expmap/graph``, recorded as deltas) are written whole."""
    decode = rec.decoder(topic)
    rows: list[dict[str, Any]] = []
    columns: dict[str, None] = {"frame": None, "time": None}
    whole = None
    if rec.channel(topic).schema_name == ExpmapGraph.PROTO_NAME:
        whole = GraphReassembler(f"{rec.path}: {topic}").full
    for m in rec.messages([topic]):
        try:
            msg = decode(m.data)
            if whole is not None:
                msg = decode(codec.encode(whole(codec.from_proto(ExpmapGraph, msg))))
            flat = codec.flatten(msg, arrays=arrays)
        except Exception as exc:  # a corrupt message is the file's fault: one line naming it
            raise PipelineError(f"{rec.path}: {topic} at frame {m.frame}: the message does not decode "
                                f"({type(exc).__name__})") from None
        row = {"frame": m.frame, "time": repr(m.log_time / 1e9), **{k: _cell(v) for k, v in flat.items()}}
        columns.update(dict.fromkeys(row))
        rows.append(row)
    writer = csv.DictWriter(out, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return len(rows)


def write_tum(rec: Recording, topic: str, out: TextIO, arrays: bool = False) -> int:
    """A pose channel (``foxglove.PoseInFrame``, one pose per message) or a ``pipeline.Trajectory`` (the
    experience map's final trajectory) as TUM lines: the same readers and writer ``pipeline eval`` uses."""
    from pipeline.trajectories import POSE_SCHEMA, TRAJECTORY_SCHEMA, read_pose_channel, read_trajectory_message
    from pipeline.trajectories import write_tum as write_poses

    schema = rec.channel(topic).schema_name
    if schema == POSE_SCHEMA:
        return write_poses(out, read_pose_channel(rec, topic))
    if schema == TRAJECTORY_SCHEMA:
        return write_poses(out, read_trajectory_message(rec, topic))
    raise PipelineError(f"--format tum needs a pose channel ({POSE_SCHEMA} or {TRAJECTORY_SCHEMA}); "
                        f"{topic} is {schema}")
