"""Decoded states of the head-direction and grid cells, one message per frame."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar


@dataclass(frozen=True)
class HdcState:
    """Head-direction cells: the decoded yaw and height rings (eq. 7), whatever the backend.

    Angles are ring positions in radians in (-pi, pi]; ``*_cells`` are the same positions in
    NeuroSLAM's cell units (``cells_per_ring`` cells per turn, in [0, cells_per_ring)). ``*_num``
    and ``*_den`` are eq. 7's sine and cosine sums, as the backend produced them. The activity
    arrays (the num cells of a ring: the learned network's activity, or the teacher's U) are filled only
    every ``activity_every`` frames and only by backends that have neurons; the ``teacher_*`` fields
    only by ann with ``compare_teacher``.
    """

    PROTO_NAME: ClassVar[str] = "pipeline.HdcState"
    frame: int = 0
    timestamp: int = 0
    backend: str = ""
    yaw_rad: float = 0.0
    height_rad: float = 0.0
    yaw_cells: float = 0.0
    height_cells: float = 0.0
    yaw_input_rad: float = 0.0
    height_input_rad: float = 0.0
    yaw_num: float = 0.0
    yaw_den: float = 0.0
    height_num: float = 0.0
    height_den: float = 0.0
    yaw_activity: tuple[float, ...] = ()
    height_activity: tuple[float, ...] = ()
    sheet: tuple[float, ...] = ()
    """NeuroSLAM backend: the 36x36 yaw-height activity sheet, yaw-major (index yaw*36 + height)."""
    sheet_shape: tuple[int, ...] = ()
    """Shape of ``sheet`` ((36, 36) when recorded)."""
    teacher_yaw_rad: float = 0.0
    """ann with ``compare_teacher``: the yaw the network's teacher CANN decodes on the same input."""
    teacher_height_rad: float = 0.0
    """ann with ``compare_teacher``: the teacher's decoded height."""
    teacher_yaw_activity: tuple[float, ...] = ()
    """ann with ``compare_teacher``: the teacher's U on the yaw ring (beside ``yaw_activity``)."""
    teacher_height_activity: tuple[float, ...] = ()
    """ann with ``compare_teacher``: the teacher's U on the height ring."""


@dataclass(frozen=True)
class GcState:
    """Grid cells: the decoded 3-D position on the torus, per axis (eq. 12 then eq. 7).

    ``x/y/z_cells`` are decoded positions in cells in [0, cells_per_ring); ``input_*_cells`` are the
    dead-reckoned positions fed in, wrapped the same way; ``*_num``/``*_den`` are the per-axis sine
    and cosine sums. ``activity`` holds the three per-axis marginals (x then y then z) when recorded: the
    teacher's (cann) or the learned network's (ann, in the teacher's units).
    """

    PROTO_NAME: ClassVar[str] = "pipeline.GcState"
    frame: int = 0
    timestamp: int = 0
    backend: str = ""
    x_cells: float = 0.0
    y_cells: float = 0.0
    z_cells: float = 0.0
    input_x_cells: float = 0.0
    input_y_cells: float = 0.0
    input_z_cells: float = 0.0
    heading_rad: float = 0.0
    x_num: float = 0.0
    x_den: float = 0.0
    y_num: float = 0.0
    y_den: float = 0.0
    z_num: float = 0.0
    z_den: float = 0.0
    activity: tuple[float, ...] = ()
    active_index: tuple[int, ...] = ()
    """NeuroSLAM backend: flat indices (x*36*36 + y*36 + z) of the cube's cells with activity > 0."""
    active_value: tuple[float, ...] = ()
    """NeuroSLAM backend: the activity of each cell in ``active_index``."""
    cube_shape: tuple[int, ...] = ()
    """Shape of the cube the indices refer to ((36, 36, 36) when recorded)."""
    teacher_x_cells: float = 0.0
    """ann with ``compare_teacher``: the position the network's teacher CANN decodes, x axis, cells."""
    teacher_y_cells: float = 0.0
    """ann with ``compare_teacher``: the teacher's decoded y, cells."""
    teacher_z_cells: float = 0.0
    """ann with ``compare_teacher``: the teacher's decoded z, cells."""
    teacher_activity: tuple[float, ...] = ()
    """ann with ``compare_teacher``: the teacher's SX | SY | SZ marginals (beside ``activity``)."""
