"""The experience map's maths (paper Section III-C, eq. 13-17; NeuroSLAM, reference/neuroslam.md section e).

Pure numpy, no messages: the ``expmap`` stage turns messages into these arrays and back.

Frame. The map lives in the frame of the VO odometry (x forward at the start, y left, z up, yaw
counter-clockwise about +z), with positions in VO units (NeuroSLAM's ``trans_v``) and yaw in radians in
(-pi, pi]. NeuroSLAM stores new-experience link headings from ``-atan2`` while placing the experience at
``+y``, so its relaxation pulls the map toward a y-mirror of its odometry; here a link's heading is
``+atan2`` of the same offset, so a map without loop closures *is* the odometry.

Storage. Nodes (eq. 13: decoded GC and HDC cells plus the map pose) and links (eq. 15-16: the pose change
as NeuroSLAM's ``(d_xy, d_z, heading, facing)``, with ``heading`` and ``facing`` relative to the from-node's
yaw) sit in preallocated arrays that double when full, so adding one is amortised O(1) and every per-frame
operation (the score, the relaxation) is a handful of array operations over all nodes or links.

Relaxation rule (eq. 17). Eq. 17 sums each node's link errors and scales by alpha. Applied to all links at
once (Jacobi, the only vectorisable order) that is ``x <- x - alpha (L x - b)`` on the graph Laplacian L,
stable only for ``alpha < 2 / lambda_max(L)``. Since ``lambda_max(L) >= max degree + 1``, alpha = 0.5 stops
converging as soon as one node has three links (``alpha * lambda_max >= 2``) and diverges beyond. We divide
each node's summed correction by its degree: ``x <- x - alpha D^-1 (L x - b)``. The eigenvalues of
``D^-1 L`` lie in [0, 2] for every graph, so any ``0 < alpha < 1`` decays every mode but the free placement
of the whole map (``|1 - alpha * lambda| < 1``), and for ``alpha <= 0.5`` without sign flips
(``1 - alpha * lambda >= 0``), whatever the degrees; for fixed yaws each sweep lowers the sum of squared link errors. A
node with a single link moves by ``alpha * err``, as in NeuroSLAM (0.5 per link, one link after the other,
Gauss-Seidel). The fixed point is eq. 17's: each node's link errors sum to zero, the least-squares fit of
the links' positions for given yaws (and of the yaws to the links' facings). The degree-weighted centroid is
conserved; no node is pinned, as in NeuroSLAM, so the map may drift and turn as a whole.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi

# Rows of ``ExpMapArrays.pose`` and of a local offset, and rows of ``ExpMapArrays.geom``.
X, Y, Z, YAW = 0, 1, 2, 3
D_XY, D_Z, HEADING, FACING = 0, 1, 2, 3


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) in (-pi, pi], NeuroSLAM's ``clip180``."""
    return math.pi - (math.pi - a) % TWO_PI if isinstance(a, float) else np.pi - (np.pi - a) % TWO_PI


def wrap_near(a: np.ndarray) -> np.ndarray:
    """Angles in [-pi, pi] (either end at exactly +-pi): the hot paths of the relaxation and the pose-graph
    solve, where ``rint`` is ~10x cheaper than a float modulo."""
    return a - TWO_PI * np.rint(a * (1.0 / TWO_PI))


@dataclass
class ExpMapArrays:
    """Node and link arrays; columns ``[:num_nodes]`` and ``[:num_links]`` are in use, the rest is capacity.

    Component-major (one contiguous row per quantity, so per-component array operations are unit-stride):
    ``pose`` (4, capacity) is x, y, z, yaw; ``cells`` (5, capacity) the decoded gc x, gc y, gc z, hdc yaw,
    hdc height in cells, wrapped onto [0, ring); ``template`` the visual template a node was created under
    (0: none); ``degree`` the number of links touching the node (float, it divides the relaxation's
    correction); ``geom`` (4, link capacity) is d_xy, d_z, heading, facing; ``link_closure`` marks links
    made by a place match (activating an existing node) rather than by creating a node.
    """

    pose: np.ndarray
    cells: np.ndarray
    frame: np.ndarray
    template: np.ndarray
    degree: np.ndarray
    link_from: np.ndarray
    link_to: np.ndarray
    geom: np.ndarray
    link_closure: np.ndarray
    num_nodes: int = 0
    num_links: int = 0

    def copy(self) -> ExpMapArrays:
        return ExpMapArrays(self.pose.copy(), self.cells.copy(), self.frame.copy(), self.template.copy(),
                            self.degree.copy(), self.link_from.copy(), self.link_to.copy(), self.geom.copy(),
                            self.link_closure.copy(), self.num_nodes, self.num_links)

    @property
    def node_capacity(self) -> int:
        return self.pose.shape[1]

    @property
    def link_capacity(self) -> int:
        return len(self.link_from)


