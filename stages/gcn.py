"""The ``gcn`` stage: 3-D grid cells, learned (GCN) or the 37^3 CANN teacher.

Each axis of the torus is a ring whose input is the dead-reckoned position in cells (NeuroSLAM's
``trans_v`` is cells per frame): x += v cos(heading), y += v sin(heading), z += height change, with the
heading decoded by the head-direction cells when they run (else the VO's integrated yaw). The position
is mapped to ring angles, one turn per ``cells_per_ring`` cells, encoded per axis (eq. 9) and decoded
per axis from the network's six outputs (eq. 12 then eq. 7).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from pipeline.stage import FrameInputs, Port, StageError
from schemas import GcState, HdcState, VoOdometry
from stages import learned_cells as lc
from stages.cann import CANN3D, ring_encode
from stages.cell_data import NUM

STATE_TOPIC = "/gcn/state"
HEADINGS = ("auto", "hdcn", "vo")


@dataclass(frozen=True)
class GcnParams:
    backend: str = "ann"
    """``ann``: the learned GCN; ``cann``: the 37^3 CANN teacher run online (separable, ~1 ms/frame)."""

    weights: str = ""
    """GCN weights file (.npz); empty: the weights shipped with the package."""

    heading: str = "auto"
    """Heading for dead reckoning: ``hdcn`` (decoded head direction, required), ``vo`` (the VO's
    integrated yaw) or ``auto`` (hdcn when /hdcn/state is there, else vo)."""

    trans_gain: float = 1.0
    """Cells per unit of VO translation (NeuroSLAM: trans_v is already in cells)."""

    height_gain: float = 1.0
    """Cells per unit of VO height change."""

    cells_per_ring: float = 36.0
    """Cells in one turn of each axis ring (NeuroSLAM: 36)."""

    activity_every: int = 0
    """Record the three per-axis marginals every this many frames (cann backend only); 0: never."""

    def __post_init__(self) -> None:
        lc.check_params(self.backend, self.cells_per_ring, self.activity_every)
        if self.heading not in HEADINGS:
            raise ValueError(f"heading must be one of {', '.join(HEADINGS)}, got {self.heading!r}")


@dataclass(frozen=True)
class GcnContext:
    params: GcnParams
    net: Any = None
    teacher: CANN3D | None = None
    model_sha256: str = ""


@dataclass(frozen=True)
class GcnState:
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vo_yaw: float = 0.0
    cells: Any = None


class GcnStage:
    name: ClassVar[str] = "gcn"
    VERSION: ClassVar[int] = 1
    Params: ClassVar[type] = GcnParams
    inputs: ClassVar[tuple[Port, ...]] = (Port("/vo/odometry", VoOdometry),
                                          Port("/hdcn/state", HdcState, optional=True))
    outputs: ClassVar[tuple[Port, ...]] = (Port(STATE_TOPIC, GcState),)

    def setup(self, params: GcnParams) -> GcnContext:
        if params.backend == "ann":
            net, sha = lc.load_net("gcn", params.weights, 3 * NUM, 6)
            return GcnContext(params, net=net, model_sha256=sha)
        return GcnContext(params, teacher=CANN3D(num=NUM))

    def provenance(self, ctx: GcnContext) -> dict[str, str]:
        return lc.provenance("gcn", ctx.params.backend, ctx.params.weights, ctx.model_sha256 if ctx.net else "")

    def init(self, ctx: GcnContext) -> GcnState:
        if ctx.net is not None:
            return GcnState(cells=ctx.net.init_state(1))
        assert ctx.teacher is not None
        return GcnState(cells=ctx.teacher.init_state())

    def step(self, ctx: GcnContext, state: GcnState, inputs: FrameInputs) -> tuple[GcnState, dict[str, object]]:
        p = ctx.params
        odo: VoOdometry = inputs["/vo/odometry"]
        hd: HdcState | None = inputs.get("/hdcn/state")
        if p.heading == "hdcn" and hd is None:
            raise StageError(f"stage gcn: gcn.heading=hdcn but there is no /hdcn/state at frame {inputs.frame}")
        vo_yaw = state.vo_yaw + odo.yaw_rot_v_rad
        heading = hd.yaw_rad if (hd is not None and p.heading != "vo") else vo_yaw
        v = p.trans_gain * odo.trans_v
        x = state.x + v * math.cos(heading)
        y = state.y + v * math.sin(heading)
        z = state.z + p.height_gain * odo.height_v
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
        return GcnState(x, y, z, vo_yaw, cells), {STATE_TOPIC: msg}
