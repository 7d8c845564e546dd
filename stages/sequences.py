"""Random input sequences for training and testing the learned head-direction and grid cells.

The paper (Section III-A) generates its training data "by a random process that creates sequential
information about angles": random sequence length, random patterns of change, random proportions of the
different patterns within a sequence and random values where the angle is constant; the values "vary
linearly within [-pi, pi] ... or are a constant value", with "multiple abrupt changes and pauses" and "some
abrupt situations ... but not as the main part". Training sequences have 500 steps, test sequences 3750
to 5000 (7-10x). The grid-cell data are three independent 1D sequences per item (Section III-B).

The process here (all angles in radians, wrapped to [-pi, pi); one step = one input sample = one teacher
Euler step):

* A sequence starts at a value drawn uniformly in [-pi, pi) and is cut into consecutive **segments** whose
  durations are drawn uniformly from the integers [min_segment, max_segment]; the last one is truncated at
  the sequence end.
* Each sequence first draws its own **mix** of segment kinds, w ~ Dirichlet(mix_concentration * p) with
  p = (p_ramp, p_constant, p_pause, p_jump), so the proportions differ from sequence to sequence but are p
  on average; every segment then draws its kind from w, independently of its duration (so p is also the
  expected share of steps of each kind).
* Kinds:
  - **ramp**: linear change at a signed rate, |rate| ~ U(0, max_rate) (rad/step) with probability
    1 - fast_share, else U(max_rate, max_fast_rate); sign +-1 equally likely. Defaults: 0-0.1 rad/step (the
    range visual odometry yaw rates fall in) and 10 % of ramps at 0.1-0.3 rad/step. The teacher lags by
    about 41.6 deg at 0.1 rad/step and smears above ~0.2 rad/step (cann-teacher.md), so only ~5 % of ramps
    are faster than 0.2.
  - **constant**: an abrupt jump to a value drawn uniformly in [-pi, pi), then hold (the paper's "value when
    the angle is constant"); jump size |wrap(new - old)| is then uniform in [0, pi].
  - **pause**: hold the current value, no jump.
  - **jump**: an abrupt step change of signed size +-U(min_jump, max_jump) (defaults 15-180 deg, so about
    55 % of these exceed 90 deg), after which the motion in force before it continues (the previous ramp's
    rate, or 0 after a pause or constant): a glitch or sudden acceleration in the middle of motion.
  At step 0 no jump is applied (the teacher starts from rest anyway): a first constant segment holds the
  initial value and a first jump segment continues from it.
* ``jump_sizes[t]`` is the absolute abrupt part of the change into step t (0 for smooth steps); ``rates[t]``
  the smooth part, so ``wrap(positions[t] - positions[t-1] - rates[t]) = +-jump_sizes[t]`` for t >= 1.
  ``scoring_mask`` leaves out the ``settle_steps`` (10) steps starting at every jump above 90 deg: the
  teacher needs 22-24 steps to follow a 90 deg jump to within 5 deg, and its decode flips ambiguously about
  7 steps after a 180 deg jump.

Everything is pure numpy and deterministic for a given ``np.random.Generator`` state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.cann import wrap_angle

__all__ = [
    "KINDS", "RAMP", "CONSTANT", "PAUSE", "JUMP", "TRAIN_LENGTH", "TEST_MIN_LENGTH", "TEST_MAX_LENGTH",
    "SequenceSpec", "SequenceSample", "random_sequence", "random_batch", "random_batch_3d", "scoring_mask",
    "test_length", "wrap",
]

KINDS: tuple[str, ...] = ("ramp", "constant", "pause", "jump")
RAMP, CONSTANT, PAUSE, JUMP = range(4)
TRAIN_LENGTH = 500
TEST_MIN_LENGTH = 3750
TEST_MAX_LENGTH = 5000
TWO_PI = 2.0 * np.pi


wrap = wrap_angle
"""Wrap radians to [-pi, pi) (arrays or scalars): the project's one wrap, ``stages.cann.wrap_angle``."""


