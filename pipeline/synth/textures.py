"""Procedural textures: seeded patterns for walls, floors and ceilings, and their mip chains.

Everything is generated once per world (not per frame), vectorized over texels. Gray levels are
float32 in [0, 255]. Wall textures are indexed (height row, position column); plane textures
(floor, ceiling) are indexed (y row, x column).

What the patterns are for:
- walls carry vertical stripes and posters of varied widths and brightness, so that every image
  column profile has strong horizontal detail (NeuroSLAM's yaw and translation come from matching
  column profiles, reference/neuroslam.md (a)) and every wall looks different from every other
  (visual templates must tell places apart, neuroslam.md (b));
- walls, floors and ceilings carry horizontal bands, beams and lights, so that a change of camera
  height moves image rows (the height estimate matches row profiles).
"""

from __future__ import annotations

import numpy as np

MIP_LEVELS = 4
"""Levels of every mip chain; level l averages 2^l x 2^l texels of level 0."""

ALIGN = 1 << (MIP_LEVELS - 1)
"""Texture sizes and atlas offsets are multiples of this, so each level halves exactly."""


def align(n: int) -> int:
    return -(-n // ALIGN) * ALIGN


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: tuple[float, float]) -> np.ndarray:
    """Zero-mean, unit-ish value noise: a random grid every ``cell`` texels, bilinearly interpolated.

    Separable, by gathers and elementwise arithmetic only (no BLAS, whose summation order may
    depend on the machine), so the same seed gives the same texels everywhere.
    """
    rows, cols = shape
    gr = int(np.ceil(rows / cell[0])) + 2
    gc = int(np.ceil(cols / cell[1])) + 2
    grid = rng.standard_normal((gr, gc)).astype(np.float32)
    jr, fr = _lerp_index(rows, cell[0])
    tmp = grid[jr] * (1 - fr)[:, None] + grid[jr + 1] * fr[:, None]
    jc, fc = _lerp_index(cols, cell[1])
    return (tmp[:, jc] * (1 - fc) + tmp[:, jc + 1] * fc).astype(np.float32)


def _lerp_index(n: int, cell: float) -> tuple[np.ndarray, np.ndarray]:
    u = np.arange(n) / cell
    j = np.floor(u).astype(np.int64)
    return j, (u - j).astype(np.float32)


def runs(rng: np.random.Generator, n: int, wmin: int, wmax: int) -> tuple[np.ndarray, np.ndarray]:
    """Split ``n`` texels into runs of random widths in [wmin, wmax]: (run index of each texel, run count)."""
    widths = rng.integers(wmin, wmax + 1, size=n // max(1, wmin) + 2)
    edges = np.cumsum(widths)
    count = int(np.searchsorted(edges, n, side="left")) + 1
    idx = np.searchsorted(edges, np.arange(n), side="right")
    return idx, count


def mip_chain(tex: np.ndarray, levels: int = MIP_LEVELS) -> list[np.ndarray]:
    """Level 0 and its 2x2 box reductions (dimensions must be multiples of 2^(levels-1)).

    The four texels are added in a fixed order, elementwise, so every machine gets the same bits.
    """
    out = [np.ascontiguousarray(tex, dtype=np.float32)]
    for _ in range(1, levels):
        t = out[-1]
        out.append(((t[0::2, 0::2] + t[1::2, 0::2]) + (t[0::2, 1::2] + t[1::2, 1::2])) * np.float32(0.25))
    return out


def glyph_plate(rng: np.random.Generator, rows: int, cols: int, bright: float, dark: float) -> np.ndarray:
    """A sign: a bright plate with a random 3x5-cell glyph pattern (a 'bay number'), ``rows x cols`` texels."""
    cells = rng.random((5, 3 * 2)) < 0.5
    plate = np.full((rows, cols), bright, dtype=np.float32)
    ri = (np.arange(rows) * 7 // max(rows, 1)) - 1  # 1-cell margin top and bottom
    ci = (np.arange(cols) * 8 // max(cols, 1)) - 1
    inside = (ri[:, None] >= 0) & (ri[:, None] < 5) & (ci[None, :] >= 0) & (ci[None, :] < 6)
    lit = cells[np.clip(ri, 0, 4)[:, None], np.clip(ci, 0, 5)[None, :]]
    plate[inside & lit] = dark
    return plate


def poster(rng: np.random.Generator, rows: int, cols: int, base: float) -> np.ndarray:
    """A poster: a framed random block pattern (blocks of 1/3 to 1/6 of its size), distinct per draw."""
    by = int(rng.integers(3, 7))
    bx = int(rng.integers(3, 7))
    blocks = rng.uniform(-1.0, 1.0, size=(by, bx)).astype(np.float32)
    ri = np.minimum(np.arange(rows) * by // max(rows, 1), by - 1)
    ci = np.minimum(np.arange(cols) * bx // max(cols, 1), bx - 1)
    img = base + 70.0 * blocks[ri[:, None], ci[None, :]]
    frame = max(1, min(rows, cols) // 12)
    img[:frame, :] = img[-frame:, :] = img[:, :frame] = img[:, -frame:] = 235.0 if base < 128 else 25.0
    return img.astype(np.float32)
