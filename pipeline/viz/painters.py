"""One painter per message type: a batch of messages of one channel -> rerun columns.

Painters are columnar so that one code path serves a finished recording (one batch per channel, sent
with ``send_columns``) and a live run (small batches of a few frames). They keep the little state that
must carry across batches (the previous pose of a trail, the unwrapped yaw), so a run painted live and
the same run painted afterwards give the same rows. Entity paths are ``<topic>/<thing>``; ``view`` names
the blueprint view an entity belongs to (see ``blueprint.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

from pipeline import topics
from pipeline.evaluate import closure_is_true
from schemas import (CompressedImage, ExpmapGraph, GcState, HdcState, PoseInFrame, StageTiming, Trajectory,
                     VoOdometry, VtMatch)

Color = tuple[int, int, int]

# Per-topic colours, so a channel looks the same in the 3D view and in the plots.
TOPIC_COLORS: dict[str, Color] = {
    topics.VO_POSE: (66, 135, 245),
    topics.GROUNDTRUTH_POSE: (60, 180, 75),
    topics.EXPMAP_POSE: (245, 130, 48),
    topics.EXPMAP_GRAPH: (230, 25, 75),
    topics.EXPMAP_TRAJECTORY: (255, 200, 40),
    topics.HDCN_STATE: (145, 30, 180),
    topics.GCN_STATE: (0, 160, 160),
}
RING_COLORS: tuple[Color, ...] = ((145, 30, 180), (240, 50, 230), (0, 130, 200))
GREY: Color = (150, 150, 150)
CLOSURE_COLORS: tuple[Color, Color] = ((40, 200, 90), (255, 140, 0))
"""Loop-closure links of a recording without ground truth: kept by the pose-graph solve (green), and
down-weighted by its robust kernel below ``CLOSURE_REJECTED`` (orange, an outlier to the solve)."""
TRUTH_COLORS: tuple[Color, Color] = ((40, 200, 90), (235, 40, 40))
"""Loop-closure links when the recording has ground truth at both ends: true (green) and false (red), by
``pipeline eval``'s rule (within 2 m and 30 degrees of heading), the colours of ``eval --plot``."""
CLOSURE_RADII: tuple[float, float] = (0.15, 0.06)
"""Line radius of a closure the solve kept, and of one it down-weighted (drawn thin in either palette)."""
CLOSURE_REJECTED = 0.1
CLOSURE_GAP = 30
"""A closure link joins nodes created more than this many frames apart (``pipeline eval --closure-gap``)."""
ARROW_LENGTH = 2.0
"""3D heading arrows, in scene units (VO units: KITTI 07's 160 frames are ~63 of them, 91 m)."""
RING_SPACING = 2.6
"""Centre-to-centre distance of the activity rings in their 2D view (ring radius 1 + 0.8 at the peak)."""

# The VO and the experience map use x forward, y left, z up, and their poses face +x. Ground truth comes
# in other frames: KITTI's is the first left camera's (x right, y down, z forward), so positions are
# turned into ours; TUM's mocap world is z up already. In both the pose is a camera's, facing its +z.
_CAM_TO_ODOM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
FRAMES: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "kitti_cam0": (_CAM_TO_ODOM, np.array([0.0, 0.0, 1.0])),
    "tum_world": (np.eye(3), np.array([0.0, 0.0, 1.0])),
}
_ODOM = (np.eye(3), np.array([1.0, 0.0, 0.0]))


@dataclass
class Paint:
    """Rows for one entity: ``columns`` for the batch rows ``rows`` (None: all), ``static`` sent once."""

    entity: str
    view: str
    columns: Any = None
    rows: np.ndarray | None = None
    static: Callable[[], Any] | None = None
    """Builds the static archetype (styling, fixed geometry); called only when first sent."""


@dataclass(frozen=True)
class Style:
    """How one recording is drawn: its label (several recordings side by side) and colour shade."""

    label: str = ""
    index: int = 0

    def color(self, base: Color) -> Color:
        # A second recording is drawn lighter, a third darker, so that the runs stay apart in shared views.
        factor = (1.0, 0.55, 1.35, 0.75)[self.index % 4]
        if factor < 1.0:
            return tuple(int(c + (255 - c) * (1 - factor)) for c in base)  # type: ignore[return-value]
        return tuple(int(min(255, c / factor)) for c in base)  # type: ignore[return-value]

    def name(self, text: str) -> str:
        return f"{self.label}: {text}" if self.label else text


