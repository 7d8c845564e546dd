"""Odometry from another source (wheel odometry, an IMU integrator, another VO) as NeuroSLAM's per-frame motion.

NeuroSLAM's cells take three numbers per frame (neuroslam.md section c): a translation ``trans_v`` in grid
cells, a yaw change ``yaw_rot_v_rad`` and a height change ``height_v``, dead-reckoned as
``yaw += dyaw; x += v cos(yaw); y += v sin(yaw); z += dz`` (stages/vo.py). A pose file is reduced to a
*planar track*: position in a right-handed, gravity-aligned frame (X, Y in the ground plane, Z up, metres)
and heading (radians, counter-clockwise seen from above, unwrapped); frames then take differences of it.

Formats (``--odometry-format``):

* ``tum``: ``t x y z qx qy qz qw`` per line (seconds, metres, unit quaternion body-to-world, scalar last).
* ``kitti``: a 3x4 row-major ``[R|t]`` per line, no times: they come from ``--times``/``--fps``, or with
  images pose i belongs to image i.
* ``csv``: a header line then one row per pose. Two forms, told apart by the header:

  - ``t,x,y,z,yaw``: seconds, metres in a z-up world, heading in radians counter-clockwise about z;
  - ``t,trans,dyaw,dz``: increments since the previous row: metres travelled in the ground plane
    (negative: backwards), radians turned (counter-clockwise positive), metres climbed. They are
    integrated the way stages/vo.py integrates, so reading them back gives the same numbers; the first
    row's increments are motion before the recording starts (frame 0 never moves).

  Blank lines and lines starting with ``#`` are ignored in every format; tum and kitti also accept commas.

Axes (``--odometry-axes``, tum and kitti only) say which way is up and which body axis points forward:

* ``robot``: world z up, body x forward (ROS REP 103: wheel odometry, IMU integrators). Default for tum.
* ``camera``: the world is a camera frame (x right, y down, z forward: the first camera's, as KITTI poses
  and most monocular VO/SLAM trajectories are) and the body is that camera. The ground plane is x-z,
  up is -y, the heading is the camera's z axis in the x-z plane: planar (X, Y, Z) = (z, -x, -y), which
  keeps the frame right-handed so a left turn is a positive yaw, as in NeuroSLAM. Default for kitti.
* ``zup-camera``: world z up, body an optical camera (z forward): TUM RGB-D's motion-capture ground truth.

Yaw (``--odometry-yaw``):

* ``heading`` (default): the change of the forward axis's heading, so the head-direction cells follow the
  body's orientation (right for turning on the spot); ``trans_v`` is the planar distance, negative when the
  step goes backwards relative to the heading. Dead reckoning then differs from the source's path where
  the body moves sideways to its heading (1.4 m over KITTI 07's first 90.6 m).
* ``motion``: the change of the direction of travel (the first frame's reference is its heading), so dead
  reckoning reproduces the source's planar path exactly; on the spot (zero distance) the direction is held.
  Use it for vehicles; it follows every jitter of a hand-held or hovering body.

Scale (``--odometry-scale``, cells per metre, default 1.0): NeuroSLAM's VO translation is dimensionless
and capped at 0.4 per frame (MAX_TRANS_V_THRESHOLD); on kitti07 it sums to 62.8 over the 90.6 m ground-truth
path (0.69 per metre), so one cell per metre is NeuroSLAM's own scale on a car, and a 36-cell grid ring then
spans 36 m. A car at 4 m/s and 10 Hz gives 0.4 cells per frame, the VO's cap; the learned cells were trained
on ring rates up to 0.3 rad per step (stages/sequences.py), i.e. 1.7 cells per frame on a 36-cell ring.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import PipelineError
from pipeline.rotations import quat_to_matrix
from pipeline.sources.groundtruth import check_rotation
from pipeline.sources.timestamps import MAX_NS, check_time_ns, parse_seconds
from schemas import Pose, PoseInFrame, Quaternion, Vector3, VoOdometry
from stages.cann import wrap_angle as _wrap

ODOMETRY_FORMATS = ("tum", "kitti", "csv")
AXES = ("robot", "camera", "zup-camera")
DEFAULT_AXES = {"tum": "robot", "kitti": "camera"}
YAW_MODES = ("heading", "motion")
DEFAULT_SCALE = 1.0
CSV_POSE_HEADER = ("t", "x", "y", "z", "yaw")
CSV_STEP_HEADER = ("t", "trans", "dyaw", "dz")
POSE_FRAME_ID = "odom"  # the frame stages/vo.py writes /vo/pose in
RING_CELLS = 36.0  # NeuroSLAM's cells per ring turn (neuroslam.md section d)
TRAINED_RING_RATE = 0.3  # rad/step: the fastest ramps of the cells' training data (stages/sequences.py)
_TUM_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
_KITTI_COLUMNS = ("r11", "r12", "r13", "tx", "r21", "r22", "r23", "ty", "r31", "r32", "r33", "tz")


@dataclass(frozen=True)
class PlanarTrack:
    """Poses reduced to what NeuroSLAM's odometry carries. ``times_ns`` is None for KITTI poses without
    times (pose i then belongs to image i)."""

    path: Path
    format: str
    axes: str
    times_ns: np.ndarray | None
    xyzh: np.ndarray
    """(N, 4): planar X, Y and height Z in metres, heading in radians (unwrapped)."""
    time_source: str

    def __len__(self) -> int:
        return int(self.xyzh.shape[0])

    def time_range(self) -> str:
        if self.times_ns is None:
            return "no times"
        return f"{int(self.times_ns[0]) / 1e9:.6f} .. {int(self.times_ns[-1]) / 1e9:.6f} s"

    def at(self, t_ns: int) -> np.ndarray | None:
        """The track at ``t_ns`` (linear in position and unwrapped heading), None outside its times."""
        assert self.times_ns is not None
        times = self.times_ns
        if t_ns < times[0] or t_ns > times[-1]:
            return None
        j = int(np.searchsorted(times, t_ns))
        if times[j] == t_ns:
            return self.xyzh[j].copy()
        t0, t1 = int(times[j - 1]), int(times[j])
        u = (t_ns - t0) / (t1 - t0)  # exact integer ns; float seconds would lose 0.2 us at Unix epochs
        return self.xyzh[j - 1] + u * (self.xyzh[j] - self.xyzh[j - 1])


def _lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise PipelineError(f"{path}: cannot read odometry ({exc})") from None
    out = [(n, s.strip()) for n, s in enumerate(text.splitlines(), start=1)]
    return [(n, s) for n, s in out if s and not s.startswith("#")]


def _numbers(path: Path, number: int, parts: list[str], columns: tuple[str, ...]) -> list[float]:
    values = []
    for name, text in zip(columns, parts):
        try:
            v = float(text)
        except ValueError:
            raise PipelineError(f"{path}:{number}: {text!r} is not a number (column {name})") from None
        if not math.isfinite(v):
            raise PipelineError(f"{path}:{number}: {text!r} is not a finite number (column {name})")
        values.append(v)
    return values


def _rows(path: Path, lines: list[tuple[int, str]], columns: tuple[str, ...], what: str, sep: str | None
          ) -> tuple[list[int], list[list[str]]]:
    numbers, rows = [], []
    for number, text in lines:
        parts = [p.strip() for p in text.split(",")] if sep == "," else text.replace(",", " ").split()
        if len(parts) != len(columns):
            raise PipelineError(f"{path}:{number}: a {what} line has {len(columns)} values "
                                f"({' '.join(columns)}), this one has {len(parts)} (is --odometry-format right?)")
        numbers.append(number)
        rows.append(parts)
    if not rows:
        raise PipelineError(f"{path}: no poses in the file")
    return numbers, rows


def _times(path: Path, numbers: list[int], texts: list[str]) -> np.ndarray:
    times = np.empty(len(texts), dtype=np.int64)
    for i, (number, text) in enumerate(zip(numbers, texts)):
        t = parse_seconds(text)
        if t is None:
            raise PipelineError(f"{path}:{number}: {text!r} is not a time in seconds (column t)")
        if abs(t) > MAX_NS:  # odometry may start before the images (negative) but must fit in ns
            check_time_ns(t, f"{path}:{number}")
        times[i] = t
    bad = np.flatnonzero(np.diff(times) <= 0)
    if bad.size:
        i = int(bad[0])
        raise PipelineError(f"{path}:{numbers[i + 1]}: time {texts[i + 1]} s does not come after "
                            f"{texts[i]} s (line {numbers[i]}); odometry times must increase")
    return times


def planar(rotations: np.ndarray, positions: np.ndarray, axes: str, path: Path, numbers: list[int]
           ) -> np.ndarray:
    """(N, 4) planar X, Y, up Z and unwrapped heading of body poses under ``axes`` (module docstring)."""
    r, p = rotations, positions
    if axes == "camera":
        xyz = np.stack([p[:, 2], -p[:, 0], -p[:, 1]], axis=1)
        fx, fy = r[:, 2, 2], -r[:, 0, 2]  # the camera's z axis, in planar coordinates
    elif axes == "robot":
        xyz = p.copy()
        fx, fy = r[:, 0, 0], r[:, 1, 0]
    elif axes == "zup-camera":
        xyz = p.copy()
        fx, fy = r[:, 0, 2], r[:, 1, 2]
    else:
        raise PipelineError(f"unknown odometry axes {axes!r} (axes: {', '.join(AXES)})")
    flat = np.flatnonzero(np.hypot(fx, fy) < 1e-6)
    if flat.size:
        raise PipelineError(f"{path}:{numbers[int(flat[0])]}: the forward axis points straight up or down, so "
                            f"it has no heading (is --odometry-axes {axes} right?)")
    heading = np.unwrap(np.arctan2(fy, fx))
    return np.concatenate([xyz, heading[:, None]], axis=1)


def read_tum(path: Path, axes: str) -> PlanarTrack:
    numbers, rows = _rows(path, _lines(path), _TUM_COLUMNS, "TUM odometry", None)
    times = _times(path, numbers, [r[0] for r in rows])
    values = np.array([_numbers(path, n, r[1:], _TUM_COLUMNS[1:]) for n, r in zip(numbers, rows)])
    q = values[:, 3:]
    norm = np.linalg.norm(q, axis=1)
    zero = np.flatnonzero(norm < 1e-9)
    if zero.size:
        raise PipelineError(f"{path}:{numbers[int(zero[0])]}: the quaternion is zero")
    rot = quat_to_matrix(q / norm[:, None])
    return PlanarTrack(Path(path), "tum", axes, times, planar(rot, values[:, :3], axes, path, numbers),
                       f"odometry file {Path(path).name}")


def read_kitti(path: Path, axes: str) -> PlanarTrack:
    """KITTI poses, without times (pose i belongs to image i until ``with_times`` gives them times)."""
    numbers, rows = _rows(path, _lines(path), _KITTI_COLUMNS, "KITTI odometry", None)
    m = np.array([_numbers(path, n, r, _KITTI_COLUMNS) for n, r in zip(numbers, rows)]).reshape(-1, 3, 4)
    for n, pose in zip(numbers, m):
        check_rotation(pose[:, :3], f"{path}:{n}")
    return PlanarTrack(Path(path), "kitti", axes, None, planar(m[:, :, :3], m[:, :, 3], axes, path, numbers),
                       "one pose per image")


def with_times(track: PlanarTrack, times_ns: list[int], time_source: str) -> PlanarTrack:
    """A KITTI track with one time per pose (from a times file or a frame rate)."""
    if len(times_ns) != len(track):
        raise PipelineError(f"{track.path} has {len(track)} poses but {time_source} gives {len(times_ns)} times")
    times = np.asarray(times_ns, dtype=np.int64)
    bad = np.flatnonzero(np.diff(times) <= 0)
    if bad.size:
        raise PipelineError(f"{time_source}: time {int(bad[0]) + 2} does not come after the one before it; "
                            f"odometry times must increase")
    return dataclasses.replace(track, times_ns=times, time_source=time_source)


def read_csv(path: Path) -> PlanarTrack:
    lines = _lines(path)
    if not lines:
        raise PipelineError(f"{path}: no poses in the file")
    number, text = lines[0]
    header = tuple(p.strip().lower() for p in text.split(","))
    if header not in (CSV_POSE_HEADER, CSV_STEP_HEADER):
        raise PipelineError(f"{path}:{number}: a csv odometry file starts with the header "
                            f"'{','.join(CSV_POSE_HEADER)}' (poses) or '{','.join(CSV_STEP_HEADER)}' "
                            f"(increments), got {text[:60]!r}")
    numbers, rows = _rows(path, lines[1:], header, "csv odometry", ",")
    times = _times(path, numbers, [r[0] for r in rows])
    values = np.array([_numbers(path, n, r[1:], header[1:]) for n, r in zip(numbers, rows)])
    xyzh = np.empty((len(rows), 4))
    if header == CSV_POSE_HEADER:
        xyzh[:, :3] = values[:, :3]
        xyzh[:, 3] = np.unwrap(values[:, 3])
    else:
        # Dead reckoning as stages/vo.py does it, from the origin: the track the increments describe.
        trans, dyaw, dz = values.T
        trans, dyaw, dz = trans.copy(), dyaw.copy(), dz.copy()
        trans[0] = dyaw[0] = dz[0] = 0.0
        yaw = np.cumsum(dyaw)
        xyzh[:, 0] = np.cumsum(trans * np.cos(yaw))
        xyzh[:, 1] = np.cumsum(trans * np.sin(yaw))
        xyzh[:, 2] = np.cumsum(dz)
        xyzh[:, 3] = yaw
    return PlanarTrack(Path(path), "csv", "", times, xyzh, f"odometry file {Path(path).name}")


def read_odometry(path: Path, fmt: str, axes: str | None = None) -> PlanarTrack:
    """The planar track of an odometry file (module docstring); kitti tracks have no times yet."""
    if fmt not in ODOMETRY_FORMATS:
        raise PipelineError(f"unknown odometry format {fmt!r} (formats: {', '.join(ODOMETRY_FORMATS)})")
    if fmt == "csv":
        if axes is not None:
            raise PipelineError("--odometry-axes does not apply to csv odometry: its yaw is already a heading "
                                "about z (up)")
        return read_csv(path)
    axes = axes or DEFAULT_AXES[fmt]
    if axes not in AXES:
        raise PipelineError(f"unknown odometry axes {axes!r} (axes: {', '.join(AXES)})")
    if fmt == "tum":
        return read_tum(path, axes)
    return read_kitti(path, axes)


class OdometryConverter:
    """Track samples at successive frames -> VoOdometry (differences) and /vo/pose (dead reckoning)."""

    def __init__(self, scale: float, yaw_mode: str) -> None:
        if not (math.isfinite(scale) and scale > 0):
            raise PipelineError(f"--odometry-scale must be a positive number of cells per metre, got {scale}")
        if yaw_mode not in YAW_MODES:
            raise PipelineError(f"unknown --odometry-yaw {yaw_mode!r} (choices: {', '.join(YAW_MODES)})")
        self.scale = scale
        self.yaw_mode = yaw_mode
        self.prev: np.ndarray | None = None
        self.course = 0.0
        self.x = self.y = self.z = self.yaw = 0.0
        self.max_trans_v = 0.0
        self.distance = 0.0
        self.along = 0.0  # |distance along the heading|: far below the distance means the axes are wrong

    def step(self, frame: int, t_ns: int, sample: np.ndarray) -> tuple[VoOdometry, PoseInFrame]:
        trans = dyaw = dz = 0.0
        if self.prev is None:
            self.course = float(sample[3])
        else:
            dx, dy = float(sample[0] - self.prev[0]), float(sample[1] - self.prev[1])
            dist = math.hypot(dx, dy)
            heading = float(sample[3])
            along = dx * math.cos(heading) + dy * math.sin(heading)
            self.distance += dist
            self.along += abs(along)
            if self.yaw_mode == "heading":
                dyaw = _wrap(heading - float(self.prev[3]))
                trans = dist if along >= 0 else -dist
            else:
                if dist > 0:
                    course = math.atan2(dy, dx)
                    dyaw = _wrap(course - self.course)
                    self.course = course
                trans = dist
            trans *= self.scale
            dz = float(sample[2] - self.prev[2]) * self.scale
        self.prev = np.asarray(sample, dtype=np.float64).copy()
        self.max_trans_v = max(self.max_trans_v, abs(trans))
        self.yaw += dyaw
        self.x += trans * math.cos(self.yaw)
        self.y += trans * math.sin(self.yaw)
        self.z += dz
        odo = VoOdometry(frame=frame, timestamp=t_ns, trans_v=trans, yaw_rot_v_rad=dyaw, height_v=dz)
        pose = PoseInFrame(t_ns, POSE_FRAME_ID, Pose(Vector3(self.x, self.y, self.z), Quaternion.from_yaw(self.yaw)))
        return odo, pose

    def warnings(self, path: Path, axes: str) -> list[str]:
        out = []
        rate = self.max_trans_v * 2 * math.pi / RING_CELLS
        if rate > TRAINED_RING_RATE:
            out.append(f"{path}: the fastest frame moves {self.max_trans_v:.3g} cells ({rate:.2f} rad on a "
                       f"{RING_CELLS:g}-cell grid ring), beyond the {TRAINED_RING_RATE} rad/step the learned cells "
                       f"were trained on; pass a smaller --odometry-scale (cells per metre, now {self.scale:g})")
        if self.yaw_mode == "heading" and axes and self.distance > 0 and self.along < 0.3 * self.distance:
            out.append(f"{path}: the body moves mostly sideways to its heading ({self.along / self.distance:.0%} "
                       f"of the distance along it); is --odometry-axes {axes} right? ({', '.join(AXES)})")
        return out
