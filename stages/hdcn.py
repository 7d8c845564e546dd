"""The ``hdcn`` stage: head-direction cells for yaw and height, learned (HDCN), the CANN teacher, or
NeuroSLAM's 36x36 yaw-height attractor.

Learned and teacher backends: the input of each ring is an absolute position, as the CANN's external input
is (eq. 3): the VO's yaw changes and height changes integrated from the first frame. The learned network
replaces the CANN's neurodynamics and decoding at once: it maps the encoded input (eq. 1-2) to eq. 7's sine
and cosine sums. Yaw and height run through the same network with separate hidden states (Section III-A),
here as one batch of two.

``neuroslam`` backend: the input is what NeuroSLAM feeds its attractor, the per-frame increments
yaw_rot_v_rad and height_v (radians of 10-degree cells), and the state is the 36x36 sheet
(``stages.neuroslam_cells.YawHeightHdc``, MATLAB-faithful; reference/neuroslam.md section c).

Visual templates (optional /vt/match, same frame: the template stage runs before the cells, section f):
``neuroslam`` adds the match's energy at the template's stored (yaw, height) cell before excitation;
``ann``/``cann`` shift their integrated inputs toward the stored state (``stages.learned_cells``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from pipeline.stage import FrameInputs, Port, StageError
from schemas import HdcState, VoOdometry, VtMatch
from stages import learned_cells as lc
from stages.cann import CANN1D, ring_encode
from stages.cell_data import NUM
from stages.neuroslam_cells import CELL_RAD, YawHeightHdc

STATE_TOPIC = "/hdcn/state"


@dataclass(frozen=True)
class HdcnParams(lc.TemplateCueParams):
    backend: str = "ann"
    """``ann``: the learned HDCN; ``cann``: BrainPy's CANN1D teacher (37 neurons) run online; ``neuroslam``:
    NeuroSLAM's 36x36 yaw-height attractor (reference/neuroslam.md section c)."""

    weights: str = ""
    """HDCN weights file (.npz); empty: the weights shipped with the package (ann backend only)."""

    height_gain: float = 1.0
    """Ring radians per unit of VO height change. NeuroSLAM turns height_v into cells of 2*pi/36,
    i.e. one unit of height_v is one radian of the height ring."""

    cells_per_ring: float = 36.0
    """Cells in one turn of a ring, for the ``*_cells`` outputs (NeuroSLAM: 36; must be 36 for neuroslam)."""

    activity_every: int = 0
    """Record the cells every this many frames; 0: never. cann: the 37 neurons of each ring; neuroslam:
    the 36x36 sheet (``sheet``, yaw-major). ann has no neurons to record."""

    def __post_init__(self) -> None:
        lc.check_params(self.backend, self.cells_per_ring, self.activity_every, self.vt_gain, self.vt_sigma_cells)


@dataclass(frozen=True)
class HdcnContext:
    params: HdcnParams
    net: Any = None
    teacher: CANN1D | None = None
    sheet: YawHeightHdc | None = None
    model_sha256: str = ""


@dataclass(frozen=True)
class HdcnState:
    yaw_in: float = 0.0
    height_in: float = 0.0
    cells: Any = None
    """The backend's state: the network's LSTM state, the teacher's U (2 x 37), or NeuroSLAM's 36x36 sheet."""
    decoded: tuple[float, ...] = ()
    """(yaw, height) decoded at the previous frame, radians; () before the first frame."""


