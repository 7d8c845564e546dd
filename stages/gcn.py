"""The ``gcn`` stage: 3-D grid cells, learned (GCN), the 37^3 CANN teacher, or NeuroSLAM's 36^3 attractor.

Learned and teacher backends: each axis of the torus is a ring whose input is the dead-reckoned position in
cells (NeuroSLAM's ``trans_v`` is cells per frame): x += v cos(heading), y += v sin(heading), z += height
change, with the heading decoded by the head-direction cells when they run (else the VO's integrated yaw).
The position is mapped to ring angles, one turn per ``cells_per_ring`` cells, encoded per axis (eq. 9) and
decoded per axis from the network's six outputs (eq. 12 then eq. 7).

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
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from pipeline.stage import FrameInputs, Port, StageError
from schemas import GcState, HdcState, VoOdometry, VtMatch
from stages import learned_cells as lc
from stages.cann import CANN3D, limit_blas_threads, ring_encode
from stages.cell_data import NUM
from stages.neuroslam_cells import CELL_RAD, GC_START, GridCells3D

STATE_TOPIC = "/gcn/state"
HEADINGS = ("auto", "hdcn", "vo")


@dataclass(frozen=True)
class GcnParams(lc.TemplateCueParams):
    backend: str = "ann"
    """``ann``: the learned GCN; ``cann``: the 37^3 CANN teacher run online (separable, ~1 ms/frame);
    ``neuroslam``: NeuroSLAM's 36^3 grid-cell attractor (reference/neuroslam.md section d)."""

    weights: str = ""
    """GCN weights file (.npz); empty: the weights shipped with the package (ann backend only)."""

    heading: str = "auto"
    """Heading for dead reckoning: ``hdcn`` (decoded head direction, required), ``vo`` (the VO's
    integrated yaw) or ``auto`` (hdcn when /hdcn/state is there, else vo)."""

    trans_gain: float = 1.0
    """Cells per unit of VO translation (NeuroSLAM: trans_v is already in cells)."""

    height_gain: float = 1.0
    """Learned/teacher: cells per unit of VO height change. neuroslam: scales height_v, which NeuroSLAM
    reads as radians of 10-degree cells (one unit = 36 / (2 pi) cells)."""

    cells_per_ring: float = 36.0
    """Cells in one turn of each axis ring (NeuroSLAM: 36; must be 36 for neuroslam)."""

    activity_every: int = 0
    """Record the cells every this many frames; 0: never. cann: the three per-axis marginals; neuroslam:
    the active cells of the cube (``active_index``/``active_value``). ann has no neurons to record."""

    def __post_init__(self) -> None:
        lc.check_params(self.backend, self.cells_per_ring, self.activity_every, self.vt_gain, self.vt_sigma_cells)
        if self.heading not in HEADINGS:
            raise ValueError(f"heading must be one of {', '.join(HEADINGS)}, got {self.heading!r}")


@dataclass(frozen=True)
class GcnContext:
    params: GcnParams
    net: Any = None
    teacher: CANN3D | None = None
    cube: GridCells3D | None = None
    model_sha256: str = ""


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


