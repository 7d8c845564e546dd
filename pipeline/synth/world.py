"""Procedural 2.5-D worlds: vertical wall segments, textured floors and ceilings, per-floor views.

A world is a plan of wall segments (x, y end points; walls are vertical and unbounded in height, the
floor and ceiling planes cut them) and one floor and one ceiling texture per deck. Stacked decks share
a plan, so which walls exist depends on where the camera is: a *view* is the set of segments that is
visible from one region (a deck, or a ramp corridor that leads to a deck), chosen per frame from the
camera position. Openings in a deck's outer wall are simply segments missing from that deck's view.

Textures are generated from the seed: the geometry is fixed per world, the appearance is not.
Coordinates: metres, x east, y north, z up.
"""

from __future__ import annotations

import dataclasses

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.synth import textures as tx

WALL_TEXEL = 0.025
"""Wall texel size, metres (level 0)."""

PLANE_TEXEL = 0.05
"""Floor and ceiling texel size, metres (level 0)."""


@dataclass(frozen=True)
class WallSpec:
    """One vertical wall segment of a plan: end points (metres), the views it is in, its paint."""

    a: tuple[float, float]
    b: tuple[float, float]
    views: tuple[str, ...]
    style: str
    floor: int | None  # deck the wall belongs to; None spans every deck (tall walls)


@dataclass(frozen=True, eq=False)
class World:
    """Everything the renderer needs, as flat arrays (see ``build_world``)."""

    name: str
    seed: int
    floors: tuple[float, ...]
    """Floor height of each deck, metres."""

    ceiling: float
    """Ceiling height above a deck's floor, metres."""

    view_names: tuple[str, ...]
    view_segments: tuple[np.ndarray, ...]
    """Indices of the segments visible in each view."""

    view_deck: tuple[int, ...]
    """Deck whose floor and ceiling textures each view shows."""

    seg_a: np.ndarray
    seg_e: np.ndarray
    """Segment start points and direction vectors (b - a), (K, 2) float64."""

    seg_len: np.ndarray
    seg_col: np.ndarray
    """Level-0 atlas column of each segment's u = 0, int64."""

    seg_cols: np.ndarray
    """Level-0 atlas columns owned by each segment."""

    tex: np.ndarray
    """Every texture (wall atlas levels, then the floor and ceiling levels of each deck), flattened
    into one float32 array, so that a frame needs a single gather."""

    wall_off: np.ndarray
    """Offset of each wall atlas level in ``tex``."""

    wall_stride: np.ndarray
    """Columns of each wall atlas level."""

    wall_rows: int
    """Rows of the level-0 wall atlas."""

    z_lo: float
    """World height of atlas row 0, metres."""

    plane_off: np.ndarray
    """(decks, 2, levels) offsets into ``tex``: [deck, 0 floor / 1 ceiling, level]."""

    plane_shape: tuple[int, int]
    """(rows, cols) of the level-0 plane textures (y, x)."""

    plane_origin: tuple[float, float]
    """World (x, y) of plane texel (0, 0)."""


def _views(regions: tuple[tuple[float, float, float, float, int], ...], deck_views: tuple[int, ...],
           floors: tuple[float, ...], x: np.ndarray, y: np.ndarray, floor_z: np.ndarray) -> np.ndarray:
    x, y, floor_z = np.asarray(x), np.asarray(y), np.asarray(floor_z)
    deck = np.argmin(np.abs(floor_z[..., None] - np.asarray(floors)), axis=-1)
    view = np.asarray(deck_views)[deck]
    for x0, x1, y0, y1, v in reversed(regions):
        view = np.where((x >= x0) & (x < x1) & (y >= y0) & (y < y1), v, view)
    return view.astype(np.int64)


# --- wall styles --------------------------------------------------------------------------------
# A style paints one segment: (rng, row heights z, column count, deck floor heights the rows belong
# to, ceiling height) -> (rows, cols) gray levels.

StyleFn = Callable[[np.random.Generator, np.ndarray, int, np.ndarray, float], np.ndarray]


