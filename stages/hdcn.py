"""The ``hdcn`` stage: head-direction cells for yaw and height, learned (HDCN), the CANN teacher, or
NeuroSLAM's 36x36 yaw-height attractor, behind one backend interface (``HdcBackend``).

Learned and teacher backends: the input of each ring is an absolute position, as the CANN's external input
is (eq. 3): the VO's yaw changes and height changes integrated from the first frame. The learned network
(stage-wise, as the authors train it) maps the encoded input (eq. 1-2) to the teacher's activity U, and
eq. 7 decodes that activity; yaw and height run through the same network with separate hidden states
(Section III-A), as one batch of two. Earlier end-to-end weights (``brainpy-example``) output eq. 7's
sums only, and have no activity to show.

``neuroslam`` backend: the input is what NeuroSLAM feeds its attractor, the per-frame increments
yaw_rot_v_rad and height_v (radians of 10-degree cells), and the state is the 36x36 sheet
(``stages.neuroslam_cells.YawHeightHdc``, MATLAB-faithful; reference/neuroslam.md section c), with its
parameters in the ``neuroslam`` block (``--set hdcn.neuroslam.excit_sigma=2``).

Visual templates (optional /vt/match, same frame: the template stage runs before the cells, section f):
``neuroslam`` adds the match's energy at the template's stored (yaw, height) cell before excitation;
``ann``/``cann`` shift their integrated inputs toward the stored state (``stages.learned_cells``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from pipeline.stage import FrameInputs, Port, StageError
from pipeline.topics import HDCN_STATE, VO_ODOMETRY, VT_MATCH
from schemas import HdcState, VoOdometry, VtMatch
from stages import learned_cells as lc
from stages.cann import TeacherParams, ring_encode, wrap_angle
from stages.neuroslam_cells import CELL_RAD, YawHeightHdc

STATE_TOPIC = HDCN_STATE


@dataclass(frozen=True)
class HdcnParams(lc.TemplateCueParams):
    backend: str = "ann"
    """``ann``: the learned HDCN; ``cann``: the CANN1D teacher (the ``cann`` block) run online;
    ``neuroslam``: NeuroSLAM's 36x36 yaw-height attractor (the ``neuroslam`` block)."""

    weights: str = ""
    """ann: HDCN weights file (.npz) or a shipped variant's name (``brainpy-example``, ``paper-25``,
    ``paper-49``); empty: the shipped default (``paper`` teacher, 37 cells)."""

    compare_teacher: bool = False
    """ann: also run the network's own teacher (recorded in its weights) on the same input, and record
    its decoded yaw/height and activity beside the network's (``teacher_*`` fields). Off: the cost of a
    second backend."""

    height_gain: float = 1.0
    """Ring radians per unit of VO height change. NeuroSLAM turns height_v into cells of 2*pi/36,
    i.e. one unit of height_v is one radian of the height ring."""

    cells_per_ring: float = 36.0
    """Cells in one turn of a ring, for the ``*_cells`` outputs (NeuroSLAM: 36; must be 36 for neuroslam)."""

    activity_every: int = -1
    """Record the cells every this many frames; 0: never; -1: every frame for ann and cann, never for
    neuroslam. ann: the network's activity (its LSTM output, in the teacher's U units); cann: the
    teacher's U; neuroslam: the 36x36 sheet (``sheet``, yaw-major)."""

    cann: lc.TeacherBlock = field(default_factory=lc.TeacherBlock)
    """cann backend: which teacher, how many cells."""

    neuroslam: YawHeightHdc = field(default_factory=YawHeightHdc)
    """neuroslam backend: the attractor's parameters (stages.neuroslam_cells.YawHeightHdc)."""

    def __post_init__(self) -> None:
        lc.check_params(self.backend, self.cells_per_ring, self.activity_every, self.vt_gain, self.vt_sigma_cells,
                        self.vt_rule)


@dataclass(frozen=True)
class HdcnState:
    yaw_in: float = 0.0
    height_in: float = 0.0
    cells: Any = None
    """The backend's state: the network's LSTM state (with the teacher's U when compared), the teacher's
    U (2 x num), or NeuroSLAM's 36x36 sheet."""
    decoded: tuple[float, ...] = ()
    """(yaw, height) decoded at the previous frame, radians; () before the first frame."""


class HdcBackend:
    """One backend of the hdcn stage: its initial state and one frame."""

    name: ClassVar[str] = ""

    def init(self) -> HdcnState:
        raise NotImplementedError

    def step(self, p: HdcnParams, state: HdcnState, inputs: FrameInputs, odo: VoOdometry,
             match: VtMatch | None) -> tuple[HdcnState, HdcState]:
        """``match`` is given only on frames where it injects into the head-direction group."""
        raise NotImplementedError

    def provenance(self) -> dict[str, str]:
        return {"backend": self.name}


