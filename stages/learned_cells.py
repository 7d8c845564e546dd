"""What the ``hdcn`` and ``gcn`` stages share: backend choice, weights resolution, ring geometry, and how a
visual-template match corrects the backends that cannot take injected energy.

Ring angles are radians in [-pi, pi); NeuroSLAM's cell units map one turn of a ring to
``cells_per_ring`` cells (36 in NeuroSLAM: the 37 neurons of the BrainPy grid span 36 intervals).

Backends: ``ann`` (the learned HDCN/GCN), ``cann`` (the CANN teacher run online) and ``neuroslam``
(NeuroSLAM's own attractors, ``stages.neuroslam_cells``).

Visual templates (/vt/match). NeuroSLAM injects energy at the matched template's stored cell, and the
attractor dynamics then pull the packet there (neuroslam.md section c step 1). The learned cells and the
teacher have no such state to add energy to: their state follows their input. So they shift the
integrated input of their rings (so the shift persists in later frames) toward the stored state, on
every frame where NeuroSLAM would inject (``inject`` and ``energy > 0``). x is the shortest vector from
the state decoded at the previous frame to the stored one, in NeuroSLAM cells (36 per turn), over the
group's rings (hdc: yaw, height; gc: x, y, z). Two rules (``vt_rule``):

* ``authors`` (default; authors-code.md section 3, fitted by the authors to NeuroSLAM's own injection
  response): nothing when |x| > ``vt_max_cells`` (9), else shift by m / (1 + m) x with
  m = ``vt_m0`` exp(-|x|^2 / ``vt_m_width``) (0.2, 9.1): 0.15 cells at |x| = 1, at most ~0.23 near 2-2.5,
  0.06 at 5.
* ``gaussian`` (this project's earlier rule), per ring: shift = vt_gain delta exp(-delta^2 / (2
  vt_sigma_cells^2)), delta that ring's component of x.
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
VT_RULES = ("authors", "gaussian")
NEUROSLAM_CELLS = 36.0
"""Cells per turn of every NeuroSLAM ring; the stored states of /vt/match are in these units."""


@dataclass(frozen=True)
class TemplateCueParams:
    """What the hdcn and gcn stages share about /vt/match (their Params derive from this)."""

    vt_inject: bool = True
    """Use /vt/match when present: on frames where NeuroSLAM injects, neuroslam adds the energy at the
    template's stored cell; ann/cann shift their integrated input toward the stored state."""

    vt_rule: str = "authors"
    """ann/cann: ``authors`` (m / (1 + m) x, m = vt_m0 exp(-|x|^2 / vt_m_width), none beyond vt_max_cells)
    or ``gaussian`` (vt_gain delta exp(-delta^2 / (2 vt_sigma_cells^2)) per ring); module docstring."""

    vt_m0: float = 0.2
    """authors rule: m at |x| = 0."""

    vt_m_width: float = 9.1
    """authors rule: |x|^2 scale of m, NeuroSLAM cells squared."""

    vt_max_cells: float = 9.0
    """authors rule: no shift when |x| exceeds this, NeuroSLAM cells (a likely false match)."""

    vt_gain: float = 0.2
    """gaussian rule: fraction of the gap to a template's stored state closed per injecting frame, for
    close states (delta in NeuroSLAM cells)."""

    vt_sigma_cells: float = 3.0
    """gaussian rule: width of the pull in NeuroSLAM cells (36 per turn)."""


@dataclass(frozen=True)
class TeacherBlock:
    """The ``cann`` backend's own parameters (``--set hdcn.cann.teacher=...``)."""

    teacher: str = "paper"
    """Teacher preset (``paper``, ``brainpy-example``) or a TOML file (stages.cann.teacher_params)."""

    cells: int = 37
    """Neurons per ring (BrainPy grid, the +-pi neuron doubled)."""


def check_params(backend: str, cells_per_ring: float, activity_every: int, vt_gain: float = 0.0,
                 vt_sigma_cells: float = 1.0, vt_rule: str = "authors") -> None:
    """Validation of the parameters the hdcn and gcn stages share (ValueError names the field)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if not cells_per_ring > 0:
        raise ValueError(f"cells_per_ring must be positive, got {cells_per_ring}")
    if backend == "neuroslam" and cells_per_ring != NEUROSLAM_CELLS:
        raise ValueError(f"cells_per_ring must be 36 for backend neuroslam (its rings have 36 cells), "
                         f"got {cells_per_ring}")
    if activity_every < -1:
        raise ValueError(f"activity_every must be >= -1, got {activity_every}")
    if not 0.0 <= vt_gain <= 1.0:
        raise ValueError(f"vt_gain must be in [0, 1], got {vt_gain}")
    if not vt_sigma_cells > 0:
        raise ValueError(f"vt_sigma_cells must be positive, got {vt_sigma_cells}")
    if vt_rule not in VT_RULES:
        raise ValueError(f"vt_rule must be one of {', '.join(VT_RULES)}, got {vt_rule!r}")


def activity_period(backend: str, every: int) -> int:
    """-1 (auto): every frame for ann and cann (37-111 numbers a ring group), never for neuroslam."""
    if every >= 0:
        return every
    return 0 if backend == "neuroslam" else 1


def teacher_from(block: TeacherBlock):
    from stages.cann import teacher_params

    try:
        return teacher_params(block.teacher, block.cells)
    except ValueError as exc:
        raise StageError(str(exc)) from None


def teacher_provenance(tp) -> dict[str, str]:
    """The stage record's teacher fields: its name, cells and full parameters (JSON)."""
    import json

    return {"teacher": tp.name, "cells": str(tp.num), "teacher_params": json.dumps(tp.to_dict(), sort_keys=True)}


