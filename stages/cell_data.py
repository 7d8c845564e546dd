"""Teacher data for the learned cells: network inputs (eq. 1-2, 9) and labels (eq. 7, 12).

HDCN: input the ring encoding of the input angle (37), label eq. 7's sine and cosine sums of the
teacher's U. GCN: input the three per-axis encodings (111, eq. 9), labels the sine and cosine sums of
the three marginals of the 37^3 teacher (eq. 12 then eq. 7), six numbers. Labels are multiplied by a
fixed scale so that they lie in about [-2, 2], a range an LSTM with a linear head learns well; the scale
travels with the weights and cancels in the atan2 anyway.
"""

from __future__ import annotations

import numpy as np

from stages.cann import CANN1D, CANN3D, ring_encode
from stages.sequences import SequenceSpec, random_batch, random_batch_3d

_DEFAULT_SPEC = SequenceSpec()

NUM = 37
HDCN_LABEL_SCALE = 0.02  # peak of sum(U cos x) on one ring is about 84 (cann-teacher.md, section 4)
GCN_LABEL_SCALE = 2e-4  # per-axis sums of the 37^3 net reach about 9e3


def hdcn_inputs(positions: np.ndarray) -> np.ndarray:
    """(..., T) angles in radians -> (..., T, 37) float32 network inputs (eq. 1-2)."""
    return ring_encode(positions, NUM).astype(np.float32)


def gcn_inputs(positions: np.ndarray) -> np.ndarray:
    """(..., T, 3) per-axis ring angles -> (..., T, 111) float32 network inputs (eq. 9)."""
    enc = ring_encode(positions, NUM)  # (..., T, 3, 37)
    return enc.reshape(*enc.shape[:-2], 3 * NUM).astype(np.float32)


def hdcn_labels(teacher: CANN1D, positions: np.ndarray) -> np.ndarray:
    """Scaled eq. 7 terms of the teacher driven by ``positions`` (..., T) -> (..., T, 2)."""
    num, den = teacher.decode_terms(teacher.run(positions))
    return (np.stack([num, den], axis=-1) * HDCN_LABEL_SCALE).astype(np.float32)


def gcn_labels(teacher: CANN3D, positions: np.ndarray, chunk: int = 16) -> np.ndarray:
    """Scaled per-axis eq. 7 terms of the 3-D teacher, (B, T, 3) positions -> (B, T, 6)."""
    out = []
    for start in range(0, positions.shape[0], chunk):
        terms = teacher.decode_terms(teacher.run(positions[start:start + chunk]))  # (b, T, 3, 2)
        out.append(terms.reshape(*terms.shape[:-2], 6))
    return (np.concatenate(out, axis=0) * GCN_LABEL_SCALE).astype(np.float32)


def hdcn_batch(rng: np.random.Generator, count: int, length: int, spec: SequenceSpec = _DEFAULT_SPEC,
               teacher: CANN1D | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inputs (count, T, 37), labels (count, T, 2), jump_sizes (count, T)) for fresh sequences."""
    teacher = teacher or CANN1D(num=NUM)
    positions, jumps = random_batch(rng, count, length, spec)
    return hdcn_inputs(positions), hdcn_labels(teacher, positions), jumps


def gcn_batch(rng: np.random.Generator, count: int, length: int, spec: SequenceSpec = _DEFAULT_SPEC,
              teacher: CANN3D | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inputs (count, T, 111), labels (count, T, 6), jump_sizes (count, T, 3)) for fresh sequences."""
    teacher = teacher or CANN3D(num=NUM, dtype=np.float32)
    positions, jumps = random_batch_3d(rng, count, length, spec)
    return gcn_inputs(positions), gcn_labels(teacher, positions), jumps


def decode_angles(outputs: np.ndarray) -> np.ndarray:
    """Network or label pairs (..., 2k) -> k angles (..., k) in radians: atan2(sin sum, cos sum)."""
    pairs = outputs.reshape(*outputs.shape[:-1], outputs.shape[-1] // 2, 2)
    return np.arctan2(pairs[..., 0], pairs[..., 1])