class _AbsoluteRings(HdcBackend):
    """ann and cann: integrate the VO into absolute ring positions, pull toward a template, decode eq. 7."""

    def _cells(self, cells: Any, pos: np.ndarray, record: bool
               ) -> tuple[Any, np.ndarray, np.ndarray | None, dict[str, Any]]:
        """-> (new cells, terms (2, 2) per ring (sin sum, cos sum), activity (2, n) or None, extra fields)."""
        raise NotImplementedError

    def step(self, p: HdcnParams, state: HdcnState, inputs: FrameInputs, odo: VoOdometry,
             match: VtMatch | None) -> tuple[HdcnState, HdcState]:
        yaw_in = state.yaw_in + odo.yaw_rot_v_rad
        height_in = state.height_in + p.height_gain * odo.height_v
        if match is not None and state.decoded:
            # The stored cells are this stage's own output, in cells_per_ring units: rescale to NeuroSLAM's 36.
            to_ns = lc.NEUROSLAM_CELLS / p.cells_per_ring
            dy, dh = lc.vt_shift((match.hdc_yaw_cells * to_ns, match.hdc_height_cells * to_ns),
                                 tuple(lc.to_cells(d, lc.NEUROSLAM_CELLS) for d in state.decoded), p)
            yaw_in += CELL_RAD * dy
            height_in += CELL_RAD * dh
        yaw_in, height_in = wrap_angle(yaw_in), wrap_angle(height_in)
        record = lc.activity_due(inputs.frame, lc.activity_period(p.backend, p.activity_every))
        cells, terms, activity, extra = self._cells(state.cells, np.array([yaw_in, height_in]), record)
        yaw = math.atan2(terms[0, 0], terms[0, 1])
        height = math.atan2(terms[1, 0], terms[1, 1])
        msg = HdcState(
            frame=inputs.frame, timestamp=inputs.timestamp, backend=p.backend,
            yaw_rad=yaw, height_rad=height,
            yaw_cells=lc.to_cells(yaw, p.cells_per_ring), height_cells=lc.to_cells(height, p.cells_per_ring),
            yaw_input_rad=yaw_in, height_input_rad=height_in,
            yaw_num=float(terms[0, 0]), yaw_den=float(terms[0, 1]),
            height_num=float(terms[1, 0]), height_den=float(terms[1, 1]),
            yaw_activity=lc.as_tuple(activity[0]) if activity is not None else (),
            height_activity=lc.as_tuple(activity[1]) if activity is not None else (), **extra)
        return HdcnState(yaw_in, height_in, cells, (yaw, height)), msg


