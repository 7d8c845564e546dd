"""Message types of a recording, one typed dataclass per schema.

Every class here is a plain frozen dataclass: stage maths builds and reads these and never sees an
encoding. ``pipeline.codec`` maps each to protobuf (the Foxglove well-known schemas for images and
poses, our own ``pipeline.*`` messages for the rest) so that recordings are self-described and open in
Foxglove and rerun.

Rules for our own messages (``PROTO_NAME`` starting with ``pipeline.``):
- field numbers follow declaration order, so fields are only ever appended;
- an ``int`` field named ``timestamp`` is sensor time in nanoseconds, encoded as
  ``google.protobuf.Timestamp``;
- ``tuple[float, ...]`` / ``tuple[int, ...]`` become packed repeated fields.
"""

from schemas.cells import GcState, HdcState
from schemas.expmap import ExpmapGraph, Trajectory
from schemas.geometry import Pose, PoseInFrame, Quaternion, Vector3
from schemas.image import CompressedImage
from schemas.odometry import VoOdometry
from schemas.templates import VtMatch
from schemas.timing import StageTiming

ALL_SCHEMAS: tuple[type, ...] = (CompressedImage, PoseInFrame, VoOdometry, StageTiming, HdcState, GcState,
                                 VtMatch, ExpmapGraph, Trajectory)

__all__ = [
    "ALL_SCHEMAS",
    "CompressedImage",
    "ExpmapGraph",
    "GcState",
    "HdcState",
    "Pose",
    "PoseInFrame",
    "Quaternion",
    "StageTiming",
    "Trajectory",
    "Vector3",
    "VoOdometry",
    "VtMatch",
]
