"""Bounded ``/expmap/graph``: snapshots recorded as what changed, full graphs rebuilt on reading.

The experience map's stage emits a whole graph every ``graph_every`` frames, which recorded as it is
grows with the square of the route (every snapshot repeats every node). The runner records each one
through a :class:`GraphDeltaEncoder`: the nodes and links created since the last snapshot, plus the
new poses of older nodes that moved by more than ``POSE_TOLERANCE`` since they were last recorded,
the most-moved first, at most ``MOVED_BASE + MOVED_PER_NODE x (new nodes)`` of them. Everything else
about a node (its frame, template, cells) and a link never changes once created. So the channel grows
linearly with the route even while relaxation after loop closures moves every node a little each
frame; a node's pose left out is refreshed in a later snapshot. The final snapshot is recorded whole,
exactly. :class:`GraphReassembler` turns the recorded stream back into full graphs (the viewer,
export): intermediate poses are the stage's as last recorded, the final graph exact.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Iterator

import numpy as np

from pipeline import topics
from pipeline.errors import PipelineError
from schemas import ExpmapGraph

POSE_TOLERANCE = 1e-3
"""Largest change (VO units for x, y, z; radians for yaw) of a node's pose left unrecorded in an
intermediate snapshot."""

MOVED_BASE = 64
"""Older-node poses a snapshot may refresh whatever its new nodes (a constant per snapshot)."""
MOVED_PER_NODE = 4
"""More older-node poses a snapshot may refresh per node it adds (linear in the map's size)."""

_NODE = ("node_x", "node_y", "node_z", "node_yaw", "node_frame", "node_template", "node_gc_x", "node_gc_y",
         "node_gc_z", "node_hdc_yaw", "node_hdc_height")
_LINK = ("link_from", "link_to", "link_d_xy", "link_d_z", "link_heading", "link_facing", "link_closure")
# ``link_weight`` (the pose-graph solve's robust weight per link) is empty until the map is first solved
# and then changes with every solve: a delta carries the new links' weights when the last recorded
# snapshot had weights for all of its links, else all weights; older links' weights in between are the
# last recorded (the final snapshot is whole and exact).
_POSE = ("node_x", "node_y", "node_z", "node_yaw")


def _pose(g: ExpmapGraph) -> np.ndarray:
    return np.array([g.node_x, g.node_y, g.node_z, g.node_yaw], dtype=np.float64).reshape(4, -1)


class GraphDeltaEncoder:
    """Turns a run's successive full snapshots into deltas (one encoder per run and channel)."""

    def __init__(self, tolerance: float = POSE_TOLERANCE) -> None:
        self.tolerance = tolerance
        self.nodes = 0
        self.links = 0
        self.sent = np.zeros((4, 0))
        self.weighted = 0

    def encode(self, g: ExpmapGraph) -> ExpmapGraph:
        pose = _pose(g)
        n, k = pose.shape[1], len(g.link_from)
        if g.final or g.delta or n < self.nodes or k < self.links:
            self.nodes, self.links, self.sent = n, k, pose.copy()
            self.weighted = len(g.link_weight)
            return g
        n0, k0 = self.nodes, self.links
        change = np.abs(pose[:, :n0] - self.sent[:, :n0])
        change[3] = np.abs((change[3] + math.pi) % (2 * math.pi) - math.pi)  # yaw on the circle
        size = change.max(axis=0) if n0 else np.zeros(0)
        moved = np.flatnonzero(size > self.tolerance)
        budget = MOVED_BASE + MOVED_PER_NODE * (n - n0)
        if moved.size > budget:  # the most-moved first (ties: lower id), the rest in later snapshots
            order = np.lexsort((moved, -size[moved]))
            moved = np.sort(moved[order[:budget]])
        self.sent = np.concatenate([self.sent[:, :n0], pose[:, n0:]], axis=1)
        self.sent[:, moved] = pose[:, moved]
        self.nodes, self.links = n, k
        fields = {f: tuple(getattr(g, f))[n0:] for f in _NODE}
        fields.update({f: tuple(getattr(g, f))[k0:] for f in _LINK})
        if len(g.link_weight) == k and self.weighted == k0:
            fields["link_weight"] = tuple(g.link_weight)[k0:]
        self.weighted = len(g.link_weight)
        return dataclasses.replace(
            g, **fields, delta=True, base_nodes=n0, base_links=k0, moved_id=tuple(int(i) for i in moved),
            moved_x=tuple(float(v) for v in pose[0, moved]), moved_y=tuple(float(v) for v in pose[1, moved]),
            moved_z=tuple(float(v) for v in pose[2, moved]), moved_yaw=tuple(float(v) for v in pose[3, moved]))


class GraphReassembler:
    """Rebuilds full snapshots from a recorded stream (in order); full messages pass through."""

    def __init__(self, where: str = topics.EXPMAP_GRAPH) -> None:
        self.where = where
        self.last: ExpmapGraph | None = None

    def full(self, m: ExpmapGraph) -> ExpmapGraph:
        if not m.delta:
            self.last = m
            return m
        prev = self.last
        have_nodes = len(prev.node_x) if prev is not None else 0
        have_links = len(prev.link_from) if prev is not None else 0
        if (have_nodes, have_links) != (m.base_nodes, m.base_links):
            raise PipelineError(f"{self.where} at frame {m.frame}: a delta snapshot over {m.base_nodes} nodes "
                                f"and {m.base_links} links follows one of {have_nodes} and {have_links} "
                                f"(a snapshot is missing)")
        fields = {f: (tuple(getattr(prev, f)) if prev is not None else ()) + tuple(getattr(m, f))
                  for f in _NODE + _LINK}
        old = tuple(prev.link_weight) if prev is not None else ()
        fields["link_weight"] = (old + tuple(m.link_weight) if len(old) == m.base_links
                                 and len(m.link_weight) == len(m.link_from) else tuple(m.link_weight))
        if m.moved_id:
            for name, values in zip(_POSE, (m.moved_x, m.moved_y, m.moved_z, m.moved_yaw)):
                arr = list(fields[name])
                for i, v in zip(m.moved_id, values):
                    arr[i] = v
                fields[name] = tuple(arr)
        full = dataclasses.replace(m, **fields, delta=False, base_nodes=0, base_links=0, moved_id=(),
                                   moved_x=(), moved_y=(), moved_z=(), moved_yaw=())
        self.last = full
        return full


def reassemble(messages: Iterable[ExpmapGraph], where: str = topics.EXPMAP_GRAPH) -> Iterator[ExpmapGraph]:
    """Full graphs, in order, from a recorded ``/expmap/graph`` stream (old recordings: unchanged)."""
    r = GraphReassembler(where)
    for m in messages:
        yield r.full(m)