class HdcnStage:
    name: ClassVar[str] = "hdcn"
    VERSION: ClassVar[int] = 2
    Params: ClassVar[type] = HdcnParams
    inputs: ClassVar[tuple[Port, ...]] = (Port("/vo/odometry", VoOdometry),
                                          Port("/vt/match", VtMatch, optional=True))
    outputs: ClassVar[tuple[Port, ...]] = (Port(STATE_TOPIC, HdcState),)

    def setup(self, params: HdcnParams) -> HdcnContext:
        if params.backend == "ann":
            net, sha = lc.load_net("hdcn", params.weights, NUM, 2)
            return HdcnContext(params, net=net, model_sha256=sha)
        if params.backend == "neuroslam":
            return HdcnContext(params, sheet=YawHeightHdc())
        return HdcnContext(params, teacher=CANN1D(num=NUM))

    def provenance(self, ctx: HdcnContext) -> dict[str, str]:
        return lc.provenance("hdcn", ctx.params.backend, ctx.params.weights, ctx.model_sha256 if ctx.net else "")

    def init(self, ctx: HdcnContext) -> HdcnState:
        if ctx.net is not None:
            return HdcnState(cells=ctx.net.init_state(2))
        if ctx.sheet is not None:
            return HdcnState(cells=ctx.sheet.init_state())
        return HdcnState(cells=np.zeros((2, NUM)))

    def step(self, ctx: HdcnContext, state: HdcnState, inputs: FrameInputs) -> tuple[HdcnState, dict[str, object]]:
        p = ctx.params
        odo: VoOdometry = inputs["/vo/odometry"]
        match: VtMatch | None = inputs.get("/vt/match")
        injects = lc.vt_injects(match, p.vt_inject, "hdc")
        yaw_in = state.yaw_in + odo.yaw_rot_v_rad
        height_in = state.height_in + p.height_gain * odo.height_v
        if ctx.sheet is not None:
            return self._step_neuroslam(ctx, state, inputs, odo, match if injects else None,
                                        lc.wrap(yaw_in), lc.wrap(height_in))
        if injects and state.decoded:
            assert match is not None
            # The template correction of the learned backends (stages.learned_cells), in NeuroSLAM cells.
            # The stored cells are this stage's own output, in cells_per_ring units: rescale to 36.
            to_ns = lc.NEUROSLAM_CELLS / p.cells_per_ring
            yaw_in += CELL_RAD * lc.vt_pull(match.hdc_yaw_cells * to_ns,
                                            lc.to_cells(state.decoded[0], lc.NEUROSLAM_CELLS),
                                            p.vt_gain, p.vt_sigma_cells)
            height_in += CELL_RAD * lc.vt_pull(match.hdc_height_cells * to_ns,
                                               lc.to_cells(state.decoded[1], lc.NEUROSLAM_CELLS),
                                               p.vt_gain, p.vt_sigma_cells)
        yaw_in, height_in = lc.wrap(yaw_in), lc.wrap(height_in)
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
        return HdcnState(yaw_in, height_in, cells, (yaw, height)), {STATE_TOPIC: msg}

    @staticmethod
    def _step_neuroslam(ctx: HdcnContext, state: HdcnState, inputs: FrameInputs, odo: VoOdometry,
                        match: VtMatch | None, yaw_in: float, height_in: float
                        ) -> tuple[HdcnState, dict[str, object]]:
        """Section c steps 1-8 on the 36x36 sheet: NeuroSLAM integrates the increments itself."""
        p = ctx.params
        assert ctx.sheet is not None
        inject = (match.hdc_yaw_cells, match.hdc_height_cells, match.energy) if match is not None else None
        try:
            sheet = ctx.sheet.step(state.cells, odo.yaw_rot_v_rad, p.height_gain * odo.height_v, inject)
        except ValueError as exc:
            raise StageError(f"stage hdcn: frame {inputs.frame}: {exc}") from None
        cells, sums = ctx.sheet.decode(sheet)
        yaw_c, height_c = (lc.fold_cells(float(c), lc.NEUROSLAM_CELLS) for c in cells)
        yaw, height = lc.cells_to_rad(yaw_c, lc.NEUROSLAM_CELLS), lc.cells_to_rad(height_c, lc.NEUROSLAM_CELLS)
        record = lc.activity_due(inputs.frame, p.activity_every)
        msg = HdcState(
            frame=inputs.frame, timestamp=inputs.timestamp, backend=p.backend,
            yaw_rad=yaw, height_rad=height, yaw_cells=yaw_c, height_cells=height_c,
            yaw_input_rad=yaw_in, height_input_rad=height_in,
            yaw_num=float(sums[0, 0]), yaw_den=float(sums[0, 1]),
            height_num=float(sums[1, 0]), height_den=float(sums[1, 1]),
            sheet=lc.as_tuple(sheet) if record else (), sheet_shape=sheet.shape if record else ())
        return HdcnState(yaw_in, height_in, sheet, (yaw, height)), {STATE_TOPIC: msg}
