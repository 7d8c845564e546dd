"""Pose-graph optimisation of the experience map: nodes (x, y, z, yaw), links as relative-pose constraints.

The map's links (``stages.expmap_graph``: NeuroSLAM's ``(d_xy, d_z, heading, facing)``) are relative
poses measured in the from-node's frame: ``t = d_xy (cos heading, sin heading)``, ``dz = d_z``,
``dyaw = facing``. Link k from node a to node b has the residual

    r_xy = R(yaw_a)^T (p_b - p_a) - t,    r_z = z_b - z_a - dz,    r_yaw = wrap(yaw_b - yaw_a - dyaw)

and the map minimises ``sum_k rho_k(||W_k^1/2 r_k||^2)`` with diagonal weights from each link's noise
model (``LinkNoise``: odometry drifts with the distance travelled, a closure adds a place-recognition
uncertainty) and, on loop-closure links, a Cauchy kernel ``rho(s) = c^2 log(1 + s / c^2)``: a closure
whose residual is many sigmas out is down-weighted to near zero instead of bending the whole map
(the robust alternative to switchable constraints; Agarwal et al. 2013 show the two behave alike).
Node 0 is held by a prior, so the solution is unique (the map's frame is the odometry's first pose).

Solver: Gauss-Newton with iteratively reweighted least squares for the kernel; each step solves the
sparse normal equations ``(J^T W J) dx = -J^T W r`` with scipy's SuperLU (a sparse direct solver with
COLAMD ordering; GTSAM and g2o use sparse Cholesky; ``benchmarks/expmap_speed.py`` compares), halving a
step that would raise the cost. Vectorised:
the Jacobian is assembled from arrays over all links at once, no Python loop over nodes or links.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi


def _wrap(a: np.ndarray) -> np.ndarray:
    return a - TWO_PI * np.rint(a / TWO_PI)


@dataclass(frozen=True)
class LinkNoise:
    """Standard deviations of a link's measurement; variances grow linearly with its length (odometry
    noise is a random walk in distance travelled)."""

    xy_per_sqrt_unit: float = 0.05
    """Horizontal translation noise, VO units per sqrt(VO unit) travelled."""

    z_per_sqrt_unit: float = 0.05
    """Height noise, VO units per sqrt(VO unit) travelled."""

    yaw_per_sqrt_unit: float = 0.01
    """Yaw noise, radians per sqrt(VO unit) travelled (0.01: 0.57 degrees after one unit)."""

    yaw_per_sqrt_rad: float = 0.1
    """Yaw noise from turning, radians per sqrt(radian) turned: a VO's turn-rate gain error puts its yaw
    error into the turns, so the solve bends the map there rather than along the straights."""

    floor_units: float = 0.1
    """Length added to every link's before scaling, VO units, so a zero-length link keeps a finite weight."""

    closure_xy: float = 0.3
    """Extra horizontal noise of a loop-closure link (where the place match puts the pose), VO units."""

    closure_yaw: float = 0.05
    """Extra yaw noise of a loop-closure link, radians (3 degrees)."""

    kernel: float = 3.0
    """Cauchy kernel width on closure links, in whitened units (sigmas); <= 0: no kernel (least squares)."""


def measurements(geom: np.ndarray) -> np.ndarray:
    """(4, k) local dx, dy, dz, dyaw of links stored as (d_xy, d_z, heading, facing)."""
    return np.stack([geom[0] * np.cos(geom[2]), geom[0] * np.sin(geom[2]), geom[1], geom[3]])


def link_sigmas(geom: np.ndarray, closure: np.ndarray, noise: LinkNoise) -> np.ndarray:
    """(4, k) standard deviations of each link's (x, y, z, yaw) residual."""
    length = np.sqrt(geom[0] ** 2 + geom[1] ** 2) + noise.floor_units
    root = np.sqrt(length)
    sx = noise.xy_per_sqrt_unit * root
    sz = noise.z_per_sqrt_unit * root
    syaw = np.sqrt(np.square(noise.yaw_per_sqrt_unit) * length + np.square(noise.yaw_per_sqrt_rad) * np.abs(geom[3]))
    sx = np.where(closure, np.hypot(sx, noise.closure_xy), sx)
    syaw = np.where(closure, np.hypot(syaw, noise.closure_yaw), syaw)
    return np.stack([sx, sx, sz, syaw])


def residuals(pose: np.ndarray, lf: np.ndarray, lt: np.ndarray, meas: np.ndarray) -> np.ndarray:
    """(4, k) residuals of every link (module docstring) for node poses ``pose`` (4, n)."""
    pa, pb = np.take(pose, lf, axis=1), np.take(pose, lt, axis=1)
    c, s = np.cos(pa[3]), np.sin(pa[3])
    dx, dy = pb[0] - pa[0], pb[1] - pa[1]
    return np.stack([c * dx + s * dy - meas[0], -s * dx + c * dy - meas[1], pb[2] - pa[2] - meas[2],
                     _wrap(pb[3] - pa[3] - meas[3])])


