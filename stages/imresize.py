"""MATLAB-compatible ``imresize`` (bicubic, antialiased) expressed as weight matrices.

Written from the algorithm description in ``reference/neuroslam.md`` section (a), "Resize
algorithm", steps 1-7. NeuroSLAM's visual odometry and visual templates both resize with MATLAB
``imresize(img, [m n])`` (default method 'bicubic', antialiasing on when shrinking), so a faithful
port has to reproduce MATLAB's tap placement, kernel stretching and edge mirroring, not OpenCV's or
PIL's bicubic, which place and weight taps differently.

Each axis is a linear map, so it is represented here as a dense ``n_out x n_in`` matrix whose row j
holds output sample j's normalised tap weights, with the symmetric edge mirroring folded in (a tap
that mirrors onto an input sample already used by the row adds its weight to that sample's column).
Resizing a 2-D image is then ``R_rows @ img @ R_cols.T``.

Float rounding: MATLAB accumulates ``sum_t w_t * x[idx_t]`` tap by tap, in tap order. A matrix
product with mirrored taps folded together sums the same real-valued terms in a different order and
grouping, so results agree with MATLAB (and with a straight tap loop) to a few ulp, not bit for bit.
For the same reason the axis order of step 6 only affects rounding here: ``(R_r @ X) @ R_c.T`` and
``R_r @ (X @ R_c.T)`` are equal in exact arithmetic. ``imresize`` still applies the axes in
MATLAB's order so that intermediate values follow MATLAB as closely as a matrix form allows.

Pure numpy, no file I/O.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["cubic_kernel", "imresize", "resize_matrix"]


def cubic_kernel(x: np.ndarray) -> np.ndarray:
    """Keys cubic convolution kernel with a = -0.5 (spec step 1), evaluated elementwise.

    The expression mirrors MATLAB's ``cubic`` helper term by term so the floating-point result of
    each tap weight matches it.
    """
    absx = np.abs(np.asarray(x, dtype=np.float64))
    absx2 = absx * absx
    absx3 = absx2 * absx
    inner = (1.5 * absx3 - 2.5 * absx2 + 1.0) * (absx <= 1.0)
    outer = (-0.5 * absx3 + 2.5 * absx2 - 4.0 * absx + 2.0) * ((absx > 1.0) & (absx <= 2.0))
    return inner + outer


def _tap_weights(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    """Unfolded taps of one axis: ``(weights, indices)``, both ``n_out x P``, indices 0-based.

    Follows spec steps 2-4 literally, with MATLAB's 1-based output and input positions, and
    converts the mirrored indices to 0-based only at the end.
    """
    scale = n_out / n_in
    if scale < 1.0:
        # Step 2: antialiasing stretches the kernel by 1/scale and rescales its height so that
        # each output averages over the footprint of the shrunk pixel.
        def kernel(x: np.ndarray) -> np.ndarray:
            return scale * cubic_kernel(scale * x)

        width = 4.0 / scale
    else:
        kernel = cubic_kernel
        width = 4.0

    # Step 3: output sample j (1-based) sits at input coordinate u; the 0.5*(1 - 1/scale) term
    # aligns pixel *edges* of the two grids, which is MATLAB's convention.
    j = np.arange(1, n_out + 1, dtype=np.float64)
    u = j / scale + 0.5 * (1.0 - 1.0 / scale)
    left = np.floor(u - width / 2.0)
    n_taps = math.ceil(width) + 2
    positions = left[:, None] + np.arange(n_taps, dtype=np.float64)[None, :]
    weights = kernel(u[:, None] - positions)
    weights = weights / np.sum(weights, axis=1, keepdims=True)

    # Step 4: symmetric padding with the edge sample repeated, i.e. MATLAB's
    # aux = [1:n, n:-1:1]; idx = aux(mod(idx - 1, 2n) + 1).
    aux = np.concatenate([np.arange(n_in), np.arange(n_in - 1, -1, -1)])
    idx = aux[np.mod(positions.astype(np.int64) - 1, 2 * n_in)]
    return weights, idx


def resize_matrix(n_in: int, n_out: int) -> np.ndarray:
    """Dense resize matrix of one axis, float64, shape ``(n_out, n_in)``.

    Row j contains the normalised bicubic (antialiased when ``n_out < n_in``) tap weights of
    output sample j, with symmetric edge mirroring folded in, so every row sums to 1 (up to
    rounding). ``resize_matrix(n, n)`` is the identity. Step 5 of the spec (dropping taps that are
    zero in every row) is implicit: a zero weight contributes nothing to the matrix.
    """
    for name, value in (("n_in", n_in), ("n_out", n_out)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    n_in = int(n_in)
    n_out = int(n_out)
    weights, idx = _tap_weights(n_in, n_out)
    matrix = np.zeros((n_out, n_in), dtype=np.float64)
    rows = np.broadcast_to(np.arange(n_out)[:, None], idx.shape)
    # add.at, not fancy assignment: mirrored taps can hit the same input sample twice.
    np.add.at(matrix, (rows, idx), weights)
    return matrix


def imresize(img: np.ndarray, out_shape: tuple[int, int]) -> np.ndarray:
    """Resize a 2-D array like MATLAB ``imresize(img, out_shape)`` (bicubic, antialiased).

    The input is converted to float64 and the output is float64, neither rounded nor clipped
    (spec step 7). Note that MATLAB rounds and saturates when given a *uint8* image; this function
    deliberately does not, because NeuroSLAM always resizes images already converted to [0, 1].

    The axes are applied in order of increasing scale, ties going to rows first (spec step 6); with
    matrices this changes only the rounding of the result (see the module docstring).
    """
    arr = np.asarray(img)
    if arr.ndim != 2:
        raise ValueError(f"img must be 2-D, got shape {arr.shape}")
    if len(out_shape) != 2:
        raise ValueError(f"out_shape must have 2 entries, got {out_shape!r}")
    m_rows, m_cols = (int(v) for v in out_shape)
    n_rows, n_cols = arr.shape
    r_rows = resize_matrix(n_rows, m_rows)
    r_cols = resize_matrix(n_cols, m_cols)
    x = arr.astype(np.float64, copy=False)
    if m_rows / n_rows <= m_cols / n_cols:
        return (r_rows @ x) @ r_cols.T
    return r_rows @ (x @ r_cols.T)