def _series(entity: str, view: str, values: np.ndarray, name: str, color: Color,
            rows: np.ndarray | None = None) -> Paint:
    return Paint(entity, view, rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)), rows,
                 lambda: rr.SeriesLines(names=[name], colors=[color]))


def _fields(entity: str, view: str, msgs: Sequence[Any], fields: Sequence[str], style: Style,
            colors: Sequence[Color]) -> Paint:
    """Several scalar fields of a message as the series of one entity (one row per message): one
    ``send_columns`` instead of one per field keeps a live run's cost down."""
    values = np.array([[getattr(m, f) for f in fields] for m in msgs], dtype=np.float64)
    return _multi(entity, view, values, [style.name(f) for f in fields], [style.color(c) for c in colors])


def _multi(entity: str, view: str, values: np.ndarray, names: list[str], colors: list[Color]) -> Paint:
    """Series k of the entity is column k of ``values`` (rows x series)."""
    return Paint(entity, view, rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)), None,
                 lambda: rr.SeriesLines(names=names, colors=colors))


def _unwrap(last: float | None, yaw: np.ndarray) -> np.ndarray:
    """Continuous yaw across batches: plotting the wrapped angle would draw a jump at every +-pi."""
    if yaw.size == 0:
        return yaw
    if last is None:
        return np.unwrap(yaw)
    return np.unwrap(np.concatenate([[last], yaw]))[1:]


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vector ``v`` (3,) by unit quaternions ``q`` (N, 4) in x, y, z, w order."""
    u, w = q[:, :3], q[:, 3:4]
    t = 2.0 * np.cross(u, np.broadcast_to(v, u.shape))
    return v + w * t + np.cross(u, t)


# rerun's 2D views have y pointing down (image rows); flipping y keeps angles counter-clockwise on screen.
_UP = np.array([1.0, -1.0])


def _rings(activity: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Polar curves of ring activity (R, k, n) -> strips (R * k, n, 2): radius 1 + 0.8 * a / max(a).

    Cell i of n sits at BrainPy's ``linspace(-pi, pi, n)`` (the CANN grid, endpoint included, so the
    curve closes on itself).
    """
    n = activity.shape[-1]
    theta = np.linspace(-math.pi, math.pi, n)
    peak = activity.max(axis=-1, keepdims=True)
    radius = 1.0 + 0.8 * np.divide(activity, peak, out=np.zeros_like(activity), where=peak > 0)
    xy = np.stack([radius * np.cos(theta), radius * np.sin(theta)], axis=-1) * _UP + centers[None, :, None, :]
    return xy.reshape(-1, n, 2)


def _activity_rings(entity: str, view: str, msgs: Sequence[Any], get: Any, k: int, centers: np.ndarray,
                    colors: list[Color]) -> list[Paint]:
    """The k activity rings of the messages where ``get(msg)`` (a flat sequence, k rings of n cells) is
    recorded with the length of the first such message; [] when none is."""
    rows = _rows_where(np.array([len(get(m)) > 0 and len(get(m)) % k == 0 for m in msgs]))
    if not rows.size:
        return []
    n = len(get(msgs[rows[0]]))
    rows = rows[[len(get(msgs[i])) == n for i in rows]]
    act = np.array([get(msgs[i]) for i in rows], dtype=np.float64).reshape(rows.size, k, n // k)
    return [Paint(entity, view, rr.LineStrips2D.columns(strips=_rings(act, centers)).partition(np.full(rows.size, k)),
                  rows, lambda: rr.LineStrips2D.from_fields(colors=colors, radii=[0.02]))]


TEACHER_OFFSET = np.array([0.0, -RING_SPACING])
"""Where the teacher's rings sit relative to the network's (``compare_teacher``): one row below."""


def _ring_base(centers: np.ndarray, labels: Sequence[str]) -> Any:
    theta = np.linspace(-math.pi, math.pi, 73)
    circle = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    return rr.LineStrips2D([circle + c for c in centers], colors=[GREY], radii=0.01, labels=list(labels),
                           show_labels=True)


def _heading_arrows(angles: np.ndarray, centers: np.ndarray) -> Any:
    """Arrows (R, k) from each ring's centre toward its decoded angle."""
    r, k = angles.shape
    vectors = 0.95 * np.stack([np.cos(angles), np.sin(angles)], axis=-1).reshape(-1, 2) * _UP
    origins = np.broadcast_to(centers, (r, k, 2)).reshape(-1, 2)
    return rr.Arrows2D.columns(origins=origins, vectors=vectors).partition(np.full(r, k))


_VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)