class GcnStage:
    name: ClassVar[str] = "gcn"
    VERSION: ClassVar[int] = 2
    Params: ClassVar[type] = GcnParams
    inputs: ClassVar[tuple[Port, ...]] = (Port("/vo/odometry", VoOdometry),
                                          Port("/hdcn/state", HdcState, optional=True),
                                          Port("/vt/match", VtMatch, optional=True))
    outputs: ClassVar[tuple[Port, ...]] = (Port(STATE_TOPIC, GcState),)

    def setup(self, params: GcnParams) -> GcnContext:
        if params.backend == "ann":
            net, sha = lc.load_net("gcn", params.weights, 3 * NUM, 6)
            return GcnContext(params, net=net, model_sha256=sha)
        if params.backend == "neuroslam":
            return GcnContext(params, cube=GridCells3D())
        return GcnContext(params, teacher=CANN3D(num=NUM))

    def provenance(self, ctx: GcnContext) -> dict[str, str]:
        return lc.provenance("gcn", ctx.params.backend, ctx.params.weights, ctx.model_sha256 if ctx.net else "")

    def init(self, ctx: GcnContext) -> GcnState:
        if ctx.net is not None:
            return GcnState(cells=ctx.net.init_state(1))
        if ctx.cube is not None:
            return GcnState(float(GC_START), float(GC_START), float(GC_START), cells=ctx.cube.init_state())
        assert ctx.teacher is not None
        return GcnState(cells=ctx.teacher.init_state())

    def step(self, ctx: GcnContext, state: GcnState, inputs: FrameInputs) -> tuple[GcnState, dict[str, object]]:
        p = ctx.params
        odo: VoOdometry = inputs["/vo/odometry"]
        hd: HdcState | None = inputs.get("/hdcn/state")
        if p.heading == "hdcn" and hd is None:
            raise StageError(f"stage gcn: gcn.heading=hdcn but there is no /hdcn/state at frame {inputs.frame}")
        match: VtMatch | None = inputs.get("/vt/match")
        injects = lc.vt_injects(match, p.vt_inject, "gc")
        vo_yaw = state.vo_yaw + odo.yaw_rot_v_rad
        v = p.trans_gain * odo.trans_v
        if ctx.cube is not None:
            return self._step_neuroslam(ctx, state, inputs, odo, match if injects else None,
                                        _heading(p, hd, vo_yaw), v, vo_yaw)
        heading = hd.yaw_rad if (hd is not None and p.heading != "vo") else vo_yaw
        x = state.x + v * math.cos(heading)
        y = state.y + v * math.sin(heading)
        z = state.z + p.height_gain * odo.height_v
        if injects and state.decoded:
            assert match is not None
            # The template correction of the learned backends (stages.learned_cells), in NeuroSLAM cells.
            scale = p.cells_per_ring / lc.NEUROSLAM_CELLS
            x, y, z = (pos + scale * lc.vt_pull(stored / scale, dec / scale, p.vt_gain, p.vt_sigma_cells)
                       for pos, stored, dec in zip((x, y, z), (match.gc_x_cells, match.gc_y_cells,
                                                              match.gc_z_cells), state.decoded))
        turn = 2 * math.pi / p.cells_per_ring
        pos = np.array([lc.wrap(x * turn), lc.wrap(y * turn), lc.wrap(z * turn)])
        activity = None
        if ctx.net is not None:
            enc = ring_encode(pos, NUM).reshape(1, 3 * NUM).astype(np.float32)
            cells, out = ctx.net.step(state.cells, enc)
            terms = np.asarray(out, dtype=np.float64).reshape(3, 2)
        else:
            assert ctx.teacher is not None
            cells = ctx.teacher.step(state.cells, pos)
            marg = ctx.teacher.marginals_of(cells)
            terms = ctx.teacher.decode_terms(marg)
            if lc.activity_due(inputs.frame, p.activity_every):
                activity = marg
        ang = np.arctan2(terms[:, 0], terms[:, 1])
        c = [lc.to_cells(float(a), p.cells_per_ring) for a in ang]
        msg = GcState(
            frame=inputs.frame, timestamp=inputs.timestamp, backend=p.backend,
            x_cells=c[0], y_cells=c[1], z_cells=c[2],
            input_x_cells=lc.to_cells(float(pos[0]), p.cells_per_ring),
            input_y_cells=lc.to_cells(float(pos[1]), p.cells_per_ring),
            input_z_cells=lc.to_cells(float(pos[2]), p.cells_per_ring),
            heading_rad=heading,
            x_num=float(terms[0, 0]), x_den=float(terms[0, 1]), y_num=float(terms[1, 0]),
            y_den=float(terms[1, 1]), z_num=float(terms[2, 0]), z_den=float(terms[2, 1]),
            activity=lc.as_tuple(activity) if activity is not None else ())
        return GcnState(x, y, z, vo_yaw, cells, tuple(c)), {STATE_TOPIC: msg}

    @staticmethod
    def _step_neuroslam(ctx: GcnContext, state: GcnState, inputs: FrameInputs, odo: VoOdometry,
                        match: VtMatch | None, heading: float, v: float, vo_yaw: float
                        ) -> tuple[GcnState, dict[str, object]]:
        """Section d steps 1-7 on the 36^3 cube."""
        p = ctx.params
        assert ctx.cube is not None
        height_v = p.height_gain * odo.height_v
        inject = None
        if match is not None:
            inject = (match.gc_x_cells, match.gc_y_cells, match.gc_z_cells, match.energy)
        try:
            # Small matrices (a few cells per axis, 36 at most): a second BLAS thread only costs (stages/cann.py).
            with limit_blas_threads(1):
                cube = ctx.cube.step(state.cells, v, heading, height_v, inject)
        except ValueError as exc:
            raise StageError(f"stage gcn: frame {inputs.frame}: {exc}") from None
        cells, sums = ctx.cube.decode(cube)
        c = [lc.fold_cells(float(a), lc.NEUROSLAM_CELLS) for a in cells]
        # Dead reckoning in the attractor's own convention, for comparison with the decoded packet.
        x = state.x + v * math.sin(heading)
        y = state.y + v * math.cos(heading)
        z = state.z + height_v / CELL_RAD
        n = lc.NEUROSLAM_CELLS
        active_index: tuple[int, ...] = ()
        active_value: tuple[float, ...] = ()
        record = lc.activity_due(inputs.frame, p.activity_every)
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
        return GcnState(x, y, z, vo_yaw, cube, tuple(c)), {STATE_TOPIC: msg}
