"""What the ``hdcn`` and ``gcn`` stages share: backend choice, weights resolution, ring geometry, and how a
visual-template match corrects the backends that cannot take injected energy.

Ring angles are radians in [-pi, pi); NeuroSLAM's cell units map one turn of a ring to
``cells_per_ring`` cells (36 in NeuroSLAM: the 37 neurons of the BrainPy grid span 36 intervals).

Backends: ``ann`` (the learned HDCN/GCN), ``cann`` (the CANN teacher run online) and ``neuroslam``
(NeuroSLAM's own attractors, ``stages.neuroslam_cells``).

Visual templates (/vt/match). NeuroSLAM injects energy at the matched template's stored cell, and the
attractor dynamics then pull the packet there (neuroslam.md section c step 1). The learned cells and the
teacher have no such state to add energy to: their state follows their input. So they get the correction
the paper's authors describe, a shift of the decoded state toward the stored one shaped by their
difference, applied to the integrated input of each ring (so it persists in later frames), on every frame
where NeuroSLAM would inject (``inject`` and ``energy > 0``)::

    delta = circular difference (stored - decoded), NeuroSLAM cells (36 per turn), in [-18, 18)
    shift = vt_gain * delta * exp(-delta^2 / (2 vt_sigma_cells^2))

``decoded`` is the state the backend decoded at the previous frame (the state the injection would act on
in NeuroSLAM). The pull is Gaussian-shaped: close states are pulled by about ``vt_gain`` of the gap per
injecting frame, far ones (likely false matches) hardly at all; the largest shift, at ``delta = sigma``,
is ``vt_gain * sigma * exp(-1/2)`` cells per frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models import shipped
from pipeline.stage import StageError
from schemas import VtMatch
from stages.cellnet import CellNet, WeightsError, load_weights, weights_sha256

BACKENDS = ("ann", "cann", "neuroslam")
NEUROSLAM_CELLS = 36.0
"""Cells per turn of every NeuroSLAM ring; the stored states of /vt/match are in these units."""


@dataclass(frozen=True)
class TemplateCueParams:
    """What the hdcn and gcn stages share about /vt/match (their Params derive from this)."""

    vt_inject: bool = True
    """Use /vt/match when present: on frames where NeuroSLAM injects, neuroslam adds the energy at the
    template's stored cell; ann/cann shift their integrated input (ring positions, or the dead-reckoned
    position per axis) toward the stored state."""

    vt_gain: float = 0.2
    """ann/cann: fraction of the gap to a template's stored state closed per injecting frame, for close
    states (the pull is vt_gain * delta * exp(-delta^2 / (2 vt_sigma_cells^2)), delta in NeuroSLAM cells)."""

    vt_sigma_cells: float = 3.0
    """ann/cann: width of that pull in NeuroSLAM cells (36 per turn); stored states far beyond it are
    treated as false matches and barely pull."""


def check_params(backend: str, cells_per_ring: float, activity_every: int, vt_gain: float = 0.0,
                 vt_sigma_cells: float = 1.0) -> None:
    """Validation of the parameters the hdcn and gcn stages share (ValueError names the field)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if not cells_per_ring > 0:
        raise ValueError(f"cells_per_ring must be positive, got {cells_per_ring}")
    if backend == "neuroslam" and cells_per_ring != NEUROSLAM_CELLS:
        raise ValueError(f"cells_per_ring must be 36 for backend neuroslam (its rings have 36 cells), "
                         f"got {cells_per_ring}")
    if activity_every < 0:
        raise ValueError(f"activity_every must be >= 0, got {activity_every}")
    if not 0.0 <= vt_gain <= 1.0:
        raise ValueError(f"vt_gain must be in [0, 1], got {vt_gain}")
    if not vt_sigma_cells > 0:
        raise ValueError(f"vt_sigma_cells must be positive, got {vt_sigma_cells}")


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


def cells_to_rad(cells: float, cells_per_ring: float) -> float:
    """Position in cells -> ring angle in (-pi, pi] (the HdcState convention)."""
    a = (cells % cells_per_ring) * (2 * math.pi / cells_per_ring)
    return a - 2 * math.pi if a > math.pi else a


def fold_cells(cells: float, cells_per_ring: float) -> float:
    """Decoded cells into [0, cells_per_ring): np.mod can round a tiny negative angle up to a full turn."""
    return 0.0 if cells >= cells_per_ring else float(cells)


def vt_pull(stored_cells: float, decoded_cells: float, gain: float, sigma_cells: float) -> float:
    """The learned backends' template correction (module docstring), NeuroSLAM cells: the shift toward
    ``stored_cells`` of a ring decoded at ``decoded_cells``."""
    n = NEUROSLAM_CELLS
    delta = (stored_cells - decoded_cells + n / 2) % n - n / 2
    return gain * delta * math.exp(-(delta * delta) / (2.0 * sigma_cells * sigma_cells))


def vt_injects(match: VtMatch | None, enabled: bool, group: str) -> bool:
    """Whether a /vt/match message asks for NeuroSLAM's injection this frame (``inject`` and energy > 0)
    into the ``group`` ("gc" or "hdc") of cells, whose stored state must be a real one."""
    if not (enabled and match is not None and match.inject and match.energy > 0):
        return False
    return bool(match.stored_gc_valid if group == "gc" else match.stored_hdc_valid)


def activity_due(frame: int, every: int) -> bool:
    return every > 0 and frame % every == 0


def as_tuple(values: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(values, dtype=np.float64).ravel())
