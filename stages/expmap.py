"""The ``expmap`` stage: the relaxed experience map (paper Section III-C, eq. 13-17; neuroslam.md section e).

Per frame: dead-reckon the VO motion since the active node; score the decoded cells against the nodes
(eq. 14); activate a known node or create a new one linked from the active node (eq. 15-16); relax the
map (eq. 17, ``stages.expmap_graph.relax``). The maths is in ``stages.expmap_graph``; this adapter turns
messages into arrays and back.

Matching, two modes:

* without ``/vt/match`` (the paper: a new node must differ from *all* existing nodes): every node is a
  candidate; if the lowest score is below ``threshold`` that node is activated, else a new node is created.
* with ``/vt/match``: NeuroSLAM's template gating (section e, steps 3-4), with ``template_threshold``. A new
  node when the template has no node yet or the score to the active node exceeds the threshold; on
  re-entering a known template (not the previous frame's), only that template's nodes are candidates: one
  below the threshold is activated, none gives a new node, more than one is a "hash collision" and nothing
  happens.

Activating an existing node other than the active one is a loop closure: a link from the active node to it
(when that link does not exist yet) carries the motion dead-reckoned since the active node, the dead
reckoning restarts from the node, and the node's pose becomes the map's pose. Deliberate differences from
the NeuroSLAM port (reference/neuroslam.md, "Port vs MATLAB"): the matched node is the node itself, not the
node numbered like its template (bug 4); relaxation covers every node, the newest included (bug 5); link
headings are ``+atan2`` (bug 6, no y-mirror: the map lives in the VO odometry's frame, x forward, y left,
z up); re-matching the active node keeps its dead reckoning (NeuroSLAM would zero it and jump back); and the
score is eq. 14 (per-group norms, no reflected yaw term).

Outputs: ``/expmap/pose`` every frame (the active node's pose after this frame's relaxation, frame
``map``); ``/expmap/graph`` every ``graph_every`` frames and once more, ``final=True``, after the last
frame; ``/expmap/trajectory`` once after the last frame: per frame, the final pose of the node active at
that frame composed with the motion dead-reckoned since its activation (the DR trajectory, eq. 17 applied).

State. The map's arrays are preallocated and grown by doubling; ``step`` updates them in place and returns
the same state object (copying the map every frame would cost O(map) per frame). ``ExpmapState.copy()``
gives an independent snapshot (for single-step tests or checkpoints).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from pipeline.stage import FrameInputs, Port, StageError
from schemas import ExpmapGraph, GcState, HdcState, Pose, PoseInFrame, Quaternion, Trajectory, Vector3, VoOdometry
from schemas import VtMatch
from stages import expmap_graph as eg

POSE_TOPIC = "/expmap/pose"
GRAPH_TOPIC = "/expmap/graph"
TRAJECTORY_TOPIC = "/expmap/trajectory"
MAP_FRAME_ID = "map"


def _finite(value: float) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


@dataclass(frozen=True)
class ExpmapParams:
    threshold: float = 3.0
    """Without /vt/match: score (eq. 14, cells) below which a node counts as the same place; when every node
    scores at or above it, a new node is created. 3 cells is about 7 frames of travel at the VO's ~0.4 cells
    per frame, or 30 degrees of turning; it must stay well below the score at which the grid torus (36 cells)
    aliases distinct places (about 6.8 on kitti07_f160)."""

    template_threshold: float = 30.0
    """With /vt/match: NeuroSLAM's DELTA_EXP_GC_HDC_THRESHOLD (cells). Templates decide places there; the
    score only vetoes: above it to the active node a new node is created, and a re-entered template's nodes
    are candidates below it. Loose on purpose (a template's cue moves the cells, which must not split it)."""

    mu_gc: float = 1.0
    """Weight of the grid-cell distance in eq. 14 (per cell of the GC torus)."""

    mu_hdc: float = 1.0
    """Weight of the head-direction distance in eq. 14 (per cell of the yaw and height rings; 10 degrees)."""

    correction: float = 0.5
    """Correction rate alpha of eq. 17 (NeuroSLAM's EXP_CORRECTION): each relaxation sweep moves a node by
    alpha times the mean error of its links; must be in (0, 1) for the sweep to converge."""

    loops: int = 5
    """Relaxation sweeps per frame (NeuroSLAM's EXP_LOOPS)."""

    graph_every: int = 20
    """Write an ``/expmap/graph`` snapshot at frames whose index is a multiple of this; 0: only the final one."""

    final_solve: bool = True
    """After the last frame, relax the map to convergence (the fixed point of eq. 17, by conjugate
    gradients) before writing the final graph and trajectory; false: keep the per-frame sweeps' state."""

    capacity: int = 1024
    """Nodes, links and frames the state's arrays hold before their first doubling (a hint, not a limit)."""

    cells_per_ring: float = 36.0
    """Cells in one turn of every GC and HDC ring, for the circular deltas of eq. 14 (NeuroSLAM: 36)."""

    def __post_init__(self) -> None:
        for name in ("threshold", "template_threshold", "mu_gc", "mu_hdc", "correction", "cells_per_ring"):
            value = getattr(self, name)
            if not _finite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.threshold <= 0:
            raise ValueError(f"threshold must be > 0 cells, got {self.threshold}")
        if self.template_threshold <= 0:
            raise ValueError(f"template_threshold must be > 0 cells, got {self.template_threshold}")
        if self.mu_gc < 0 or self.mu_hdc < 0:
            raise ValueError(f"mu_gc and mu_hdc must be >= 0, got mu_gc={self.mu_gc}, mu_hdc={self.mu_hdc}")
        if self.mu_gc == 0 and self.mu_hdc == 0:
            raise ValueError("mu_gc and mu_hdc are both 0: the score (eq. 14) would match every node")
        if not 0 < self.correction < 1:
            raise ValueError(f"correction must be in (0, 1) for relaxation to converge, got {self.correction}")
        if self.loops < 1:
            raise ValueError(f"loops must be >= 1, got {self.loops}")
        if self.graph_every < 0:
            raise ValueError(f"graph_every must be >= 0 (0: only the final graph), got {self.graph_every}")
        if self.capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {self.capacity}")
        if self.cells_per_ring <= 0:
            raise ValueError(f"cells_per_ring must be > 0, got {self.cells_per_ring}")


@dataclass
class ExpmapState:
    """The map, the active node, the offset dead-reckoned since its activation, and per-frame records.

    ``local`` is (x, y, z, yaw) in the active node's frame. Entries ``[:num_frames]`` of ``rec_*`` (columns of
    ``rec_local``, which is (4, capacity)) hold, per frame, the frame index, its time (ns), the active node and
    ``local`` after matching: the trajectory's inputs.
    """

    graph: eg.ExpMapArrays
    local: np.ndarray = field(default_factory=lambda: np.zeros(4))
    current: int = 0
    prev_template: int = 0
    loop_closures: int = 0
    hash_collisions: int = 0
    rec_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rec_time: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rec_node: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rec_local: np.ndarray = field(default_factory=lambda: np.zeros((4, 0)))
    num_frames: int = 0

    def copy(self) -> ExpmapState:
        return ExpmapState(self.graph.copy(), self.local.copy(), self.current, self.prev_template,
                           self.loop_closures, self.hash_collisions, self.rec_frame.copy(), self.rec_time.copy(),
                           self.rec_node.copy(), self.rec_local.copy(), self.num_frames)

    def record(self, frame: int, t_ns: int) -> None:
        if self.num_frames == len(self.rec_frame):
            size = max(2 * len(self.rec_frame), 1)
            self.rec_frame, self.rec_time = eg.grown(self.rec_frame, size), eg.grown(self.rec_time, size)
            self.rec_node, self.rec_local = eg.grown(self.rec_node, size), eg.grown(self.rec_local, size)
        i = self.num_frames
        self.rec_frame[i], self.rec_time[i], self.rec_node[i] = frame, t_ns, self.current
        self.rec_local[:, i] = self.local
        self.num_frames += 1


def _floats(a: np.ndarray) -> tuple[float, ...]:
    return tuple(a.tolist())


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

    def init(self, ctx: ExpmapParams) -> ExpmapState:
        c = ctx.capacity
        return ExpmapState(eg.new_map(c), rec_frame=np.zeros(c, np.int64), rec_time=np.zeros(c, np.int64),
                           rec_node=np.zeros(c, np.int64), rec_local=np.zeros((4, c)))

    # --- per frame ------------------------------------------------------------------------------

    def step(self, ctx: ExpmapParams, state: ExpmapState, inputs: FrameInputs
             ) -> tuple[ExpmapState, dict[str, object]]:
        odo: VoOdometry = inputs["/vo/odometry"]
        hd: HdcState = inputs["/hdcn/state"]
        gc: GcState = inputs["/gcn/state"]
        vt: VtMatch | None = inputs.get("/vt/match")
        cells = self._cells(inputs.frame, odo, hd, gc, ctx.cells_per_ring)
        g = state.graph
        eg.dead_reckon(state.local, odo.trans_v, odo.yaw_rot_v_rad, odo.height_v)
        if g.num_nodes == 0:
            # The first node is the zero pose (the paper's initial state) before the first frame's motion,
            # holding the first decoded cells (the earliest we have); that motion is its first offset.
            state.current = eg.add_node(g, np.zeros(4), cells, inputs.frame, 0)
        if vt is None:
            self._match_all(ctx, state, cells, inputs.frame)
        else:
            self._match_template(ctx, state, cells, inputs.frame, vt)
        eg.relax(g, ctx.correction, ctx.loops)
        state.record(inputs.frame, inputs.timestamp)
        p = g.pose[:, state.current]
        out: dict[str, object] = {POSE_TOPIC: PoseInFrame(
            inputs.timestamp, MAP_FRAME_ID,
            Pose(Vector3(float(p[0]), float(p[1]), float(p[2])), Quaternion.from_yaw(float(p[3]))))}
        if ctx.graph_every and inputs.frame % ctx.graph_every == 0:
            out[GRAPH_TOPIC] = self._graph(state, inputs.frame, inputs.timestamp, final=False)
        return state, out

    def finish(self, ctx: ExpmapParams, state: ExpmapState) -> dict[str, object]:
        """After the last frame: the final graph and the relaxed DR trajectory."""
        n = state.num_frames
        if n == 0:
            return {}
        frame, t_ns = int(state.rec_frame[n - 1]), int(state.rec_time[n - 1])
        nodes = state.rec_node[:n]
        if ctx.final_solve:
            eg.solve(state.graph)
        poses = eg.compose(state.graph.pose[:, nodes], state.rec_local[:, :n])
        traj = Trajectory(frame=frame, timestamp=t_ns, frames=tuple(state.rec_frame[:n].tolist()),
                          timestamps=tuple(state.rec_time[:n].tolist()), x=_floats(poses[0]),
                          y=_floats(poses[1]), z=_floats(poses[2]), yaw=_floats(poses[3]),
                          node_id=tuple(nodes.tolist()))
        return {GRAPH_TOPIC: self._graph(state, frame, t_ns, final=True), TRAJECTORY_TOPIC: traj}

    # --- helpers --------------------------------------------------------------------------------

    @staticmethod
    def _cells(frame: int, odo: VoOdometry, hd: HdcState, gc: GcState, ring: float) -> np.ndarray:
        """(gc x, y, z, hdc yaw, height) in cells, wrapped onto the rings; a non-finite input is an error."""
        for topic, msg, names in (("/vo/odometry", odo, ("trans_v", "yaw_rot_v_rad", "height_v")),
                                  ("/hdcn/state", hd, ("yaw_cells", "height_cells")),
                                  ("/gcn/state", gc, ("x_cells", "y_cells", "z_cells"))):
            for name in names:
                if not _finite(getattr(msg, name)):
                    raise StageError(f"stage expmap: {topic} at frame {frame} has {name}={getattr(msg, name)!r}")
        return np.array([gc.x_cells, gc.y_cells, gc.z_cells, hd.yaw_cells, hd.height_cells]) % ring

    @staticmethod
    def _create(state: ExpmapState, cells: np.ndarray, frame: int, template: int) -> None:
        """A new node placed by eq. 16 from the active node and linked from it (eq. 15)."""
        g = state.graph
        geom = eg.link_geometry(state.local)
        new = eg.add_node(g, eg.place(g.pose[:, state.current], geom), cells, frame, template)
        eg.add_link(g, state.current, new, geom)
        state.current = new
        state.local[:] = 0.0

    @staticmethod
    def _activate(state: ExpmapState, target: int) -> None:
        """Loop closure onto an existing node (no-op for the active node itself)."""
        if target == state.current:
            return
        g = state.graph
        if not eg.has_link(g, state.current, target):
            eg.add_link(g, state.current, target, eg.link_geometry(state.local))
        state.current = target
        state.local[:] = 0.0
        state.loop_closures += 1

    def _match_all(self, ctx: ExpmapParams, state: ExpmapState, cells: np.ndarray, frame: int) -> None:
        g = state.graph
        s = eg.scores(g.cells[:, : g.num_nodes], cells, ctx.mu_gc, ctx.mu_hdc, ctx.cells_per_ring)
        best = int(np.argmin(s))
        if s[best] < ctx.threshold:
            self._activate(state, best)
        else:
            self._create(state, cells, frame, 0)

    def _match_template(self, ctx: ExpmapParams, state: ExpmapState, cells: np.ndarray, frame: int,
                        vt: VtMatch) -> None:
        """NeuroSLAM's template-gated rule (neuroslam.md section e, steps 3-4)."""
        t = vt.template_id
        if t < 1:
            raise StageError(f"stage expmap: /vt/match at frame {frame} has template_id {t}; templates count from 1")
        g = state.graph
        members = np.flatnonzero(g.template[: g.num_nodes] == t)
        s_cur = eg.scores(g.cells[:, state.current: state.current + 1], cells, ctx.mu_gc, ctx.mu_hdc,
                          ctx.cells_per_ring)[0]
        thr = ctx.template_threshold
        if members.size == 0 or s_cur > thr:
            self._create(state, cells, frame, t)
        elif t != state.prev_template:
            s = eg.scores(g.cells[:, members], cells, ctx.mu_gc, ctx.mu_hdc, ctx.cells_per_ring)
            if np.count_nonzero(s < thr) > 1:
                state.hash_collisions += 1
            else:
                j = int(np.argmin(s))
                if s[j] < thr:
                    self._activate(state, int(members[j]))
                else:
                    self._create(state, cells, frame, t)
        state.prev_template = t

    @staticmethod
    def _graph(state: ExpmapState, frame: int, t_ns: int, *, final: bool) -> ExpmapGraph:
        g = state.graph
        n, k = g.num_nodes, g.num_links
        pose, cells, geom = g.pose[:, :n], g.cells[:, :n], g.geom[:, :k]
        return ExpmapGraph(
            frame=frame, timestamp=t_ns, current_id=state.current, num_nodes=n, num_links=k, final=final,
            node_x=_floats(pose[0]), node_y=_floats(pose[1]), node_z=_floats(pose[2]),
            node_yaw=_floats(pose[3]), node_frame=tuple(g.frame[:n].tolist()),
            link_from=tuple(g.link_from[:k].tolist()), link_to=tuple(g.link_to[:k].tolist()),
            node_template=tuple(g.template[:n].tolist()),
            node_gc_x=_floats(cells[0]), node_gc_y=_floats(cells[1]), node_gc_z=_floats(cells[2]),
            node_hdc_yaw=_floats(cells[3]), node_hdc_height=_floats(cells[4]),
            link_d_xy=_floats(geom[0]), link_d_z=_floats(geom[1]), link_heading=_floats(geom[2]),
            link_facing=_floats(geom[3]), loop_closures=state.loop_closures,
            hash_collisions=state.hash_collisions)
