"""Teacher data for the learned cells: network inputs (eq. 1-2, 9), stimuli, activity and labels (eq. 7, 12).

HDCN: input the ring encoding of the input angle (``num`` entries, num - 1 intervals), stimulus the
teacher's input Gaussian over A, activity the teacher's U times ``HDCN_ACTIVITY_SCALE``, and eq. 7's
sine and cosine sums. GCN: input the three per-axis encodings (3 num, eq. 9), stimulus the three
per-axis Gaussians, activity the SX | SY | SZ marginals of the num^3 teacher (eq. 12) scaled to a peak
near 0.26 (the authors' 1/4000 at 37 cells), and the six sums of eq. 7 over the marginals.

Two network layouts read the same way (``split_outputs``): the stage-wise networks output
[activity, terms] (``meta["activity_size"]``), the earlier end-to-end ones only the (scaled) terms.
"""

from __future__ import annotations

import numpy as np

from stages.cann import CANN1D, CANN3D, TeacherParams, ring_encode, teacher_params
from stages.sequences import SequenceSpec, random_batch, random_batch_3d

_DEFAULT_SPEC = SequenceSpec()

NUM = 37
HDCN_LABEL_SCALE = 0.02  # end-to-end nets: the peak of sum(U cos x) on one ring is about 84
GCN_LABEL_SCALE = 2e-4  # end-to-end nets: per-axis sums of the 37^3 net reach about 9e3
HDCN_ACTIVITY_SCALE = 0.05
"""Stage-wise HDCN: U times this (the driven peak of ~10 becomes 0.5, inside the LSTM's (-1, 1))."""


def gcn_activity_scale(num: int) -> float:
    """Stage-wise GCN: the marginals times this; 1/4000 at 37 cells (the authors'), and (36 / (num - 1))^2
    of it elsewhere, since a marginal's peak grows with the square of the neurons per radian."""
    return (36.0 / (num - 1)) ** 2 / 4000.0


def hdcn_inputs(positions: np.ndarray, num: int = NUM) -> np.ndarray:
    """(..., T) angles in radians -> (..., T, num) float32 network inputs (eq. 1-2)."""
    return ring_encode(positions, num).astype(np.float32)


def gcn_inputs(positions: np.ndarray, num: int = NUM) -> np.ndarray:
    """(..., T, 3) per-axis ring angles -> (..., T, 3 num) float32 network inputs (eq. 9)."""
    enc = ring_encode(positions, num)  # (..., T, 3, num)
    return enc.reshape(*enc.shape[:-2], 3 * num).astype(np.float32)


def hdcn_labels(teacher: CANN1D, positions: np.ndarray) -> np.ndarray:
    """Scaled eq. 7 terms of the teacher driven by ``positions`` (..., T) -> (..., T, 2) (end-to-end nets)."""
    num, den = teacher.decode_terms(teacher.run(positions))
    return (np.stack([num, den], axis=-1) * HDCN_LABEL_SCALE).astype(np.float32)


def gcn_marginals(teacher: CANN3D, positions: np.ndarray, chunk: int = 16) -> np.ndarray:
    """Marginals of the 3-D teacher after every step, (B, T, 3) positions -> (B, T, 3, num) float32."""
    return np.concatenate([teacher.run(positions[s:s + chunk]) for s in range(0, positions.shape[0], chunk)]
                          ).astype(np.float32)


def gcn_labels(teacher: CANN3D, positions: np.ndarray, chunk: int = 16) -> np.ndarray:
    """Scaled per-axis eq. 7 terms of the 3-D teacher, (B, T, 3) positions -> (B, T, 6) (end-to-end nets)."""
    terms = teacher.decode_terms(gcn_marginals(teacher, positions, chunk))
    return (terms.reshape(*terms.shape[:-2], 6) * GCN_LABEL_SCALE).astype(np.float32)


def hdcn_batch(rng: np.random.Generator, count: int, length: int, spec: SequenceSpec = _DEFAULT_SPEC,
               teacher: CANN1D | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """End-to-end nets: (inputs (count, T, 37), labels (count, T, 2), jump_sizes (count, T))."""
    teacher = teacher or teacher_params("brainpy-example").ring()
    positions, jumps = random_batch(rng, count, length, spec)
    return hdcn_inputs(positions), hdcn_labels(teacher, positions), jumps


def gcn_batch(rng: np.random.Generator, count: int, length: int, spec: SequenceSpec = _DEFAULT_SPEC,
              teacher: CANN3D | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """End-to-end nets: (inputs (count, T, 111), labels (count, T, 6), jump_sizes (count, T, 3))."""
    teacher = teacher or teacher_params("brainpy-example").torus()
    positions, jumps = random_batch_3d(rng, count, length, spec)
    return gcn_inputs(positions), gcn_labels(teacher, positions), jumps


def stagewise_hdcn(tp: TeacherParams, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stage-wise HDCN data for (B, T) positions: (inputs, stimulus / A, U * HDCN_ACTIVITY_SCALE), float32."""
    t = tp.ring()
    stim = t.stimulus(positions) / t.A
    return (hdcn_inputs(positions, tp.num), stim.astype(np.float32),
            (t.run(positions) * HDCN_ACTIVITY_SCALE).astype(np.float32))


def stagewise_gcn(tp: TeacherParams, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stage-wise GCN data for (B, T, 3) positions: (inputs, per-axis Gaussians, scaled marginals), float32,
    each (B, T, 3 num) with the axes concatenated x | y | z."""
    t = tp.torus()
    n = tp.num
    stim = t.stimulus_axes(positions).reshape(*positions.shape[:-1], 3 * n)
    marg = gcn_marginals(t, positions).reshape(*positions.shape[:-1], 3 * n) * gcn_activity_scale(n)
    return gcn_inputs(positions, n), stim.astype(np.float32), marg.astype(np.float32)


def readout(tp: TeacherParams, axes: int) -> np.ndarray:
    """The fixed eq. 7 readout of the activity: (2 axes, axes num), rows (sin, cos) per axis over the
    teacher's decode weights (the duplicate neuron dropped where the teacher drops it)."""
    t = tp.ring()
    n = tp.num
    out = np.zeros((2 * axes, axes * n))
    for ax in range(axes):
        out[2 * ax, ax * n:(ax + 1) * n] = t._sin_x
        out[2 * ax + 1, ax * n:(ax + 1) * n] = t._cos_x
    return out


def activity_size(meta: dict | object) -> int:
    """Activity outputs at the front of a network's output (0 for the end-to-end nets)."""
    m = getattr(meta, "meta", meta)
    return int(dict(m).get("activity_size", 0))  # type: ignore[arg-type]


def split_outputs(y: np.ndarray, activity: int) -> tuple[np.ndarray | None, np.ndarray]:
    """A network's output (..., activity + 2k) -> (activity or None, terms (..., 2k))."""
    if activity == 0:
        return None, y
    return y[..., :activity], y[..., activity:]


def decode_angles(outputs: np.ndarray) -> np.ndarray:
    """Network or label pairs (..., 2k) -> k angles (..., k) in radians: atan2(sin sum, cos sum)."""
    pairs = outputs.reshape(*outputs.shape[:-1], outputs.shape[-1] // 2, 2)
    return np.arctan2(pairs[..., 0], pairs[..., 1])