def robust_weights(white: np.ndarray, closure: np.ndarray, kernel: float) -> np.ndarray:
    """Per link, the IRLS weight of the Cauchy kernel on its whitened squared norm (1 for odometry)."""
    if kernel <= 0:
        return np.ones(white.shape[1])
    s = np.sum(white * white, axis=0)
    return np.where(closure, 1.0 / (1.0 + s / (kernel * kernel)), 1.0)


def _normal_equations(pose: np.ndarray, lf: np.ndarray, lt: np.ndarray, r: np.ndarray, w: np.ndarray,
                      prior: float) -> tuple[object, np.ndarray]:
    """The sparse ``H = J^T W J`` (+ node 0's prior) and ``g = J^T W r`` over unknowns ``4 node + axis``."""
    from scipy import sparse

    n = pose.shape[1]
    k = len(lf)
    pa, pb = np.take(pose, lf, axis=1), np.take(pose, lt, axis=1)
    c, s = np.cos(pa[3]), np.sin(pa[3])
    dx, dy = pb[0] - pa[0], pb[1] - pa[1]
    ia, ib = 4 * lf, 4 * lt
    one = np.ones(k)
    # Rows 4k + (0: r_x, 1: r_y, 2: r_z, 3: r_yaw); columns and values of each nonzero.
    rows = np.concatenate([np.repeat(0, 5 * k).reshape(5, k), np.repeat(1, 5 * k).reshape(5, k),
                           np.full((2, k), 2), np.full((2, k), 3)]) + 4 * np.arange(k)
    cols = np.concatenate([np.stack([ia, ia + 1, ia + 3, ib, ib + 1]), np.stack([ia, ia + 1, ia + 3, ib, ib + 1]),
                           np.stack([ia + 2, ib + 2]), np.stack([ia + 3, ib + 3])])
    vals = np.concatenate([np.stack([-c, -s, -s * dx + c * dy, c, s]), np.stack([s, -c, -c * dx - s * dy, -s, c]),
                           np.stack([-one, one]), np.stack([-one, one])])
    jac = sparse.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(4 * k, 4 * n))
    wd = sparse.diags(w.T.ravel())
    h = (jac.T @ wd @ jac).tocsc()
    g = jac.T @ (w.T.ravel() * r.T.ravel())
    h = h + sparse.csc_matrix((np.full(4, prior), (np.arange(4), np.arange(4))), shape=(4 * n, 4 * n))
    return h, g


def optimise(pose: np.ndarray, lf: np.ndarray, lt: np.ndarray, geom: np.ndarray, closure: np.ndarray,
             noise: LinkNoise, *, iterations: int = 10, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray, int]:
    """Gauss-Newton with IRLS (module docstring) from ``pose`` (4, n), which is not modified.

    Returns the solved poses, each link's final kernel weight (closures near 0 were rejected by the
    kernel) and the iterations taken; stops when no node moves more than ``tol`` (VO units, radians).
    """
    from scipy.sparse.linalg import spsolve

    x = np.array(pose, dtype=np.float64, copy=True)
    n = x.shape[1]
    if n < 2 or len(lf) == 0:
        return x, np.ones(len(lf)), 0
    meas = measurements(geom)
    info = 1.0 / np.square(link_sigmas(geom, closure, noise))
    x0 = x[:, 0].copy()
    weight = np.ones(len(lf))
    done = 0
    for it in range(1, iterations + 1):
        done = it
        r = residuals(x, lf, lt, meas)
        weight = robust_weights(r * np.sqrt(info), closure, noise.kernel)
        w = info * weight
        h, g = _normal_equations(x, lf, lt, r, w, prior=1e6 * float(np.max(info)))
        # Node 0's prior pulls it back to where it started (the residual of the prior is x - x0).
        g[:4] += 1e6 * float(np.max(info)) * (x[:, 0] - x0)
        step = spsolve(h, -g, permc_spec="COLAMD").reshape(n, 4).T
        # Backtracking: a Gauss-Newton step that raises the (weighted) cost is halved, up to 5 times, so a
        # start far from the optimum cannot make the solve diverge.
        cost = float(np.sum(w * r * r))
        for _ in range(6):
            trial = x + step
            trial[3] = _wrap(trial[3])
            rt = residuals(trial, lf, lt, meas)
            if float(np.sum(w * rt * rt)) <= cost:
                break
            step *= 0.5
        x = trial
        if float(np.max(np.abs(step))) <= tol:
            break
    r = residuals(x, lf, lt, meas)
    return x, robust_weights(r * np.sqrt(info), closure, noise.kernel), done
