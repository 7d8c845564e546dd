"""Every channel name the pipeline writes or reads, in one place (stages import theirs from here too)."""

from __future__ import annotations

CAMERA_IMAGE = "/camera/image"
GROUNDTRUTH_POSE = "/groundtruth/pose"
VO_ODOMETRY = "/vo/odometry"
VO_POSE = "/vo/pose"
VT_MATCH = "/vt/match"
HDCN_STATE = "/hdcn/state"
GCN_STATE = "/gcn/state"
EXPMAP_POSE = "/expmap/pose"
EXPMAP_GRAPH = "/expmap/graph"
EXPMAP_TRAJECTORY = "/expmap/trajectory"


def timing(stage_name: str) -> str:
    """A stage's per-frame cost channel."""
    return f"/{stage_name}/timing"