def _colormap(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] -> RGB uint8 along a 5-stop viridis-like ramp."""
    x = np.clip(values, 0.0, 1.0) * (len(_VIRIDIS) - 1)
    i = np.minimum(x.astype(np.int64), len(_VIRIDIS) - 2)
    f = (x - i)[:, None]
    return (_VIRIDIS[i] * (1 - f) + _VIRIDIS[i + 1] * f).astype(np.uint8)


def _rows_where(mask: np.ndarray) -> np.ndarray:
    return np.flatnonzero(mask)


class Painter:
    """Base: ``paint(frames, times_ns, msgs)`` -> paints for those rows, in order, batch after batch."""

    def __init__(self, topic: str, style: Style) -> None:
        self.topic = topic
        self.style = style

    def paint(self, frames: np.ndarray, times: np.ndarray, msgs: Sequence[Any]) -> list[Paint]:
        raise NotImplementedError


_MEDIA = {"jpeg": "image/jpeg", "jpg": "image/jpeg", "png": "image/png", "webp": "image/webp", "avif": "image/avif",
          "bmp": "image/bmp", "gif": "image/gif", "tiff": "image/tiff"}


class ImagePainter(Painter):
    """foxglove.CompressedImage -> EncodedImage, the original bytes (the viewer decodes them)."""

    def paint(self, frames: np.ndarray, times: np.ndarray, msgs: Sequence[CompressedImage]) -> list[Paint]:
        media = [_MEDIA.get(m.format.lower()) for m in msgs]
        # An unknown format leaves the media type out: the viewer then sniffs it from the bytes.
        columns = (rr.EncodedImage.columns(blob=[m.data for m in msgs], media_type=media) if all(media)
                   else rr.EncodedImage.columns(blob=[m.data for m in msgs]))
        return [Paint(self.topic, "camera", columns)]


class PosePainter(Painter):
    """foxglove.PoseInFrame -> a trail (one segment per frame), the current heading arrow, the yaw plot."""

    def __init__(self, topic: str, style: Style) -> None:
        super().__init__(topic, style)
        self._last_pos: np.ndarray | None = None
        self._last_yaw: float | None = None
        self.track: GroundTruthTrack | None = None
        """Set on the ground-truth painter by ``make_painters``: the poses it paints are also kept here."""

    def paint(self, frames: np.ndarray, times: np.ndarray, msgs: Sequence[PoseInFrame]) -> list[Paint]:
        if self.track is not None:
            self.track.add(frames, msgs)
        pos, q = _poses(msgs)
        to_odom, facing = FRAMES.get(msgs[0].frame_id, _ODOM)
        fwd = _rotate(q, facing) @ to_odom.T
        pos = pos @ to_odom.T
        yaw = _unwrap(self._last_yaw, np.arctan2(fwd[:, 1], fwd[:, 0]))
        prev = np.concatenate([[pos[0] if self._last_pos is None else self._last_pos], pos[:-1]])
        self._last_pos, self._last_yaw = pos[-1], float(yaw[-1])
        heading = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=-1) * ARROW_LENGTH
        color = self.style.color(TOPIC_COLORS.get(self.topic, GREY))
        return [
            Paint(f"{self.topic}/trail", "world", rr.LineStrips3D.columns(strips=np.stack([prev, pos], axis=1)),
                  static=lambda: rr.LineStrips3D.from_fields(colors=[color], radii=[0.15])),
            Paint(f"{self.topic}/current", "world", rr.Arrows3D.columns(origins=pos, vectors=heading),
                  static=lambda: rr.Arrows3D.from_fields(colors=[color], radii=[0.25])),
            _series(f"{self.topic}/yaw", "yaw", yaw, self.style.name(self.topic.split("/")[1]), color),
        ]


class OdometryPainter(Painter):
    """pipeline.VoOdometry -> per-frame translation and rotation plots."""

    def paint(self, frames: np.ndarray, times: np.ndarray, msgs: Sequence[VoOdometry]) -> list[Paint]:
        return [_fields(f"{self.topic}/motion", "odometry", msgs, ("trans_v", "yaw_rot_v_rad", "height_v"),
                        self.style, ((66, 135, 245), (245, 130, 48), (60, 180, 75)))]


class TimingPainter(Painter):
    """pipeline.StageTiming -> the stage's milliseconds per frame."""

    def paint(self, frames: np.ndarray, times: np.ndarray, msgs: Sequence[StageTiming]) -> list[Paint]:
        stage = msgs[0].stage or self.topic.split("/")[1]
        palette = ((66, 135, 245), (145, 30, 180), (0, 160, 160), (230, 25, 75), (245, 130, 48))
        color = self.style.color(palette[sum(map(ord, stage)) % len(palette)])
        return [Paint(self.topic, "timing", rr.Scalars.columns(scalars=np.array([m.step_ms for m in msgs])),
                      static=lambda: rr.SeriesLines(names=[self.style.name(f"{stage} ms")], colors=[color]))]