@dataclass(frozen=True)
class SequenceSpec:
    """Parameters of the random 1D input process (see the module docstring). Angles in radians, time in steps."""

    min_segment: int = 10
    """Shortest segment, in steps (>= 1). Segment durations are uniform on the integers [min_segment,
    max_segment]."""

    max_segment: int = 150
    """Longest segment, in steps (>= min_segment). With the defaults a 500-step sequence has about 6
    segments."""

    p_ramp: float = 0.5
    """Mean share of segments (and of steps) that are linear ramps at a random rate."""

    p_constant: float = 0.15
    """Mean share of segments that jump to a uniformly random angle in [-pi, pi) and hold it."""

    p_pause: float = 0.2
    """Mean share of segments that hold the current value (no jump)."""

    p_jump: float = 0.15
    """Mean share of segments that start with an abrupt step change of random size (``min_jump`` to
    ``max_jump``) and then continue the motion in force before it. The four p_* need not sum to 1; they are
    normalised."""

    mix_concentration: float = 5.0
    """Concentration of the per-sequence Dirichlet over the four kinds: each sequence draws its own kind
    probabilities w ~ Dirichlet(mix_concentration * p) (mean p). Larger values keep every sequence near p;
    0 (or less) disables the per-sequence draw and uses p itself."""

    max_rate: float = 0.1
    """Upper bound, in rad/step, of the common ramp rates: |rate| ~ U(0, max_rate) for a share 1 -
    fast_share of ramps. 0.1 rad/step covers visual odometry yaw rates; the teacher lags 41.6 deg there."""

    fast_share: float = 0.1
    """Probability that a ramp is fast, with |rate| ~ U(max_rate, max_fast_rate)."""

    max_fast_rate: float = 0.3
    """Upper bound, in rad/step, of the fast ramp rates (>= max_rate). Above about 0.2 rad/step the teacher's
    bump smears (population vector below half), so such rates are kept rare: with the defaults 5 % of
    ramps."""

    min_jump: float = np.pi / 12
    """Smallest abrupt jump of a ``jump`` segment, radians (15 deg). Jump sizes are U(min_jump, max_jump)
    with a random sign."""

    max_jump: float = np.pi
    """Largest abrupt jump of a ``jump`` segment, radians (<= pi; 180 deg). With the defaults about 55 % of
    these jumps exceed 90 deg."""

    def probabilities(self) -> np.ndarray:
        """The normalised mean kind probabilities (p_ramp, p_constant, p_pause, p_jump)."""
        p = np.array([self.p_ramp, self.p_constant, self.p_pause, self.p_jump], dtype=np.float64)
        if (p < 0).any() or p.sum() <= 0:
            raise ValueError(f"SequenceSpec: kind probabilities must be >= 0 and not all 0, got {p}")
        return p / p.sum()

    def validate(self) -> None:
        if not 1 <= self.min_segment <= self.max_segment:
            raise ValueError(f"SequenceSpec: need 1 <= min_segment <= max_segment, got {self.min_segment}, "
                             f"{self.max_segment}")
        if not 0 <= self.max_rate <= self.max_fast_rate:
            raise ValueError(f"SequenceSpec: need 0 <= max_rate <= max_fast_rate, got {self.max_rate}, "
                             f"{self.max_fast_rate}")
        if not 0 <= self.fast_share <= 1:
            raise ValueError(f"SequenceSpec: fast_share must be in [0, 1], got {self.fast_share}")
        if not 0 <= self.min_jump <= self.max_jump <= np.pi:
            raise ValueError(f"SequenceSpec: need 0 <= min_jump <= max_jump <= pi, got {self.min_jump}, "
                             f"{self.max_jump}")
        self.probabilities()


@dataclass(frozen=True)
class SequenceSample:
    """One random 1D sequence, all arrays of shape (length,)."""

    positions: np.ndarray
    """float64, radians in [-pi, pi): the input angle at every step."""

    jump_sizes: np.ndarray
    """float64, radians in [0, pi]: absolute size of the abrupt change into each step, 0 where smooth."""

    kinds: np.ndarray
    """int8: the kind of segment each step belongs to, an index into ``KINDS``."""

    rates: np.ndarray
    """float64, rad/step: the smooth (linear) part of the change into each step (0 in holds)."""


def _kind_weights(rng: np.random.Generator, spec: SequenceSpec) -> np.ndarray:
    p = spec.probabilities()
    if spec.mix_concentration <= 0:
        return p
    w = np.zeros(4)
    pos = p > 0
    w[pos] = rng.dirichlet(spec.mix_concentration * p[pos])
    return w


def _draw_rate(rng: np.random.Generator, spec: SequenceSpec) -> float:
    if rng.random() < spec.fast_share:
        mag = rng.uniform(spec.max_rate, spec.max_fast_rate)
    else:
        mag = rng.uniform(0.0, spec.max_rate)
    return mag if rng.random() < 0.5 else -mag