def new_map(capacity: int) -> ExpMapArrays:
    """An empty map with room for ``capacity`` nodes and as many links before the first doubling."""
    c = max(int(capacity), 1)
    return ExpMapArrays(pose=np.zeros((4, c)), cells=np.zeros((5, c)), frame=np.zeros(c, np.int64),
                        template=np.zeros(c, np.int64), degree=np.zeros(c), link_from=np.zeros(c, np.int64),
                        link_to=np.zeros(c, np.int64), geom=np.zeros((4, c)), link_closure=np.zeros(c, bool))


def grown(a: np.ndarray, size: int) -> np.ndarray:
    """``a`` with its last axis enlarged to ``size`` (zero-filled)."""
    out = np.zeros(a.shape[:-1] + (size,), dtype=a.dtype)
    out[..., : a.shape[-1]] = a
    return out


def add_node(m: ExpMapArrays, pose: np.ndarray, cells: np.ndarray, frame: int, template: int) -> int:
    """Append a node (eq. 13, or eq. 16 with ``pose`` from ``place``); returns its index."""
    if m.num_nodes == m.node_capacity:
        size = 2 * m.node_capacity
        m.pose, m.cells, m.frame = grown(m.pose, size), grown(m.cells, size), grown(m.frame, size)
        m.template, m.degree = grown(m.template, size), grown(m.degree, size)
    i = m.num_nodes
    m.pose[:, i] = pose
    m.cells[:, i] = cells
    m.frame[i] = frame
    m.template[i] = template
    m.num_nodes += 1
    return i


def add_link(m: ExpMapArrays, a: int, b: int, geom: np.ndarray, closure: bool = False) -> int:
    """Append link ``a -> b`` holding the pose change ``geom`` = (d_xy, d_z, heading, facing); returns its
    index. ``closure``: made by a place match (the pose graph gives it a robust kernel)."""
    if m.num_links == m.link_capacity:
        size = 2 * m.link_capacity
        m.link_from, m.link_to = grown(m.link_from, size), grown(m.link_to, size)
        m.geom, m.link_closure = grown(m.geom, size), grown(m.link_closure, size)
    k = m.num_links
    m.link_from[k], m.link_to[k] = a, b
    m.link_closure[k] = closure
    m.geom[:, k] = geom
    m.degree[a] += 1.0
    m.degree[b] += 1.0
    m.num_links += 1
    return k


def has_link(m: ExpMapArrays, a: int, b: int) -> bool:
    """Whether link ``a -> b`` exists (NeuroSLAM checks the current experience's outgoing links only)."""
    k = m.num_links
    return bool(np.any((m.link_from[:k] == a) & (m.link_to[:k] == b)))


def scores(node_cells: np.ndarray, cells: np.ndarray, mu_gc: float, mu_hdc: float, ring: float) -> np.ndarray:
    """Eq. 14 for every column of ``node_cells`` (5, k) against ``cells`` (5,), both wrapped onto [0, ring).

    ``S = mu_gc |dP_gc| + mu_hdc |dP_hdc|`` with circular min-deltas on the ``ring``-cell rings and the
    Euclidean norm within each group (GC: x, y, z; HDC: yaw, height). NeuroSLAM pools the five deltas into
    one norm and also tries a reflected yaw (``18 - yaw``); we follow eq. 14 and the plain circular delta.
    """
    d = np.abs(node_cells - cells[:, None])
    np.minimum(d, ring - d, out=d)
    d *= d
    gc = np.sqrt(d[0] + d[1] + d[2])
    hdc = np.sqrt(d[3] + d[4])
    return mu_gc * gc + mu_hdc * hdc


def dead_reckon(local: np.ndarray, trans_v: float, yaw_rot_v: float, height_v: float) -> None:
    """Advance the offset since the active node, in that node's frame (section e step 1), in place.

    NeuroSLAM accumulates in the map frame starting from the node's yaw; accumulating in the node's own
    frame gives the same numbers while the node's yaw stays put, and stays right when relaxation turns the
    node meanwhile (the offset is composed with the node's current yaw, ``compose``).
    """
    yaw = float(wrap_angle(float(local[YAW]) + yaw_rot_v))
    local[YAW] = yaw
    local[X] += trans_v * math.cos(yaw)
    local[Y] += trans_v * math.sin(yaw)
    local[Z] += height_v