class HdcPainter(Painter):
    """pipeline.HdcState -> decoded scalars, the yaw plot, the two rings (activity when recorded) and,
    for the NeuroSLAM backend, the yaw-height sheet as an image."""

    CENTERS = np.array([[0.0, 0.0], [RING_SPACING, 0.0]])

    def __init__(self, topic: str, style: Style) -> None:
        super().__init__(topic, style)
        self._last_yaw: float | None = None

    def paint(self, frames: np.ndarray, times: np.ndarray, msgs: Sequence[HdcState]) -> list[Paint]:
        t = self.topic
        color = self.style.color(TOPIC_COLORS[topics.HDCN_STATE])
        yaw = np.array([m.yaw_rad for m in msgs])
        unwrapped = _unwrap(self._last_yaw, yaw)
        self._last_yaw = float(unwrapped[-1])
        out = [_series(f"{t}/yaw", "yaw", unwrapped, self.style.name("hdcn"), color)]
        out.append(_fields(f"{t}/decoded", "hdcn", msgs, ("yaw_rad", "yaw_input_rad", "height_rad", "height_input_rad"),
                           self.style, (RING_COLORS[0], GREY, RING_COLORS[1], GREY)))
        angles = np.array([(m.yaw_rad, m.height_rad) for m in msgs])
        out.append(Paint(f"{t}/heading", "hdc_ring", _heading_arrows(angles, self.CENTERS),
                         static=lambda: rr.Arrows2D.from_fields(colors=[color])))
        out.append(Paint(f"{t}/ring_base", "hdc_ring", static=lambda: _ring_base(self.CENTERS, ["yaw", "height"])))

        def both(m: HdcState) -> tuple[float, ...]:
            same = len(m.yaw_activity) == len(m.height_activity)
            return tuple(m.yaw_activity) + tuple(m.height_activity) if same else ()

        def teacher(m: HdcState) -> tuple[float, ...]:
            return tuple(m.teacher_yaw_activity) + tuple(m.teacher_height_activity)

        out.extend(_activity_rings(f"{t}/rings", "hdc_ring", msgs, both, 2, self.CENTERS, list(RING_COLORS[:2])))
        # ann with compare_teacher: the teacher's bumps beside the network's, a row below
        teacher_rings = _activity_rings(f"{t}/teacher_rings", "hdc_ring", msgs, teacher, 2,
                                        self.CENTERS + TEACHER_OFFSET, [GREY, GREY])
        if teacher_rings:
            out.append(Paint(f"{t}/teacher_base", "hdc_ring", static=lambda: _ring_base(
                self.CENTERS + TEACHER_OFFSET, ["teacher yaw", "teacher height"])))
        out.extend(teacher_rings)
        out.extend(_sheet(t, msgs))
        return out


