"""The ``gcn`` stage: 3-D grid cells, learned (GCN), the num^3 CANN teacher, or NeuroSLAM's 36^3 attractor,
behind one backend interface (``GcBackend``).

Learned and teacher backends: each axis of the torus is a ring whose input is the dead-reckoned position in
cells (NeuroSLAM's ``trans_v`` is cells per frame): x += v cos(heading), y += v sin(heading), z += height
change, with the heading decoded by the head-direction cells when they run (else the VO's integrated yaw).
The position is mapped to ring angles, one turn per ``cells_per_ring`` cells, encoded per axis (eq. 9) and
decoded per axis (eq. 12 then eq. 7): the stage-wise network outputs the teacher's SX | SY | SZ
marginals, and eq. 7 decodes them (earlier end-to-end weights output the six sums only).

``neuroslam`` backend: NeuroSLAM's 36^3 attractor (``stages.neuroslam_cells.GridCells3D``, MATLAB-faithful;
reference/neuroslam.md section d) driven as its main loop drives it (section f): trans_v cells along the
heading, the decoded head direction yaw_cells * 2 pi / 36 (else the VO's integrated yaw), and height_v
radians of 10-degree cells. In NeuroSLAM's convention a heading theta moves the packet by
(v sin theta, v cos theta) with x the first axis; ``input_*_cells`` then hold that dead reckoning, started
at the packet's initial cell 17.

Visual templates (optional /vt/match, same frame): ``neuroslam`` adds the match's energy at the template's
stored (x, y, z) cell before excitation; ``ann``/``cann`` shift the dead-reckoned position toward the stored
state (``stages.learned_cells``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from pipeline.stage import FrameInputs, Port, StageError
from pipeline.topics import GCN_STATE, HDCN_STATE, VO_ODOMETRY, VT_MATCH
from schemas import GcState, HdcState, VoOdometry, VtMatch
from stages import learned_cells as lc
from stages.cann import TeacherParams, limit_blas_threads, ring_encode, wrap_angle
from stages.cell_data import gcn_activity_scale
from stages.neuroslam_cells import CELL_RAD, GC_START, GridCells3D

STATE_TOPIC = GCN_STATE
HEADINGS = ("auto", "hdcn", "vo")


@dataclass(frozen=True)
class GcnParams(lc.TemplateCueParams):
    backend: str = "ann"
    """``ann``: the learned GCN; ``cann``: the num^3 CANN teacher (the ``cann`` block) run online
    (separable, ~1 ms/frame at 37); ``neuroslam``: NeuroSLAM's 36^3 attractor (the ``neuroslam`` block)."""

    weights: str = ""
    """ann: GCN weights file (.npz) or a shipped variant's name (``brainpy-example``, ``paper-25``,
    ``paper-49``); empty: the shipped default (``paper`` teacher, 37 cells)."""

    compare_teacher: bool = False
    """ann: also run the network's own teacher on the same input and record its decoded position and
    marginals (``teacher_*`` fields). Off: a 37^3 teacher costs ~1 ms a frame."""

    heading: str = "auto"
    """Heading for dead reckoning: ``hdcn`` (decoded head direction, required), ``vo`` (the VO's
    integrated yaw) or ``auto`` (hdcn when /hdcn/state is there, else vo)."""

    trans_gain: float = 1.0
    """Cells per unit of VO translation (NeuroSLAM: trans_v is already in cells)."""

    height_gain: float = 36.0 / (2.0 * math.pi)
    """Grid cells (z) per unit of VO height change, every backend; the default 36 / (2 pi) reads height_v
    as NeuroSLAM does, radians of 10-degree cells (one unit = 5.73 cells). (The earlier learned/teacher
    default, 1, moved the z ring 5.7 times less than NeuroSLAM's: on the carpark's two decks the cells
    then told the decks apart too weakly and, without vt, the map closed false loops: RMSE 12.97 m
    against 5.67 m.)"""

    cells_per_ring: float = 36.0
    """Cells in one turn of each axis ring (NeuroSLAM: 36; must be 36 for neuroslam)."""

    activity_every: int = -1
    """Record the cells every this many frames; 0: never; -1: every frame for ann and cann, never for
    neuroslam. ann: the network's SX | SY | SZ activity (teacher units); cann: the teacher's marginals;
    neuroslam: the active cells of the cube (``active_index``/``active_value``)."""

    cann: lc.TeacherBlock = field(default_factory=lc.TeacherBlock)
    """cann backend: which teacher, how many cells."""

    neuroslam: GridCells3D = field(default_factory=GridCells3D)
    """neuroslam backend: the attractor's parameters (stages.neuroslam_cells.GridCells3D)."""

    def __post_init__(self) -> None:
        lc.check_params(self.backend, self.cells_per_ring, self.activity_every, self.vt_gain, self.vt_sigma_cells,
                        self.vt_rule)
        if self.heading not in HEADINGS:
            raise ValueError(f"heading must be one of {', '.join(HEADINGS)}, got {self.heading!r}")


