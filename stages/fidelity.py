"""How closely a learned cell network replicates its teacher, in decoded position.

Errors are the wrapped angular difference between the network's and the teacher's decoded positions
(eq. 7), in degrees, leaving out the ``settle_steps`` steps after any input jump larger than 90
degrees: a cross-fading teacher passes through intermediate angles there, and at a 180 degree jump its
decode flips direction on an ill-conditioned step (reference/cann-teacher.md, section 3).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from stages.cann import CANN1D, CANN3D, wrap_angle
from stages.cell_data import NUM, decode_angles, gcn_inputs, hdcn_inputs
from stages.sequences import random_batch, random_batch_3d, scoring_mask, test_length


@dataclass(frozen=True)
class FidelityStats:
    mean_abs_deg: float
    p99_abs_deg: float
    max_abs_deg: float
    sequences: int
    steps: int

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def angle_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs(wrap_angle(np.asarray(a) - np.asarray(b))))


def stats(err_deg: np.ndarray, mask: np.ndarray, sequences: int) -> FidelityStats:
    e = err_deg[mask]
    if e.size == 0:
        raise ValueError("no steps left to score")
    return FidelityStats(float(e.mean()), float(np.percentile(e, 99)), float(e.max()), sequences, int(e.size))


def score(net_angles: np.ndarray, teacher_angles: np.ndarray, jump_sizes: np.ndarray,
          settle_steps: int = 10) -> FidelityStats:
    """Stats over (B, T) angle arrays (or (B, T, 3) per axis: pass one axis at a time)."""
    mask = scoring_mask(jump_sizes, threshold_rad=np.pi / 2, settle_steps=settle_steps)
    return stats(angle_error_deg(net_angles, teacher_angles), mask, int(net_angles.shape[0]))


def _lengths(rng: np.random.Generator, count: int, length: int | None) -> list[int]:
    return [int(length) if length else int(test_length(rng)) for _ in range(count)]


def evaluate_hdcn(net: object, rng: np.random.Generator, sequences: int = 20, length: int | None = None,
                  settle_steps: int = 10) -> FidelityStats:
    """HDCN against CANN1D on fresh random test sequences (3,750-5,000 steps unless ``length``)."""
    teacher = CANN1D(num=NUM)
    errs, masks = [], []
    for n in _lengths(rng, sequences, length):
        pos, jumps = random_batch(rng, 1, n)
        y, _ = net.run(hdcn_inputs(pos))  # type: ignore[attr-defined]
        num, den = teacher.decode_terms(teacher.run(pos))
        errs.append(angle_error_deg(decode_angles(np.asarray(y))[..., 0], np.arctan2(num, den)).ravel())
        masks.append(scoring_mask(jumps, np.pi / 2, settle_steps).ravel())
    return stats(np.concatenate(errs), np.concatenate(masks), sequences)


def evaluate_gcn(net: object, rng: np.random.Generator, sequences: int = 20, length: int | None = None,
                 settle_steps: int = 10) -> dict[str, FidelityStats]:
    """GCN against the 37^3 teacher, per axis, on fresh random 3-D test sequences."""
    teacher = CANN3D(num=NUM, dtype=np.float32)
    errs: list[list[np.ndarray]] = [[], [], []]
    masks: list[list[np.ndarray]] = [[], [], []]
    for n in _lengths(rng, sequences, length):
        pos, jumps = random_batch_3d(rng, 1, n)
        y, _ = net.run(gcn_inputs(pos))  # type: ignore[attr-defined]
        net_ang = decode_angles(np.asarray(y))  # (1, T, 3)
        terms = teacher.decode_terms(teacher.run(pos))  # (1, T, 3, 2)
        ref_ang = np.arctan2(terms[..., 0], terms[..., 1])
        for axis in range(3):
            errs[axis].append(angle_error_deg(net_ang[..., axis], ref_ang[..., axis]).ravel())
            masks[axis].append(scoring_mask(jumps[..., axis], np.pi / 2, settle_steps).ravel())
    return {name: stats(np.concatenate(errs[i]), np.concatenate(masks[i]), sequences)
            for i, name in enumerate("xyz")}
