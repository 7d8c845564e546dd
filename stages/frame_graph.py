"""The experience map's final trajectory at frame resolution: every frame a pose, every re-entry one constraint.

The map (``stages.expmap``) puts each frame at the pose of the node active then, composed with the motion
dead-reckoned since that node was made or re-entered. On a revisit it runs along an earlier visit's
nodes, so each frame of the revisit takes the first visit's geometry outright, and the revisit's own
odometry between two re-entries is dropped.

Here every frame is a pose, joined to the one before by its own VO step (the map's dead reckoning,
``expmap_graph.dead_reckon``, from the zero pose; pose 0 is node 0, the zero pose before the first frame's
motion, and the node made at frame record r sits at pose r + 1). Each frame at which the map re-entered a
node made on an earlier stretch (at least ``min_gap`` of travel before) is one constraint: the frame's pose
is the node's, composed with the offset the map kept (the view's yaw relative to the node's), with a
loop closure's noise and robust kernel. That is all the map observed: each of its links is a run of steps
(a node's creation link) or a re-entry composed with the steps since, so the links add nothing. Re-entries
of the stretch in progress (the view still on a template a few frames old) are left out: they say the map
stood still where the odometry says it moved on. The solve is the map's pose graph (``stages.pose_graph``),
from the map's trajectory as it stands after the last frame; it holds every constraint the node graph's
final solve would, so it replaces that solve (the trajectories agree to 1e-13 units either way). Where
that trajectory follows a re-entry beyond the robust kernel's width of the frame's own dead reckoning (a
closure that slipped through: the map's solved graph disowns it, yet the frames after it were put at
the wrong node), the start dead-reckons those frames instead, up to the next re-entry; followed, whole
stretches start tens of units off and the solve settles there (``benchmarks/expmap_speed.py``, 5 % of
the re-entries planted: 50.8 units against 0.45 without them, 0.44 with the guard). None of the 64
battery routes and seeds has such a re-entry.

Measured (README, "What changed in the tenth release"): on 64 synthetic routes and seeds the trajectory
is closer to the ground truth on 39 and further on 20 (the rest within 0.001 x the VO), the mean map / VO
RMSE 0.223 -> 0.216 and the worst 0.65 -> 0.58.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages import expmap_graph as eg
from stages import pose_graph as pg


@dataclass(frozen=True)
class FrameSolution:
    """The frame-resolution solve's result."""

    pose: np.ndarray
    """(4, n) x, y, z, yaw of each frame record (VO units, radians)."""

    node_pose: np.ndarray
    """(4, nodes) each node's pose: its frame's (node 0's held where it was)."""

    reentries: int
    """Re-entries constrained (frames at which the map re-entered an earlier stretch's node)."""


def step_geometry(steps: np.ndarray) -> np.ndarray:
    """(4, n) link geometry ``(d_xy, d_z, heading, facing)`` of each frame's VO step, rows ``trans_v``,
    ``yaw_rot_v_rad``, ``height_v`` of ``steps`` (3, n): eq. 15 of the offset one frame's dead reckoning makes
    from the zero pose (the yaw turns first, then the translation runs along it)."""
    steps = np.asarray(steps, dtype=np.float64)
    yaw = np.asarray(eg.wrap_angle(steps[1]), dtype=np.float64)
    return offset_geometry(np.stack([steps[0] * np.cos(yaw), steps[0] * np.sin(yaw), steps[2], yaw]))


def offset_geometry(local: np.ndarray) -> np.ndarray:
    """(4, k) link geometry of offsets ``local`` (4, k: x, y, z, yaw in the from-pose's frame), eq. 15 as
    ``expmap_graph.link_geometry`` gives it for one."""
    local = np.asarray(local, dtype=np.float64)
    return np.stack([np.hypot(local[0], local[1]), local[2], np.arctan2(local[1], local[0]),
                     np.asarray(eg.wrap_angle(local[3]), dtype=np.float64)])


