"""Generate ``brainpy_paper_traces.npz``: the authors' teacher run by BrainPy itself (not a dependency).

Run once, in a scratch environment with ``pip install brainpy jax jaxlib`` (brainpy 2.8.2, jax 0.10.2 were
used): ``python tests/reference/make_brainpy_paper_traces.py``. The model is written from the facts in
reference/authors-code.md section 1 (tau 0.1, J0 0.4, k 8.1, a 0.5, A 10, rho = N / 2 pi in the
normalisation and in the 1D recurrence, linspace(-pi, pi, N) grid, BrainPy's wrapped distance) and is
integrated by ``bp.odeint``'s default method (Euler) at dt 0.1, one step per input sample, float32 as
JAX computes by default. Stored: the input positions and U after every step, for N = 25 and 37 on
three schedules (hold, smooth ramp at 0.03 rad/step, jumps of 90 and 180 degrees with pauses).
"""

from __future__ import annotations

from pathlib import Path

import brainpy as bp
import brainpy.math as bm
import numpy as np


def _model(num: int):
    tau, k, a, A, J0 = 0.1, 8.1, 0.5, 10.0, 0.4
    z_min, z_max = -np.pi, np.pi
    z_range = z_max - z_min
    x = bm.linspace(z_min, z_max, num)
    rho = num / z_range

    def dist(d):
        d = bm.remainder(d, z_range)
        return bm.where(d > 0.5 * z_range, d - z_range, d)

    d = dist(x[:, None] - x[None, :])
    conn = J0 * bm.exp(-0.5 * bm.square(d / a)) / (bm.sqrt(2 * bm.pi) * a)

    def derivative(u, t, irec, iext):
        return (-u + irec + iext) / tau

    integral = bp.odeint(derivative)  # BrainPy's default method: Euler

    def stimulus(pos):
        return A * bm.exp(-0.25 * bm.square(dist(x - pos) / a))

    def step(u, pos, t):
        r1 = bm.square(u)
        r2 = 1.0 + k * rho * bm.sum(r1)
        r = r1 / r2
        irec = rho * bm.dot(conn, r)
        return integral(u, t, irec, stimulus(pos), dt=0.1)

    return step


def schedules(T: int = 300) -> dict[str, np.ndarray]:
    hold = np.full(T, 0.7)
    ramp = np.remainder(-2.0 + 0.03 * np.arange(T) + np.pi, 2 * np.pi) - np.pi
    jumps = np.concatenate([np.full(60, 0.3), np.full(60, 0.3 + np.pi / 2), np.full(60, 0.3 + np.pi / 2 - np.pi),
                            0.3 + 0.02 * np.arange(120)])
    return {"hold": hold, "ramp": ramp, "jumps": np.remainder(jumps + np.pi, 2 * np.pi) - np.pi}


def main() -> None:
    out: dict[str, np.ndarray] = {"brainpy_version": np.array(bp.__version__)}
    for num in (25, 37):
        step = _model(num)
        for name, pos in schedules().items():
            u = bm.zeros(num)
            us = []
            for t, p in enumerate(pos):
                u = step(u, float(p), t * 0.1)
                us.append(np.asarray(u))
            out[f"pos_{name}"] = pos
            out[f"U_{num}_{name}"] = np.stack(us).astype(np.float32)
    path = Path(__file__).with_name("brainpy_paper_traces.npz")
    np.savez_compressed(path, **out)
    print(path)


if __name__ == "__main__":
    main()
