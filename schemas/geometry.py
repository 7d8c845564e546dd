"""Poses, mirroring Foxglove's ``foxglove.PoseInFrame`` (so viewers draw them natively)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar


@dataclass(frozen=True)
class Vector3:
    PROTO_NAME: ClassVar[str] = "foxglove.Vector3"
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@dataclass(frozen=True)
class Quaternion:
    PROTO_NAME: ClassVar[str] = "foxglove.Quaternion"
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0

    @staticmethod
    def from_yaw(yaw_rad: float) -> Quaternion:
        """Rotation by ``yaw_rad`` about +z."""
        return Quaternion(0.0, 0.0, math.sin(0.5 * yaw_rad), math.cos(0.5 * yaw_rad))


@dataclass(frozen=True)
class Pose:
    PROTO_NAME: ClassVar[str] = "foxglove.Pose"
    position: Vector3 = field(default_factory=Vector3)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass(frozen=True)
class PoseInFrame:
    """A pose at sensor time ``timestamp`` (ns) in the named frame of reference."""

    PROTO_NAME: ClassVar[str] = "foxglove.PoseInFrame"
    timestamp: int = 0
    frame_id: str = ""
    pose: Pose = field(default_factory=Pose)
