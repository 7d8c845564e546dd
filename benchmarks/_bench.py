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


def print_table(title: str, rows: list[tuple[str, str, str, str]]) -> None:
    """``rows`` of (measurement, value, unit, target) under ``title``, columns aligned."""
    print(title)
    header = ("measurement", "value", "unit", "target")
    widths = [max(len(r[i]) for r in [*rows, header]) for i in range(4)]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths))
    print(line)
    print("-" * len(line))
    for r in rows:
        print("  ".join([r[0].ljust(widths[0]), r[1].rjust(widths[1]), r[2].ljust(widths[2]), r[3]]))


def png_blobs(folder: Path) -> list:
    """The bytes of every PNG in ``folder`` (sorted), as uint8 arrays for cv2.imdecode; [] if none."""
    import numpy as np

    return [np.frombuffer(p.read_bytes(), dtype=np.uint8) for p in sorted(Path(folder).glob("*.png"))]
