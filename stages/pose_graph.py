"""Pose-graph optimisation of the experience map: nodes (x, y, z, yaw), links as relative-pose constraints.

The map's links (``stages.expmap_graph``: NeuroSLAM's ``(d_xy, d_z, heading, facing)``) are relative
poses measured in the from-node's frame: ``t = d_xy (cos heading, sin heading)``, ``dz = d_z``,
``dyaw = facing``. Link k from node a to node b has the residual

    r_xy = R(yaw_a)^T (p_b - p_a) - t,    r_z = z_b - z_a - dz,    r_yaw = wrap(yaw_b - yaw_a - dyaw)

and the map minimises ``sum_k rho_k(s_k)``, ``s_k = ||W_k^1/2 r_k||^2`` the whitened squared norm, with
diagonal weights from each link's noise model (``LinkNoise``: odometry drifts with the distance
travelled, a closure adds a place-recognition uncertainty). Odometric links are least squares
(``rho(s) = s``); loop-closure links carry a robust kernel of width c sigmas, so a closure whose residual
is many sigmas out stops bending the map (the robust alternative to switchable constraints; Agarwal et
al. 2013 show the two behave alike). Node 0 is held where it is, so the solution is unique (the map's
frame is the odometry's first pose).

Robustness in two kernels (the graduated idea of Yang et al. 2020, GNC, in two steps): first Cauchy,
``rho(s) = c^2 log(1 + s / c^2)``, which accepts a new closure whose residual is still large (its weight
``1 / (1 + s / c^2)`` decays slowly, so the solve pulls the map in step by step); then, from the Cauchy
optimum, Geman-McClure, ``rho(s) = c^2 s / (c^2 + s)``, whose influence redescends to zero
(``~ c^4 / e^3`` at ``e`` sigmas against Cauchy's ``c^2 / e``). Under Cauchy alone the rejected closures
still pull with ``c^2 / e`` each, and on a large map with weakly held long-range modes that pull moves
the map by metres (``benchmarks/expmap_speed.py``: 8.4 units RMSE under Cauchy at its optimum, 1.06 under
Geman-McClure, 1.06 with the outliers removed by hand).

Solver, each kernel in turn:

1. A linear start, yaw first (the LAGO idea, Carlone et al. 2014): with each link's kernel weight at the
   given poses, the yaws are the weighted least-squares fit of the links' facings (wrapped against the
   given poses), then x, y, z the weighted least-squares fit of the offsets the links predict from those
   yaws: sparse graph-Laplacian systems in n unknowns, two rounds (weights re-evaluated in between). For
   the second kernel only the positions are refitted (one round, the Cauchy optimum's yaws kept: a
   yaw-only refit there can throw a true closure out of Geman-McClure's basin, seen on carpark-twin s2).
   The start is kept only if it lowers the robust cost (an online map near its optimum may be better).
2. Levenberg-Marquardt on all of (x, y, yaw) jointly and z (its block of the normal equations is
   separate: no residual mixes z with the others), with the kernel's second-order term in the curvature
   (Triggs et al. 2000; clamped so each link's curvature along its residual stays >= 0): plain IRLS
   overstates the curvature of a link whose weight is changing and converges only linearly. A step is
   accepted when it lowers the robust cost, with the damping set by the ratio of actual to predicted
   reduction (raised when below 0.25, dropped when above 0.75; a half and a quarter step are tried before
   refactorising, since damping slows exactly the weakly held modes a large map moves along); the
   kernel is converged when an undamped step lowers the cost by less than ``ftol`` relative or moves no
   unknown more than ``tol``.

The normal equations are assembled from arrays over all links at once (per-link 3 x 3 blocks, no Python
loop over nodes or links), in a fill-reducing node order found once per solve (minimum degree on the
node graph, SuperLU's ``MMD_AT_PLUS_A``), and factorised by SuperLU in that order with diagonal pivots
(the matrices are symmetric positive definite). ``benchmarks/expmap_speed.py`` compares with GTSAM.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.expmap_graph import wrap_near

KERNELS = ("cauchy", "geman-mcclure")
# Relative cost reduction below which the first (Cauchy) kernel counts as converged: it only has to bring
# the map near the optimum for the second to start from; the last kernel uses optimise's ``ftol``.
_FIRST_FTOL = 1e-6


@dataclass(frozen=True)
class LinkNoise:
    """Standard deviations of a link's measurement; variances grow linearly with its length (odometry
    noise is a random walk in distance travelled)."""

    xy_per_sqrt_unit: float = 0.05
    """Horizontal translation noise, VO units per sqrt(VO unit) travelled."""

    xy_per_sqrt_rad: float = 0.0
    """Horizontal translation noise from turning, VO units per sqrt(radian) turned: a scanline VO reads the
    image's change as distance, and a turn changes the image more than a straight of the same length."""

    z_per_sqrt_unit: float = 0.05
    """Height noise, VO units per sqrt(VO unit) travelled."""

    yaw_per_sqrt_unit: float = 0.01
    """Yaw noise, radians per sqrt(VO unit) travelled (0.01: 0.57 degrees after one unit)."""

    yaw_per_sqrt_rad: float = 0.1
    """Yaw noise from turning, radians per sqrt(radian) turned: a VO's turn-rate gain error puts its yaw
    error into the turns, so the solve bends the map there rather than along the straights."""

    yaw_per_sqrt_climb: float = 0.0
    """Yaw noise from climbing, radians per sqrt(VO unit) of height change: a scanline VO's yaw drifts on
    ramps (the scene slides through the profile), so the solve turns the map there."""

    floor_units: float = 0.1
    """Length added to every link's before scaling, VO units, so a zero-length link keeps a finite weight."""

    closure_xy: float = 0.3
    """Extra horizontal noise of a loop-closure link (where the place match puts the pose), VO units."""

    closure_yaw: float = 0.05
    """Extra yaw noise of a loop-closure link, radians (3 degrees)."""

    kernel: float = 3.0
    """Robust kernel width on closure links, in whitened units (sigmas); <= 0: no kernel (least squares)."""

    redescend: bool = True
    """After converging under Cauchy, continue under Geman-McClure of the same width to convergence
    (module docstring); false: Cauchy alone."""