def weights_path(stage: str, weights: str) -> Path:
    """A weights file: empty -> the shipped default (``paper`` teacher, 37 cells); a shipped variant's name
    (``brainpy-example``, ``paper-25``, ``paper-49``...) -> ``models/STAGE-NAME.npz``; else a path."""
    if not weights:
        return shipped(stage)
    if "/" not in weights and not weights.endswith(".npz"):
        return shipped(f"{stage}-{weights}")
    return Path(weights)


def load_net(stage: str, weights: str) -> tuple[CellNet, str]:
    """The network and the sha256 of its weights file; a clear error names a bad or missing file or a
    network of the wrong kind (HDCN: num -> [activity,] 2; GCN: 3 num -> [activity,] 6)."""
    path = weights_path(stage, weights)
    if not path.is_file():
        hint = f"train them with `pipeline train {stage}`" if not weights else "check --set " + stage + ".weights"
        raise StageError(f"stage {stage}: weights file {path} not found; {hint}")
    try:
        w = load_weights(path)
    except WeightsError as exc:
        raise StageError(f"stage {stage}: {exc}") from None
    terms = 2 if stage == "hdcn" else 6
    rings = 1 if stage == "hdcn" else 3
    act = int(w.meta.get("activity_size", 0))
    if w.config.output_size != act + terms or w.config.input_size % rings:
        raise StageError(f"stage {stage}: {path} is a {w.config.input_size}->{w.config.output_size} network; "
                         f"{stage} needs {rings} ring(s) in and {terms} decode terms out")
    return CellNet(w), weights_sha256(path)


def cells_of(net: CellNet, stage: str) -> int:
    """Neurons per ring of a network (its input width per ring)."""
    return net.config.input_size // (1 if stage == "hdcn" else 3)


def provenance(stage: str, backend: str, weights: str, model_sha256: str) -> dict[str, str]:
    """The stage record's extra fields: the backend, and for the network its weights and their sha256."""
    if not model_sha256:
        return {"backend": backend}
    return {"backend": backend, "model_sha256": model_sha256, "weights": str(weights_path(stage, weights))}


def to_cells(angle: float, cells_per_ring: float) -> float:
    """Ring angle (radians) -> position in cells in [0, cells_per_ring)."""
    c = (angle % (2 * math.pi)) / (2 * math.pi) * cells_per_ring
    return 0.0 if c >= cells_per_ring else c


def cells_to_rad(cells: float, cells_per_ring: float) -> float:
    """Position in cells -> ring angle in (-pi, pi] (the HdcState convention)."""
    a = (cells % cells_per_ring) * (2 * math.pi / cells_per_ring)
    return a - 2 * math.pi if a > math.pi else a


def fold_cells(cells: float, cells_per_ring: float) -> float:
    """Decoded cells into [0, cells_per_ring): np.mod can round a tiny negative angle up to a full turn."""
    return 0.0 if cells >= cells_per_ring else float(cells)


def vt_pull(stored_cells: float, decoded_cells: float, gain: float, sigma_cells: float) -> float:
    """The gaussian rule (module docstring), NeuroSLAM cells: the shift toward ``stored_cells`` of a ring
    decoded at ``decoded_cells``."""
    n = NEUROSLAM_CELLS
    delta = (stored_cells - decoded_cells + n / 2) % n - n / 2
    return gain * delta * math.exp(-(delta * delta) / (2.0 * sigma_cells * sigma_cells))


def vt_shift(stored: tuple[float, ...], decoded: tuple[float, ...], p: TemplateCueParams) -> tuple[float, ...]:
    """The shift of each ring toward the stored state, NeuroSLAM cells, by ``p.vt_rule``."""
    n = NEUROSLAM_CELLS
    x = [(s - d + n / 2) % n - n / 2 for s, d in zip(stored, decoded)]
    if p.vt_rule == "gaussian":
        return tuple(vt_pull(s, d, p.vt_gain, p.vt_sigma_cells) for s, d in zip(stored, decoded))
    r2 = sum(v * v for v in x)
    if r2 > p.vt_max_cells * p.vt_max_cells:
        return tuple(0.0 for _ in x)
    m = p.vt_m0 * math.exp(-r2 / p.vt_m_width)
    return tuple(m / (1.0 + m) * v for v in x)


def vt_injects(match: VtMatch | None, enabled: bool, group: str) -> bool:
    """Whether a /vt/match message asks for NeuroSLAM's injection this frame (``inject`` and energy > 0)
    into the ``group`` ("gc" or "hdc") of cells, whose stored state must be a real one."""
    if not (enabled and match is not None and match.inject and match.energy > 0):
        return False
    return bool(match.stored_gc_valid if group == "gc" else match.stored_hdc_valid)


def activity_due(frame: int, every: int) -> bool:
    return every > 0 and frame % every == 0


def as_tuple(values: np.ndarray) -> tuple[float, ...]:
    """An array as a flat tuple of Python floats (``tolist`` converts in C: ~20x a per-element float())."""
    return tuple(np.asarray(values, dtype=np.float64).ravel().tolist())
