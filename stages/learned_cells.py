"""What the ``hdcn`` and ``gcn`` stages share: backend choice, weights resolution, ring geometry.

Ring angles are radians in [-pi, pi); NeuroSLAM's cell units map one turn of a ring to
``cells_per_ring`` cells (36 in NeuroSLAM: the 37 neurons of the BrainPy grid span 36 intervals).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from models import shipped
from pipeline.stage import StageError
from stages.cellnet import CellNet, WeightsError, load_weights, weights_sha256

BACKENDS = ("ann", "cann")


def check_params(backend: str, cells_per_ring: float, activity_every: int) -> None:
    """Validation of the parameters the hdcn and gcn stages share (ValueError names the field)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if cells_per_ring <= 0:
        raise ValueError(f"cells_per_ring must be positive, got {cells_per_ring}")
    if activity_every < 0:
        raise ValueError(f"activity_every must be >= 0, got {activity_every}")


def weights_path(stage: str, weights: str) -> Path:
    return Path(weights) if weights else shipped(stage)


def load_net(stage: str, weights: str, input_size: int, output_size: int) -> tuple[CellNet, str]:
    """The network and the sha256 of its weights file; a clear error names a bad or missing file."""
    path = weights_path(stage, weights)
    if not path.is_file():
        hint = f"train them with `pipeline train {stage}`" if not weights else "check --set " + stage + ".weights"
        raise StageError(f"stage {stage}: weights file {path} not found; {hint}")
    try:
        w = load_weights(path)
    except WeightsError as exc:
        raise StageError(f"stage {stage}: {exc}") from None
    if w.config.input_size != input_size or w.config.output_size != output_size:
        raise StageError(f"stage {stage}: {path} is a {w.config.input_size}->{w.config.output_size} network; "
                         f"{stage} needs {input_size}->{output_size}")
    return CellNet(w), weights_sha256(path)


def provenance(stage: str, backend: str, weights: str, model_sha256: str) -> dict[str, str]:
    """The stage record's extra fields: the backend, and for the network its weights and their sha256."""
    if not model_sha256:
        return {"backend": backend}
    return {"backend": backend, "model_sha256": model_sha256, "weights": str(weights_path(stage, weights))}


def to_cells(angle: float, cells_per_ring: float) -> float:
    """Ring angle (radians) -> position in cells in [0, cells_per_ring)."""
    c = (angle % (2 * math.pi)) / (2 * math.pi) * cells_per_ring
    return 0.0 if c >= cells_per_ring else c


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def activity_due(frame: int, every: int) -> bool:
    return every > 0 and frame % every == 0


def as_tuple(values: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(values, dtype=np.float64).ravel())