def link_geometry(local: np.ndarray) -> np.ndarray:
    """Eq. 15 as NeuroSLAM stores it: (d_xy, d_z, heading, facing) of a local offset (x, y, z, yaw).

    ``heading`` is the direction of travel and ``facing`` the change of yaw, both relative to the from-node's
    yaw (so relaxation can correct yaw, eq. 17 on theta); ``+atan2``, not the port's mirrored ``-atan2``.
    """
    return np.array([math.hypot(local[X], local[Y]), local[Z], math.atan2(local[Y], local[X]),
                     float(wrap_angle(float(local[YAW])))])


def place(pose_from: np.ndarray, geom: np.ndarray) -> np.ndarray:
    """Eq. 16: the pose a link predicts for its to-node, the same expression relaxation checks links with,
    so a freshly placed node satisfies its link exactly (a tree of links needs no correction)."""
    ang = pose_from[YAW] + geom[HEADING]
    return np.array([pose_from[X] + geom[D_XY] * math.cos(ang), pose_from[Y] + geom[D_XY] * math.sin(ang),
                     pose_from[Z] + geom[D_Z], float(wrap_angle(float(pose_from[YAW] + geom[FACING])))])


def compose(poses: np.ndarray, locals_: np.ndarray) -> np.ndarray:
    """Node poses (4, k) composed with offsets (4, k) in the nodes' frames: ``pose ⊕ local``."""
    c, s = np.cos(poses[YAW]), np.sin(poses[YAW])
    out = np.empty_like(poses)
    out[X] = poses[X] + c * locals_[X] - s * locals_[Y]
    out[Y] = poses[Y] + s * locals_[X] + c * locals_[Y]
    out[Z] = poses[Z] + locals_[Z]
    out[YAW] = wrap_angle(poses[YAW] + locals_[YAW])
    return out


def link_errors(pose: np.ndarray, link_from: np.ndarray, link_to: np.ndarray, geom: np.ndarray) -> np.ndarray:
    """Per link, the to-node's pose minus the pose the link predicts from its from-node (4, m); yaw wrapped.

    This is the term in eq. 17's sums, with NeuroSLAM's prediction ``from + d_xy (cos, sin)(yaw + heading)``,
    ``z + d_z`` and ``yaw + facing``.
    """
    # np.take along the node axis is ~3x faster than fancy indexing pose[:, idx] on a 2-D array.
    pa = np.take(pose, link_from, axis=1)
    err = np.take(pose, link_to, axis=1)
    err -= pa
    ang = pa[YAW] + geom[HEADING]
    err[X] -= geom[D_XY] * np.cos(ang)
    err[Y] -= geom[D_XY] * np.sin(ang)
    err[Z] -= geom[D_Z]
    err[YAW] = wrap_near(err[YAW] - geom[FACING])
    return err


def relax(m: ExpMapArrays, alpha: float, loops: int) -> None:
    """Eq. 17, ``loops`` Jacobi sweeps over all links at once, in place (module docstring: the rule).

    Each sweep: link errors from one snapshot of the poses; each from-node gains ``+err`` and each to-node
    ``-err`` (NeuroSLAM's signs) through two ``np.bincount`` scatter-adds over the flattened (node, axis)
    index; each node then moves by ``alpha / degree`` times its sum. No loop over nodes or links.
    """
    n, k = m.num_nodes, m.num_links
    if k < n:
        # Fewer links than nodes: no loop was closed yet (each new node brings one link), the graph is a
        # tree and every link holds exactly as placed (eq. 16): eq. 17 has nothing to correct.
        return
    pose = m.pose[:, :n]
    lf, lt, geom = m.link_from[:k], m.link_to[:k], m.geom[:, :k]
    rows = np.arange(4)[:, None] * n
    flat_from, flat_to = (rows + lf).ravel(), (rows + lt).ravel()
    gain = alpha / np.maximum(m.degree[:n], 1.0)
    for _ in range(loops):
        err = link_errors(pose, lf, lt, geom).ravel()
        corr = np.bincount(flat_from, err, 4 * n) - np.bincount(flat_to, err, 4 * n)
        pose += gain * corr.reshape(4, n)
    # Link errors wrap their own yaw differences, so node yaws need wrapping only once per call.
    pose[YAW] = wrap_angle(pose[YAW])


