"""The ``vt`` stage: NeuroSLAM's visual templates (local view cells) over ``/camera/image``.

The maths lives in ``stages.visual_templates``; this adapter decodes the image (as the VO does), reads
the cells' decoded state of the previous frame (lagged, optional) as the pose a new template stores,
and publishes which template the frame matched or created on ``/vt/match``.
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from pipeline import topics
from pipeline.stage import FrameInputs, Port, StageError
from schemas import CompressedImage, GcState, HdcState, VtMatch
from stages import visual_templates as vtm
from stages.cann import limit_blas_threads

MATCH_TOPIC = topics.VT_MATCH
HDC_TOPIC = topics.HDCN_STATE
GC_TOPIC = topics.GCN_STATE

VtParams = vtm.VisualTemplateParams


@dataclass(frozen=True)
class VtState:
    """Kernels are built at the first frame, when the image size is known."""

    kernels: vtm.VtKernels | None = None
    bank: vtm.TemplateBank | None = None


def _stored_cells(inputs: FrameInputs) -> tuple[float, float, float, float, float]:
    """(gc x, y, z, hdc yaw, height) in cells from the previous frame's cell states; NaN where absent
    (the first frame, or runs without the cell stages). NaN, not 0: every backend starts elsewhere
    (NeuroSLAM's grid at cell 17, the learned cells at 0), so a made-up state would pull the cells to a
    wrong place; the message marks such a group ``stored_gc_valid`` / ``stored_hdc_valid`` False and
    that cell stage ignores the template."""
    gc: GcState | None = inputs.get(GC_TOPIC)
    hdc: HdcState | None = inputs.get(HDC_TOPIC)
    nan = math.nan
    x, y, z = (gc.x_cells, gc.y_cells, gc.z_cells) if gc is not None else (nan, nan, nan)
    yaw, height = (hdc.yaw_cells, hdc.height_cells) if hdc is not None else (nan, nan)
    return float(x), float(y), float(z), float(yaw), float(height)


class VtStage:
    name: ClassVar[str] = "vt"
    VERSION: ClassVar[int] = 3  # 2: /vt/match lists the alternate templates; 3: and the view's yaw
    Params: ClassVar[type] = VtParams
    # The template stage at frame k stores the cells' decoded state of frame k-1 (NeuroSLAM's main loop).
    inputs: ClassVar[tuple[Port, ...]] = (Port(topics.CAMERA_IMAGE, CompressedImage),
                                          Port(HDC_TOPIC, HdcState, lag=1, optional=True),
                                          Port(GC_TOPIC, GcState, lag=1, optional=True))
    outputs: ClassVar[tuple[Port, ...]] = (Port(MATCH_TOPIC, VtMatch),)

    def setup(self, params: vtm.VisualTemplateParams) -> vtm.VisualTemplateParams:
        return params.resolved({})  # a run resolves fov_deg from its VO first; this covers direct use

    def init(self, ctx: vtm.VisualTemplateParams) -> VtState:
        return VtState()

    def step(self, ctx: vtm.VisualTemplateParams, state: VtState, inputs: FrameInputs
             ) -> tuple[VtState, dict[str, object]]:
        gray = inputs.gray(topics.CAMERA_IMAGE)
        kernels, bank = state.kernels, state.bank
        if kernels is None or bank is None:
            try:
                kernels = vtm.build_kernels(ctx, gray.shape)
            except ValueError as exc:
                raise StageError(f"stage vt at frame {inputs.frame}: {exc}") from None
            bank = vtm.init_state(kernels)
        elif gray.shape != kernels.image_shape:
            raise StageError(f"stage vt: image at frame {inputs.frame} is {gray.shape[1]}x{gray.shape[0]}, "
                             f"earlier frames were {kernels.image_shape[1]}x{kernels.image_shape[0]}")
        # One BLAS thread: the resize's products are small, and an idle OpenBLAS worker spinning on the
        # second core slowed the (non-BLAS) matching 3-5x on the shared 2-core machine (measured).
        with limit_blas_threads(1):
            bank, r = vtm.step(kernels, bank, gray, _stored_cells(inputs))
        finite = np.isfinite(np.asarray(r.cells, dtype=np.float64))
        gx, gy, gz, yaw, height = (float(c) for c in np.nan_to_num(np.asarray(r.cells, dtype=np.float64)))
        msg = VtMatch(
            frame=inputs.frame, timestamp=inputs.timestamp, template_id=r.template_id, created=r.created,
            score=r.score, num_templates=r.num_templates, inject=r.inject, energy=r.energy, decay=r.decay,
            shift_x_px=r.shift_x, shift_y_px=r.shift_y, gc_x_cells=gx, gc_y_cells=gy, gc_z_cells=gz,
            hdc_yaw_cells=yaw, hdc_height_cells=height, best_template_id=r.best_id,
            stored_gc_valid=bool(finite[:3].all()), stored_hdc_valid=bool(finite[3:].all()),
            alternate_ids=r.alternates, alternate_scores=r.alternate_scores, view_yaw_rad=r.view_yaw)
        return VtState(kernels, bank), {MATCH_TOPIC: msg}
