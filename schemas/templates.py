"""Visual templates (NeuroSLAM's local view cells): which template the current image matched."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar


@dataclass(frozen=True)
class VtMatch:
    """The template matched (or created) at one frame, and what it asks of the cells.

    ``template_id`` counts from 1 (NeuroSLAM's template 0 is a dummy that is never matched). The stored
    state is the decoded cell state (in cells, NeuroSLAM units) recorded when the template was created:
    injecting energy there (NeuroSLAM backends) or shifting the decoded state toward it (learned
    backends) is the loop-closure cue. ``inject`` is NeuroSLAM's rule: a matched template that was
    re-entered at least once (its ``first`` flag cleared).
    """

    PROTO_NAME: ClassVar[str] = "pipeline.VtMatch"
    frame: int = 0
    timestamp: int = 0
    template_id: int = 0
    created: bool = False
    score: float = 0.0
    """Best match score against the stored templates (NeuroSLAM's ``diff``; the threshold is 3.4)."""
    num_templates: int = 0
    inject: bool = False
    energy: float = 0.0
    """NeuroSLAM's injection energy 0.1 * (30 - exp(1.2 * decay)) / 30 when ``inject``, else 0."""
    decay: float = 0.0
    shift_x_px: int = 0
    shift_y_px: int = 0
    gc_x_cells: float = 0.0
    gc_y_cells: float = 0.0
    gc_z_cells: float = 0.0
    hdc_yaw_cells: float = 0.0
    hdc_height_cells: float = 0.0
    best_template_id: int = 0
    """Stored template with the lowest score this frame (0: none scored below the dummy's 10); ``score``
    and ``shift_*_px`` are its. Equals ``template_id`` on a match; on a creation it is the nearest miss."""
    stored_gc_valid: bool = False
    """Whether ``gc_*_cells`` came from a real /gcn/state (False for a template created before the grid
    cells produced anything, e.g. on the first frame, or in a run without the gcn stage)."""
    stored_hdc_valid: bool = False
    """The same for ``hdc_*_cells`` and /hdcn/state."""
    alternate_ids: tuple[int, ...] = ()
    """On a match, the other stored templates that also scored below the threshold, lowest score first
    (at most ``vt.alternates``; empty on a creation). Where a view repeats, as a door every few metres
    does, they are the other places this view may be."""
    alternate_scores: tuple[float, ...] = ()
    """Their scores, as ``score``."""
    view_yaw_rad: float = 0.0
    """Yaw of this frame's view relative to the view ``template_id`` was made from, radians,
    counter-clockwise positive as ``/vo/odometry``'s (from ``shift_x_px`` through the camera's pinhole,
    ``vt.fov_deg``); 0 on a creation. The experience map turns a re-entered node's link by it."""
