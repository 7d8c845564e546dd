"""Trajectories out of recordings and ground-truth files, as ``PoseSeries`` arrays; TUM files for evo.

A run recording holds the pure VO trajectory on ``/vo/pose`` (one ``foxglove.PoseInFrame`` per frame)
and the experience map's on ``/expmap/trajectory`` (one ``pipeline.Trajectory`` written after the last
frame: the final, relaxed trajectory) or, failing that, ``/expmap/pose`` (per frame, as estimated
online). Ground truth is the recording's ``/groundtruth/pose`` or a KITTI/TUM file.

Body axes: our odometry and experience map turn about +z with x forward (forward-left-up). KITTI and
TUM RGB-D ground truth are poses of a camera's optical frame (x right, y down, z forward), so their
orientations are re-expressed in forward-left-up axes before RPE compares body-frame motions;
positions, and with them MAE/RMSE/MTE/ATE, are untouched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from pipeline import codec, topics
from pipeline.errors import PipelineError
from pipeline.evaluate import OPTICAL_TO_FLU, PoseSeries, reexpress_body, series
from pipeline.rotations import yaw_quaternions
from pipeline.recording import Recording
from pipeline.sources import groundtruth as gtio
from pipeline.sources.timestamps import read_times
from schemas import Trajectory

VO_TOPIC = topics.VO_POSE
EXPMAP_TRAJECTORY_TOPIC = topics.EXPMAP_TRAJECTORY
EXPMAP_POSE_TOPIC = topics.EXPMAP_POSE
GT_TOPIC = topics.GROUNDTRUTH_POSE
POSE_SCHEMA = "foxglove.PoseInFrame"
TRAJECTORY_SCHEMA = Trajectory.PROTO_NAME
TIMING_SCHEMA = "pipeline.StageTiming"
# Frame ids `pipeline ingest` gives KITTI and TUM ground truth (pipeline.ingest.GT_FRAME_IDS): both are
# camera optical frames.
CAMERA_FRAME_IDS = frozenset({"kitti_cam0", "tum_world"})
GT_AXES = ("auto", "camera", "flu")
"""How the ground truth's body axes are read: ``camera`` optical axes (re-expressed as forward-left-up),
``flu`` (used as they are), or ``auto`` (camera for KITTI/TUM ground truth, else as they are)."""


@dataclass(frozen=True)
class GroundTruth:
    """Ground-truth poses, where they came from, and whether they pair with a run by frame index by
    default (they do when indexed by the run's own frames; KITTI poses with a times file pair by time)."""

    poses: PoseSeries
    source: str
    by_frame: bool


def _empty(rec: Recording, topic: str) -> PipelineError:
    return PipelineError(f"{rec.path}: channel {topic} holds no messages")


def read_pose_channel(rec: Recording, topic: str) -> PoseSeries:
    """Every ``foxglove.PoseInFrame`` of a channel: its log time (sensor time) and frame index."""
    info = rec.channel(topic)
    if info.schema_name != POSE_SCHEMA:
        raise PipelineError(f"{rec.path}: channel {topic} has schema {info.schema_name!r}, not {POSE_SCHEMA}")
    decode = rec.decoder(topic)
    times, frames, values = [], [], []
    for m in rec.messages([topic]):
        try:
            p = decode(m.data).pose
        except codec.CodecError as exc:
            raise PipelineError(f"{rec.path}: {topic} at frame {m.frame}: {exc}") from None
        o = p.orientation
        times.append(m.log_time)
        frames.append(m.frame)
        values.append((p.position.x, p.position.y, p.position.z, o.x, o.y, o.z, o.w))
    if not values:
        raise _empty(rec, topic)
    arr = np.array(values, dtype=np.float64)
    _check_finite(rec, topic, arr, np.asarray(frames))
    return series(np.array(times), np.array(frames), arr[:, :3], arr[:, 3:])


def _check_finite(rec: Recording, topic: str, arr: np.ndarray, frames: np.ndarray) -> None:
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if bad.size:
        raise PipelineError(f"{rec.path}: {topic} holds a non-finite pose at frame {int(frames[bad[0]])}")


def read_trajectory_message(rec: Recording, topic: str) -> PoseSeries:
    """The last ``pipeline.Trajectory`` of a channel (the one written after the last frame)."""
    info = rec.channel(topic)
    if info.schema_name != TRAJECTORY_SCHEMA:
        raise PipelineError(f"{rec.path}: channel {topic} has schema {info.schema_name!r}, "
                            f"not {TRAJECTORY_SCHEMA}")
    decode = rec.decoder(topic)
    last = None
    for m in rec.messages([topic]):
        last = m
    if last is None:
        raise _empty(rec, topic)
    try:
        traj: Trajectory = codec.from_proto(Trajectory, decode(last.data))
    except codec.CodecError as exc:
        raise PipelineError(f"{rec.path}: {topic} at frame {last.frame}: {exc}") from None
    n = len(traj.timestamps)
    lengths = {"frames": len(traj.frames), "timestamps": n, "x": len(traj.x), "y": len(traj.y),
               "z": len(traj.z), "yaw": len(traj.yaw)}
    if len(set(lengths.values())) != 1 or n == 0:
        detail = ", ".join(f"{k} {v}" for k, v in lengths.items())
        raise PipelineError(f"{rec.path}: {topic} at frame {last.frame} has arrays of unequal or zero "
                            f"length ({detail})")
    xyz = np.column_stack([traj.x, traj.y, traj.z]).astype(np.float64)
    frames = np.asarray(traj.frames, dtype=np.int64)
    _check_finite(rec, topic, np.column_stack([xyz, traj.yaw]), frames)
    times = np.asarray(traj.timestamps, dtype=np.int64)
    if np.any(np.diff(times) <= 0):
        raise PipelineError(f"{rec.path}: {topic} timestamps do not increase")
    return series(times, frames, xyz, yaw_quaternions(np.asarray(traj.yaw)))


def run_trajectories(rec: Recording) -> dict[str, tuple[PoseSeries, str]]:
    """``{"vo": (poses, topic), "expmap": (poses, topic)}`` for what the recording has."""
    out: dict[str, tuple[PoseSeries, str]] = {}
    if VO_TOPIC in rec.channels:
        out["vo"] = (read_pose_channel(rec, VO_TOPIC), VO_TOPIC)
    if EXPMAP_TRAJECTORY_TOPIC in rec.channels and rec.channels[EXPMAP_TRAJECTORY_TOPIC].message_count:
        out["expmap"] = (read_trajectory_message(rec, EXPMAP_TRAJECTORY_TOPIC), EXPMAP_TRAJECTORY_TOPIC)
    elif EXPMAP_POSE_TOPIC in rec.channels:
        out["expmap"] = (read_pose_channel(rec, EXPMAP_POSE_TOPIC), EXPMAP_POSE_TOPIC)
    if not out:
        known = ", ".join(sorted(rec.channels)) or "none"
        raise PipelineError(f"{rec.path} holds no trajectory to evaluate: it needs {VO_TOPIC}, "
                            f"{EXPMAP_TRAJECTORY_TOPIC} or {EXPMAP_POSE_TOPIC} (channels: {known}); "
                            f"run `pipeline run --stages vo,...` first")
    return out


def _body_axes(poses: PoseSeries, camera: bool) -> PoseSeries:
    return reexpress_body(poses, OPTICAL_TO_FLU) if camera else poses


def _wants_camera(axes: str, detected_camera: bool) -> bool:
    if axes not in GT_AXES:
        raise PipelineError(f"--gt-axes must be one of {', '.join(GT_AXES)}, got {axes!r}")
    return detected_camera if axes == "auto" else axes == "camera"


def recording_groundtruth(rec: Recording, axes: str = "auto") -> GroundTruth:
    """``/groundtruth/pose`` of a recording, paired with the run's trajectories by frame index."""
    if GT_TOPIC not in rec.channels:
        raise PipelineError(f"{rec.path} has no {GT_TOPIC} channel; ingest with --gt, or pass "
                            f"--gt FILE --gt-format tum|kitti")
    poses = read_pose_channel(rec, GT_TOPIC)
    decode = rec.decoder(GT_TOPIC)
    first = next(iter(rec.messages([GT_TOPIC])))
    frame_id = decode(first.data).frame_id
    return GroundTruth(_body_axes(poses, _wants_camera(axes, frame_id in CAMERA_FRAME_IDS)),
                       f"{rec.path}:{GT_TOPIC}", by_frame=True)


def file_groundtruth(path: Path, fmt: str, *, times_path: Path | None, frame_times: dict[int, int],
                     axes: str = "auto") -> GroundTruth:
    """A KITTI or TUM ground-truth file.

    TUM lines carry their times. KITTI line ``k`` is the pose of image ``k``, which is recording frame
    ``k`` (ingest keeps source indices as frame numbers): with ``times_path`` (KITTI ``times.txt``) it is
    paired by time, else by frame index, taking each frame's time from ``frame_times`` (frame -> ns).
    """
    if fmt not in gtio.GT_FORMATS:
        raise PipelineError(f"--gt-format must be one of {', '.join(gtio.GT_FORMATS)}, got {fmt!r}")
    camera = _wants_camera(axes, True)
    if fmt == "tum":
        if times_path is not None:
            raise PipelineError("--gt-times is for KITTI ground truth; TUM lines carry their own times")
        times, poses = gtio.read_tum(path)
        frames = np.full(len(times), -1, dtype=np.int64)
        gt = series(times, frames, poses[:, :3], poses[:, 3:])
        return GroundTruth(_body_axes(gt, camera), str(path), by_frame=False)
    poses = gtio.read_kitti(path)
    if times_path is not None:
        times = np.asarray(read_times(times_path).times_ns, dtype=np.int64)
        if len(times) != len(poses):
            raise PipelineError(f"{times_path} has {len(times)} times but {path} has {len(poses)} poses; "
                                f"KITTI needs one time per pose")
        if np.any(np.diff(times) <= 0):
            raise PipelineError(f"{times_path}: times do not increase")
        gt = series(times, np.arange(len(poses)), poses[:, :3], poses[:, 3:])
        return GroundTruth(_body_axes(gt, camera), str(path), by_frame=False)
    known = np.array(sorted(f for f in frame_times if 0 <= f < len(poses)), dtype=np.int64)
    if known.size == 0:
        top = max(frame_times, default=-1)
        raise PipelineError(f"{path} has {len(poses)} poses (frames 0..{len(poses) - 1}) but the run's "
                            f"frames are {min(frame_times, default=-1)}..{top}: they do not overlap; "
                            f"pass --gt-times if the file is not indexed by frame")
    times = np.array([frame_times[int(f)] for f in known], dtype=np.int64)
    gt = series(times, known, poses[known, :3], poses[known, 3:])
    return GroundTruth(_body_axes(gt, camera), str(path), by_frame=True)


def stage_time_s(rec: Recording, stages: list[str] | None) -> float | None:
    """Seconds the named stages (all with a timing channel when None) spent in their per-frame steps:
    the sum of ``step_ms`` on ``/<stage>/timing``. None when a named stage has no timing channel."""
    topics = [t for t, info in rec.channels.items() if info.schema_name == TIMING_SCHEMA]
    if stages is not None:
        wanted = [f"/{s}/timing" for s in stages]
        if any(t not in topics for t in wanted):
            return None
        topics = wanted
    if not topics:
        return None
    decoders = {t: rec.decoder(t) for t in topics}
    total_ms = 0.0
    for m in rec.messages(topics):
        try:
            total_ms += decoders[m.topic](m.data).step_ms
        except codec.CodecError as exc:
            raise PipelineError(f"{rec.path}: {m.topic} at frame {m.frame}: {exc}") from None
    return total_ms / 1e3


def backends(rec: Recording) -> dict[str, str]:
    """The cell backends a run used, from its stage records (``{"hdcn": "ann", "gcn": "cann"}``)."""
    out = {}
    for stage in ("hdcn", "gcn"):
        backend = rec.metadata.get(f"pipeline.stage.{stage}", {}).get("backend")
        if backend:
            out[stage] = backend
    return out


def describe_backends(found: dict[str, str]) -> str:
    values = set(found.values())
    if not values:
        return ""
    if len(values) == 1 and len(found) == 2:
        return values.pop()
    return ",".join(f"{k}={v}" for k, v in found.items())


def write_tum(out: TextIO, poses: PoseSeries) -> int:
    """``t x y z qx qy qz qw`` per pose (seconds with 9 decimals; floats as repr, so they read back
    exactly), the format evo's ``file_interface.read_tum_trajectory_file`` reads."""
    for t, p, q in zip(poses.times_ns, poses.xyz, poses.quat_xyzw):
        values = (*p, *q)
        if not all(math.isfinite(v) for v in values):
            raise PipelineError("cannot write a non-finite pose to a TUM file")
        seconds, nanos = divmod(abs(int(t)), 1_000_000_000)
        sign = "-" if t < 0 else ""
        out.write(f"{sign}{seconds}.{nanos:09d} " + " ".join(repr(float(v)) for v in values) + "\n")
    return len(poses)