@dataclass(frozen=True)
class GcnState:
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    """Dead-reckoned position, cells (neuroslam: NeuroSLAM's convention, from cell 17)."""
    vo_yaw: float = 0.0
    cells: Any = None
    decoded: tuple[float, ...] = ()
    """(x, y, z) cells decoded at the previous frame; () before the first frame."""


def _heading(p: GcnParams, hd: HdcState | None, vo_yaw: float) -> float:
    """The heading NeuroSLAM's main loop passes to the grid cells (section f step 7), in [0, 2 pi)."""
    if hd is None or p.heading == "vo":
        return vo_yaw % (2 * math.pi)
    if hd.backend == "neuroslam":
        # MATLAB passes curYawTheta * YAW_HEIGHT_HDC_Y_TH_SIZE; its decode is 1-based, so its heading is
        # one cell (10 degrees) ahead of the packet's own yaw and its grid path turns by 10 degrees as a
        # whole. We pass the packet's yaw (0-based), the heading the head-direction sheet integrated.
        return hd.yaw_cells * CELL_RAD
    return hd.yaw_rad % (2 * math.pi)


class GcBackend:
    """One backend of the gcn stage: its initial state and one frame."""

    name: ClassVar[str] = ""

    def init(self) -> GcnState:
        raise NotImplementedError

    def step(self, p: GcnParams, state: GcnState, inputs: FrameInputs, odo: VoOdometry, hd: HdcState | None,
             match: VtMatch | None) -> tuple[GcnState, GcState]:
        """``match`` is given only on frames where it injects into the grid-cell group."""
        raise NotImplementedError

    def provenance(self) -> dict[str, str]:
        return {"backend": self.name}


class _AbsoluteTorus(GcBackend):
    """ann and cann: dead-reckon in cells, pull toward a template, wrap onto the rings, decode per axis."""

    def init(self) -> GcnState:
        return GcnState(cells=self._init_cells())

    def _init_cells(self) -> Any:
        raise NotImplementedError

    def _cells(self, cells: Any, pos: np.ndarray, record: bool
               ) -> tuple[Any, np.ndarray, np.ndarray | None, dict[str, Any]]:
        """-> (new cells, terms (3, 2), marginals (3, n) or None, extra fields (cells_per_ring not applied))."""
        raise NotImplementedError

    def step(self, p: GcnParams, state: GcnState, inputs: FrameInputs, odo: VoOdometry, hd: HdcState | None,
             match: VtMatch | None) -> tuple[GcnState, GcState]:
        vo_yaw = state.vo_yaw + odo.yaw_rot_v_rad
        v = p.trans_gain * odo.trans_v
        heading = hd.yaw_rad if (hd is not None and p.heading != "vo") else vo_yaw
        x = state.x + v * math.cos(heading)
        y = state.y + v * math.sin(heading)
        z = state.z + p.height_gain * odo.height_v
        if match is not None and state.decoded:
            # The template correction of the learned backends (stages.learned_cells), in NeuroSLAM cells.
            scale = p.cells_per_ring / lc.NEUROSLAM_CELLS
            shift = lc.vt_shift(tuple(v / scale for v in (match.gc_x_cells, match.gc_y_cells, match.gc_z_cells)),
                                tuple(d / scale for d in state.decoded), p)
            x, y, z = (pos + scale * d for pos, d in zip((x, y, z), shift))
        turn = 2 * math.pi / p.cells_per_ring
        pos = np.array([wrap_angle(x * turn), wrap_angle(y * turn), wrap_angle(z * turn)])
        record = lc.activity_due(inputs.frame, lc.activity_period(p.backend, p.activity_every))
        cells, terms, activity, extra = self._cells(state.cells, pos, record)
        ang = np.arctan2(terms[:, 0], terms[:, 1])
        c = [lc.to_cells(float(a), p.cells_per_ring) for a in ang]
        if "teacher_ang" in extra:
            t_ang = extra.pop("teacher_ang")
            extra.update({f"teacher_{k}_cells": lc.to_cells(float(a), p.cells_per_ring) for k, a in zip("xyz", t_ang)})
        msg = GcState(
            frame=inputs.frame, timestamp=inputs.timestamp, backend=p.backend,
            x_cells=c[0], y_cells=c[1], z_cells=c[2],
            input_x_cells=lc.to_cells(float(pos[0]), p.cells_per_ring),
            input_y_cells=lc.to_cells(float(pos[1]), p.cells_per_ring),
            input_z_cells=lc.to_cells(float(pos[2]), p.cells_per_ring),
            heading_rad=heading,
            x_num=float(terms[0, 0]), x_den=float(terms[0, 1]), y_num=float(terms[1, 0]),
            y_den=float(terms[1, 1]), z_num=float(terms[2, 0]), z_den=float(terms[2, 1]),
            activity=lc.as_tuple(activity) if activity is not None else (), **extra)
        return GcnState(x, y, z, vo_yaw, cells, tuple(c)), msg