def random_sequence(rng: np.random.Generator, length: int, spec: SequenceSpec = SequenceSpec()) -> SequenceSample:
    """Draw one sequence of ``length`` steps (see the module docstring for the process)."""
    length = int(length)
    if length < 1:
        raise ValueError(f"random_sequence: length must be >= 1, got {length}")
    spec.validate()
    cw = np.cumsum(_kind_weights(rng, spec))
    pos = np.empty(length)
    jumps = np.zeros(length)
    rates = np.zeros(length)
    kinds = np.empty(length, dtype=np.int8)
    prev = rng.uniform(-np.pi, np.pi)     # the value "before" step 0
    rate = 0.0                            # the smooth motion in force
    t = 0
    while t < length:
        d = min(int(rng.integers(spec.min_segment, spec.max_segment + 1)), length - t)
        kind = min(int(np.searchsorted(cw, rng.random() * cw[-1], side="right")), 3)
        k = np.arange(1, d + 1)
        delta = 0.0
        if kind == RAMP:
            rate = _draw_rate(rng, spec)
            seg = prev + rate * k
        elif kind == PAUSE:
            rate = 0.0
            seg = np.full(d, prev)
        elif kind == CONSTANT:
            rate = 0.0
            value = rng.uniform(-np.pi, np.pi)
            if t > 0:
                delta = float(wrap(value - prev))
            seg = np.full(d, prev + delta)
        else:  # JUMP
            size = rng.uniform(spec.min_jump, spec.max_jump)
            if rng.random() < 0.5:
                size = -size
            if t > 0:
                delta = size
            seg = prev + delta + rate * k
        pos[t:t + d] = seg
        rates[t:t + d] = rate
        kinds[t:t + d] = kind
        jumps[t] = abs(float(wrap(delta))) if delta != 0.0 else 0.0
        prev = float(wrap(seg[-1]))
        t += d
    return SequenceSample(positions=wrap(pos), jump_sizes=jumps, kinds=kinds, rates=rates)


def random_batch(rng: np.random.Generator, count: int, length: int,
                 spec: SequenceSpec = SequenceSpec()) -> tuple[np.ndarray, np.ndarray]:
    """``count`` independent sequences: (positions (count, length), jump_sizes (count, length)), float64."""
    pos = np.empty((int(count), int(length)))
    jumps = np.empty((int(count), int(length)))
    for i in range(int(count)):
        s = random_sequence(rng, length, spec)
        pos[i], jumps[i] = s.positions, s.jump_sizes
    return pos, jumps


def random_batch_3d(rng: np.random.Generator, count: int, length: int,
                    spec: SequenceSpec = SequenceSpec()) -> tuple[np.ndarray, np.ndarray]:
    """Grid-cell inputs: three independent 1D sequences per item (x, y, z drawn in that order, item by item).

    Returns (positions (count, length, 3), jump_sizes (count, length, 3)), float64.
    """
    pos = np.empty((int(count), int(length), 3))
    jumps = np.empty((int(count), int(length), 3))
    for i in range(int(count)):
        for ax in range(3):
            s = random_sequence(rng, length, spec)
            pos[i, :, ax], jumps[i, :, ax] = s.positions, s.jump_sizes
    return pos, jumps


def scoring_mask(jump_sizes, threshold_rad: float = np.pi / 2, settle_steps: int = 10,
                 time_axis: int | None = None) -> np.ndarray:
    """True where a step should be scored: False for the ``settle_steps`` steps starting at every jump larger
    than ``threshold_rad`` (the jump step itself and the next settle_steps - 1).

    ``jump_sizes`` as produced here: (T,), (B, T) or (B, T, 3); the time axis is axis 0 for 1D input and axis
    1 otherwise, unless ``time_axis`` says. The mask has the same shape (per axis for 3D; combine the axes
    with ``.all(-1)`` if one mask per step is wanted).
    """
    j = np.asarray(jump_sizes, dtype=np.float64)
    if j.ndim == 0:
        raise ValueError("scoring_mask: jump_sizes needs a time axis")
    axis = (0 if j.ndim == 1 else 1) if time_axis is None else time_axis
    big = np.moveaxis(j > threshold_rad, axis, -1)
    settle = int(settle_steps)
    if settle <= 0:
        return np.ones(j.shape, dtype=bool)
    c = np.cumsum(big, axis=-1, dtype=np.int64)
    lagged = np.zeros_like(c)
    if settle < c.shape[-1]:
        lagged[..., settle:] = c[..., :-settle]
    excluded = (c - lagged) > 0           # a big jump within the last `settle` steps, this one included
    return np.moveaxis(~excluded, -1, axis)


def test_length(rng: np.random.Generator) -> int:
    """A test-sequence length, uniform on the integers [3750, 5000] (7.5-10x the 500-step training length)."""
    return int(rng.integers(TEST_MIN_LENGTH, TEST_MAX_LENGTH + 1))


# pytest collects module-level callables named test_*; this is not a test
test_length.__test__ = False  # type: ignore[attr-defined]