def _deck_rows(z: np.ndarray, decks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Deck index of each row and the height above that deck's floor."""
    k = np.clip(np.searchsorted(decks, z + 1e-9, side="right") - 1, 0, len(decks) - 1)
    return k, z - decks[k]


def _stripes(rng: np.random.Generator, n: int, wmin_m: float, wmax_m: float, base: float, contrast: float,
             joint: float) -> np.ndarray:
    """Vertical panels of random widths and brightness with thin dark joints: the column detail."""
    idx, count = tx.runs(rng, n, max(1, int(wmin_m / WALL_TEXEL)), max(2, int(wmax_m / WALL_TEXEL)))
    values = base + contrast * rng.standard_normal(count).astype(np.float32)
    out = values[idx]
    edge = np.flatnonzero(np.diff(idx)) + 1
    joints = edge[rng.random(edge.size) < joint]
    out[joints] *= 0.45
    return out


def _panel_wall(rng: np.random.Generator, z: np.ndarray, n: int, decks: np.ndarray, ceiling: float, *,
                base: float, contrast: float, band: float, posters: float, signs: float,
                formwork: bool = False, wide: float = 1.6) -> np.ndarray:
    """Concrete or painted wall: panels, skirting, a painted band, posters and bay signs per deck."""
    deck, zr = _deck_rows(z, decks)
    out = np.empty((z.size, n), dtype=np.float32)
    for k in range(len(decks)):
        rows = deck == k
        if not rows.any():
            continue
        zk = zr[rows]
        col = _stripes(rng, n, 0.12, wide, base, contrast, 0.5)
        img = np.broadcast_to(col, (zk.size, n)).copy()
        img[zk < 0.12] = base * 0.35  # skirting
        top = zk > ceiling - 0.3
        img[top] = img[top] * 0.55  # shadow under the beams
        img[zk > ceiling] = 55.0  # slab edge between decks
        stripe = (zk >= 0.85) & (zk < 1.0)
        img[stripe] = band
        _posters(rng, img, zk, n, posters)
        _signs(rng, img, zk, n, signs)
        out[rows] = img
    if formwork:
        # Horizontal formwork joints every 0.6 m of world height: rows that move when the camera
        # climbs, for the height estimate.
        lines = (np.mod(z, 0.6) < WALL_TEXEL * 1.5)
        out[lines] *= 0.6
    out += 7.0 * tx.smooth_noise(rng, out.shape, (4.0, 4.0)) + 2.5 * rng.standard_normal(out.shape).astype(
        np.float32)
    return out


def _posters(rng: np.random.Generator, img: np.ndarray, zr: np.ndarray, n: int, per_metre: float) -> None:
    length = n * WALL_TEXEL
    count = int(rng.poisson(per_metre * length))
    for _ in range(count):
        w = int(rng.uniform(0.5, 1.6) / WALL_TEXEL)
        h = rng.uniform(0.45, 1.0)
        z0 = rng.uniform(1.1, 1.45)
        c0 = int(rng.integers(0, max(1, n - w)))
        rows = np.flatnonzero((zr >= z0) & (zr < z0 + h))
        if rows.size == 0 or w < 2:
            continue
        patch = tx.poster(rng, rows.size, min(w, n - c0), float(rng.uniform(40, 215)))
        img[rows[0]:rows[-1] + 1, c0:c0 + patch.shape[1]] = patch[::-1]


def _signs(rng: np.random.Generator, img: np.ndarray, zr: np.ndarray, n: int, spacing: float) -> None:
    if spacing <= 0:
        return
    step = int(spacing / WALL_TEXEL)
    w = int(0.45 / WALL_TEXEL)
    rows = np.flatnonzero((zr >= 1.75) & (zr < 2.05))
    if rows.size == 0:
        return
    for c0 in range(int(rng.integers(0, step)), n - w, step):
        plate = tx.glyph_plate(rng, rows.size, w, 225.0, 35.0)
        img[rows[0]:rows[-1] + 1, c0:c0 + w] = plate[::-1]


def _pillar(rng: np.random.Generator, z: np.ndarray, n: int, decks: np.ndarray, ceiling: float) -> np.ndarray:
    """Painted pillar face: hazard stripes at the bottom, a deck colour band, a number plate."""
    deck, zr = _deck_rows(z, decks)
    u = np.arange(n) * WALL_TEXEL
    base = float(rng.uniform(150, 200))
    img = np.full((z.size, n), base, dtype=np.float32)
    hazard = np.floor((u[None, :] + zr[:, None]) / 0.18) % 2 == 0
    low = (zr < 0.8)[:, None]
    img = np.where(low & hazard, 30.0, np.where(low, 215.0, img)).astype(np.float32)
    band_level = float(rng.uniform(40, 110))
    img[(zr >= 1.0) & (zr < 1.2)] = band_level
    rows = np.flatnonzero((zr >= 1.4) & (zr < 1.75))
    w = max(2, int(n * 0.7))
    c0 = (n - w) // 2
    if rows.size:
        img[rows[0]:rows[-1] + 1, c0:c0 + w] = tx.glyph_plate(rng, rows.size, w, 230.0, 20.0)[::-1]
    img[zr > ceiling] = 55.0
    del deck
    img += 5.0 * tx.smooth_noise(rng, img.shape, (4.0, 4.0))
    return img


def _core(rng: np.random.Generator, z: np.ndarray, n: int, decks: np.ndarray, ceiling: float) -> np.ndarray:
    """Lift-core wall: dark tiles, bright metal lift doors with a seam, a lit sign above each."""
    deck, zr = _deck_rows(z, decks)
    u = np.arange(n) * WALL_TEXEL
    img = np.broadcast_to(_stripes(rng, n, 0.3, 0.3, float(rng.uniform(60, 90)), 12.0, 1.0),
                          (z.size, n)).copy()
    door_w = 1.1
    count = max(1, int(n * WALL_TEXEL // 2.4))
    centres = (np.arange(count) + 0.5) * (n * WALL_TEXEL / count)
    for c in centres:
        inside = np.abs(u - c) < door_w / 2
        seam = np.abs(u - c) < WALL_TEXEL
        door_rows = zr < 2.1
        img[np.ix_(door_rows, inside)] = float(rng.uniform(175, 215))
        img[np.ix_(door_rows, seam)] = 40.0
        sign_rows = (zr >= 2.2) & (zr < 2.4)
        img[np.ix_(sign_rows, np.abs(u - c) < 0.3)] = 250.0
    img[zr < 0.1] = 30.0
    img[zr > ceiling] = 55.0
    del deck
    return img + 4.0 * tx.smooth_noise(rng, img.shape, (4.0, 4.0))


def _corridor(rng: np.random.Generator, z: np.ndarray, n: int, decks: np.ndarray, ceiling: float) -> np.ndarray:
    """Office corridor: plaster, a door every ~4 m (nearly identical: repetitive), rare notice boards."""
    _, zr = _deck_rows(z, decks)
    u = np.arange(n) * WALL_TEXEL
    plaster = float(rng.uniform(160, 185))
    img = np.full((z.size, n), plaster, dtype=np.float32)
    period = 4.0
    phase = float(rng.uniform(0, period))
    k = np.floor((u - phase) / period)
    local = (u - phase) - k * period  # position within the period
    door = (local > 1.2) & (local < 2.1)
    frame = ((local > 1.12) & (local <= 1.2)) | ((local >= 2.1) & (local < 2.18))
    shade = 95.0 + 6.0 * rng.standard_normal(int(k.max() - k.min()) + 1).astype(np.float32)
    door_val = shade[(k - k.min()).astype(np.int64)]
    low = zr < 2.05
    img = np.where(low[:, None] & door[None, :], door_val[None, :], img)
    img = np.where((zr < 2.13)[:, None] & frame[None, :], 55.0, img)
    img[np.ix_((zr >= 2.05) & (zr < 2.13), door | frame)] = 55.0
    handle = (local > 1.9) & (local < 2.0)
    img[np.ix_((zr > 0.95) & (zr < 1.02), handle)] = 230.0
    img[zr < 0.1] = 45.0
    img[(zr > 0.9) & (zr < 0.94)] *= 0.8  # dado rail
    # A few unique notice boards between doors, so some places can be told apart.
    for c in np.flatnonzero(rng.random(int(k.max() - k.min()) + 1) < 0.25):
        start = int(((k.min() + c) * period + phase + 2.6) / WALL_TEXEL)
        w = int(0.9 / WALL_TEXEL)
        rows = np.flatnonzero((zr >= 1.2) & (zr < 1.8))
        if start >= 0 and start + w <= n and rows.size:
            img[rows[0]:rows[-1] + 1, start:start + w] = tx.poster(rng, rows.size, w, float(rng.uniform(60, 200)))
    img[zr > ceiling] = 60.0
    return img + 4.0 * tx.smooth_noise(rng, img.shape, (4.0, 4.0)) + 2.0 * rng.standard_normal(img.shape).astype(
        np.float32)


def _outer(rng: np.random.Generator, z: np.ndarray, n: int, decks: np.ndarray, ceiling: float) -> np.ndarray:
    return _panel_wall(rng, z, n, decks, ceiling, base=float(rng.uniform(95, 150)), contrast=32.0,
                       band=float(rng.uniform(30, 230)), posters=0.12, signs=2.5)


def _ramp(rng: np.random.Generator, z: np.ndarray, n: int, decks: np.ndarray, ceiling: float) -> np.ndarray:
    # One band over the whole height (a ramp wall spans both decks), with formwork joints.
    return _panel_wall(rng, z, n, decks[:1], 1e3, base=float(rng.uniform(100, 140)), contrast=35.0,
                       band=float(rng.uniform(40, 90)), posters=0.08, signs=0.0, formwork=True, wide=2.4)


def _island(rng: np.random.Generator, z: np.ndarray, n: int, decks: np.ndarray, ceiling: float) -> np.ndarray:
    return _panel_wall(rng, z, n, decks, ceiling, base=float(rng.uniform(70, 190)), contrast=40.0,
                       band=float(rng.uniform(30, 230)), posters=0.3, signs=0.0, wide=1.0)


def _hall(rng: np.random.Generator, z: np.ndarray, n: int, decks: np.ndarray, ceiling: float) -> np.ndarray:
    return _panel_wall(rng, z, n, decks, ceiling, base=float(rng.uniform(110, 160)), contrast=30.0,
                       band=float(rng.uniform(30, 230)), posters=0.1, signs=4.0, formwork=True)


STYLES: dict[str, StyleFn] = {"outer": _outer, "ramp": _ramp, "island": _island, "hall": _hall,
                              "pillar": _pillar, "core": _core, "corridor": _corridor}


# --- plane textures -----------------------------------------------------------------------------

@dataclass(frozen=True)
class _PlaneGrid:
    x: np.ndarray  # (cols,) world x of each texel column
    y: np.ndarray  # (rows,) world y of each texel row


def _concrete(rng: np.random.Generator, grid: _PlaneGrid, base: float) -> np.ndarray:
    shape = (grid.y.size, grid.x.size)
    img = base + 12.0 * tx.smooth_noise(rng, shape, (16.0, 16.0)) + 5.0 * tx.smooth_noise(rng, shape, (3.0, 3.0))
    stains = tx.smooth_noise(rng, shape, (30.0, 30.0))
    img = np.where(stains > 1.6, img * 0.7, img)
    return (img + 2.0 * rng.standard_normal(shape).astype(np.float32)).astype(np.float32)


def _lines_x(grid: _PlaneGrid, xs: np.ndarray, y0: float, y1: float, width: float) -> np.ndarray:
    """Mask of lines running along y at positions ``xs`` between y0 and y1."""
    near = np.min(np.abs(grid.x[:, None] - xs[None, :]), axis=1) < width / 2
    return ((grid.y >= y0) & (grid.y < y1))[:, None] & near[None, :]


def _lines_y(grid: _PlaneGrid, ys: np.ndarray, x0: float, x1: float, width: float) -> np.ndarray:
    near = np.min(np.abs(grid.y[:, None] - ys[None, :]), axis=1) < width / 2
    return near[:, None] & ((grid.x >= x0) & (grid.x < x1))[None, :]


def _light_pools(grid: _PlaneGrid, lights: np.ndarray, sigma: float) -> np.ndarray:
    """Brightness gain under ceiling lights: a Gaussian pool per light, summed light by light."""
    acc = np.zeros((grid.y.size, grid.x.size), dtype=np.float32)
    for lx, ly in lights:
        gx = np.exp(-0.5 * ((grid.x - lx) / sigma) ** 2).astype(np.float32)
        gy = np.exp(-0.5 * ((grid.y - ly) / sigma) ** 2).astype(np.float32)
        acc += gy[:, None] * gx[None, :]
    return (1.0 + 0.35 * np.minimum(acc, 1.0)).astype(np.float32)


def _carpark_lights() -> np.ndarray:
    xs = np.array([5.0, 12.5, 20.0, 27.5, 35.0])
    ys = np.array([5.0, 16.0, 27.0])
    return np.array([(x, y) for x in xs for y in ys] + [(43.0, y) for y in (4.0, 12.0, 20.0, 28.0)]
                    + [(-3.0, y) for y in (4.0, 12.0, 20.0, 28.0)])


def _carpark_floor(rng: np.random.Generator, grid: _PlaneGrid, deck: int) -> np.ndarray:
    img = _concrete(rng, grid, 100.0 + 18.0 * deck)
    paint = 205.0 if deck == 0 else 175.0
    bays_x = np.arange(7.5, 33.0, 2.5)
    mask = np.zeros(img.shape, dtype=bool)
    for y0, y1 in ((8.5, 13.0), (19.0, 23.5), (0.3, 2.2), (29.8, 31.7)):
        mask |= _lines_x(grid, bays_x, y0, y1, 0.1)
    mask |= _lines_y(grid, np.array([8.5, 23.5]), 7.5, 32.5, 0.1)
    # dashed aisle centre lines
    dash = (np.floor(grid.x / 1.5) % 2 == 0)[None, :] | (np.floor(grid.y / 1.5) % 2 == 0)[:, None]
    centre = _lines_y(grid, np.array([5.0, 27.0]), 2.0, 38.0, 0.12) | _lines_x(grid, np.array([5.0, 20.0, 35.0]),
                                                                              2.0, 30.0, 0.12)
    mask |= centre & dash
    img[mask] = paint
    # Ramp surfaces (outside the deck's footprint): chevrons across the slope.
    for x0, x1 in ((40.0, 46.0), (-6.0, 0.0)):
        cols = (grid.x >= x0) & (grid.x < x1)
        xc = (x0 + x1) / 2
        chevron = (np.mod(grid.y[:, None] + 0.6 * np.abs(grid.x[None, :] - xc), 1.8) < 0.25) & cols[None, :]
        img[chevron] = 185.0
    img *= _light_pools(grid, _carpark_lights(), 1.8)
    return img


def _carpark_ceiling(rng: np.random.Generator, grid: _PlaneGrid, deck: int) -> np.ndarray:
    img = _concrete(rng, grid, 75.0 + 8.0 * deck)
    beams = (np.mod(grid.x - 1.25, 5.0) < 0.45)[None, :] & np.ones((grid.y.size, 1), dtype=bool)
    img[beams] = 45.0
    edges = (np.abs(np.mod(grid.x - 1.25, 5.0) - 0.47) < 0.04)[None, :] & np.ones((grid.y.size, 1), dtype=bool)
    img[edges] = 120.0
    lights = _carpark_lights()
    lit = np.zeros(img.shape, dtype=bool)
    for lx, ly in lights:
        lit |= (np.abs(grid.y - ly) < 0.12)[:, None] & (np.abs(grid.x - lx) < 0.7)[None, :]
    img[lit] = 250.0
    pipes = _lines_x(grid, np.array([2.2, 17.6, 38.1]), -1.0, 33.0, 0.15)
    img[pipes] = 150.0 + 20.0 * deck
    return img


def _corridor_floor(rng: np.random.Generator, grid: _PlaneGrid, deck: int) -> np.ndarray:
    tile = 0.6
    ti = np.floor(grid.x / tile).astype(np.int64)
    tj = np.floor(grid.y / tile).astype(np.int64)
    values = 125.0 + 10.0 * rng.standard_normal((tj.max() - tj.min() + 1, ti.max() - ti.min() + 1))
    img = values[(tj - tj.min())[:, None], (ti - ti.min())[None, :]].astype(np.float32)
    joints = (np.mod(grid.x, tile) < PLANE_TEXEL)[None, :] | (np.mod(grid.y, tile) < PLANE_TEXEL)[:, None]
    img[joints] = 80.0
    return img + 3.0 * tx.smooth_noise(rng, img.shape, (4.0, 4.0))


def _corridor_ceiling(rng: np.random.Generator, grid: _PlaneGrid, deck: int) -> np.ndarray:
    tile = 0.6
    img = np.full((grid.y.size, grid.x.size), 190.0, dtype=np.float32)
    joints = (np.mod(grid.x, tile) < PLANE_TEXEL)[None, :] | (np.mod(grid.y, tile) < PLANE_TEXEL)[:, None]
    img[joints] = 120.0
    panel = ((np.mod(grid.x, 2.4) > 0.6) & (np.mod(grid.x, 2.4) < 1.2))[None, :] & \
        ((np.mod(grid.y - 0.6, 12.0) < 0.6) | (np.mod(grid.y - 11.4, 12.0) < 0.6))[:, None]
    img[panel] = 250.0
    return img + 3.0 * tx.smooth_noise(rng, img.shape, (4.0, 4.0))


def _hall_floor(rng: np.random.Generator, grid: _PlaneGrid, deck: int) -> np.ndarray:
    img = _concrete(rng, grid, 115.0)
    # Painted hall markings: a grid of 3 m squares and two circles round the islands.
    lines = _lines_x(grid, np.arange(0.0, 37.0, 3.0), 0.0, 18.0, 0.08) | _lines_y(grid, np.arange(0.0, 19.0, 3.0),
                                                                                0.0, 36.0, 0.08)
    img[lines] = 170.0
    for cx in (10.0, 26.0):
        r = np.hypot(grid.x[None, :] - cx, grid.y[:, None] - 9.0)
        img[np.abs(r - 3.2) < 0.1] = 210.0
    lights = np.array([(x, y) for x in np.arange(3.0, 36.0, 6.0) for y in (4.5, 13.5)])
    return img * _light_pools(grid, lights, 2.5)


def _hall_ceiling(rng: np.random.Generator, grid: _PlaneGrid, deck: int) -> np.ndarray:
    img = _concrete(rng, grid, 95.0)
    truss = _lines_x(grid, np.arange(0.0, 37.0, 3.0), -1.0, 19.0, 0.3) | _lines_y(grid, np.array([4.5, 13.5]),
                                                                                -1.0, 37.0, 0.25)
    img[truss] = 50.0
    lit = np.zeros(img.shape, dtype=bool)
    for lx in np.arange(3.0, 36.0, 6.0):
        for ly in (4.5, 13.5):
            lit |= (np.abs(grid.y - ly) < 0.4)[:, None] & (np.abs(grid.x - lx) < 0.4)[None, :]
    img[lit] = 250.0
    return img


# --- plans --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Plan:
    name: str
    floors: tuple[float, ...]
    ceiling: float
    bounds: tuple[float, float, float, float]  # x0, x1, y0, y1 of the plane textures
    views: tuple[str, ...]
    view_deck: tuple[int, ...]
    regions: tuple[tuple[float, float, float, float, str], ...]
    deck_views: tuple[str, ...]
    walls: tuple[WallSpec, ...]
    floor_fn: Callable[[np.random.Generator, _PlaneGrid, int], np.ndarray]
    ceiling_fn: Callable[[np.random.Generator, _PlaneGrid, int], np.ndarray]
    contrast: float
    """Gray levels are squeezed towards mid-gray by this factor (see ``build_world``)."""
    twin_decks: bool = False
    """Every deck looks exactly like deck 0 (walls, floor, ceiling): a place on one deck is only told
    from the same place on another by its height (the aliasing case loop closure must refuse)."""


def _box(x0: float, y0: float, x1: float, y1: float, views: tuple[str, ...], style: str,
         floor: int | None) -> list[WallSpec]:
    """Four walls of an axis-aligned box, counter-clockwise."""
    pts = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    return [WallSpec(pts[i], pts[(i + 1) % 4], views, style, floor) for i in range(4)]


def _carpark_plan() -> _Plan:
    deck0, deck1 = ("deck0", "west_ramp"), ("deck1", "east_ramp")
    every = ("deck0", "deck1", "east_ramp", "west_ramp")
    walls: list[WallSpec] = []
    # Outer walls of the 40 x 32 m decks. East and west walls are tall (shared by both decks); the
    # ramp openings at y 2-8 (deck 0) and y 24-30 (deck 1) are walls only where the other deck is.
    for x in (40.0, 0.0):
        for y0, y1, views in ((0.0, 2.0, every), (2.0, 8.0, deck1), (8.0, 24.0, every), (24.0, 30.0, deck0),
                              (30.0, 32.0, every)):
            walls.append(WallSpec((x, y0), (x, y1), views, "outer", None))
    for deck, views in ((0, deck0), (1, deck1)):
        walls.append(WallSpec((0.0, 0.0), (40.0, 0.0), views, "outer", deck))
        walls.append(WallSpec((40.0, 32.0), (0.0, 32.0), views, "outer", deck))
        for px, py in ((10, 10), (15, 10), (25, 10), (30, 10), (25, 16), (30, 16), (10, 22), (15, 22), (25, 22),
                       (30, 22)):
            walls += _box(px - 0.3, py - 0.3, px + 0.3, py + 0.3, views, "pillar", deck)
        walls += _box(9.0, 13.0, 14.0, 17.0, views, "core", deck)
    # Ramp corridors outside the east and west walls (6 m wide, closed at both ends).
    for x_in, x_out in ((40.0, 46.0), (0.0, -6.0)):
        walls.append(WallSpec((x_out, 0.0), (x_out, 32.0), every, "ramp", None))
        walls.append(WallSpec((x_in, 0.0), (x_out, 0.0), every, "ramp", None))
        walls.append(WallSpec((x_in, 32.0), (x_out, 32.0), every, "ramp", None))
    return _Plan(
        name="carpark", floors=(0.0, 3.0), ceiling=2.6, bounds=(-7.0, 47.0, -1.0, 33.0),
        views=every, view_deck=(0, 1, 1, 0),
        regions=((40.0, 1e9, -1e9, 1e9, "east_ramp"), (-1e9, 0.0, -1e9, 1e9, "west_ramp")),
        deck_views=("deck0", "deck1"), walls=tuple(walls), floor_fn=_carpark_floor, ceiling_fn=_carpark_ceiling,
        contrast=0.3)


def _ring_plan(name: str, length: float, depth: float, width: float) -> _Plan:
    """An office corridor ring: the space between a ``length`` x ``depth`` box and one ``width`` inside it
    (metres), one floor."""
    views = ("ring",)
    walls = (_box(0.0, 0.0, length, depth, views, "corridor", 0)
             + _box(width, width, length - width, depth - width, views, "corridor", 0))
    return _Plan(name=name, floors=(0.0,), ceiling=2.5, bounds=(-1.0, length + 1.0, -1.0, depth + 1.0), views=views,
                 view_deck=(0,), regions=(), deck_views=("ring",), walls=tuple(walls),
                 floor_fn=_corridor_floor, ceiling_fn=_corridor_ceiling, contrast=0.17)


def _corridor_plan() -> _Plan:
    return _ring_plan("corridor", 32.0, 12.0, 2.4)


def _figure8_plan() -> _Plan:
    views = ("hall",)
    walls = _box(0.0, 0.0, 36.0, 18.0, views, "hall", 0)
    for cx in (10.0, 26.0):
        walls += _box(cx - 2.0, 7.0, cx + 2.0, 11.0, views, "island", 0)
    for px, py in ((4.0, 2.5), (32.0, 2.5), (4.0, 15.5), (32.0, 15.5), (18.0, 2.0), (18.0, 16.0)):
        walls += _box(px - 0.3, py - 0.3, px + 0.3, py + 0.3, views, "pillar", 0)
    return _Plan(name="figure8", floors=(0.0,), ceiling=4.0, bounds=(-1.0, 37.0, -1.0, 19.0), views=views,
                 view_deck=(0,), regions=(), deck_views=("hall",), walls=tuple(walls),
                 floor_fn=_hall_floor, ceiling_fn=_hall_ceiling, contrast=0.17)


def _carpark_twin_plan() -> _Plan:
    return dataclasses.replace(_carpark_plan(), name="carpark-twin", twin_decks=True)


def _carpark_loops_plan() -> _Plan:
    return dataclasses.replace(_carpark_plan(), name="carpark-loops")


def _corridor_twice_plan() -> _Plan:
    return dataclasses.replace(_corridor_plan(), name="corridor-twice")


def _corridor_ring_plan() -> _Plan:
    # A building-sized ring (80 x 32 m outside, 3 m wide): a straight of 74 m shows the same door 18 times.
    return _ring_plan("corridor-ring", 80.0, 32.0, 3.0)


PLANS: dict[str, Callable[[], _Plan]] = {"carpark": _carpark_plan, "corridor": _corridor_plan,
                                         "figure8": _figure8_plan, "carpark-twin": _carpark_twin_plan,
                                         "corridor-twice": _corridor_twice_plan, "corridor-ring": _corridor_ring_plan,
                                         "carpark-loops": _carpark_loops_plan}


def _twin_decks(plan: _Plan, atlas: np.ndarray, z: np.ndarray, col0: np.ndarray, cols: np.ndarray) -> None:
    """Give every deck above deck 0 deck 0's wall texture, in place: the band of rows from just below deck
    0's floor to just above its ceiling is copied up by each deck's height (a whole number of texels),
    for shared walls into their own columns, for a deck's own walls from the deck-0 wall on the same line."""
    base = plan.floors[0]
    src = np.flatnonzero((z >= base - 0.2) & (z < base + plan.ceiling + 0.2))
    for deck, floor in enumerate(plan.floors[1:], start=1):
        shift = int(round((floor - base) / WALL_TEXEL))
        for j, w in enumerate(plan.walls):
            if w.floor is not None and w.floor != deck:
                continue
            i = j if w.floor is None else next(k for k, v in enumerate(plan.walls)
                                               if v.floor == 0 and v.a == w.a and v.b == w.b)
            block = atlas[src, col0[i]:col0[i] + cols[i]].copy()
            atlas[src + shift, col0[j]:col0[j] + cols[j]] = block


@dataclass(frozen=True)
class Layout:
    """The geometry facts of a world that need no textures (cheap: no rendering set-up)."""

    name: str
    floors: tuple[float, ...]
    ceiling: float
    view_names: tuple[str, ...]

    def views_at(self, x: np.ndarray, y: np.ndarray, floor_z: np.ndarray) -> np.ndarray:
        """View index for camera positions: the first region containing (x, y), else the nearest deck's."""
        plan = PLANS[self.name]()
        index = {v: i for i, v in enumerate(plan.views)}
        return _views(tuple((r[0], r[1], r[2], r[3], index[r[4]]) for r in plan.regions),
                      tuple(index[v] for v in plan.deck_views), plan.floors, x, y, floor_z)


def layout(name: str) -> Layout:
    plan = PLANS[name]()
    return Layout(plan.name, plan.floors, plan.ceiling, plan.views)


def _tone(tex: np.ndarray, contrast: float) -> np.ndarray:
    """Clip to 8 bits, then squeeze towards mid-gray.

    NeuroSLAM's translation is 30 x the mean absolute difference of consecutive mean-normalised
    column profiles, and values above 0.4 are rejected (reference/neuroslam.md (a) "Translation").
    Real carpark footage is dim and low in contrast, so its profiles change little per frame; crisp
    synthetic textures change several times more and would have nearly every translation rejected.
    Measured on the carpark route at 0.4 m/frame: full contrast gives a median of 0.73 (2 % accepted),
    0.3 gives 0.22 (98 % accepted); the yaw estimate is the same at every contrast.
    """
    return (128.0 + contrast * (np.clip(tex, 0.0, 255.0) - 128.0)).astype(np.float32)


def build_world(name: str, seed: int) -> World:
    """The world ``name`` with textures drawn from ``seed`` (same seed, same bytes)."""
    plan = PLANS[name]()
    root = np.random.SeedSequence([seed, sum(name.encode())])
    wall_seq, plane_seq = root.spawn(2)
    floors = np.asarray(plan.floors)

    # Wall atlas: one row per texel of world height over every deck, one column block per segment.
    z_lo = floors.min() - 0.5
    z_hi = floors.max() + plan.ceiling + 0.5
    rows = tx.align(int(np.ceil((z_hi - z_lo) / WALL_TEXEL)))
    z = (z_lo + (np.arange(rows) + 0.5) * WALL_TEXEL).astype(np.float64)
    a = np.array([w.a for w in plan.walls], dtype=np.float64)
    e = np.array([w.b for w in plan.walls], dtype=np.float64) - a
    length = np.hypot(e[:, 0], e[:, 1])
    cols = np.array([tx.align(int(np.ceil(n / WALL_TEXEL)) + 1) for n in length], dtype=np.int64)
    col0 = np.concatenate(([0], np.cumsum(cols)[:-1]))
    atlas = np.empty((rows, int(cols.sum())), dtype=np.float32)
    for i, (w, rng_seq) in enumerate(zip(plan.walls, wall_seq.spawn(len(plan.walls)))):
        rng = np.random.default_rng(rng_seq)
        decks = floors if w.floor is None else floors[w.floor:w.floor + 1]
        atlas[:, col0[i]:col0[i] + cols[i]] = STYLES[w.style](rng, z, int(cols[i]), decks, plan.ceiling)
    if plan.twin_decks:
        _twin_decks(plan, atlas, z, col0, cols)
    wall_levels = tx.mip_chain(_tone(atlas, plan.contrast))

    # Plane textures: a floor and a ceiling per deck over the plan's bounds.
    x0, x1, y0, y1 = plan.bounds
    nx = tx.align(int(np.ceil((x1 - x0) / PLANE_TEXEL)))
    ny = tx.align(int(np.ceil((y1 - y0) / PLANE_TEXEL)))
    grid = _PlaneGrid(x=x0 + (np.arange(nx) + 0.5) * PLANE_TEXEL, y=y0 + (np.arange(ny) + 0.5) * PLANE_TEXEL)
    parts = [t.ravel() for t in wall_levels]
    wall_off = np.cumsum([0] + [p.size for p in parts[:-1]]).astype(np.int64)
    offsets = np.zeros((len(plan.floors), 2, tx.MIP_LEVELS), dtype=np.int64)
    pos = sum(p.size for p in parts)
    seqs = plane_seq.spawn(len(plan.floors))
    deck0 = seqs[0].spawn(2) if plan.twin_decks else None
    for deck, seq in enumerate(seqs):
        look = 0 if plan.twin_decks else deck  # twin decks: every deck drawn from deck 0's generators
        frng, crng = (np.random.default_rng(s) for s in (deck0 if deck0 is not None else seq.spawn(2)))
        for kind, tex in enumerate((plan.floor_fn(frng, grid, look), plan.ceiling_fn(crng, grid, look))):
            for level, t in enumerate(tx.mip_chain(_tone(tex, plan.contrast))):
                offsets[deck, kind, level] = pos
                parts.append(t.ravel())
                pos += t.size
    tex = np.concatenate(parts)
    if tex.size >= 2 ** 31:
        raise ValueError(f"world {name}: {tex.size} texels do not fit 32-bit indices")
    return World(
        name=plan.name, seed=seed, floors=plan.floors, ceiling=plan.ceiling, view_names=plan.views,
        view_segments=tuple(np.array([i for i, w in enumerate(plan.walls) if v in w.views], dtype=np.int64)
                            for v in plan.views),
        view_deck=plan.view_deck,
        seg_a=a, seg_e=e, seg_len=length, seg_col=col0, seg_cols=cols,
        tex=tex, wall_off=wall_off, wall_stride=np.array([t.shape[1] for t in wall_levels], dtype=np.int64),
        wall_rows=rows, z_lo=float(z_lo), plane_off=offsets, plane_shape=(ny, nx), plane_origin=(x0, y0))