def _sheet(topic: str, msgs: Sequence[HdcState]) -> list[Paint]:
    """The NeuroSLAM yaw x height sheet as a grey image, scaled to its own peak each frame."""
    rows = _rows_where(np.array([len(m.sheet) > 0 for m in msgs]))
    if not rows.size:
        return []
    first = msgs[rows[0]]
    shape = tuple(first.sheet_shape) if len(first.sheet_shape) == 2 else (36, len(first.sheet) // 36)
    size = shape[0] * shape[1]
    rows = rows[[len(msgs[i].sheet) == size for i in rows]]
    if not rows.size:
        return []
    sheet = np.array([msgs[i].sheet for i in rows], dtype=np.float64)
    peak = sheet.max(axis=1, keepdims=True)
    img = np.divide(sheet, peak, out=np.zeros_like(sheet), where=peak > 0)
    fmt = rr.components.ImageFormat(width=shape[1], height=shape[0], color_model="L", channel_datatype="U8")
    return [Paint(f"{topic}/sheet", "hdc_sheet", rr.Image.columns(buffer=(img * 255).astype(np.uint8)), rows,
                  lambda: rr.Image.from_fields(format=fmt))]


class GcPainter(Painter):
    """pipeline.GcState -> decoded scalars, three per-axis rings (the x, y, z marginals when recorded)
    and, for the NeuroSLAM backend, the active cells of the cube as 3D points."""

    CENTERS = np.array([[0.0, 0.0], [RING_SPACING, 0.0], [2 * RING_SPACING, 0.0]])

    def paint(self, frames: np.ndarray, times: np.ndarray, msgs: Sequence[GcState]) -> list[Paint]:
        t = self.topic
        out = [_fields(f"{t}/decoded", "gcn", msgs, ("x_cells", "input_x_cells", "y_cells", "input_y_cells",
                                                     "z_cells", "input_z_cells"),
                       self.style, (RING_COLORS[0], GREY, RING_COLORS[1], GREY, RING_COLORS[2], GREY))]
        angles = np.array([(math.atan2(m.x_num, m.x_den), math.atan2(m.y_num, m.y_den),
                            math.atan2(m.z_num, m.z_den)) for m in msgs])
        out.append(Paint(f"{t}/heading", "gc_rings", _heading_arrows(angles, self.CENTERS),
                         static=lambda: rr.Arrows2D.from_fields(
                             colors=[self.style.color(TOPIC_COLORS[topics.GCN_STATE])])))
        out.append(Paint(f"{t}/ring_base", "gc_rings", static=lambda: _ring_base(self.CENTERS, ["x", "y", "z"])))
        out.extend(_activity_rings(f"{t}/rings", "gc_rings", msgs, lambda m: m.activity, 3, self.CENTERS,
                                   list(RING_COLORS)))
        teacher_rings = _activity_rings(f"{t}/teacher_rings", "gc_rings", msgs, lambda m: m.teacher_activity, 3,
                                        self.CENTERS + TEACHER_OFFSET, [GREY, GREY, GREY])
        if teacher_rings:
            out.append(Paint(f"{t}/teacher_base", "gc_rings", static=lambda: _ring_base(
                self.CENTERS + TEACHER_OFFSET, ["teacher x", "teacher y", "teacher z"])))
        out.extend(teacher_rings)
        out.extend(_cube(t, msgs))
        return out


def _cube(topic: str, msgs: Sequence[GcState]) -> list[Paint]:
    """NeuroSLAM's 36^3 grid-cell cube: its active cells as points coloured by activity (per-frame peak)."""
    rows = _rows_where(np.array([len(m.active_index) > 0 and len(m.active_index) == len(m.active_value)
                                 and len(m.cube_shape) == 3 for m in msgs]))
    if not rows.size:
        return []
    shape = tuple(int(s) for s in msgs[rows[0]].cube_shape)
    rows = rows[[tuple(msgs[i].cube_shape) == shape for i in rows]]
    counts = np.array([len(msgs[i].active_index) for i in rows])
    index = np.concatenate([np.asarray(msgs[i].active_index, dtype=np.int64) for i in rows])
    value = np.concatenate([np.asarray(msgs[i].active_value, dtype=np.float64) for i in rows])
    index = np.clip(index, 0, int(np.prod(shape)) - 1)
    points = np.stack(np.unravel_index(index, shape), axis=-1).astype(np.float32)
    peak = np.repeat(np.maximum.reduceat(value, np.concatenate([[0], np.cumsum(counts)[:-1]])), counts)
    colors = _colormap(np.divide(value, peak, out=np.zeros_like(value), where=peak > 0))
    half = np.array(shape, dtype=np.float64) / 2
    return [
        Paint(f"{topic}/cube", "gc_cube", rr.Points3D.columns(positions=points, colors=colors).partition(counts),
              rows, lambda: rr.Points3D.from_fields(radii=[0.35])),
        Paint(f"{topic}/cube_bounds", "gc_cube",
              static=lambda: rr.Boxes3D(centers=[half - 0.5], half_sizes=[half], colors=[GREY])),
    ]


class VtPainter(Painter):
    """pipeline.VtMatch -> matched template id, template count, match score and how many other templates
    the view fits too (its alternates: high along a repeating corridor)."""

    def paint(self, frames: np.ndarray, times: np.ndarray, msgs: Sequence[VtMatch]) -> list[Paint]:
        values = np.array([(m.template_id, m.num_templates, m.score, len(m.alternate_ids)) for m in msgs],
                          dtype=np.float64)
        names = [self.style.name(n) for n in ("template_id", "num_templates", "score", "alternates")]
        colors = [self.style.color(c) for c in ((66, 135, 245), (60, 180, 75), (230, 25, 75), (145, 30, 180))]
        return [_multi(f"{self.topic}/decoded", "vt", values, names, colors)]


def _poses(msgs: Sequence[PoseInFrame]) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 3) and unit quaternions (N, 4, x y z w) of pose messages."""
    pos = np.array([(m.pose.position.x, m.pose.position.y, m.pose.position.z) for m in msgs], dtype=np.float64)
    q = np.array([(m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w)
                  for m in msgs], dtype=np.float64)
    q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    return pos, q


class GroundTruthTrack:
    """Ground-truth positions and forward axes by frame, gathered from the ground-truth pose channel as it
    is painted, so that the graph painter can tell true closures from false ones (``pipeline eval``'s
    rule). Distances and the angle between forward axes do not depend on the world frame, so the poses
    are kept in their own frame; only the body's facing axis comes from ``FRAMES``."""

    def __init__(self) -> None:
        self._frames: list[np.ndarray] = []
        self._xyz: list[np.ndarray] = []
        self._fwd: list[np.ndarray] = []
        self._index: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def add(self, frames: np.ndarray, msgs: Sequence[PoseInFrame]) -> None:
        if not len(msgs):
            return
        pos, q = _poses(msgs)
        self._frames.append(np.asarray(frames, dtype=np.int64))
        self._xyz.append(pos)
        self._fwd.append(_rotate(q, FRAMES.get(msgs[0].frame_id, _ODOM)[1]))
        self._index = None

    def lookup(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xyz, forward, known) at ``frames``; ``known`` is False where no ground truth was recorded."""
        frames = np.asarray(frames, dtype=np.int64)
        if self._index is None:
            if not self._frames:
                return np.zeros((len(frames), 3)), np.zeros((len(frames), 3)), np.zeros(len(frames), dtype=bool)
            f = np.concatenate(self._frames)
            order = np.argsort(f, kind="stable")
            self._index = (f[order], np.concatenate(self._xyz)[order], np.concatenate(self._fwd)[order])
        f, xyz, fwd = self._index
        i = np.minimum(np.searchsorted(f, frames), len(f) - 1)
        return xyz[i], fwd[i], f[i] == frames


def closure_segments(m: ExpmapGraph, pos: np.ndarray, truth: GroundTruthTrack | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closure links of one graph snapshot as (k, 2, 3) segments between node positions ``pos``, their
    (k, 3) colours and (k,) radii: ``TRUTH_COLORS`` where ``truth`` knows both ends' ground truth, else
    ``CLOSURE_COLORS`` (kept or rejected by the solve's kernel); a rejected one is drawn thin."""
    a = np.asarray(m.link_from, dtype=np.int64)
    b = np.asarray(m.link_to, dtype=np.int64)
    k = min(a.size, b.size)
    a, b = a[:k], b[:k]
    made = np.asarray(m.node_frame, dtype=np.int64)
    ok = (a >= 0) & (a < len(pos)) & (b >= 0) & (b < len(pos)) & (len(made) == len(pos))
    long = np.zeros(k, dtype=bool)
    long[ok] = np.abs(made[a[ok]] - made[b[ok]]) > CLOSURE_GAP
    weight = np.asarray(m.link_weight, dtype=np.float64)
    rejected = (weight[:k] < CLOSURE_REJECTED if len(weight) >= k else np.zeros(k, dtype=bool))[long]
    colours = np.array([CLOSURE_COLORS[int(r)] for r in rejected], dtype=np.uint8).reshape(-1, 3)
    if truth is not None and long.any():
        xa, fa, ka = truth.lookup(made[a[long]])
        xb, fb, kb = truth.lookup(made[b[long]])
        known = ka & kb
        true = closure_is_true(xa, fa, xb, fb)
        colours[known] = np.array([TRUTH_COLORS[0 if t else 1] for t in true[known]], dtype=np.uint8).reshape(-1, 3)
    radii = np.array([CLOSURE_RADII[int(r)] for r in rejected], dtype=np.float32)
    return np.stack([pos[a[long]], pos[b[long]]], axis=1).reshape(-1, 2, 3), colours, radii


