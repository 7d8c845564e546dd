"""Ground-truth files: KITTI pose matrices (one per image) and TUM ``t x y z qx qy qz qw`` lists."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pipeline.errors import PipelineError
from pipeline.rotations import matrix_to_quat
from pipeline.sources.timestamps import parse_seconds

GT_FORMATS = ("kitti", "tum")


def _rows(path: Path, width: int, what: str) -> list[list[str]]:
    try:
        lines = Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise PipelineError(f"{path}: cannot read ground truth ({exc})") from None
    rows = []
    for number, line in enumerate(lines, start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.replace(",", " ").split()
        if len(parts) != width:
            raise PipelineError(f"{path}:{number}: a {what} line has {width} numbers, this one has "
                                f"{len(parts)} (is --gt-format right?)")
        rows.append(parts)
    if not rows:
        raise PipelineError(f"{path}: no poses in the file")
    return rows


def _floats(path: Path, number: int, parts: list[str]) -> list[float]:
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise PipelineError(f"{path}: pose {number} holds a value that is not a number") from None
    if not all(math.isfinite(v) for v in values):
        raise PipelineError(f"{path}: pose {number} holds a non-finite value")
    return values


ROTATION_TOLERANCE = 1e-3
"""Largest |R^T R - I| entry of a pose's rotation (KITTI's matrices are orthonormal to ~1e-6)."""


def check_rotation(r: np.ndarray, where: str) -> None:
    """A 3x3 block that is a proper rotation (orthonormal, determinant +1), else one line naming it."""
    err = float(np.max(np.abs(r.T @ r - np.eye(3))))
    if not err <= ROTATION_TOLERANCE or not np.linalg.det(r) > 0:
        raise PipelineError(f"{where}: the 3x3 block is not a rotation (|R^T R - I| up to {err:.3g}, "
                            f"det {np.linalg.det(r):.3g}); a KITTI pose is [R|t] with R orthonormal")


def read_kitti(path: Path) -> np.ndarray:
    """N x 7 array (x, y, z, qx, qy, qz, qw) from KITTI's 3x4 row-major [R|t] per line."""
    rows = _rows(path, 12, "KITTI pose")
    out = np.empty((len(rows), 7))
    for i, parts in enumerate(rows):
        m = np.array(_floats(path, i + 1, parts)).reshape(3, 4)
        check_rotation(m[:, :3], f"{path}: pose {i + 1}")
        out[i, :3] = m[:, 3]
        out[i, 3:] = matrix_to_quat(m[:, :3])
    return out


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(times in ns, N x 7 poses) from a TUM trajectory, refusing times that do not increase."""
    rows = _rows(path, 8, "TUM pose")
    times = np.empty(len(rows), dtype=np.int64)
    poses = np.empty((len(rows), 7))
    for i, parts in enumerate(rows):
        t = parse_seconds(parts[0])
        if t is None:
            raise PipelineError(f"{path}: pose {i + 1} has no valid timestamp")
        times[i] = t
        poses[i] = _floats(path, i + 1, parts[1:])
        q = poses[i, 3:]
        n = float(np.linalg.norm(q))
        if n < 1e-9:
            raise PipelineError(f"{path}: pose {i + 1} has a zero quaternion")
        poses[i, 3:] = q / n
    bad = np.flatnonzero(np.diff(times) <= 0)
    if bad.size:
        raise PipelineError(f"{path}: timestamps do not increase at pose {int(bad[0]) + 2}")
    return times, poses


def _slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    dot = float(np.dot(q0, q1))
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + u * (q1 - q0)
    else:
        theta = math.acos(dot)
        q = (math.sin((1 - u) * theta) * q0 + math.sin(u * theta) * q1) / math.sin(theta)
    return q / np.linalg.norm(q)


def interpolate(times: np.ndarray, poses: np.ndarray, at_ns: int, max_gap_ns: int) -> np.ndarray | None:
    """Pose at ``at_ns``: linear position, slerp orientation; None outside the data or across a gap."""
    j = int(np.searchsorted(times, at_ns))
    if j < len(times) and times[j] == at_ns:
        return poses[j].copy()
    if j == 0 or j == len(times):
        return None
    t0, t1 = int(times[j - 1]), int(times[j])
    if t1 - t0 > max_gap_ns:
        return None
    u = (at_ns - t0) / (t1 - t0)
    out = np.empty(7)
    out[:3] = poses[j - 1, :3] + u * (poses[j, :3] - poses[j - 1, :3])
    out[3:] = _slerp(poses[j - 1, 3:], poses[j, 3:], u)
    return out