class TeacherGc(_AbsoluteTorus):
    name = "cann"

    def __init__(self, tp: TeacherParams) -> None:
        self.tp = tp
        self.teacher = tp.torus(np.float64)

    def _init_cells(self) -> Any:
        return self.teacher.init_state()

    def advance(self, u: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One teacher step: (new U, marginals (3, n), terms (3, 2))."""
        u = self.teacher.step(u, pos)
        marg = self.teacher.marginals_of(u)
        return u, marg, self.teacher.decode_terms(marg)

    def _cells(self, cells: Any, pos: np.ndarray, record: bool
               ) -> tuple[Any, np.ndarray, np.ndarray | None, dict[str, Any]]:
        u, marg, terms = self.advance(cells, pos)
        return u, terms, (marg if record else None), {}

    def provenance(self) -> dict[str, str]:
        return {"backend": self.name, **lc.teacher_provenance(self.tp)}


class LearnedGc(_AbsoluteTorus):
    name = "ann"

    def __init__(self, p: GcnParams) -> None:
        from stages.fidelity import teacher_of

        self.net, self.sha = lc.load_net("gcn", p.weights)
        self.num = lc.cells_of(self.net, "gcn")
        self.activity = int(self.net.weights.meta.get("activity_size", 0))
        self.scale = gcn_activity_scale(self.num)
        self.weights = p.weights
        self.tp = teacher_of(self.net.weights)
        self.compare = TeacherGc(self.tp) if p.compare_teacher else None

    def _init_cells(self) -> Any:
        net0 = self.net.init_state(1)
        return (net0, self.compare.teacher.init_state()) if self.compare else net0

    def _cells(self, cells: Any, pos: np.ndarray, record: bool
               ) -> tuple[Any, np.ndarray, np.ndarray | None, dict[str, Any]]:
        net_state, u = cells if self.compare else (cells, None)
        enc = ring_encode(pos, self.num).reshape(1, 3 * self.num).astype(np.float32)
        net_state, out = self.net.step(net_state, enc)
        out = np.asarray(out, dtype=np.float64)[0]
        terms = out[self.activity:].reshape(3, 2)
        activity = out[:self.activity] / self.scale if (record and self.activity) else None
        if self.compare is None:
            return net_state, terms, activity, {}
        u, marg, t_terms = self.compare.advance(u, pos)
        extra: dict[str, Any] = {"teacher_ang": np.arctan2(t_terms[:, 0], t_terms[:, 1])}
        if record:
            extra["teacher_activity"] = lc.as_tuple(marg)
        return (net_state, u), terms, activity, extra

    def provenance(self) -> dict[str, str]:
        out = lc.provenance("gcn", self.name, self.weights, self.sha)
        out.update(lc.teacher_provenance(self.tp))
        out["sequences"] = self.net.weights.meta.get("sequences", "")
        return out


class NeuroslamGc(GcBackend):
    """Section d steps 1-7 on the 36^3 cube."""

    name = "neuroslam"

    def __init__(self, cube: GridCells3D) -> None:
        self.cube = cube

    def init(self) -> GcnState:
        return GcnState(float(GC_START), float(GC_START), float(GC_START), cells=self.cube.init_state())

    def step(self, p: GcnParams, state: GcnState, inputs: FrameInputs, odo: VoOdometry, hd: HdcState | None,
             match: VtMatch | None) -> tuple[GcnState, GcState]:
        vo_yaw = state.vo_yaw + odo.yaw_rot_v_rad
        v = p.trans_gain * odo.trans_v
        heading = _heading(p, hd, vo_yaw)
        height_v = p.height_gain * CELL_RAD * odo.height_v  # NeuroSLAM's radians of 10-degree cells
        inject = None
        if match is not None:
            inject = (match.gc_x_cells, match.gc_y_cells, match.gc_z_cells, match.energy)
        try:
            # Small matrices (a few cells per axis, 36 at most): a second BLAS thread only costs (stages/cann.py).
            with limit_blas_threads(1):
                cube = self.cube.step(state.cells, v, heading, height_v, inject)
        except ValueError as exc:
            raise StageError(f"stage gcn: frame {inputs.frame}: {exc}") from None
        cells, sums = self.cube.decode(cube)
        c = [lc.fold_cells(float(a), lc.NEUROSLAM_CELLS) for a in cells]
        # Dead reckoning in the attractor's own convention, for comparison with the decoded packet.
        x = state.x + v * math.sin(heading)
        y = state.y + v * math.cos(heading)
        z = state.z + height_v / CELL_RAD
        n = lc.NEUROSLAM_CELLS
        active_index: tuple[int, ...] = ()
        active_value: tuple[float, ...] = ()
        record = lc.activity_due(inputs.frame, lc.activity_period(p.backend, p.activity_every))
        if record:
            flat = np.flatnonzero(cube > 0)  # C order: x * 1296 + y * 36 + z
            active_index = tuple(int(i) for i in flat)
            active_value = lc.as_tuple(cube.ravel()[flat])
        msg = GcState(
            frame=inputs.frame, timestamp=inputs.timestamp, backend=p.backend,
            x_cells=c[0], y_cells=c[1], z_cells=c[2],
            input_x_cells=lc.fold_cells(x % n, n), input_y_cells=lc.fold_cells(y % n, n),
            input_z_cells=lc.fold_cells(z % n, n), heading_rad=heading,
            x_num=float(sums[0, 0]), x_den=float(sums[0, 1]), y_num=float(sums[1, 0]),
            y_den=float(sums[1, 1]), z_num=float(sums[2, 0]), z_den=float(sums[2, 1]),
            active_index=active_index, active_value=active_value,
            cube_shape=cube.shape if record else ())
        return GcnState(x, y, z, vo_yaw, cube, tuple(c)), msg


def make_backend(p: GcnParams) -> GcBackend:
    """The backend ``p.backend`` names, built from its own parameters."""
    if p.backend == "ann":
        return LearnedGc(p)
    if p.backend == "neuroslam":
        return NeuroslamGc(p.neuroslam)
    return TeacherGc(lc.teacher_from(p.cann))


@dataclass(frozen=True)
class GcnContext:
    params: GcnParams
    backend: GcBackend


class GcnStage:
    name: ClassVar[str] = "gcn"
    VERSION: ClassVar[int] = 3
    Params: ClassVar[type] = GcnParams
    inputs: ClassVar[tuple[Port, ...]] = (Port(VO_ODOMETRY, VoOdometry),
                                          Port(HDCN_STATE, HdcState, optional=True),
                                          Port(VT_MATCH, VtMatch, optional=True))
    outputs: ClassVar[tuple[Port, ...]] = (Port(STATE_TOPIC, GcState),)

    def setup(self, params: GcnParams) -> GcnContext:
        return GcnContext(params, make_backend(params))

    def provenance(self, ctx: GcnContext) -> dict[str, str]:
        return ctx.backend.provenance()

    def init(self, ctx: GcnContext) -> GcnState:
        return ctx.backend.init()

    def step(self, ctx: GcnContext, state: GcnState, inputs: FrameInputs) -> tuple[GcnState, dict[str, object]]:
        p = ctx.params
        hd: HdcState | None = inputs.get(HDCN_STATE)
        if p.heading == "hdcn" and hd is None:
            raise StageError(f"stage gcn: gcn.heading=hdcn but there is no /hdcn/state at frame {inputs.frame}")
        match: VtMatch | None = inputs.get(VT_MATCH)
        injects = lc.vt_injects(match, p.vt_inject, "gc")
        new, msg = ctx.backend.step(p, state, inputs, inputs[VO_ODOMETRY], hd, match if injects else None)
        return new, {STATE_TOPIC: msg}