class GraphPainter(Painter):
    """pipeline.ExpmapGraph -> nodes as points, links as segments, closures coloured (``closure_segments``),
    the current node; each snapshot replaces the previous one (latest-at), so the map is seen growing and
    relaxing."""

    truth: GroundTruthTrack | None = None
    """Set by ``make_painters`` when the recording has ground truth: closures are then coloured true/false."""

    def paint(self, frames: np.ndarray, times: np.ndarray, msgs: Sequence[ExpmapGraph]) -> list[Paint]:
        t = self.topic
        color = self.style.color(TOPIC_COLORS[topics.EXPMAP_GRAPH])
        # A snapshot whose coordinate arrays disagree in length is drawn empty rather than guessed at.
        nodes = [np.stack([np.asarray(m.node_x), np.asarray(m.node_y), np.asarray(m.node_z)], axis=-1)
                 .reshape(-1, 3) if len(m.node_x) == len(m.node_y) == len(m.node_z) else np.zeros((0, 3))
                 for m in msgs]
        counts = np.array([len(n) for n in nodes])
        strips, link_counts, current, current_rows = [], [], [], []
        closures, closure_colors, closure_radii, closure_counts = [], [], [], []
        for i, (m, pos) in enumerate(zip(msgs, nodes, strict=True)):
            a = np.asarray(m.link_from, dtype=np.int64)
            b = np.asarray(m.link_to, dtype=np.int64)
            k = min(a.size, b.size)
            ok = (a[:k] >= 0) & (a[:k] < len(pos)) & (b[:k] >= 0) & (b[:k] < len(pos))
            strips.append(np.stack([pos[a[:k][ok]], pos[b[:k][ok]]], axis=1))
            link_counts.append(int(ok.sum()))
            seg, col, rad = closure_segments(m, pos, self.truth)
            closures.append(seg)
            closure_colors.append(col)
            closure_radii.append(rad)
            closure_counts.append(len(seg))
            if 0 <= m.current_id < len(pos):
                current.append(pos[m.current_id])
                current_rows.append(i)
        out = [
            Paint(f"{t}/nodes", "world",
                  rr.Points3D.columns(positions=np.concatenate(nodes)).partition(counts),
                  static=lambda: rr.Points3D.from_fields(colors=[color], radii=[0.3])),
            Paint(f"{t}/links", "world",
                  rr.LineStrips3D.columns(strips=np.concatenate(strips).reshape(-1, 2, 3))
                  .partition(np.array(link_counts)),
                  static=lambda: rr.LineStrips3D.from_fields(colors=[color], radii=[0.06])),
            Paint(f"{t}/closures", "world",
                  rr.LineStrips3D.columns(strips=np.concatenate(closures).reshape(-1, 2, 3),
                                          colors=np.concatenate(closure_colors).reshape(-1, 3),
                                          radii=np.concatenate(closure_radii))
                  .partition(np.array(closure_counts))),
            _multi(f"{t}/size", "expmap", np.stack([counts, np.array(link_counts)], axis=1),
                   [self.style.name("nodes"), self.style.name("links")], [color, self.style.color(GREY)]),
        ]
        if current:
            out.append(Paint(f"{t}/current", "world", rr.Points3D.columns(positions=np.array(current)),
                             np.array(current_rows),
                             lambda: rr.Points3D.from_fields(colors=[(255, 255, 255)], radii=[0.6])))
        return out


