"""How closely a learned cell network replicates its teacher: decoded position, activity, and lag.

Errors are the wrapped angular difference between the network's and the teacher's decoded positions
(eq. 7), in degrees, leaving out the ``settle_steps`` steps after any input jump larger than 90
degrees: a cross-fading teacher passes through intermediate angles there, and at a 180 degree jump its
decode flips direction on an ill-conditioned step (reference/cann-teacher.md, section 3). For the
stage-wise networks, whose output is the teacher's activity, the Pearson correlation of the learned
activity with the teacher's (U, or the SX | SY | SZ marginals) over all scored steps is reported too.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from stages.cann import TeacherParams, teacher_params, wrap_angle
from stages.cell_data import activity_size, decode_angles, gcn_activity_scale, gcn_inputs, gcn_marginals
from stages.cell_data import hdcn_inputs, split_outputs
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


def teacher_of(weights: Any) -> TeacherParams:
    """The teacher recorded in a weights file's meta; the earlier (unrecorded) weights were trained on
    ``brainpy-example`` at 37 cells."""
    raw = dict(getattr(weights, "meta", {})).get("teacher")
    return teacher_params(json.loads(raw)) if raw else teacher_params("brainpy-example")


def angle_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs(wrap_angle(np.asarray(a) - np.asarray(b))))


def ring_tracking_rms(decoded: np.ndarray, reference: np.ndarray, period: float) -> float:
    """RMS of the wrapped difference ``decoded - reference`` on a ring of ``period`` (the same units),
    after removing their mean circular offset: where a backend's packet starts is its own convention
    (NeuroSLAM's grid at cell 17, the learned cells at 0), how far it then strays from its input is
    what path integration is judged by. NaN for no samples."""
    d = np.asarray(decoded, dtype=np.float64) - np.asarray(reference, dtype=np.float64)
    if d.size == 0:
        return float("nan")
    phase = np.exp(2j * np.pi * d / period)
    offset = np.angle(phase.mean()) * period / (2 * np.pi)
    e = (d - offset + period / 2) % period - period / 2
    return float(np.sqrt(np.mean(e**2)))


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


class _Corr:
    """Running Pearson correlation over many arrays."""

    def __init__(self) -> None:
        self.n = 0
        self.s = np.zeros(5)  # sum x, sum y, sum xx, sum yy, sum xy

    def add(self, x: np.ndarray, y: np.ndarray) -> None:
        x, y = np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()
        self.n += x.size
        self.s += [x.sum(), y.sum(), x @ x, y @ y, x @ y]

    def value(self) -> float | None:
        if self.n == 0:
            return None
        n, (sx, sy, sxx, syy, sxy) = self.n, self.s
        return float((sxy - sx * sy / n) / np.sqrt((sxx - sx * sx / n) * (syy - sy * sy / n)))


def evaluate_hdcn(net: Any, rng: np.random.Generator, sequences: int = 20, length: int | None = None,
                  settle_steps: int = 10, teacher: TeacherParams | None = None,
                  keep: list | None = None) -> dict[str, Any]:
    """HDCN against its 1D teacher on fresh random test sequences (3,750-5,000 steps unless ``length``).

    Returns the decode stats (``mean_abs_deg`` ...) and ``activity_corr`` (None for end-to-end nets).
    ``keep``: a list that receives (positions, net angles, teacher angles, net activity, teacher U) per
    sequence, for plots."""
    tp = teacher or teacher_of(net.weights)
    t = tp.ring()
    act = activity_size(net.weights)
    corr = _Corr()
    errs, masks = [], []
    for n in _lengths(rng, sequences, length):
        pos, jumps = random_batch(rng, 1, n)
        y, _ = net.run(hdcn_inputs(pos, tp.num))
        a, terms = split_outputs(np.asarray(y, np.float64), act)
        U = t.run(pos)
        net_ang, ref = decode_angles(terms)[..., 0], t.decode(U)
        mask = scoring_mask(jumps, np.pi / 2, settle_steps)
        errs.append(angle_error_deg(net_ang, ref).ravel())
        masks.append(mask.ravel())
        if a is not None:
            corr.add(a[mask], U[mask])
        if keep is not None:
            keep.append((pos[0], net_ang[0], ref[0], None if a is None else a[0] / float(net.weights.label_scale),
                         U[0]))
    out: dict[str, Any] = stats(np.concatenate(errs), np.concatenate(masks), sequences).to_dict()
    out["activity_corr"] = corr.value()
    out["teacher"] = tp.name
    out["cells"] = tp.num
    return out


def evaluate_gcn(net: Any, rng: np.random.Generator, sequences: int = 20, length: int | None = None,
                 settle_steps: int = 10, teacher: TeacherParams | None = None,
                 keep: list | None = None) -> dict[str, Any]:
    """GCN against its num^3 teacher, per axis (``x``, ``y``, ``z`` stats), on fresh random 3-D test
    sequences; ``activity_corr`` over the three marginals (None for end-to-end nets)."""
    tp = teacher or teacher_of(net.weights)
    t = tp.torus()
    n_cells = tp.num
    act = activity_size(net.weights)
    corr = _Corr()
    errs: list[list[np.ndarray]] = [[], [], []]
    masks: list[list[np.ndarray]] = [[], [], []]
    for n in _lengths(rng, sequences, length):
        pos, jumps = random_batch_3d(rng, 1, n)
        y, _ = net.run(gcn_inputs(pos, n_cells))
        a, terms = split_outputs(np.asarray(y, np.float64), act)
        net_ang = decode_angles(terms)  # (1, T, 3)
        marg = gcn_marginals(t, pos)  # (1, T, 3, n)
        ref_ang = t.decode(marg)
        step_mask = np.ones(jumps.shape[:2], bool)
        for axis in range(3):
            m = scoring_mask(jumps[..., axis], np.pi / 2, settle_steps)
            step_mask &= m
            errs[axis].append(angle_error_deg(net_ang[..., axis], ref_ang[..., axis]).ravel())
            masks[axis].append(m.ravel())
        if a is not None:
            corr.add(a[step_mask], marg.reshape(*marg.shape[:2], -1)[step_mask] * gcn_activity_scale(n_cells))
        if keep is not None:
            keep.append((pos[0], net_ang[0], ref_ang[0],
                         None if a is None else a[0].reshape(-1, 3, n_cells) / gcn_activity_scale(n_cells), marg[0]))
    out: dict[str, Any] = {name: stats(np.concatenate(errs[i]), np.concatenate(masks[i]), sequences).to_dict()
                           for i, name in enumerate("xyz")}
    out["activity_corr"] = corr.value()
    out["teacher"] = tp.name
    out["cells"] = tp.num
    return out


def lag_frames(decoded: np.ndarray, target: np.ndarray, max_shift: int = 10) -> float:
    """How many frames ``decoded`` trails ``target`` (angles, radians, one per frame), by cross-correlation.

    Both are unwrapped and differenced (the per-frame increments, so a constant offset does not count);
    the increments' cross-correlation is taken at shifts -max_shift..max_shift and its peak refined by a
    parabola through the best shift and its neighbours. Positive: decoded lags. 0 for a still input.
    """
    d = np.diff(np.unwrap(np.asarray(decoded, np.float64)))
    t = np.diff(np.unwrap(np.asarray(target, np.float64)))
    n = min(len(d), len(t))
    d, t = d[:n] - d[:n].mean(), t[:n] - t[:n].mean()
    if n < 2 * max_shift + 3 or not np.any(t):
        return 0.0
    shifts = np.arange(-max_shift, max_shift + 1)
    cc = np.array([np.dot(d[max(0, s):n + min(0, s)], t[max(0, -s):n - max(0, s)]) for s in shifts])
    k = int(np.argmax(cc))
    if 0 < k < len(cc) - 1:
        a, b, c = cc[k - 1], cc[k], cc[k + 1]
        den = a - 2 * b + c
        off = 0.5 * (a - c) / den if den != 0 else 0.0
    else:
        off = 0.0
    return float(shifts[k] + off)


def run_lag(hd_states: list) -> dict[str, float]:
    """Lag and error of a run's decoded yaw against its integrated input (``HdcState`` messages)."""
    yaw = np.array([s.yaw_rad for s in hd_states])
    target = np.array([s.yaw_input_rad for s in hd_states])
    err = angle_error_deg(yaw, target)
    return {"frames": len(hd_states), "lag_frames": lag_frames(yaw, target), "mean_abs_deg": float(err.mean()),
            "max_abs_deg": float(err.max()),
            "turned_deg": float(np.degrees(np.ptp(np.unwrap(target)))) if len(target) else 0.0}