def measurements(geom: np.ndarray) -> np.ndarray:
    """(4, k) local dx, dy, dz, dyaw of links stored as (d_xy, d_z, heading, facing)."""
    return np.stack([geom[0] * np.cos(geom[2]), geom[0] * np.sin(geom[2]), geom[1], geom[3]])


def link_sigmas(geom: np.ndarray, closure: np.ndarray, noise: LinkNoise) -> np.ndarray:
    """(4, k) standard deviations of each link's (x, y, z, yaw) residual."""
    length = np.sqrt(geom[0] ** 2 + geom[1] ** 2) + noise.floor_units
    root = np.sqrt(length)
    sx = np.sqrt(np.square(noise.xy_per_sqrt_unit) * length + np.square(noise.xy_per_sqrt_rad) * np.abs(geom[3]))
    sz = noise.z_per_sqrt_unit * root
    syaw = np.sqrt(np.square(noise.yaw_per_sqrt_unit) * length + np.square(noise.yaw_per_sqrt_rad) * np.abs(geom[3])
                   + np.square(noise.yaw_per_sqrt_climb) * np.abs(geom[1]))
    sx = np.where(closure, np.hypot(sx, noise.closure_xy), sx)
    syaw = np.where(closure, np.hypot(syaw, noise.closure_yaw), syaw)
    return np.stack([sx, sx, sz, syaw])


def residuals(pose: np.ndarray, lf: np.ndarray, lt: np.ndarray, meas: np.ndarray) -> np.ndarray:
    """(4, k) residuals of every link (module docstring) for node poses ``pose`` (4, n)."""
    pa, pb = np.take(pose, lf, axis=1), np.take(pose, lt, axis=1)
    c, s = np.cos(pa[3]), np.sin(pa[3])
    dx, dy = pb[0] - pa[0], pb[1] - pa[1]
    return np.stack([c * dx + s * dy - meas[0], -s * dx + c * dy - meas[1], pb[2] - pa[2] - meas[2],
                     wrap_near(pb[3] - pa[3] - meas[3])])