class TrajectoryPainter(Painter):
    """pipeline.Trajectory (the experience map's final corrected path) -> one line strip per message."""

    def paint(self, frames: np.ndarray, times: np.ndarray, msgs: Sequence[Trajectory]) -> list[Paint]:
        strips = [np.stack([np.asarray(m.x), np.asarray(m.y), np.asarray(m.z)], axis=-1).reshape(-1, 3)
                  if len(m.x) == len(m.y) == len(m.z) else np.zeros((0, 3)) for m in msgs]
        color = self.style.color(TOPIC_COLORS[topics.EXPMAP_TRAJECTORY])
        return [Paint(f"{self.topic}/path", "world", rr.LineStrips3D.columns(strips=strips),
                      static=lambda: rr.LineStrips3D.from_fields(colors=[color], radii=[0.12]))]


PAINTERS: dict[type, type[Painter]] = {
    CompressedImage: ImagePainter,
    PoseInFrame: PosePainter,
    VoOdometry: OdometryPainter,
    StageTiming: TimingPainter,
    HdcState: HdcPainter,
    GcState: GcPainter,
    VtMatch: VtPainter,
    ExpmapGraph: GraphPainter,
    Trajectory: TrajectoryPainter,
}


def painter_for(topic: str, schema: type, style: Style) -> Painter | None:
    cls = PAINTERS.get(schema)
    return cls(topic, style) if cls is not None else None


