"""The CANN teacher: BrainPy's 1D continuous attractor network (Wu, Hamaguchi & Amari 2008) and its
separable 3D torus extension, in plain numpy.

The model (BrainPy example ``attractors/Wu_2008_CANN``, the paper's eq. 3-6 with the plain sums BrainPy
uses, i.e. no explicit rho, and eq. 5 with the square)::

    tau du_i/dt = -u_i + sum_j J_ij r_j + I_i
    r_i  = u_i^2 / (1 + k sum_j u_j^2)
    J_ij = J0 / (sqrt(2 pi) a) * exp(-0.5 * (dist(x_i - x_j) / a)^2)
    I_i  = A * exp(-0.25 * (dist(x_i - z) / a)^2)                  (``stimulus(z)``)
    dist(d) = remainder(d, z_range), minus z_range where > z_range / 2

integrated with one explicit Euler step per input sample (dt = 0.1, BrainPy's default, tau = 1). The
grid is BrainPy's ``linspace(z_min, z_max, num)`` with the endpoint, so for num = 37 the neurons sit at
-180, -170, ..., 180 degrees and the +-pi neuron is doubled. ``endpoint=False`` (not in BrainPy) gives
the even ring ``linspace(z_min, z_max, num, endpoint=False)`` with spacing z_range / num and no doubled
neuron; there the distance wrap, the kernel and the population-vector decode are exactly rotation
invariant.

Time convention (BrainPy ``DSRunner(inputs=('input', Iext, 'iter'), monitors=['u'])``): at step t the
input Iext[t] is added to the (zeroed) input variable, one Euler step is taken with it, and u after that
step is recorded. So ``run`` returns U[t] = u after the step driven by positions[t].

At the defaults the network is input-driven: with input on the peak U is ~10.28 of which the recurrent
term supplies ~0.28, so it behaves like the leaky integrator u <- 0.9 u + 0.1 I (tau = 10 steps). See
``../shared/reference/cann-teacher.md`` (beside the repo) for the measured behaviour.

Threads: the matrices here are small (37 x 37 against 37 x 1369 at most), and OpenBLAS's second thread only
costs: on this 2-core box with another process busy, the 3D step took 28 ms instead of 1 ms with two BLAS
threads. ``run`` therefore limits numpy's OpenBLAS to ``blas_threads`` (default 1) threads while it runs
(``limit_blas_threads``, through ctypes; a no-op where the library is not found). Parallelise over
processes instead.
"""

from __future__ import annotations

import contextlib
import dataclasses
import ctypes
import math
import re
from collections.abc import Mapping

import numpy as np

__all__ = ["CANN1D", "CANN3D", "TEACHERS", "TeacherParams", "limit_blas_threads", "ring_encode", "teacher_params",
           "wrap_angle"]

TWO_PI = 2.0 * np.pi

