"""Imported first by every benchmark script: one thread per numeric library (set before numpy loads,
the targets are per core), and the checkout on sys.path so a script runs with or without an install."""

from __future__ import annotations

import os
import sys
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def best_of(fn, repeat: int, inner: int = 1) -> float:  # noqa: ANN001
    """Smallest wall time of one call of ``fn`` (seconds), over ``repeat`` rounds of ``inner`` calls: the
    host is shared, and the fastest round is the one least disturbed by its neighbours."""
    import time

    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t0) / inner)
    return best