def reentries(rec_node: np.ndarray, node_record: np.ndarray, node_odometer: np.ndarray, odometer: np.ndarray,
              min_gap: float) -> np.ndarray:
    """Frame records at which the map re-entered a node made at least ``min_gap`` of travel before: the
    active node changed there to one made at an earlier record. ``odometer`` (n,) is the distance travelled
    at each record, ``node_odometer`` at each node's creation (the same units)."""
    rec_node = np.asarray(rec_node, dtype=np.int64)
    n = len(rec_node)
    if n < 2:
        return np.zeros(0, dtype=np.int64)
    r = np.arange(1, n)
    node = rec_node[1:]
    moved = (node != rec_node[:-1]) & (np.asarray(node_record, dtype=np.int64)[node] < r)
    far = np.asarray(odometer, dtype=np.float64)[1:] - np.asarray(node_odometer, dtype=np.float64)[node] >= min_gap
    return r[moved & far]


def _unsnapped(start: np.ndarray, step_geom: np.ndarray, at: np.ndarray, target: np.ndarray,
               reentry_geom: np.ndarray, noise: pg.LinkNoise) -> np.ndarray:
    """``start`` (4, n + 1) with the frames after each re-entry the start itself puts beyond the robust
    kernel's width from where the frame before and its step put it (the map's trajectory followed a
    re-entry that its own solved graph disowns: a closure that slipped through) dead-reckoned from the
    frame before instead, up to the next re-entry. Left to follow such a re-entry, whole stretches
    start tens of units off, and the solve settles there."""
    if noise.kernel <= 0:
        return start
    sig = pg.link_sigmas(reentry_geom, np.ones(len(at), dtype=bool), noise)
    bounds = np.r_[at, step_geom.shape[1]]
    for j, r in enumerate(at):
        via = eg.place(start[:, r], step_geom[:, r])
        # x and y share one sigma, so the error's norm is the same in the world's frame as in the node's
        err = eg.link_errors(np.stack([start[:, target[j]], via], axis=1), np.array([0]), np.array([1]),
                             reentry_geom[:, j:j + 1])[:, 0]
        if np.sum(np.square(err / sig[:, j])) <= noise.kernel ** 2:
            continue
        start[:, r + 1] = via
        for k in range(r + 1, bounds[j + 1]):
            start[:, k + 1] = eg.place(start[:, k], step_geom[:, k])
    return start


def solve_frames(steps: np.ndarray, rec_node: np.ndarray, rec_local: np.ndarray, node_record: np.ndarray,
                 node_odometer: np.ndarray, start: np.ndarray, noise: pg.LinkNoise, iterations: int,
                 min_gap: float) -> FrameSolution | None:
    """The frame-resolution solve (module docstring), or None when the map re-entered no earlier stretch
    (the chain alone: the trajectory is the map's own). ``steps`` (3, n) are the frame records' VO steps
    (``step_geometry``), ``rec_node`` (n,) their active nodes, ``rec_local`` (4, n) their offsets from those
    nodes, ``node_record`` and ``node_odometer`` each node's creation record and distance travelled then
    (``hypot(trans_v, height_v)`` summed, as ``steps`` give it), and ``start`` (4, n + 1) the poses to start
    from: node 0's (held), then the records'."""
    steps = np.asarray(steps, dtype=np.float64)
    n = steps.shape[1]
    odometer = np.cumsum(np.hypot(steps[0], steps[2]))
    at = reentries(rec_node, node_record, node_odometer, odometer, min_gap)
    if len(at) == 0:
        return None
    idx = np.asarray(node_record, dtype=np.int64) + 1
    idx[0] = 0
    node = np.asarray(rec_node, dtype=np.int64)[at]
    lf = np.concatenate([np.arange(n), idx[node]])
    lt = np.concatenate([np.arange(1, n + 1), at + 1])
    links = np.concatenate([step_geometry(steps), offset_geometry(np.asarray(rec_local)[:, at])], axis=1)
    closure = np.arange(n + len(at)) >= n
    start = _unsnapped(np.array(start, dtype=np.float64), links[:, :n], at, idx[node], links[:, n:], noise)
    pose, _w, _it = pg.optimise(start, lf, lt, links, closure, noise, iterations=iterations)
    return FrameSolution(pose=pose[:, 1:], node_pose=pose[:, idx], reentries=len(at))