def _laplacian(v: np.ndarray, lf: np.ndarray, lt: np.ndarray, n: int) -> np.ndarray:
    """The graph Laplacian applied to each row of ``v`` (c, n): per node, the sum over its links of
    (own value - neighbour's value). Two scatter-adds over the links, no loop."""
    d = np.take(v, lt, axis=1) - np.take(v, lf, axis=1)
    out = np.empty_like(v)
    for c in range(v.shape[0]):  # rows are x, y, z (or yaw): at most three, not per node or link
        out[c] = np.bincount(lt, d[c], n) - np.bincount(lf, d[c], n)
    return out


def _pcg(b: np.ndarray, x0: np.ndarray, lf: np.ndarray, lt: np.ndarray, degree: np.ndarray,
         iterations: int, tol: float) -> np.ndarray:
    """Solve ``L x = b`` row by row (all rows at once) by conjugate gradients preconditioned with the
    degrees (the Jacobi sweeps' own scaling, so this reaches their fixed point in far fewer steps).

    L is singular (a constant added to a connected component changes nothing) but ``b`` sums to zero per
    component, so CG started from the current poses converges to the nearest solution: the map keeps its
    overall placement, as the sweeps do.
    """
    n = x0.shape[1]
    inv_d = 1.0 / np.maximum(degree, 1.0)
    x = x0.copy()
    r = b - _laplacian(x, lf, lt, n)
    z = r * inv_d
    p = z.copy()
    rz = np.sum(r * z, axis=1)
    scale = np.maximum(np.linalg.norm(b, axis=1), 1e-300)
    for _ in range(iterations):
        if np.all(np.linalg.norm(r, axis=1) <= tol * scale):
            break
        q = _laplacian(p, lf, lt, n)
        pq = np.sum(p * q, axis=1)
        alpha = np.where(pq > 0, rz / np.where(pq > 0, pq, 1.0), 0.0)
        x += alpha[:, None] * p
        r -= alpha[:, None] * q
        z = r * inv_d
        rz_new = np.sum(r * z, axis=1)
        beta = np.where(rz > 0, rz_new / np.where(rz > 0, rz, 1.0), 0.0)
        p = z + beta[:, None] * p
        rz = rz_new
    return x


def solve(m: ExpMapArrays, rounds: int = 3, iterations: int = 2000, tol: float = 1e-10) -> None:
    """Relax to convergence: the fixed point of eq. 17 (every node's link errors sum to zero), in place.

    The per-frame Jacobi sweeps (``relax``) move a correction about one node per sweep, so a loop of
    hundreds of nodes closed late in a run is far from relaxed when the run ends. The fixed point is a
    least-squares fit of the links: for the yaws, of each link's ``facing``; for the positions, given the
    yaws, of each link's predicted offset. Both are linear systems in the graph Laplacian, solved here by
    preconditioned conjugate gradients, alternating yaw then position ``rounds`` times (the offsets turn
    with the from-node's yaw). Used once, after the last frame, for the final corrected trajectory.
    """
    n, k = m.num_nodes, m.num_links
    if k < n:  # a tree: already the fixed point (see ``relax``)
        return
    pose = m.pose[:, :n]
    lf, lt, geom = m.link_from[:k], m.link_to[:k], m.geom[:, :k]
    deg = m.degree[:n]
    for _ in range(rounds):
        # Yaw: the change that makes the wrapped facing residuals e least-squares consistent, L d = -B^T e.
        e = wrap_near(np.take(pose[YAW], lt) - np.take(pose[YAW], lf) - geom[FACING])
        rhs = -(np.bincount(lt, e, n) - np.bincount(lf, e, n))
        delta = _pcg(rhs[None, :], np.zeros((1, n)), lf, lt, deg, iterations, tol)[0]
        pose[YAW] = wrap_angle(pose[YAW] + delta)
        # Positions for these yaws: L p = B^T d with d each link's predicted offset (eq. 16).
        ang = np.take(pose[YAW], lf) + geom[HEADING]
        d = np.stack([geom[D_XY] * np.cos(ang), geom[D_XY] * np.sin(ang), geom[D_Z]])
        rhs3 = np.stack([np.bincount(lt, d[c], n) - np.bincount(lf, d[c], n) for c in range(3)])
        pose[:3] = _pcg(rhs3, pose[:3], lf, lt, deg, iterations, tol)
