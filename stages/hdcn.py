"""The ``hdcn`` stage: head-direction cells for yaw and height, learned (HDCN) or the CANN teacher.

The input of each ring is an absolute position, as the CANN's external input is (eq. 3): the VO's yaw
changes and height changes integrated from the first frame. The learned network replaces the CANN's
neurodynamics and decoding at once: it maps the encoded input (eq. 1-2) to eq. 7's sine and cosine
sums. Yaw and height run through the same network with separate hidden states (Section III-A), here
as one batch of two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from pipeline.stage import FrameInputs, Port
from schemas import HdcState, VoOdometry
from stages import learned_cells as lc
from stages.cann import CANN1D, ring_encode
from stages.cell_data import NUM

STATE_TOPIC = "/hdcn/state"


@dataclass(frozen=True)
class HdcnParams:
    backend: str = "ann"
    """``ann``: the learned HDCN; ``cann``: BrainPy's CANN1D teacher (37 neurons) run online."""

    weights: str = ""
    """HDCN weights file (.npz); empty: the weights shipped with the package."""

    height_gain: float = 1.0
    """Ring radians per unit of VO height change. NeuroSLAM turns height_v into cells of 2*pi/36,
    i.e. one unit of height_v is one radian of the height ring."""

    cells_per_ring: float = 36.0
    """Cells in one turn of a ring, for the ``*_cells`` outputs (NeuroSLAM: 36)."""

    activity_every: int = 0
    """Record the 37 neurons of each ring every this many frames (cann backend only); 0: never."""

    def __post_init__(self) -> None:
        lc.check_params(self.backend, self.cells_per_ring, self.activity_every)


@dataclass(frozen=True)
class HdcnContext:
    params: HdcnParams
    net: Any = None
    teacher: CANN1D | None = None
    model_sha256: str = ""


@dataclass(frozen=True)
class HdcnState:
    yaw_in: float = 0.0
    height_in: float = 0.0
    cells: Any = None
    """The backend's state: the network's LSTM state, or the teacher's U (2 x 37)."""


class HdcnStage:
    name: ClassVar[str] = "hdcn"
    VERSION: ClassVar[int] = 1
    Params: ClassVar[type] = HdcnParams
    inputs: ClassVar[tuple[Port, ...]] = (Port("/vo/odometry", VoOdometry),)
    outputs: ClassVar[tuple[Port, ...]] = (Port(STATE_TOPIC, HdcState),)

    def setup(self, params: HdcnParams) -> HdcnContext:
        if params.backend == "ann":
            net, sha = lc.load_net("hdcn", params.weights, NUM, 2)
            return HdcnContext(params, net=net, model_sha256=sha)
        return HdcnContext(params, teacher=CANN1D(num=NUM))

    def provenance(self, ctx: HdcnContext) -> dict[str, str]:
        return lc.provenance("hdcn", ctx.params.backend, ctx.params.weights, ctx.model_sha256 if ctx.net else "")

    def init(self, ctx: HdcnContext) -> HdcnState:
        if ctx.net is not None:
            return HdcnState(cells=ctx.net.init_state(2))
        return HdcnState(cells=np.zeros((2, NUM)))

    def step(self, ctx: HdcnContext, state: HdcnState, inputs: FrameInputs) -> tuple[HdcnState, dict[str, object]]:
        p = ctx.params
        odo: VoOdometry = inputs["/vo/odometry"]
        yaw_in = lc.wrap(state.yaw_in + odo.yaw_rot_v_rad)
        height_in = lc.wrap(state.height_in + p.height_gain * odo.height_v)
        pos = np.array([yaw_in, height_in])
        activity: tuple[np.ndarray, np.ndarray] | None = None
        if ctx.net is not None:
            cells, y = ctx.net.step(state.cells, ring_encode(pos, NUM).astype(np.float32))
            terms = np.asarray(y, dtype=np.float64)  # (2, 2): per ring (sin sum, cos sum), scaled
        else:
            assert ctx.teacher is not None
            cells = ctx.teacher.step(state.cells, ctx.teacher.stimulus(pos))
            num, den = ctx.teacher.decode_terms(cells)
            terms = np.stack([num, den], axis=-1)
            if lc.activity_due(inputs.frame, p.activity_every):
                activity = (cells[0], cells[1])
        yaw = math.atan2(terms[0, 0], terms[0, 1])
        height = math.atan2(terms[1, 0], terms[1, 1])
        msg = HdcState(
            frame=inputs.frame, timestamp=inputs.timestamp, backend=p.backend,
            yaw_rad=yaw, height_rad=height,
            yaw_cells=lc.to_cells(yaw, p.cells_per_ring), height_cells=lc.to_cells(height, p.cells_per_ring),
            yaw_input_rad=yaw_in, height_input_rad=height_in,
            yaw_num=float(terms[0, 0]), yaw_den=float(terms[0, 1]),
            height_num=float(terms[1, 0]), height_den=float(terms[1, 1]),
            yaw_activity=lc.as_tuple(activity[0]) if activity else (),
            height_activity=lc.as_tuple(activity[1]) if activity else ())
        return HdcnState(yaw_in, height_in, cells), {STATE_TOPIC: msg}
