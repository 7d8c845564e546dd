"""NeuroSLAM's pose-cell attractors in vectorised numpy: the 36x36 yaw-height head-direction sheet and the
36^3 grid-cell torus (reference/neuroslam.md sections c and d; the per-frame order of section f).

Both networks are pure functions of an explicit state array, one ``step`` per frame in the order of
sections c and d:

1. view-template injection: ``+energy`` at one cell (only when the caller passes one);
2. local excitation ``B[(c + o) mod 36] += A[c] Kexc[o]``; 3. local inhibition ``A = B - Kinh * B``;
4. global inhibition ``A = (A >= g) (A - g)``; 5. normalisation ``A /= sum A``;
6. path integration (HDC: yaw then height; GC: in-plane, then vertical);

and ``decode(state)``: per-axis marginals of a wrapped window around the peak, circular mean per axis.

Vectorisation. The kernels are products of 1-D Gaussians normalised to sum 1 (offsets ``-size//2 ..
size - size//2 - 1``: -4..+3 for the 8-wide HDC excitation), so excitation is the 36x36 circulant ``Ce`` of
the 1-D kernel applied along every axis, and excitation then inhibition is the linear map
``A -> Ce(x)Ce(x)Ce A - K(x)K(x)K A`` with ``K = Ci Ce``. The grid cells apply it only to the index sets the
active cells reach (per axis; any union of cells, so several packets are exact too), and the in-plane path
integration of section d step 5 is separable: in the rotated frame its four weights factor,
``ne, nw, se, sw = (1-a)(1-b), (1-a) b, a (1-b), a b`` with ``a = v sin d`` (rows) and ``b = v cos d``
(columns), because ``sw = v^2 sin d cos d = a b``. MATLAB's padded scheme is circular except for two
overflow cells it drops (padded (1, 37) and (37, 1)); their share is subtracted explicitly. No Python loop
runs over cells, planes or kernel taps per frame.

MATLAB-faithful by default. ``port_bugs`` (a ``PortBug`` flag set) reproduces the OpenNeuroSLAM Python port
instead, one behaviour at a time; it exists to check this code against the port's recorded runs
(reference/openneuroslam_kitti07*), see ``PortBug``.

Cells are 0-based like the port: MATLAB's one-hot starts (1, 1) and (18, 18, 18) are (0, 0) and
(17, 17, 17) here. MATLAB's decode uses 1-based lookups, so its decoded values are these plus 1 (mod 36).
Two consequences of that offset we do not copy, on purpose: MATLAB hands the grid cells a heading one
cell (10 degrees) ahead of the head-direction packet (its whole grid path is turned by 10 degrees; the
gcn stage passes the packet's own yaw), and its injection clip sends stored values in [35, 35.5) to cell
0 (``inject_index`` takes the nearest cell on the ring).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntFlag

import numpy as np

N = 36
"""Cells per axis of both attractors."""
CELL_RAD = 2.0 * math.pi / N
"""Angular size of one cell ("s" in neuroslam.md); yaw_rot_v and height_v are radians of it."""

_SIN = np.sin(np.arange(N) * CELL_RAD)
_COS = np.cos(np.arange(N) * CELL_RAD)


class PortBug(IntFlag):
    """Behaviours of the OpenNeuroSLAM Python port that differ from MATLAB (neuroslam.md "Port vs MATLAB").

    Only for checking this code against the port's recorded runs; the stages always run MATLAB's maths."""

    DECODE = 1
    """Item 1: decode peak by C-order argmax unravelled in F order (swaps yaw/height, and x/z)."""
    HEADING = 2
    """Item 2: grid-cell heading yaw_cells * pi / 180 instead of yaw_cells * 2 pi / 36."""
    SHIFT = 4
    """Item 3: the general-angle in-plane step shifts by -1 column and loses what leaves through column 0.
    With it, the port's arithmetic on trans_v: its trans_v is a numpy float32 (the VO's profiles are
    float32), so under numpy 2 ``trans_v**2`` and ``1 - trans_v`` round to float32. Emulated for trans_v
    values that are float32 numbers (the port's initial 0.025 is a Python float and is not)."""
    INJECT = 8
    """Item 10: injection cell clip(np.round(c), 1, 35) (half to even, never cell 0)."""
    NONE = 0
    ALL = DECODE | HEADING | SHIFT | INJECT


def gaussian_1d(size: int, sigma: float) -> np.ndarray:
    """One factor of NeuroSLAM's kernels: exp(-o^2 / (2 sigma^2)) at o = -size//2 .. size - size//2 - 1, summing
    to 1 (their outer products are the port's normalised 2-D and 3-D weights)."""
    o = np.arange(size, dtype=np.float64) - size // 2
    g = np.exp(-(o**2) / (2.0 * sigma**2))
    return g / g.sum()


def circulant(kernel: np.ndarray, n: int = N) -> np.ndarray:
    """M with (M @ a)[i] = sum_o k[o] a[(i - o) mod n], i.e. the wrapped scatter B[(c + o) mod n] += a[c] k[o] of
    section c step 2, the kernel's offsets starting at -len(kernel)//2."""
    size = len(kernel)
    offsets = np.arange(size) - size // 2
    cols = np.broadcast_to(np.arange(n), (size, n))
    m = np.zeros((n, n))
    np.add.at(m, ((cols + offsets[:, None]) % n, cols),
              np.broadcast_to(np.asarray(kernel, dtype=np.float64)[:, None], (size, n)))
    return m


GC_START = N // 2 - 1
"""The grid cells' initial packet cell on every axis: 17, MATLAB's floor(36 / 2) = 18 (1-based)."""


def round_half_away(x: float) -> int:
    """MATLAB's round: halves go away from zero (numpy's go to even)."""
    r = math.floor(abs(x) + 0.5)
    return int(r if x >= 0 else -r)


def inject_index(cells: float, port_bugs: PortBug = PortBug.NONE) -> int:
    """Cell receiving a template's energy (section c step 1), c in NeuroSLAM cells (0-based, [0, 36)):
    the nearest cell on the ring, MATLAB's round (halves away from zero), wrapped (35.7 goes to cell 0).

    MATLAB clips its 1-based decoded value, round(mod(c + 1, 36)) into [1, 36]: that wraps [35.5, 36)
    to cell 0 as we do, but also sends [35, 35.5) to cell 0 instead of 35; we take the circular
    nearest cell there. PortBug.INJECT: the port's clip(np.round(c), 1, 35)."""
    if port_bugs & PortBug.INJECT:
        return int(min(max(float(np.round(cells)), 1.0), N - 1))
    return round_half_away(cells) % N


def _two_roll_moves(v: float) -> tuple[tuple[int, float], tuple[int, float]] | None:
    """Section c step 6: q = |v| / s cells, split between shifts floor(q) and ceil(q) (mod 36, signed) with
    weights 1 - frac(q) and frac(q), where frac 0 counts as 1. None when v == 0 (no step)."""
    if v == 0:
        return None
    q = abs(v) / CELL_RAD
    w = q % 1.0
    if w == 0:
        w = 1.0
    sgn = 1 if v > 0 else -1
    return (sgn * math.floor(q % N), 1.0 - w), (sgn * math.ceil(q % N), w)


def two_roll(a: np.ndarray, v: float, axis: int) -> np.ndarray:
    """Path integration by ``v`` radians along one axis (section c steps 6-7, section d step 6)."""
    moves = _two_roll_moves(v)
    if moves is None:
        return a
    (lo, w_lo), (hi, w_hi) = moves
    return np.roll(a, lo, axis=axis) * w_lo + np.roll(a, hi, axis=axis) * w_hi


def peak_index(a: np.ndarray, port_bugs: PortBug = PortBug.NONE) -> tuple[int, ...]:
    """The maximum cell: MATLAB's first maximum in column-major order. PortBug.DECODE: the port's C-order
    argmax unravelled in F order."""
    # Like MATLAB's max(A(find(A))): only the active cells are searched (a boolean scan, then a few hundred).
    flat = np.flatnonzero(a != 0)
    values = a.ravel()[flat]
    top = flat[values == values.max()]  # ascending C order
    if port_bugs & PortBug.DECODE:
        return tuple(int(i) for i in np.unravel_index(int(top[0]), a.shape, order="F"))
    if top.size == 1:
        return tuple(int(i) for i in np.unravel_index(int(top[0]), a.shape))
    subs = np.unravel_index(top, a.shape)
    first = int(np.argmin(np.ravel_multi_index(subs, a.shape, order="F")))
    return tuple(int(s[first]) for s in subs)


def decode_window(a: np.ndarray, packet: int, port_bugs: PortBug = PortBug.NONE
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Population-vector decode (section c step 8, d step 7): marginals of the wrapped (2 packet + 1)^ndim window
    around the peak, circular mean per axis, in cells.

    Returns (cells (ndim,), sums (ndim, 2) of (sin, cos)). Cells are np.mod(angle / s, 36) as in both
    originals, so a tiny negative angle can give exactly 36.0."""
    span = np.arange(-packet, packet + 1)
    idx = [(p + span) % N for p in peak_index(a, port_bugs)]
    win = a[np.ix_(*idx)]
    cells = np.empty(a.ndim)
    sums = np.empty((a.ndim, 2))
    for ax in range(a.ndim):  # two or three axes
        m = win.sum(axis=tuple(j for j in range(a.ndim) if j != ax))
        s, c = float(_SIN[idx[ax]] @ m), float(_COS[idx[ax]] @ m)
        sums[ax] = (s, c)
        cells[ax] = np.mod(math.atan2(s, c) / CELL_RAD, N)
    return cells, sums


def _inhibit_normalise(a: np.ndarray, inhib: float) -> np.ndarray:
    """Section c steps 4-5: subtract the global inhibition where activity stays >= 0, zero elsewhere, sum to 1."""
    a = np.where(a >= inhib, a - inhib, 0.0)
    total = a.sum()
    if not total > 0:  # MATLAB would divide by zero and carry NaNs from here on
        raise ValueError(f"no activity is left above the global inhibition {inhib}")
    return a / total


@dataclass(frozen=True)
class YawHeightHdc:
    """The 36x36 yaw-height head-direction attractor (neuroslam.md section c), QUT-carpark parameters.

    State ``A[yaw, height]``: float64 (36, 36), both axes circular, one-hot at (0, 0) initially."""

    port_bugs: PortBug = PortBug.NONE
    """Port behaviours to reproduce (DECODE and INJECT apply here); NONE: MATLAB."""
    excit_size: int = 8
    """Excitation kernel width per axis, cells (8: offsets -4..+3, asymmetric in both originals)."""
    excit_sigma: float = 1.9
    """Excitation Gaussian sigma, cells (YAW_HEIGHT_HDC_EXCIT_*_VAR, used as sigma)."""
    inhib_size: int = 5
    """Inhibition kernel width per axis, cells (offsets -2..+2)."""
    inhib_sigma: float = 3.1
    """Inhibition Gaussian sigma, cells."""
    global_inhib: float = 0.0002
    """Global inhibition per frame, activity units (the sheet sums to 1)."""
    packet: int = 5
    """Decode half-window, cells (an 11x11 window)."""
    _ce: np.ndarray = field(init=False, repr=False, compare=False)
    _k: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        ce = circulant(gaussian_1d(self.excit_size, self.excit_sigma))
        object.__setattr__(self, "_ce", ce)
        object.__setattr__(self, "_k", circulant(gaussian_1d(self.inhib_size, self.inhib_sigma)) @ ce)

    def init_state(self) -> np.ndarray:
        a = np.zeros((N, N))
        a[0, 0] = 1.0
        return a

    def inject(self, a: np.ndarray, yaw_cells: float, height_cells: float, energy: float) -> np.ndarray:
        """Section c step 1: ``energy`` added at the template's stored (yaw, height) cell; nothing if <= 0."""
        if not energy > 0:
            return a
        out = a.copy()
        out[inject_index(yaw_cells, self.port_bugs), inject_index(height_cells, self.port_bugs)] += energy
        return out

    def attract(self, a: np.ndarray) -> np.ndarray:
        """Section c steps 2-5: local excitation, local inhibition (of the excited sheet), global inhibition,
        normalisation: Ce A Ce^T - K A K^T with K = Ci Ce."""
        ce, k = self._ce, self._k
        return _inhibit_normalise(ce @ a @ ce.T - k @ a @ k.T, self.global_inhib)

    def integrate(self, a: np.ndarray, yaw_rot_v_rad: float, height_v: float) -> np.ndarray:
        """Section c steps 6-7: yaw then height path integration, both radians of the 10-degree cells."""
        return two_roll(two_roll(a, yaw_rot_v_rad, 0), height_v, 1)

    def step(self, a: np.ndarray, yaw_rot_v_rad: float, height_v: float,
             inject: tuple[float, float, float] | None = None) -> np.ndarray:
        """One frame; ``inject`` = (yaw_cells, height_cells, energy) of a matched template, or None."""
        if inject is not None:
            a = self.inject(a, *inject)
        return self.integrate(self.attract(a), yaw_rot_v_rad, height_v)

    def decode(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((yaw_cells, height_cells) in [0, 36], their (sin, cos) sums (2, 2))."""
        return decode_window(a, self.packet, self.port_bugs)


# --- grid cells: the box (index sets per axis + values) machinery -----------------------------------

Box = tuple[list[np.ndarray], np.ndarray]
"""A sparse cube: sorted cell indices per axis and the dense values on their product (zero elsewhere)."""


def _support(g: np.ndarray) -> Box:
    """The smallest box holding every active cell of a cube."""
    flat = np.flatnonzero(g != 0)
    coords = (flat // (N * N), (flat // N) % N, flat % N)
    sel = [np.flatnonzero(np.bincount(c, minlength=N)) for c in coords]
    return sel, g[np.ix_(*sel)]


def _to_cube(box: Box) -> np.ndarray:
    sel, values = box
    g = np.zeros((N, N, N))
    g[np.ix_(*sel)] = values
    return g


def _apply(x: np.ndarray, axis: int, m: np.ndarray) -> np.ndarray:
    """y = m applied along ``axis`` of the 3-D box x (m: out x in)."""
    if axis == 0:
        n0, n1, n2 = x.shape
        return (m @ x.reshape(n0, n1 * n2)).reshape(m.shape[0], n1, n2)
    if axis == 1:
        return np.matmul(m, x)
    return x @ m.T


def _shift_matrix(sel: np.ndarray, moves: tuple[tuple[int, float], ...]) -> tuple[np.ndarray, np.ndarray]:
    """Cells reached from ``sel`` by the (shift, weight) ``moves`` along one circular axis, and the out x in
    matrix of that weighted sum of shifts."""
    targets = [(sel + s) % N for s, _ in moves]
    hit = np.zeros(N, dtype=bool)
    for t in targets:
        hit[t] = True
    out = np.flatnonzero(hit)
    row = np.empty(N, dtype=np.intp)
    row[out] = np.arange(out.size)
    m = np.zeros((out.size, sel.size))
    cols = np.arange(sel.size)
    for (_, w), t in zip(moves, targets):  # two moves
        m[row[t], cols] += w
    return out, m


def _find(sel: list[np.ndarray], cell: tuple[int, int]) -> tuple[int, int] | None:
    """Position of world cell (x, y) in a box's first two index sets, or None if outside."""
    i, j = np.searchsorted(sel[0], cell[0]), np.searchsorted(sel[1], cell[1])
    if i < sel[0].size and sel[0][i] == cell[0] and j < sel[1].size and sel[1][j] == cell[1]:
        return int(i), int(j)
    return None


def _rot90_layout(k: int) -> tuple[tuple[int, int], tuple[int, int], tuple[tuple[int, int], ...]]:
    """For MATLAB's rotate-by-k-quarter-turns trick (rot90, the same in numpy): the world (axis, step) of the
    rotated frame's +1 row and +1 column shifts, and the world cells of the rotated cells (0, 0), (0, 35) and
    (35, 0) (where the two dropped overflows would have gone, and where they come from)."""
    xs, ys = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    rx, ry = np.rot90(xs, k), np.rot90(ys, k)

    def move(i: int, j: int) -> tuple[int, int]:
        dx = (int(rx[i, j] - rx[0, 0]) + 1) % N - 1
        dy = (int(ry[i, j] - ry[0, 0]) + 1) % N - 1
        return (0, dx) if dx else (1, dy)

    cells = tuple((int(rx[c]), int(ry[c])) for c in ((0, 0), (0, N - 1), (N - 1, 0)))
    return move(1, 0), move(0, 1), cells


_LAYOUTS = {k: _rot90_layout(k) for k in range(4)}
_SPECIAL = {0.0: (1, 1), math.pi / 2: (0, 1), math.pi: (1, -1), 3 * math.pi / 2: (0, -1)}
"""MATLAB's exact-equality headings (section d step 5): a plain circular shift, (axis, step)."""


def _is_float32(v: float) -> bool:
    return float(np.float32(v)) == v


def _plane_shift_port(g: np.ndarray, theta: float, v: float) -> np.ndarray:
    """PortBug.SHIFT: the port's general-angle in-plane step on all z planes at once, as coded: the 38x38
    zero-padded rotated plane, shifted by -1 column (MATLAB: +1), overflow added back as in MATLAB."""
    k = math.floor(theta * 2 / math.pi)
    d = theta - k * math.pi / 2
    p = np.zeros((N + 2, N + 2, g.shape[2]))
    p[1:-1, 1:-1] = np.rot90(g, k, axes=(0, 1))
    v2 = float(np.float32(v) ** 2) if _is_float32(v) else v**2
    sw = v2 * math.cos(d) * math.sin(d)
    se = v * math.sin(d) - sw
    nw = v * math.cos(d) - sw
    ne = 1.0 - sw - se - nw
    col = np.roll(p, -1, axis=1)
    p = p * ne + col * nw + np.roll(p, 1, axis=0) * se + np.roll(col, 1, axis=0) * sw
    inner = p[1:-1, 1:-1].copy()
    inner[1:, 0] += p[2:-1, -1]
    inner[0, 1:] += p[-1, 2:-1]
    inner[0, 0] += p[-1, -1]
    return np.ascontiguousarray(np.rot90(inner, 4 - k, axes=(0, 1)))


@dataclass(frozen=True)
class GridCells3D:
    """The 36^3 grid-cell attractor (neuroslam.md section d), QUT-carpark parameters.

    State ``G[x, y, z]``: float64 (36, 36, 36), fully toroidal, one-hot at (17, 17, 17) initially. A heading
    theta moves the packet (v sin theta, v cos theta) cells per frame, x being the first axis."""

    port_bugs: PortBug = PortBug.NONE
    """Port behaviours to reproduce (DECODE, HEADING, SHIFT, INJECT); NONE: MATLAB."""
    excit_size: int = 7
    """Excitation kernel width per axis, cells (offsets -3..3)."""
    excit_sigma: float = 1.5
    """Excitation Gaussian sigma, cells."""
    inhib_size: int = 5
    """Inhibition kernel width per axis, cells (offsets -2..2)."""
    inhib_sigma: float = 2.0
    """Inhibition Gaussian sigma, cells."""
    global_inhib: float = 0.0002
    """Global inhibition per frame, activity units (the cube sums to 1)."""
    packet: int = 4
    """Decode half-window, cells (a 9x9x9 window)."""
    _ce: np.ndarray = field(init=False, repr=False, compare=False)
    _k: np.ndarray = field(init=False, repr=False, compare=False)
    _reach: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        ce = circulant(gaussian_1d(self.excit_size, self.excit_sigma))
        k = circulant(gaussian_1d(self.inhib_size, self.inhib_sigma)) @ ce
        object.__setattr__(self, "_ce", ce)
        object.__setattr__(self, "_k", k)
        object.__setattr__(self, "_reach", (k != 0) | (ce != 0))

    def init_state(self) -> np.ndarray:
        g = np.zeros((N, N, N))
        g[GC_START, GC_START, GC_START] = 1.0
        return g

    def heading_from_yaw_cells(self, yaw_cells: float) -> float:
        """The heading the main loop hands on (section f step 7): yaw_cells * 2 pi / 36 (PortBug.HEADING:
        * pi / 180)."""
        return yaw_cells * (math.pi / 180.0 if self.port_bugs & PortBug.HEADING else CELL_RAD)

    def inject(self, g: np.ndarray, x_cells: float, y_cells: float, z_cells: float, energy: float) -> np.ndarray:
        """Section d step 1: ``energy`` added at the template's stored (x, y, z) cell; nothing if <= 0."""
        if not energy > 0:
            return g
        out = g.copy()
        out[tuple(inject_index(c, self.port_bugs) for c in (x_cells, y_cells, z_cells))] += energy
        return out

    def attract_box(self, box: Box) -> Box:
        """Section d steps 2-4 on a box: the cells the kernels reach from it, excited, inhibited, globally
        inhibited and normalised."""
        sel, values = box
        out = [np.flatnonzero(self._reach.take(s, axis=1).any(axis=1)) for s in sel]
        e, k = values, values
        for ax in range(3):
            e = _apply(e, ax, self._ce.take(out[ax], axis=0).take(sel[ax], axis=1))
            k = _apply(k, ax, self._k.take(out[ax], axis=0).take(sel[ax], axis=1))
        return out, _inhibit_normalise(e - k, self.global_inhib)

    def attract(self, g: np.ndarray) -> np.ndarray:
        """Section d steps 2-4 on a full cube."""
        return _to_cube(self.attract_box(_support(g)))

    def integrate_box(self, box: Box, theta: float, v: float, height_v: float) -> Box:
        """Section d steps 5-6 on a box: in-plane by ``v`` cells along heading ``theta`` (radians), then vertical
        by ``height_v`` radians of the 10-degree cells."""
        sel, values = list(box[0]), box[1]
        if v != 0:
            if theta in _SPECIAL:
                (axis, stp), dropped = _SPECIAL[theta], None
                moves = {axis: ((0, 1.0 - v), (stp, v))}
                nw = se = 0.0
            else:
                k = math.floor(theta * 2 / math.pi)
                d = theta - k * math.pi / 2
                sw = v**2 * math.cos(d) * math.sin(d)
                se, nw = v * math.sin(d) - sw, v * math.cos(d) - sw
                (r_axis, r_stp), (c_axis, c_stp), dropped = _LAYOUTS[k % 4]
                a, b = se + sw, nw + sw  # row and column weights: the stencil factors (module docstring)
                moves = {r_axis: ((0, 1.0 - a), (r_stp, a)), c_axis: ((0, 1.0 - b), (c_stp, b))}
            before = (sel[:2], values)
            for axis, mv in moves.items():
                sel[axis], m = _shift_matrix(sel[axis], mv)
                values = _apply(values, axis, m)
            if dropped is not None:
                values = _drop_overflow(before, sel, values, dropped, nw, se)
        vertical = _two_roll_moves(height_v)
        if vertical is not None:
            sel[2], m = _shift_matrix(sel[2], vertical)
            values = _apply(values, 2, m)
        return sel, values

    def integrate(self, g: np.ndarray, theta: float, v: float, height_v: float) -> np.ndarray:
        """Section d steps 5-6 on a full cube."""
        if self.port_bugs & PortBug.SHIFT:
            return self._integrate_port(g, theta, v, height_v)
        return _to_cube(self.integrate_box(_support(g), theta, v, height_v))

    @staticmethod
    def _integrate_port(g: np.ndarray, theta: float, v: float, height_v: float) -> np.ndarray:
        if theta in _SPECIAL:
            axis, stp = _SPECIAL[theta]
            keep = float(np.float32(1.0) - np.float32(v)) if _is_float32(v) else 1.0 - v
            g = keep * g + np.roll(g, stp, axis=axis) * v
        else:
            g = _plane_shift_port(g, theta, v)
        return two_roll(g, height_v, 2)

    def step(self, g: np.ndarray, trans_v: float, theta: float, height_v: float,
             inject: tuple[float, float, float, float] | None = None) -> np.ndarray:
        """One frame: ``trans_v`` cells along heading ``theta`` (radians), ``height_v`` radians of the 10-degree
        cells up; ``inject`` = (x_cells, y_cells, z_cells, energy) of a matched template, or None."""
        if inject is not None:
            g = self.inject(g, *inject)
        box = self.attract_box(_support(g))
        if self.port_bugs & PortBug.SHIFT:
            return self._integrate_port(_to_cube(box), theta, trans_v, height_v)
        return _to_cube(self.integrate_box(box, theta, trans_v, height_v))

    def decode(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((x, y, z) cells in [0, 36], their (sin, cos) sums (3, 2))."""
        return decode_window(g, self.packet, self.port_bugs)


def _drop_overflow(before: tuple[list[np.ndarray], np.ndarray], sel: list[np.ndarray], values: np.ndarray,
                   cells: tuple[tuple[int, int], ...], nw: float, se: float) -> np.ndarray:
    """MATLAB's padded in-plane scheme does not wrap two overflows into the rotated cell (0, 0): the column
    shift's from (0, 35) (padded (1, 37)) and the row shift's from (35, 0) (padded (37, 1)). The separable
    circular stencil put nw resp. se of them there; take it back out, for every z."""
    to, from_nw, from_se = cells
    old_sel, old = before
    lost = [w * old[pos] for w, pos in ((nw, _find(old_sel, from_nw)), (se, _find(old_sel, from_se)))
            if pos is not None and w != 0]
    if not lost:
        return values
    at = _find(sel, to)
    assert at is not None  # the stencil moved that mass to ``to``, so it is in the box
    values = values.copy()
    values[at] -= sum(lost)
    return values