_BLAS_API = (("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
             ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
             ("openblas_get_num_threads", "openblas_set_num_threads"))
_blas_handles: list | None = None


def _openblas_handles() -> list:
    """(get, set) thread-count functions of every OpenBLAS loaded in this process (Linux: /proc/self/maps)."""
    global _blas_handles
    if _blas_handles is None:
        found = []
        try:
            with open("/proc/self/maps") as f:
                paths = sorted(set(re.findall(r"(/\S*openblas\S*\.so\S*)", f.read())))
        except OSError:
            paths = []
        for path in paths:
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                continue
            for get_name, set_name in _BLAS_API:
                if hasattr(lib, get_name) and hasattr(lib, set_name):
                    get, set_ = getattr(lib, get_name), getattr(lib, set_name)
                    get.restype, get.argtypes = ctypes.c_int, []
                    set_.restype, set_.argtypes = None, [ctypes.c_int]
                    found.append((get, set_))
                    break
        _blas_handles = found
    return _blas_handles


@contextlib.contextmanager
def limit_blas_threads(n: int | None = 1):
    """Limit numpy's OpenBLAS to n threads inside the block, restoring the previous count after (n = None:
    leave it). Process-wide while active; a no-op where no OpenBLAS is found."""
    if n is None:
        yield
        return
    handles = _openblas_handles()
    before = [get() for get, _ in handles]
    try:
        for _, set_ in handles:
            set_(int(n))
        yield
    finally:
        for (_, set_), k in zip(handles, before):
            set_(k)


def wrap_angle(theta):
    """Wrap angles (radians, any real, any shape) to [-pi, pi). Returns float64 (a float for a scalar).

    The project's one angle wrap (the cell stages, sequences, odometry and fidelity use it)."""
    if isinstance(theta, (float, int)):
        # scalar fast path (a cell stage wraps a few angles a frame): the same value as the array path
        w = math.fmod(float(theta) + math.pi, TWO_PI)
        if w < 0.0:
            w += TWO_PI
        w -= math.pi
        return w - TWO_PI if w >= math.pi else w
    t = np.asarray(theta, dtype=np.float64)
    w = np.remainder(t + np.pi, TWO_PI) - np.pi
    # remainder(-tiny, 2 pi) rounds to 2 pi, which would give +pi: fold it back.
    w = np.where(w >= np.pi, w - TWO_PI, w)
    return w if w.ndim else float(w)


def ring_encode(theta, num: int = 37) -> np.ndarray:
    """Eq. 1-2 (one-hot plus linear interpolation) on the BrainPy grid ``linspace(-pi, pi, num)``.

    theta (radians, any real, shape (...)) is wrapped to [-pi, pi); C = (theta + pi) / (2 pi) * (num - 1)
    (num - 1 intervals between neurons); the output (..., num) float64 has 1 - frac(C) at floor(C) and
    frac(C) at floor(C) + 1. Index num - 1 is the doubled +pi neuron, so an angle just below pi puts its
    weight on the last neuron, and -pi itself is neuron 0. Each row sums to 1.
    """
    if num < 2:
        raise ValueError(f"ring_encode: num must be >= 2, got {num}")
    t = np.asarray(theta, dtype=np.float64)
    if t.size <= 8:
        # A cell stage's frame (2-3 angles): scalar arithmetic, the same values as the array path below,
        # at a tenth of its cost (the array path's ~15 numpy calls dominated a learned cell's frame).
        out = np.zeros(t.shape + (num,), dtype=np.float64)
        flat = out.reshape(-1, num)
        for row, value in enumerate(t.ravel().tolist()):
            c = (wrap_angle(value) + np.pi) / TWO_PI * (num - 1)
            lo = math.floor(c)
            frac = c - lo
            if lo >= num - 1:
                lo, frac = num - 2, 1.0
            flat[row, lo] = 1.0 - frac
            flat[row, lo + 1] = frac
        return out
    w = np.asarray(wrap_angle(t), dtype=np.float64)
    c = (w + np.pi) / TWO_PI * (num - 1)
    i0 = np.floor(c)
    frac = c - i0
    i0 = i0.astype(np.intp)
    # guard against c rounding up to num - 1 exactly (theta a hair below pi)
    over = i0 >= num - 1
    i0 = np.where(over, num - 2, i0)
    frac = np.where(over, 1.0, frac)
    out = np.zeros(w.shape + (num,), dtype=np.float64)
    # Flat fancy indexing: put_along_axis cost ~25 us a call, most of a learned cell's frame budget.
    flat = out.reshape(-1, num)
    rows = np.arange(flat.shape[0])
    lo = i0.ravel()
    flat[rows, lo] = (1.0 - frac).ravel()
    flat[rows, lo + 1] = frac.ravel()
    return out


class _Grid:
    """Shared parameters, grid and wrapped distance of the 1D and 3D networks."""

    def __init__(self, num, tau, k, a, A, J0, z_min, z_max, dt, dtype, endpoint, blas_threads,
                 rho_norm=False, rho_rec=False, decode_drop_last=False):
        if int(num) != num or num < 2:
            raise ValueError(f"num must be an integer >= 2, got {num}")
        if not z_max > z_min:
            raise ValueError(f"z_max ({z_max}) must be greater than z_min ({z_min})")
        self.num = int(num)
        self.tau = float(tau)
        self.k = float(k)
        self.a = float(a)
        self.A = float(A)
        self.J0 = float(J0)
        self.z_min = float(z_min)
        self.z_max = float(z_max)
        self.z_range = self.z_max - self.z_min
        self.dt = float(dt)
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"dtype must be float32 or float64, got {self.dtype}")
        self.endpoint = bool(endpoint)
        self.blas_threads = blas_threads
        # The grid is kept in float64 whatever dtype is (the decode uses it); the network arrays are cast.
        self.x = np.linspace(self.z_min, self.z_max, self.num, endpoint=self.endpoint)
        # BrainPy's example defines these but never uses them in the dynamics; the authors' teacher (the
        # ``paper`` preset) uses rho in the normalisation (r = u^2 / (1 + k rho sum u^2)) and, in 1D, in
        # the recurrence (Irec = rho J r): the paper's eq. 4 and 6 taken literally.
        self.rho = self.num / self.z_range
        self.dx = self.z_range / self.num
        self.rho_norm = bool(rho_norm)
        self.rho_rec = bool(rho_rec)
        self.k_eff = self.k * (self.rho if self.rho_norm else 1.0)
        # Decode weights: the authors decode over linspace(-pi, pi, N) without its last (duplicate) neuron.
        self.decode_drop_last = bool(decode_drop_last)
        w = np.ones(self.num)
        if self.decode_drop_last:
            w[-1] = 0.0
        self.decode_weights = w
        self._sin_x = np.sin(self.x) * w
        self._cos_x = np.cos(self.x) * w

    def dist(self, d):
        """BrainPy's wrapped distance: remainder(d, z_range), minus z_range where it exceeds z_range / 2."""
        d = np.remainder(d, self.z_range)
        return np.where(d > 0.5 * self.z_range, d - self.z_range, d)

    def _kernel(self) -> np.ndarray:
        """exp(-0.5 (dist(x_i - x_j) / a)^2), float64, num x num (d_ij = x_i - x_j as BrainPy's make_conn)."""
        d = self.dist(self.x[:, None] - self.x[None, :])
        return np.exp(-0.5 * np.square(d / self.a))

    def _gauss_in(self, pos) -> np.ndarray:
        """exp(-0.25 (dist(x - pos) / a)^2) in float64, pos (...,) -> (..., num).

        Deviation (rounding level, measured <= 1e-15): rather than BrainPy's remainder on every
        (position, neuron) pair, pos is first wrapped into [z_min, z_min + z_range), so d = x - pos lies in
        (-z_range, z_range] and |dist(d)| = min(|d|, z_range - |d|); only the square is used. 3x faster:
        the per-element remainder dominated the cost of a batch run.
        """
        R = self.z_range
        pw = self.z_min + np.remainder(np.asarray(pos, dtype=np.float64) - self.z_min, R)
        d = self.x - pw[..., None]
        np.abs(d, out=d)
        np.minimum(d, R - d, out=d)
        d /= self.a
        np.square(d, out=d)
        d *= -0.25
        return np.exp(d, out=d)

    def _decode_pair(self, S) -> tuple[np.ndarray, np.ndarray]:
        S = np.asarray(S)
        if S.shape[-1] != self.num:
            raise ValueError(f"the last axis must have {self.num} neurons, got shape {S.shape}")
        return S @ self._sin_x, S @ self._cos_x


