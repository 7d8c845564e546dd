"""Per-frame visual odometry, as NeuroSLAM's scanline VO computes it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar


@dataclass(frozen=True)
class VoOdometry:
    """Motion since the previous frame, the input of the head-direction and grid cells.

    ``trans_v`` is NeuroSLAM's dimensionless translation (30 x the best column-profile match score);
    it is both the map distance and the grid-cell shift in cells per frame.
    """

    PROTO_NAME: ClassVar[str] = "pipeline.VoOdometry"
    frame: int = 0
    timestamp: int = 0
    trans_v: float = 0.0
    yaw_rot_v_rad: float = 0.0
    height_v: float = 0.0
    mode: int = 0
    yaw_offset_px: int = 0
    yaw_score: float = 0.0
    height_offset_px: int = 0
    height_score: float = 0.0
    trans_accepted: bool = True
    yaw_accepted: bool = True
    height_accepted: bool = True
