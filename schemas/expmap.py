"""The experience map: its graph, and the trajectory it yields once relaxed."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar


@dataclass(frozen=True)
class ExpmapGraph:
    """A snapshot of the experience map (eq. 13-17): node poses after relaxation, and the links.

    Positions are in VO units (NeuroSLAM's trans_v), in the odometry frame (x forward at the start,
    z up); yaw in radians in (-pi, pi]. ``link_from[k] -> link_to[k]`` is link k. ``final`` marks the
    snapshot written after the last frame.
    """

    PROTO_NAME: ClassVar[str] = "pipeline.ExpmapGraph"
    frame: int = 0
    timestamp: int = 0
    current_id: int = 0
    num_nodes: int = 0
    num_links: int = 0
    final: bool = False
    node_x: tuple[float, ...] = ()
    node_y: tuple[float, ...] = ()
    node_z: tuple[float, ...] = ()
    node_yaw: tuple[float, ...] = ()
    node_frame: tuple[int, ...] = ()
    """Frame at which each node was created."""
    link_from: tuple[int, ...] = ()
    link_to: tuple[int, ...] = ()
    node_template: tuple[int, ...] = ()
    """Visual template each node was created under (0: none, /vt/match absent)."""
    node_gc_x: tuple[float, ...] = ()
    """Decoded grid-cell x (cells) stored with each node (eq. 13); likewise y, z and the HDC yaw, height."""
    node_gc_y: tuple[float, ...] = ()
    node_gc_z: tuple[float, ...] = ()
    node_hdc_yaw: tuple[float, ...] = ()
    node_hdc_height: tuple[float, ...] = ()
    link_d_xy: tuple[float, ...] = ()
    """Pose change of each link (eq. 15, NeuroSLAM's form): horizontal distance, VO units."""
    link_d_z: tuple[float, ...] = ()
    """Height change of each link, VO units."""
    link_heading: tuple[float, ...] = ()
    """Direction of travel of each link relative to its from-node's yaw, radians."""
    link_facing: tuple[float, ...] = ()
    """Yaw change of each link (to-node yaw minus from-node yaw), radians."""
    loop_closures: int = 0
    """Times so far an existing node other than the active one was activated (dead reckoning reset to it)."""
    hash_collisions: int = 0
    """Times so far a re-entered template had more than one experience below the threshold (nothing done)."""
    delta: bool = False
    """A recorded snapshot holding only what changed since the one before (``pipeline.expmap_deltas``):
    the node and link arrays then hold nodes ``base_nodes..num_nodes-1`` and links
    ``base_links..num_links-1``, and ``moved_*`` the new poses of older nodes that moved. Readers
    rebuild the full graph; the final snapshot is always whole."""
    base_nodes: int = 0
    base_links: int = 0
    moved_id: tuple[int, ...] = ()
    moved_x: tuple[float, ...] = ()
    moved_y: tuple[float, ...] = ()
    moved_z: tuple[float, ...] = ()
    moved_yaw: tuple[float, ...] = ()
    link_closure: tuple[bool, ...] = ()
    """Per link, whether it was made by activating an existing node (a place match), not by creating one."""
    link_weight: tuple[float, ...] = ()
    """Per link, the pose-graph solve's robust-kernel weight (1: fully trusted, near 0: rejected as an
    outlier); empty when the map was not solved as a pose graph (``expmap.solver=relax``)."""
    closures_accepted: int = 0
    """Loop closures onto a far place (beyond ``near_xy``) that passed verification so far."""
    closures_rejected: int = 0
    """Place matches that failed verification so far (height gate, implausible correction, or a sequence
    of matches that did not agree)."""


@dataclass(frozen=True)
class Trajectory:
    """A whole trajectory in one message: one pose per frame, arrays of equal length.

    The experience map writes its final corrected trajectory this way after the last frame: each
    frame's pose is that of the experience active at the frame, after the final relaxation, composed
    with the motion dead-reckoned since the experience was activated.
    """

    PROTO_NAME: ClassVar[str] = "pipeline.Trajectory"
    frame: int = 0
    timestamp: int = 0
    frames: tuple[int, ...] = ()
    timestamps: tuple[int, ...] = ()
    """Sensor time of each pose, nanoseconds."""
    x: tuple[float, ...] = ()
    y: tuple[float, ...] = ()
    z: tuple[float, ...] = ()
    yaw: tuple[float, ...] = ()
    node_id: tuple[int, ...] = ()
    """The experience each pose belongs to."""