def kernel_terms(s: np.ndarray, closure: np.ndarray, width: float, kind: str
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per link, ``rho(s)``, ``rho'(s)`` (the IRLS weight) and ``rho''(s)`` of the whitened squared norm s:
    the kernel ``kind`` (``KERNELS``) of width ``width`` sigmas on closures, least squares elsewhere and
    everywhere when ``width <= 0``."""
    if width <= 0:
        return s, np.ones_like(s), np.zeros_like(s)
    c2 = width * width
    if kind == "cauchy":
        q = 1.0 + s / c2
        r0, r1, r2 = c2 * np.log(q), 1.0 / q, -1.0 / (c2 * q * q)
    elif kind == "geman-mcclure":
        q = c2 + s
        r1 = np.square(c2 / q)
        r0, r2 = c2 * s / q, -2.0 * r1 / q
    else:
        raise ValueError(f"kernel must be one of {', '.join(KERNELS)}, got {kind!r}")
    return np.where(closure, r0, s), np.where(closure, r1, 1.0), np.where(closure, r2, 0.0)


def link_weights(pose: np.ndarray, lf: np.ndarray, lt: np.ndarray, geom: np.ndarray, closure: np.ndarray,
                 noise: LinkNoise) -> np.ndarray:
    """Each link's kernel weight ``rho'`` at poses ``pose`` (4, n) under the solve's last kernel (what
    ``optimise`` returns at its solution; closures near 0 are rejected there): for poses solved some
    other way, such as the map's nodes placed by the frame-resolution solve."""
    lf, lt = np.asarray(lf, dtype=np.int64), np.asarray(lt, dtype=np.int64)
    u = residuals(np.asarray(pose, dtype=np.float64), lf, lt, measurements(geom)) / link_sigmas(geom, closure, noise)
    kind = KERNELS[-1] if noise.redescend and noise.kernel > 0 else KERNELS[0]
    return kernel_terms(np.sum(u * u, axis=0), np.asarray(closure, dtype=bool), noise.kernel, kind)[1]


class _Problem:
    """One solve's fixed data: measurements, weights, the node order and the sparse patterns."""

    def __init__(self, n: int, lf: np.ndarray, lt: np.ndarray, geom: np.ndarray, closure: np.ndarray,
                 noise: LinkNoise) -> None:
        from scipy import sparse

        self.n, self.k = n, len(lf)
        self.lf, self.lt, self.closure = lf, lt, closure
        self.meas = measurements(geom)
        self.info = 1.0 / np.square(link_sigmas(geom, closure, noise))
        self.root = np.sqrt(self.info)
        # Fill-reducing order of the nodes, from the node graph's structure alone (the same every
        # iteration); ``rank[i]`` is node i's place in it. Node 0 is held: its rows and columns are dropped.
        one = np.ones(self.k)
        adj = sparse.coo_matrix((one, (lf, lt)), shape=(n, n))
        adj = adj + adj.T
        # The unit-weight Laplacian plus the identity: the pattern of every system below, and positive definite.
        pattern = (sparse.diags(np.asarray(adj.sum(axis=1)).ravel() + 1.0) - adj).tocsc()
        self.rank = _lu(pattern, order=True).perm_c
        ra, rb = self.rank[lf], self.rank[lt]
        self.ra, self.rb = ra, rb
        # Scalar (n x n) Laplacian pattern: entries aa, ab, ba, bb of every link.
        rows, cols = np.r_[ra, ra, rb, rb], np.r_[ra, rb, ra, rb]
        self.scalar = _Assembly(rows, cols, (rows != self.rank[0]) & (cols != self.rank[0]), n)
        # (x, y, yaw) pattern: 3 x 3 blocks aa, ab, ba, bb of every link.
        ia = (3 * ra[:, None] + np.arange(3)).astype(np.int32)
        ib = (3 * rb[:, None] + np.arange(3)).astype(np.int32)
        self.ia, self.ib = ia, ib
        rows3, cols3 = [], []
        for i, j in ((ia, ia), (ia, ib), (ib, ia), (ib, ib)):
            rows3.append(np.broadcast_to(i[:, :, None], (self.k, 3, 3)).ravel())
            cols3.append(np.broadcast_to(j[:, None, :], (self.k, 3, 3)).ravel())
        r3, c3 = np.concatenate(rows3), np.concatenate(cols3)
        del rows3, cols3
        held = 3 * self.rank[0]
        keep3 = ((r3 < held) | (r3 >= held + 3)) & ((c3 < held) | (c3 >= held + 3))
        self.block = _Assembly(r3, c3, keep3, 3 * n)
        del r3, c3

    def evaluate(self, x: np.ndarray, width: float, kind: str) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """Robust cost, whitened residuals (4, k), rho' and rho'' at poses ``x``."""
        u = residuals(x, self.lf, self.lt, self.meas) * self.root
        r0, r1, r2 = kernel_terms(np.sum(u * u, axis=0), self.closure, width, kind)
        return float(np.sum(r0)), u, r1, r2

    def laplacian_data(self, w: np.ndarray) -> np.ndarray:
        """The data of the n x n weighted graph Laplacian (link weights ``w``) in node order (the pattern
        of ``scalar``), node 0 held (identity row)."""
        data = self.scalar.data(np.r_[w, -w, -w, w])
        data[self.scalar.diag[self.rank[0]]] += 1.0
        return data

    def laplacian(self, w: np.ndarray) -> object:
        return self.scalar.matrix(self.laplacian_data(w))

    def incidence(self, v: np.ndarray) -> np.ndarray:
        """Per node (in node order), the sum of ``v`` over its links as to-node minus as from-node; 0 at node 0."""
        out = np.bincount(self.rb, v, self.n) - np.bincount(self.ra, v, self.n)
        out[self.rank[0]] = 0.0
        return out