class TeacherHdc(_AbsoluteRings):
    name = "cann"

    def __init__(self, tp: TeacherParams) -> None:
        self.tp = tp
        self.teacher = tp.ring()

    def init(self) -> HdcnState:
        return HdcnState(cells=self.teacher.init_state(2))

    def advance(self, u: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One teacher step: (new U (2, n), terms (2, 2))."""
        u = self.teacher.step(u, self.teacher.stimulus(pos))
        num, den = self.teacher.decode_terms(u)
        return u, np.stack([num, den], axis=-1)

    def _cells(self, cells: Any, pos: np.ndarray, record: bool
               ) -> tuple[Any, np.ndarray, np.ndarray | None, dict[str, Any]]:
        u, terms = self.advance(cells, pos)
        return u, terms, (u if record else None), {}

    def provenance(self) -> dict[str, str]:
        return {"backend": self.name, **lc.teacher_provenance(self.tp)}


class LearnedHdc(_AbsoluteRings):
    name = "ann"

    def __init__(self, p: HdcnParams) -> None:
        from stages.fidelity import teacher_of

        self.net, self.sha = lc.load_net("hdcn", p.weights)
        self.num = lc.cells_of(self.net, "hdcn")
        self.activity = int(self.net.weights.meta.get("activity_size", 0))
        self.scale = float(self.net.weights.label_scale)
        self.weights = p.weights
        self.tp = teacher_of(self.net.weights)
        self.compare = TeacherHdc(self.tp) if p.compare_teacher else None

    def init(self) -> HdcnState:
        net0 = self.net.init_state(2)
        return HdcnState(cells=(net0, self.compare.teacher.init_state(2)) if self.compare else net0)

    def _cells(self, cells: Any, pos: np.ndarray, record: bool
               ) -> tuple[Any, np.ndarray, np.ndarray | None, dict[str, Any]]:
        net_state, u = cells if self.compare else (cells, None)
        net_state, y = self.net.step(net_state, ring_encode(pos, self.num).astype(np.float32))
        y = np.asarray(y, dtype=np.float64)
        terms = y[:, self.activity:]  # per ring (sin sum, cos sum), scaled
        activity = y[:, :self.activity] / self.scale if (record and self.activity) else None
        extra: dict[str, Any] = {}
        if self.compare is None:
            return net_state, terms, activity, extra
        u, t_terms = self.compare.advance(u, pos)
        extra = {"teacher_yaw_rad": math.atan2(t_terms[0, 0], t_terms[0, 1]),
                 "teacher_height_rad": math.atan2(t_terms[1, 0], t_terms[1, 1])}
        if record:
            extra["teacher_yaw_activity"] = lc.as_tuple(u[0])
            extra["teacher_height_activity"] = lc.as_tuple(u[1])
        return (net_state, u), terms, activity, extra

    def provenance(self) -> dict[str, str]:
        out = lc.provenance("hdcn", self.name, self.weights, self.sha)
        out.update(lc.teacher_provenance(self.tp))
        out["sequences"] = self.net.weights.meta.get("sequences", "")
        return out


class NeuroslamHdc(HdcBackend):
    """Section c steps 1-8 on the 36x36 sheet: NeuroSLAM integrates the increments itself."""

    name = "neuroslam"

    def __init__(self, sheet: YawHeightHdc) -> None:
        self.sheet = sheet

    def init(self) -> HdcnState:
        return HdcnState(cells=self.sheet.init_state())

    def step(self, p: HdcnParams, state: HdcnState, inputs: FrameInputs, odo: VoOdometry,
             match: VtMatch | None) -> tuple[HdcnState, HdcState]:
        yaw_in = wrap_angle(state.yaw_in + odo.yaw_rot_v_rad)
        height_in = wrap_angle(state.height_in + p.height_gain * odo.height_v)
        inject = (match.hdc_yaw_cells, match.hdc_height_cells, match.energy) if match is not None else None
        try:
            sheet = self.sheet.step(state.cells, odo.yaw_rot_v_rad, p.height_gain * odo.height_v, inject)
        except ValueError as exc:
            raise StageError(f"stage hdcn: frame {inputs.frame}: {exc}") from None
        cells, sums = self.sheet.decode(sheet)
        yaw_c, height_c = (lc.fold_cells(float(c), lc.NEUROSLAM_CELLS) for c in cells)
        yaw, height = lc.cells_to_rad(yaw_c, lc.NEUROSLAM_CELLS), lc.cells_to_rad(height_c, lc.NEUROSLAM_CELLS)
        record = lc.activity_due(inputs.frame, lc.activity_period(p.backend, p.activity_every))
        msg = HdcState(
            frame=inputs.frame, timestamp=inputs.timestamp, backend=p.backend,
            yaw_rad=yaw, height_rad=height, yaw_cells=yaw_c, height_cells=height_c,
            yaw_input_rad=yaw_in, height_input_rad=height_in,
            yaw_num=float(sums[0, 0]), yaw_den=float(sums[0, 1]),
            height_num=float(sums[1, 0]), height_den=float(sums[1, 1]),
            sheet=lc.as_tuple(sheet) if record else (), sheet_shape=sheet.shape if record else ())
        return HdcnState(yaw_in, height_in, sheet, (yaw, height)), msg


def make_backend(p: HdcnParams) -> HdcBackend:
    """The backend ``p.backend`` names, built from its own parameters."""
    if p.backend == "ann":
        return LearnedHdc(p)
    if p.backend == "neuroslam":
        return NeuroslamHdc(p.neuroslam)
    return TeacherHdc(lc.teacher_from(p.cann))


@dataclass(frozen=True)
class HdcnContext:
    params: HdcnParams
    backend: HdcBackend


class HdcnStage:
    name: ClassVar[str] = "hdcn"
    VERSION: ClassVar[int] = 3
    Params: ClassVar[type] = HdcnParams
    inputs: ClassVar[tuple[Port, ...]] = (Port(VO_ODOMETRY, VoOdometry),
                                          Port(VT_MATCH, VtMatch, optional=True))
    outputs: ClassVar[tuple[Port, ...]] = (Port(STATE_TOPIC, HdcState),)

    def setup(self, params: HdcnParams) -> HdcnContext:
        return HdcnContext(params, make_backend(params))

    def provenance(self, ctx: HdcnContext) -> dict[str, str]:
        return ctx.backend.provenance()

    def init(self, ctx: HdcnContext) -> HdcnState:
        return ctx.backend.init()

    def step(self, ctx: HdcnContext, state: HdcnState, inputs: FrameInputs) -> tuple[HdcnState, dict[str, object]]:
        p = ctx.params
        match: VtMatch | None = inputs.get(VT_MATCH)
        injects = lc.vt_injects(match, p.vt_inject, "hdc")
        new, msg = ctx.backend.step(p, state, inputs, inputs[VO_ODOMETRY], match if injects else None)
        return new, {STATE_TOPIC: msg}