def make_painters(channels: dict[str, type], style: Style) -> dict[str, Painter]:
    """The painters of one recording's channels, in the order they must paint each batch: the ground
    truth first, so that the map's closures painted after it can be told true or false."""
    painters = {t: p for t, s in sorted(channels.items()) if (p := painter_for(t, s, style)) is not None}
    gt = painters.get(topics.GROUNDTRUTH_POSE)
    if isinstance(gt, PosePainter):
        gt.track = GroundTruthTrack()
        for p in painters.values():
            if isinstance(p, GraphPainter):
                p.truth = gt.track
        painters = {topics.GROUNDTRUTH_POSE: gt, **{t: p for t, p in painters.items() if t != topics.GROUNDTRUTH_POSE}}
    return painters


@dataclass
class Canvas:
    """Sends paints to one rerun recording stream under per-recording roots, and remembers which
    entities of which views received data (the blueprint shows those and nothing else)."""

    rec: Any
    time_kind: str = "duration"
    views: dict[str, dict[str, list[str]]] = field(default_factory=dict)
    _statics: set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        # The VO, the experience map and the converted ground truth are x forward, y left, z up.
        self.rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def draw(self, root: str, frames: np.ndarray, times: np.ndarray, paints: list[Paint]) -> bool:
        """Send ``paints`` for rows ``frames``/``times``; True when a view or entity appeared."""
        grew = False
        for p in paints:
            path = root + p.entity
            # strict: rerun reports a malformed batch as a warning and drops it; we want it raised.
            if p.static is not None and path not in self._statics:
                self.rec.log(path, p.static(), static=True, strict=True)
                self._statics.add(path)
            if p.columns is not None:
                idx = slice(None) if p.rows is None else p.rows
                self.rec.send_columns(path, indexes=self._index(frames[idx], times[idx]), columns=p.columns,
                                      strict=True)
            entities = self.views.setdefault(root, {}).setdefault(p.view, [])
            if p.entity not in entities:
                entities.append(p.entity)
                grew = True
        return grew

    def _index(self, frames: np.ndarray, times: np.ndarray) -> list[Any]:
        t = np.asarray(times, dtype=np.int64)
        when = (rr.TimeColumn("time", timestamp=t.astype("datetime64[ns]")) if self.time_kind == "timestamp"
                else rr.TimeColumn("time", duration=t.astype("timedelta64[ns]")))
        return [rr.TimeColumn("frame", sequence=np.asarray(frames, dtype=np.int64)), when]


def time_kind(first_ns: int) -> str:
    """Sensor time as wall-clock dates when it is epoch-based (TUM), else as a duration (KITTI's
    seconds from the start): a 1970 date would be misleading."""
    return "timestamp" if first_ns >= 10**17 else "duration"