class _Assembly:
    """Sums values given per (row, col) entry, duplicates included, straight into the data of a CSC
    matrix of a fixed pattern (every diagonal entry included): the pattern and each entry's slot are found
    once per solve, and an iteration then costs one ``bincount`` (scipy's COO route re-sorts and copies
    the indices every time). The solve runs after every accepted closure, so its working set matters."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, keep: np.ndarray, size: int) -> None:
        # rows, cols: of every value the caller will pass; keep: which of them belong in the matrix.
        kept = int(np.count_nonzero(keep))
        diagonal = np.arange(size, dtype=np.int32)
        r = np.concatenate([rows[keep].astype(np.int32), diagonal])
        c = np.concatenate([cols[keep].astype(np.int32), diagonal])
        order = np.lexsort((r, c))
        rs, cs = r[order], c[order]
        del r, c
        first = np.ones(len(rs), dtype=bool)
        first[1:] = (rs[1:] != rs[:-1]) | (cs[1:] != cs[:-1])
        slot = np.empty(len(rs), dtype=np.int32)
        slot[order] = np.cumsum(first, dtype=np.int32) - 1
        del order
        self.nnz = int(np.count_nonzero(first))
        self.pos = np.full(len(rows), self.nnz, dtype=np.intp)  # dropped values land in a spare slot
        self.pos[keep] = slot[:kept]
        self.diag = slot[kept:]
        starts = np.flatnonzero(first)
        self.indices = rs[starts].astype(np.int32)
        self.indptr = np.searchsorted(cs[starts], np.arange(size + 1)).astype(np.int32)
        self.size = size

    def data(self, vals: np.ndarray) -> np.ndarray:
        return np.bincount(self.pos, weights=vals, minlength=self.nnz + 1)[: self.nnz]

    def matrix(self, data: np.ndarray) -> object:
        from scipy import sparse

        return sparse.csc_matrix((data, self.indices, self.indptr), shape=(self.size, self.size))


def _lu(a: object, order: bool = False) -> object:
    """SuperLU of a symmetric positive definite matrix: diagonal pivots, in the given order (or, with
    ``order``, a minimum-degree one, whose ``perm_c`` the caller reuses)."""
    from scipy.sparse.linalg import splu

    return splu(a, permc_spec="MMD_AT_PLUS_A" if order else "NATURAL", diag_pivot_thresh=0.0,
                options={"SymmetricMode": True})


def _linear_start(p: _Problem, x: np.ndarray, width: float, kind: str, rounds: int = 2,
                  yaw: bool = True) -> np.ndarray:
    """Yaw first (unless ``yaw`` is false), then positions (module docstring, step 1), from the kernel
    weights at ``x``."""
    for _ in range(rounds):
        _f, u, w, _r2 = p.evaluate(x, width, kind)
        x = x.copy()
        if yaw:
            e = u[3] / p.root[3]  # the wrapped yaw residuals at x
            wy = w * p.info[3]
            delta = _lu(p.laplacian(wy)).solve(-p.incidence(wy * e))
            x[3] = wrap_near(x[3] + delta[p.rank])
        ang = np.take(x[3], p.lf)
        c, s = np.cos(ang), np.sin(ang)
        off = np.stack([c * p.meas[0] - s * p.meas[1], s * p.meas[0] + c * p.meas[1]])
        wxy, wz = w * p.info[0], w * p.info[2]
        # Solve for the change from x (node 0 held at its place): rhs is the weighted misfit of the offsets.
        d = np.take(x[:3], p.lt, axis=1) - np.take(x[:3], p.lf, axis=1)
        mis = np.stack([off[0] - d[0], off[1] - d[1], p.meas[2] - d[2]])
        lu_xy = _lu(p.laplacian(wxy))
        for axis in (0, 1):
            x[axis] += lu_xy.solve(p.incidence(wxy * mis[axis]))[p.rank]
        x[2] += _lu(p.laplacian(wz)).solve(p.incidence(wz * mis[2]))[p.rank]
    return x


def _levenberg_marquardt(p: _Problem, x: np.ndarray, width: float, kind: str, iterations: int, tol: float,
                         ftol: float) -> tuple[np.ndarray, int]:
    """Module docstring, step 2; returns the poses and the iterations taken."""

    n, k = p.n, p.k
    f, u, r1, r2 = p.evaluate(x, width, kind)
    lam = 0.0
    sel = [0, 1, 3]
    eye = np.eye(3)
    done = 0
    for it in range(1, iterations + 1):
        done = it
        pa, pb = np.take(x, p.lf, axis=1), np.take(x, p.lt, axis=1)
        c, s = np.cos(pa[3]), np.sin(pa[3])
        dx, dy = pb[0] - pa[0], pb[1] - pa[1]
        # Whitened Jacobians of (r_x, r_y, r_yaw) by (x, y, yaw) of the from- and to-node, (k, 3, 3),
        # filled in place: the map's solve runs after every accepted closure, so its working set is kept
        # small (a 20,000-frame run's peak memory is these temporaries).
        root3 = p.root[sel].T
        ja, jb = np.zeros((k, 3, 3)), np.zeros((k, 3, 3))
        ja[:, 0, 0], ja[:, 0, 1], ja[:, 0, 2] = -c, -s, c * dy - s * dx
        ja[:, 1, 0], ja[:, 1, 1], ja[:, 1, 2] = s, -c, -c * dx - s * dy
        ja[:, 2, 2] = -1.0
        jb[:, 0, 0], jb[:, 0, 1] = c, s
        jb[:, 1, 0], jb[:, 1, 1] = -s, c
        jb[:, 2, 2] = 1.0
        ja *= root3[:, :, None]
        jb *= root3[:, :, None]
        u3 = u[sel].T
        # Curvature of rho(|u|^2)/2 in whitened units: rho' I + 2 rho'' u u^T, the second term clamped so
        # no link's curvature along its residual is negative (Triggs' correction; IRLS drops it).
        norm3 = np.sum(u3 * u3, axis=1)
        coef = np.maximum(2.0 * r2, -r1 / np.maximum(norm3, 1e-300))
        curv = u3[:, :, None] * u3[:, None, :]
        curv *= coef[:, None, None]
        curv += r1[:, None, None] * eye
        vals = np.empty((4, k, 3, 3))
        jat, jbt = ja.transpose(0, 2, 1), jb.transpose(0, 2, 1)
        ca = curv @ ja
        np.matmul(jat, ca, out=vals[0])
        np.matmul(curv, jb, out=ca)
        np.matmul(jat, ca, out=vals[1])
        vals[2] = vals[1].transpose(0, 2, 1)  # ba is ab transposed (exactly: the system stays symmetric)
        np.matmul(jbt, ca, out=vals[3])
        del ca, curv
        hdata = p.block.data(vals.reshape(-1))
        del vals
        gl = r1[:, None] * u3
        g = (np.bincount(p.ia.ravel(), np.einsum("kij,ki->kj", ja, gl).ravel(), 3 * n)
             + np.bincount(p.ib.ravel(), np.einsum("kij,ki->kj", jb, gl).ravel(), 3 * n))
        held = 3 * p.rank[0]
        g[held:held + 3] = 0.0
        hdata[p.block.diag[held:held + 3]] += 1.0
        h = p.block.matrix(hdata)
        # z: its own block (r_z depends on z alone), the same clamped curvature.
        az = np.maximum(r1 + 2.0 * r2 * u[2] * u[2], 0.0) * p.info[2]
        hzdata = p.laplacian_data(az)
        hz = p.scalar.matrix(hzdata)
        gz = p.incidence(r1 * p.root[2] * u[2])
        diag = np.maximum(hdata[p.block.diag], 1e-12)
        diagz = np.maximum(hzdata[p.scalar.diag], 1e-12)
        while True:
            try:
                damped, dampedz = hdata.copy(), hzdata.copy()
                damped[p.block.diag] += lam * diag
                dampedz[p.scalar.diag] += lam * diagz
                step = -_lu(p.block.matrix(damped)).solve(g)
                stepz = -_lu(p.scalar.matrix(dampedz)).solve(gz)
                del damped, dampedz
            except RuntimeError:  # singular without damping (a node held by nothing): damp and retry
                lam = max(4.0 * lam, 1e-6)
                continue
            gd = g @ step + gz @ stepz
            dhd = step @ (h @ step) + stepz @ (hz @ stepz)
            move = step.reshape(n, 3)[p.rank]
            # The full step, then (a cheaper retry than refactorising) half and a quarter of it; the model
            # is of half the cost (g and h are of rho / 2).
            for scale in (1.0, 0.5, 0.25):
                trial = x.copy()
                trial[0] += scale * move[:, 0]
                trial[1] += scale * move[:, 1]
                trial[2] += scale * stepz[p.rank]
                trial[3] = wrap_near(trial[3] + scale * move[:, 2])
                ft, ut, r1t, r2t = p.evaluate(trial, width, kind)
                predicted = -(scale * gd + 0.5 * scale * scale * dhd)
                ratio = 0.5 * (f - ft) / predicted if predicted > 0 else (1.0 if ft < f else -1.0)
                if ratio > 1e-3:
                    break
            if ratio > 1e-3:
                if scale == 1.0 and ratio > 0.75:
                    lam = 0.0 if lam < 1e-9 else lam / 10.0
                elif scale == 1.0 and ratio < 0.25:
                    lam = max(4.0 * lam, 1e-6)
                break
            lam = max(4.0 * lam, 1e-6)
            if lam > 1e10:  # no step lowers the cost: converged to the precision of the arithmetic
                return x, done
        largest = scale * max(float(np.max(np.abs(move))), float(np.max(np.abs(stepz))))
        gain = f - ft
        x, f, u, r1, r2 = trial, ft, ut, r1t, r2t
        # Converged: an undamped (or barely damped) step that no longer changes the cost or the poses.
        if lam <= 1e-6 and (gain <= ftol * abs(f) or largest <= tol):
            break
    return x, done


def optimise(pose: np.ndarray, lf: np.ndarray, lt: np.ndarray, geom: np.ndarray, closure: np.ndarray,
             noise: LinkNoise, *, iterations: int = 10, tol: float = 1e-6, ftol: float = 1e-10
             ) -> tuple[np.ndarray, np.ndarray, int]:
    """The robust pose-graph solve (module docstring) from ``pose`` (4, n), which is not modified.

    ``iterations`` caps the Levenberg-Marquardt iterations of each kernel; a kernel stops when an accepted
    step lowers the cost by less than ``ftol`` relative (the first kernel: 1e-6) or moves no unknown more
    than ``tol`` (VO units, radians). Returns the solved poses, each link's final kernel weight
    ``rho'`` (closures near 0 were rejected) and the iterations taken in all.
    """
    x = np.array(pose, dtype=np.float64, copy=True)
    n = x.shape[1]
    lf, lt = np.asarray(lf, dtype=np.int64), np.asarray(lt, dtype=np.int64)
    if n < 2 or len(lf) == 0:
        return x, np.ones(len(lf)), 0
    p = _Problem(n, lf, lt, geom, closure, noise)
    kinds = ["cauchy", "geman-mcclure"] if noise.redescend and noise.kernel > 0 else ["cauchy"]
    done = 0
    for i, kind in enumerate(kinds):
        last = i == len(kinds) - 1
        # The linear start is kept only where it lowers the robust cost (a map already near its optimum, as
        # in the online solves, may be better than the decoupled fit).
        try:
            lin = _linear_start(p, x, noise.kernel, kind, rounds=2 if i == 0 else 1, yaw=i == 0)
        except RuntimeError:  # a Laplacian without a path to node 0 (a part of the graph held by nothing)
            lin = x
        if p.evaluate(lin, noise.kernel, kind)[0] < p.evaluate(x, noise.kernel, kind)[0]:
            x = lin
        x, it = _levenberg_marquardt(p, x, noise.kernel, kind, iterations, tol, ftol if last else _FIRST_FTOL)
        done += it
    _f, _u, weight, _r2 = p.evaluate(x, noise.kernel, kinds[-1])
    return x, weight, done
