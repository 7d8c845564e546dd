"""The ``expmap`` stage: the relaxed experience map (eq. 13-17). SKELETON: being written."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from pipeline.stage import FrameInputs, Port, StageError
from schemas import ExpmapGraph, GcState, HdcState, PoseInFrame, Trajectory, VoOdometry, VtMatch

POSE_TOPIC = "/expmap/pose"
GRAPH_TOPIC = "/expmap/graph"
TRAJECTORY_TOPIC = "/expmap/trajectory"


@dataclass(frozen=True)
class ExpmapParams:
    threshold: float = 30.0
    """Score (eq. 14) above which a new experience is created, in cells."""


class ExpmapStage:
    name: ClassVar[str] = "expmap"
    VERSION: ClassVar[int] = 1
    Params: ClassVar[type] = ExpmapParams
    inputs: ClassVar[tuple[Port, ...]] = (Port("/vo/odometry", VoOdometry),
                                          Port("/hdcn/state", HdcState),
                                          Port("/gcn/state", GcState),
                                          Port("/vt/match", VtMatch, optional=True))
    outputs: ClassVar[tuple[Port, ...]] = (Port(POSE_TOPIC, PoseInFrame), Port(GRAPH_TOPIC, ExpmapGraph),
                                           Port(TRAJECTORY_TOPIC, Trajectory))

    def setup(self, params: ExpmapParams) -> ExpmapParams:
        return params

    def init(self, ctx: ExpmapParams) -> None:
        return None

    def step(self, ctx: ExpmapParams, state: None, inputs: FrameInputs) -> tuple[None, dict[str, object]]:
        raise StageError("stage expmap: not yet implemented")
