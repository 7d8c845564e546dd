"""The ``vt`` stage: NeuroSLAM's visual templates (local view cells). SKELETON: being written."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from pipeline.stage import FrameInputs, Port, StageError
from schemas import CompressedImage, GcState, HdcState, VtMatch

MATCH_TOPIC = "/vt/match"


@dataclass(frozen=True)
class VtParams:
    match_threshold: float = 3.4
    """NeuroSLAM's VT_MATCH_THRESHOLD: a best score above it creates a new template."""


class VtStage:
    name: ClassVar[str] = "vt"
    VERSION: ClassVar[int] = 1
    Params: ClassVar[type] = VtParams
    # The template stage at frame k stores the cells' decoded state of frame k-1 (NeuroSLAM's main loop).
    inputs: ClassVar[tuple[Port, ...]] = (Port("/camera/image", CompressedImage),
                                          Port("/hdcn/state", HdcState, lag=1, optional=True),
                                          Port("/gcn/state", GcState, lag=1, optional=True))
    outputs: ClassVar[tuple[Port, ...]] = (Port(MATCH_TOPIC, VtMatch),)

    def setup(self, params: VtParams) -> VtParams:
        return params

    def init(self, ctx: VtParams) -> None:
        return None

    def step(self, ctx: VtParams, state: None, inputs: FrameInputs) -> tuple[None, dict[str, object]]:
        raise StageError("stage vt: not yet implemented")