class CANN1D(_Grid):
    """BrainPy's CANN1D (Wu_2008_CANN example), Euler-integrated, batched over leading axes.

    Parameters (BrainPy's names and defaults): ``num`` neurons; ``tau`` synaptic time constant;
    ``k`` global inhibition strength; ``a`` connection half-width (rad); ``A`` input amplitude; ``J0``
    connection strength; ``z_min``/``z_max`` the feature range; ``dt`` the Euler step (``bm.get_dt()``
    default 0.1); ``dtype`` float64 or float32 (JAX's default, as the BrainPy reference traces).
    ``endpoint`` is an addition: True (BrainPy) puts neurons at both z_min and z_max; False gives the
    even ring. ``blas_threads``: OpenBLAS threads while ``run``/``step`` compute (None = leave as is).

    Attributes: ``x`` preferred positions (float64, (num,)), ``conn_mat`` J (dtype, (num, num)),
    ``rho``/``dx`` (defined as in BrainPy, unused), and the parameters.
    """

    def __init__(self, num: int, tau: float = 1.0, k: float = 8.1, a: float = 0.5, A: float = 10.0,
                 J0: float = 4.0, z_min: float = -np.pi, z_max: float = np.pi, dt: float = 0.1,
                 dtype=np.float64, endpoint: bool = True, blas_threads: int | None = 1,
                 rho_norm: bool = False, rho_rec: bool = False, decode_drop_last: bool = False):
        super().__init__(num, tau, k, a, A, J0, z_min, z_max, dt, dtype, endpoint, blas_threads,
                         rho_norm, rho_rec, decode_drop_last)
        # BrainPy make_conn: J0 * exp(-0.5 * square(d / a)) / (sqrt(2 pi) * a), in float64 then cast; the
        # authors' 1D recurrence multiplies J r by rho, folded into the matrix here (rounding-level change).
        c = self.J0 / (np.sqrt(2.0 * np.pi) * self.a) * (self.rho if self.rho_rec else 1.0)
        self.conn_mat = (c * self._kernel()).astype(self.dtype)
        self._conn_T64 = np.ascontiguousarray(self.conn_mat.T, dtype=np.float64)

    # -- input ---------------------------------------------------------------------------------------
    def stimulus(self, pos) -> np.ndarray:
        """BrainPy's get_stimulus_by_pos: A * exp(-0.25 * (dist(x - pos) / a)^2); pos (...,) -> (..., num)."""
        return (self.A * self._gauss_in(pos)).astype(self.dtype)

    def init_state(self, batch: int | None = None) -> np.ndarray:
        """Zeros of shape (num,) or (batch, num) in the model dtype (BrainPy's initial u)."""
        shape = (self.num,) if batch is None else (int(batch), self.num)
        return np.zeros(shape, dtype=self.dtype)

    # -- dynamics ------------------------------------------------------------------------------------
    def _workspace(self, B: int) -> dict:
        """Work buffers for a batch of B. The recurrent product always runs as a float64 GEMM with at least
        two rows: OpenBLAS takes a GEMV path for one row and, in float32, sums edge tiles of a GEMM in
        another order, so this is what makes a sequence's result independent of the batch it is run in
        (checked bit for bit in tests/test_cann.py). In float32 mode r is widened exactly and Irec rounded
        back, a rounding-level difference from a float32 dot."""
        n, Bp = self.num, max(B, 2)
        ws = {"r64": np.zeros((Bp, n)), "irec64": np.empty((Bp, n)), "s": np.empty((B, 1), self.dtype)}
        if self.dtype == np.float64:
            ws["r"], ws["irec"] = ws["r64"][:B], ws["irec64"][:B]
        else:
            ws["r"], ws["irec"] = np.empty((B, n), self.dtype), np.empty((B, n), self.dtype)
        return ws

    def _euler_inplace(self, u: np.ndarray, cur, ws: dict) -> None:
        """u (B, num) <- one Euler step with input currents cur (B, num) (None = no input), BrainPy's order."""
        r, s, irec = ws["r"], ws["s"], ws["irec"]
        dt = self.dtype.type
        B = u.shape[0]
        np.square(u, out=r)                                  # r1 = square(u)
        np.sum(r, axis=-1, keepdims=True, out=s)
        s *= dt(self.k_eff)
        s += dt(1.0)                                         # r2 = 1.0 + k (rho) * sum(r1)
        r /= s                                               # r = r1 / r2
        if self.dtype != np.float64:
            ws["r64"][:B] = r
        np.matmul(ws["r64"], self._conn_T64, out=ws["irec64"])   # Irec = dot(conn_mat, r), row by row
        if self.dtype != np.float64:
            irec[...] = ws["irec64"][:B]
        irec -= u                                            # -u + Irec  (== Irec - u exactly)
        if cur is not None:
            irec += cur                                      # + input
        if self.tau != 1.0:                                  # x / 1.0 == x, so skipping it is exact
            irec /= dt(self.tau)                             # du = (...) / tau
        irec *= dt(self.dt)                                  # du * dt
        u += irec                                            # u + du * dt

    def step(self, u, inputs) -> np.ndarray:
        """One Euler step in BrainPy's order of operations; u and inputs (..., num) -> new u (..., num).

        r1 = square(u); r2 = 1.0 + k * sum(r1); r = r1 / r2; Irec = dot(conn_mat, r);
        du = (-u + Irec + input) / tau; u + du * dt. The sum is over the last axis per batch item; for a
        batch Irec is r @ conn_mat.T (the same products, summed by BLAS). Bit-identical to ``run``.
        """
        u = np.asarray(u, dtype=self.dtype)
        shape = u.shape
        if shape[-1] != self.num:
            raise ValueError(f"u must have shape (..., {self.num}), got {shape}")
        v = np.array(u.reshape(-1, self.num))
        cur = np.broadcast_to(np.asarray(inputs, dtype=self.dtype), shape).reshape(-1, self.num)
        self._euler_inplace(v, cur, self._workspace(v.shape[0]))
        return v.reshape(shape)

    def run_currents(self, inputs, u0=None) -> np.ndarray:
        """Run on explicit input currents (..., T, num) -> U (..., T, num), U[t] = u after step t."""
        inputs = np.asarray(inputs, dtype=self.dtype)
        if inputs.ndim < 2 or inputs.shape[-1] != self.num:
            raise ValueError(f"inputs must have shape (..., T, {self.num}), got {inputs.shape}")
        lead, T = inputs.shape[:-2], inputs.shape[-2]
        It = inputs.reshape((-1, T, self.num)).transpose(1, 0, 2)
        return self._run_time_major(T, It.shape[1], lambda t0, t1: It[t0:t1], u0, lead)

    def _run_time_major(self, T: int, B: int, currents, u0, lead: tuple) -> np.ndarray:
        """currents(t0, t1) -> (t1 - t0, B, num) input currents; returns U (*lead, T, num). The currents are
        fetched in blocks of time steps so a long batch never materialises its whole input array."""
        u = np.zeros((B, self.num), self.dtype) if u0 is None else \
            np.array(np.broadcast_to(np.asarray(u0, self.dtype), lead + (self.num,))).reshape(B, self.num)
        out = np.empty((B, T, self.num), self.dtype)
        ws = self._workspace(B)
        block = max(1, (1 << 19) // (B * self.num))       # ~4 MB of float64 currents per block
        with limit_blas_threads(self.blas_threads):
            for t0 in range(0, T, block):
                t1 = min(T, t0 + block)
                It = currents(t0, t1)
                for t in range(t0, t1):
                    self._euler_inplace(u, It[t - t0], ws)
                    out[:, t] = u
        return out.reshape(lead + (T, self.num))

    def run(self, positions, input_on=None, u0=None) -> np.ndarray:
        """Drive the network with a stimulus at ``positions`` (radians, (T,) or (B, T), any (..., T)).

        ``input_on`` (bool, same shape; None = always on): where False that step has no input (zero
        current). ``u0`` initial state (num,) or (..., num), default zeros. Returns U after every step,
        (..., T, num) in the model dtype.
        """
        positions = np.asarray(positions, dtype=np.float64)
        if positions.ndim < 1:
            raise ValueError("positions must have at least one (time) axis")
        lead, T = positions.shape[:-1], positions.shape[-1]
        P = positions.reshape(-1, T).T                      # (T, B): the stimulus is built time-major
        off = None
        if input_on is not None:
            on = np.asarray(input_on, dtype=bool)
            if on.shape != positions.shape:
                raise ValueError(f"input_on has shape {on.shape}, positions {positions.shape}")
            off = ~on.reshape(-1, T).T

        def currents(t0: int, t1: int) -> np.ndarray:
            It = self.stimulus(P[t0:t1])
            if off is not None:
                It[off[t0:t1]] = 0.0
            return It

        return self._run_time_major(T, P.shape[1], currents, u0, lead)

    # -- decoding ------------------------------------------------------------------------------------
    def decode_terms(self, U) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 7's atan2 arguments over the last axis: (sum_i U_i sin x_i, sum_i U_i cos x_i).

        Uses the TRUE preferred positions x (BrainPy's linspace grid), not eq. 7's 2 pi p_i / N: eq. 7
        assumes an even ring, while BrainPy's grid has spacing 2 pi / (N - 1) with the +-pi neuron
        doubled, so decoding a BrainPy N = 37 state with 2 pi i / N literally gives errors up to 5 deg
        (mean 1.7 deg); with the true x the residual (from the doubled neuron) is up to 2.8 deg (mean
        0.95 deg), and 0 on the even ring (cann-teacher.md, section 1, item 4). U >= 0 always (inputs and
        J are >= 0, dt < tau), so eq. 7's [U]_+ is U.
        """
        return self._decode_pair(U)

    def decode(self, U) -> np.ndarray:
        """atan2 of ``decode_terms`` (radians, in (-pi, pi])."""
        s, c = self.decode_terms(U)
        th = np.arctan2(s, c)
        return np.where(th == -np.pi, np.pi, th)


class CANN3D(_Grid):
    """The num^3 torus CANN (BrainPy's 2D example extended to 3D), computed separably.

    J between neurons p = (x_i, y_j, z_l) and q is J0 / (sqrt(2 pi) a) * exp(-|d(p, q)|^2 / (2 a^2)) with
    d the per-axis wrapped (torus) distance and the 1D normalisation, and the inhibition is global:
    r = u^2 / (1 + k sum over ALL num^3 neurons of u^2). Because exp(-|d|^2 / 2a^2) is the product of the
    per-axis 1D kernels K, J = c K (x) K (x) K, so J r is three num x num matrix products, one along each
    axis (3 num^4 multiply-adds per item, never a dense num^3 x num^3 matrix). The input is
    A exp(-0.25 |d(p, z)|^2 / a^2) = A gx gy gz, the product of three per-axis Gaussians. Each axis uses
    the same grid as CANN1D (``x``; ``endpoint`` and ``blas_threads`` as there).

    Euler order as CANN1D: r1 = u^2; r2 = 1 + k sum r1; r = r1 / r2; Irec = J r; du = (-u + Irec + I) /
    tau; u + du dt. Deviations (rounding-level only): c is applied to r (r1 * (c / r2)) instead of inside
    J, the input is A gx gy gz rather than exp of the summed squares, and the three products are summed
    in a different order than a dense dot.
    """

    def __init__(self, num: int = 37, tau: float = 1.0, k: float = 8.1, a: float = 0.5, A: float = 10.0,
                 J0: float = 4.0, z_min: float = -np.pi, z_max: float = np.pi, dt: float = 0.1,
                 dtype=np.float64, endpoint: bool = True, blas_threads: int | None = 1,
                 rho_norm: bool = False, rho_rec: bool = False, decode_drop_last: bool = False):
        super().__init__(num, tau, k, a, A, J0, z_min, z_max, dt, dtype, endpoint, blas_threads,
                         rho_norm, rho_rec, decode_drop_last)
        self.c = self.J0 / (np.sqrt(2.0 * np.pi) * self.a) * (self.rho if self.rho_rec else 1.0)
        self.kernel = self._kernel().astype(self.dtype)   # K, the per-axis factor of J / c
        self._ones_n = np.ones((1, self.num), self.dtype)
        self._ones_nn = np.ones(self.num * self.num, self.dtype)
        # items per chunk in run(): as many as keep the five work arrays within ~2 MB (one L2)
        self.chunk = max(1, (2 << 20) // (5 * self.num ** 3 * self.dtype.itemsize))
        self._ws: dict = {}

    def init_state(self, batch: int | None = None) -> np.ndarray:
        """Zeros of shape (num, num, num) or (batch, num, num, num) in the model dtype."""
        n = self.num
        shape = (n, n, n) if batch is None else (int(batch), n, n, n)
        return np.zeros(shape, dtype=self.dtype)

    def dense_conn(self) -> np.ndarray:
        """The explicit num^3 x num^3 J (float64) from the Euclidean torus distance; for tests, small num only."""
        n = self.num
        if n > 12:
            raise ValueError(f"dense_conn is for tests (num <= 12); num = {n} would need {n ** 6} entries")
        g = np.stack(np.meshgrid(self.x, self.x, self.x, indexing="ij"), axis=-1).reshape(-1, 3)
        d = self.dist(g[:, None, :] - g[None, :, :])
        dd = np.sqrt(np.sum(np.square(d), axis=-1))
        return self.J0 * np.exp(-0.5 * np.square(dd / self.a)) / (np.sqrt(2.0 * np.pi) * self.a)

    def stimulus_axes(self, pos3) -> np.ndarray:
        """Per-axis input factors without A: (..., 3) -> (..., 3, num) with gx, gy, gz (float64)."""
        pos3 = np.asarray(pos3, dtype=np.float64)
        if pos3.shape[-1:] != (3,):
            raise ValueError(f"positions must have a last axis of 3, got {pos3.shape}")
        return self._gauss_in(pos3)

    def stimulus(self, pos3) -> np.ndarray:
        """The full input A gx gy gz, (..., 3) -> (..., num, num, num) in the model dtype."""
        g = self.stimulus_axes(pos3)
        gx, gy, gz = g[..., 0, :], g[..., 1, :], g[..., 2, :]
        return (self.A * gx[..., :, None, None] * gy[..., None, :, None] * gz[..., None, None, :]
                ).astype(self.dtype)

    # -- internals -----------------------------------------------------------------------------------
    def _workspace(self, B: int) -> dict:
        ws = self._ws.get(B)
        if ws is None:
            n, dt = self.num, self.dtype
            ws = {name: np.empty((B, n, n, n), dt) for name in ("r", "t1", "t2", "I")}
            ws["xy"] = np.empty((B, n, n), dt)
            ws["s"] = np.empty((B,), dt)
            ws["yz"] = np.empty((B, 1, n * n), dt)
            if len(self._ws) > 4:
                self._ws.clear()
            self._ws[B] = ws
        return ws

    def _rotate_apply(self, a: np.ndarray, out: np.ndarray) -> None:
        """out[b, l, i, j] = sum_m K[l, m] a[b, i, j, m]: K along the last axis, axes rotated (i, j, l) -> (l, i, j).

        One GEMM per item, (n x n) @ (n x n^2), the second operand a transposed view BLAS reads directly.
        Three calls apply K along every axis and restore the axis order.
        """
        B, n = a.shape[0], self.num
        np.matmul(self.kernel, a.reshape(B, n * n, n).transpose(0, 2, 1), out=out.reshape(B, n, n * n))

    def _step_inplace(self, u: np.ndarray, gx, gy, gz, on, ws: dict) -> None:
        """u (B, n, n, n) <- one Euler step. gx/gy/gz (B, n) per-axis input Gaussians (A folded into gx);
        on (B,) bool or None (all on)."""
        dtype = self.dtype
        r, t1, t2, s = ws["r"], ws["t1"], ws["t2"], ws["s"]
        B = u.shape[0]
        np.square(u, out=r)                                         # r1
        np.sum(r.reshape(B, -1), axis=1, out=s)
        s *= dtype.type(self.k_eff)
        s += dtype.type(1.0)                                        # r2
        scale = (self.c / s.astype(np.float64)).astype(dtype)       # c / r2
        r *= scale[:, None, None, None]                             # c * r
        self._rotate_apply(r, t1)                                   # K along z   -> (z, x, y)
        self._rotate_apply(t1, t2)                                  # K along y   -> (y, z, x)
        self._rotate_apply(t2, t1)                                  # K along x   -> (x, y, z): Irec
        irec = t1
        irec -= u                                                   # -u + Irec
        if on is None or on.any():
            inp = ws["I"]
            np.multiply(gx[:, :, None], gy[:, None, :], out=ws["xy"])
            np.multiply(ws["xy"][..., None], gz[:, None, None, :], out=inp)
            if on is not None and not on.all():
                inp[~on] = 0.0
            irec += inp                                             # + input
        if self.tau != 1.0:
            irec /= dtype.type(self.tau)                            # du
        irec *= dtype.type(self.dt)                                 # du * dt
        u += irec                                                   # u + du * dt

    def _factors(self, pos3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        g = self.stimulus_axes(pos3)                                # (..., 3, n) float64
        gx = (self.A * g[..., 0, :]).astype(self.dtype)
        return gx, g[..., 1, :].astype(self.dtype), g[..., 2, :].astype(self.dtype)

    # -- public dynamics -----------------------------------------------------------------------------
    def step(self, u, pos3, input_on=None) -> np.ndarray:
        """One Euler step driven by the input at pos3. u (n, n, n) with pos3 (3,), or u (B, n, n, n) with
        pos3 (B, 3); ``input_on`` optional bool (scalar or (B,)). Returns the new u (u is not modified)."""
        n = self.num
        u = np.array(u, dtype=self.dtype)       # copy
        single = u.ndim == 3
        if single:
            u = u[None]
        if u.shape[1:] != (n, n, n):
            raise ValueError(f"u must have shape (B, {n}, {n}, {n}) or ({n}, {n}, {n}), got {u.shape}")
        B = u.shape[0]
        p = np.broadcast_to(np.asarray(pos3, np.float64), (B, 3))
        on = None if input_on is None else np.broadcast_to(np.asarray(input_on, bool), (B,))
        gx, gy, gz = self._factors(p)
        ws = self._workspace(B)
        with limit_blas_threads(self.blas_threads):
            self._step_inplace(u, gx, gy, gz, on, ws)
        return u[0] if single else u

    def marginals_of(self, U) -> np.ndarray:
        """Eq. 12: (SX, SY, SZ) of U (..., n, n, n) -> (..., 3, n)."""
        U = np.asarray(U)
        sxy = U.sum(axis=-1)
        return np.stack([sxy.sum(axis=-1), sxy.sum(axis=-2), U.sum(axis=(-3, -2))], axis=-2)

    def _marginals_into(self, u: np.ndarray, out: np.ndarray, ws: dict) -> None:
        """out (B, 3, n) <- eq. 12 marginals of u (B, n, n, n), by two matrix-vector products (faster than
        numpy's strided reductions): S_yz = 1 @ u (sum over x), SX = u @ 1 (sum over y, z)."""
        B, n = u.shape[0], self.num
        flat = u.reshape(B, n, n * n)
        yz = ws["yz"]
        np.matmul(self._ones_n, flat, out=yz)                       # (B, 1, n*n): sum over x
        out[:, 0] = flat @ self._ones_nn                            # SX
        yz2 = yz.reshape(B, n, n)
        np.sum(yz2, axis=2, out=out[:, 1])                          # SY
        np.sum(yz2, axis=1, out=out[:, 2])                          # SZ

    def run(self, positions, input_on=None, u0=None, return_state: bool = False):
        """Drive the net with inputs at ``positions`` ((T, 3) or (B, T, 3), radians per axis).

        ``input_on`` optional bool (T,) or (B, T). ``u0`` optional initial state ((n,n,n) or (B,n,n,n)),
        default zeros. Returns the per-axis marginals of U after every step (eq. 12), (T, 3, num) or
        (B, T, 3, num) in the model dtype; the full U history is never stored. With ``return_state`` also
        returns the final u.
        """
        n = self.num
        positions = np.asarray(positions, dtype=np.float64)
        single = positions.ndim == 2
        if single:
            positions = positions[None]
        if positions.ndim != 3 or positions.shape[-1] != 3:
            raise ValueError(f"positions must have shape (T, 3) or (B, T, 3), got {positions.shape}")
        B, T = positions.shape[:2]
        on_all = None
        if input_on is not None:
            on_all = np.asarray(input_on, dtype=bool)
            if single:
                on_all = on_all[None]
            if on_all.shape != (B, T):
                raise ValueError(f"input_on has shape {np.shape(input_on)}, expected {positions.shape[:-1]}")
        if u0 is None:
            u = np.zeros((B, n, n, n), self.dtype)
        else:
            u = np.array(np.broadcast_to(np.asarray(u0, self.dtype), (B, n, n, n)))
        gx, gy, gz = self._factors(positions)                       # (B, T, n) each
        out = np.empty((B, T, 3, n), self.dtype)
        # Chunks of items run through all T steps in turn, so that u and the work buffers of a chunk stay
        # in the L2 cache (a batch of 32 at once was 1.1-1.3x slower per item than one item at a time).
        with limit_blas_threads(self.blas_threads):
            for c0 in range(0, B, self.chunk):
                c1 = min(B, c0 + self.chunk)
                uc = u[c0:c1]
                ws = self._workspace(c1 - c0)
                for t in range(T):
                    on = None if on_all is None else on_all[c0:c1, t]
                    self._step_inplace(uc, gx[c0:c1, t], gy[c0:c1, t], gz[c0:c1, t], on, ws)
                    self._marginals_into(uc, out[c0:c1, t], ws)
        res = out[0] if single else out
        if return_state:
            return res, (u[0] if single else u)
        return res

    # -- decoding ------------------------------------------------------------------------------------
    def decode_terms(self, marginals) -> np.ndarray:
        """The six GCN labels: per axis (sum_i S_i sin x_i, sum_i S_i cos x_i); (..., 3, n) -> (..., 3, 2).

        True preferred positions x as in CANN1D.decode_terms. Magnitudes reach ~9e3 at num = 37 (against
        ~84 for one ring): normalise before training.
        """
        s, c = self._decode_pair(marginals)
        return np.stack([s, c], axis=-1)

    def decode(self, marginals) -> np.ndarray:
        """Per-axis decoded position, radians in (-pi, pi]; (..., 3, n) -> (..., 3)."""
        s, c = self._decode_pair(marginals)
        th = np.arctan2(s, c)
        return np.where(th == -np.pi, np.pi, th)


# ----------------------------------------------------------------------------------------------------
# Named teachers


@dataclasses.dataclass(frozen=True)
class TeacherParams:
    """A CANN teacher's full parameter set (the 1D ring and the 3D torus share it).

    Presets (``TEACHERS``): ``paper``, the model the paper's authors trained on (their
    ``src/cann_in_math.py`` / ``cann3d_in_math.py``: tau 0.1, J0 0.4, rho in the normalisation and the 1D
    recurrence, decode without the duplicate neuron; authors-code.md section 1), and ``brainpy-example``,
    BrainPy's classic CANN1D example (tau 1, J0 4, no rho), the teacher of the earlier weights. A TOML file
    with any of these fields (a ``[teacher]`` table or top level) gives any other teacher; unnamed fields
    take the ``paper`` values.
    """

    name: str = "paper"
    """Label recorded with the weights (a preset's name, or the TOML file's stem)."""
    num: int = 37
    """Neurons per ring, including BrainPy's doubled +-pi neuron (``cells``; the paper uses 25, 37, 49)."""
    tau: float = 0.1
    """Synaptic time constant, in the time unit of dt."""
    k: float = 8.1
    """Global inhibition strength."""
    a: float = 0.5
    """Connection half-width, radians."""
    A: float = 10.0
    """Input amplitude."""
    J0: float = 0.4
    """Connection strength."""
    dt: float = 0.1
    """Euler step (BrainPy's default); one step per input sample."""
    rho_norm: bool = True
    """Multiply the inhibition sum by rho = num / 2 pi: r = u^2 / (1 + k rho sum u^2) (eq. 4)."""
    rho_rec: bool = True
    """1D: multiply the recurrent input by rho: Irec = rho J r (eq. 6)."""
    rho_rec_3d: bool = False
    """3D: the same for the torus (the authors' 3D model leaves rho out of its recurrence)."""
    endpoint: bool = True
    """True: BrainPy's grid linspace(-pi, pi, num) with the +-pi neuron doubled; False: the even ring."""
    decode_drop_last: bool = True
    """Eq. 7 decode without the last (duplicate) neuron, as the authors decode; False counts it twice."""

    def __post_init__(self) -> None:
        if int(self.num) != self.num or self.num < 9:
            raise ValueError(f"teacher {self.name}: num (cells) must be an integer >= 9, got {self.num}")
        for field_name in ("tau", "a", "A", "dt"):
            if not getattr(self, field_name) > 0:
                raise ValueError(f"teacher {self.name}: {field_name} must be positive, got {getattr(self, field_name)}")
        if self.k < 0 or self.J0 < 0:
            raise ValueError(f"teacher {self.name}: k and J0 must be >= 0")
        if self.dt > self.tau:
            raise ValueError(f"teacher {self.name}: dt ({self.dt}) above tau ({self.tau}) makes Euler overshoot")

    def to_dict(self) -> dict:
        """The parameters as a JSON-able dict (recorded with weights, training records and runs)."""
        return dataclasses.asdict(self)

    def with_cells(self, num: int | None) -> TeacherParams:
        return self if not num else dataclasses.replace(self, num=int(num))

    def ring(self, dtype=np.float64) -> CANN1D:
        """The 1D teacher (HDCN labels)."""
        return CANN1D(num=self.num, tau=self.tau, k=self.k, a=self.a, A=self.A, J0=self.J0, dt=self.dt,
                      dtype=dtype, endpoint=self.endpoint, rho_norm=self.rho_norm, rho_rec=self.rho_rec,
                      decode_drop_last=self.decode_drop_last)

    def torus(self, dtype=np.float32) -> CANN3D:
        """The 3D teacher (GCN labels)."""
        return CANN3D(num=self.num, tau=self.tau, k=self.k, a=self.a, A=self.A, J0=self.J0, dt=self.dt,
                      dtype=dtype, endpoint=self.endpoint, rho_norm=self.rho_norm, rho_rec=self.rho_rec_3d,
                      decode_drop_last=self.decode_drop_last)


TEACHERS: dict[str, TeacherParams] = {
    "paper": TeacherParams(),
    "brainpy-example": TeacherParams(name="brainpy-example", tau=1.0, J0=4.0, rho_norm=False, rho_rec=False,
                                     decode_drop_last=False),
}
"""The named teachers; ``paper`` is the default everywhere."""


def teacher_params(spec: str | Mapping | None = None, cells: int | None = None) -> TeacherParams:
    """A preset name, a TOML file path, or a dict of fields (as recorded) -> TeacherParams, with ``cells``
    overriding num. ValueError names the unknown preset, the file, or the bad field."""
    if spec is None or spec == "":
        base = TEACHERS["paper"]
    elif isinstance(spec, Mapping):
        raw = dict(spec)
        bad = sorted(set(raw) - {f.name for f in dataclasses.fields(TeacherParams)})
        if bad:
            raise ValueError(f"teacher: unknown field {bad[0]}")
        base = TeacherParams(**raw)
    elif spec in TEACHERS:
        base = TEACHERS[spec]
    elif str(spec).endswith(".toml"):
        import tomllib
        from pathlib import Path

        path = Path(spec)
        try:
            raw = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ValueError(f"teacher file {path}: {' '.join(str(exc).split())}") from None
        raw = raw.get("teacher", raw)
        raw.setdefault("name", path.stem)
        try:
            base = teacher_params(raw)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"teacher file {path}: {exc}") from None
    else:
        raise ValueError(f"unknown teacher {spec!r} (named: {', '.join(TEACHERS)}, or a .toml file)")
    return base.with_cells(cells)
