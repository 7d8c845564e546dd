"""The random training/test input process (stages.sequences)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stages.sequences import (
    CONSTANT, JUMP, KINDS, PAUSE, RAMP, SequenceSample, SequenceSpec, random_batch, random_batch_3d,
    random_sequence, scoring_mask, test_length, wrap,
)


def draws(n: int, length: int = 500, seed: int = 0, spec: SequenceSpec | None = None) -> list[SequenceSample]:
    rng = np.random.default_rng(seed)
    spec = SequenceSpec() if spec is None else spec
    return [random_sequence(rng, length, spec) for _ in range(n)]


def segments(kinds: np.ndarray, jumps: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) of runs of one kind; a jump step also starts a new segment (two jump segments in a row)."""
    starts = [0] + [t for t in range(1, len(kinds)) if kinds[t] != kinds[t - 1] or jumps[t] > 0]
    return list(zip(starts, starts[1:] + [len(kinds)]))


def test_every_field_is_documented():
    import ast
    import inspect

    import stages.sequences as mod

    tree = ast.parse(inspect.getsource(mod))
    for cls in ("SequenceSpec", "SequenceSample"):
        node = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == cls)
        body = node.body
        for i, stmt in enumerate(body):
            if isinstance(stmt, ast.AnnAssign):
                doc = body[i + 1] if i + 1 < len(body) else None
                assert isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant), \
                    f"{cls}.{stmt.target.id} has no docstring"
                assert len(doc.value.value) > 30
    assert {f.name for f in dataclasses.fields(SequenceSpec)} >= {"max_rate", "fast_share", "max_fast_rate"}


def test_deterministic_for_a_seed():
    a = random_batch(np.random.default_rng(42), 4, 300)
    b = random_batch(np.random.default_rng(42), 4, 300)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    c = random_batch(np.random.default_rng(43), 4, 300)
    assert not np.array_equal(a[0], c[0])
    a3 = random_batch_3d(np.random.default_rng(7), 2, 100, SequenceSpec())
    b3 = random_batch_3d(np.random.default_rng(7), 2, 100, SequenceSpec())
    np.testing.assert_array_equal(a3[0], b3[0])
    np.testing.assert_array_equal(a3[1], b3[1])


def test_shapes_ranges_and_wrapping():
    rng = np.random.default_rng(1)
    pos, jumps = random_batch(rng, 50, 500)
    assert pos.shape == jumps.shape == (50, 500) and pos.dtype == jumps.dtype == np.float64
    assert (pos >= -np.pi).all() and (pos < np.pi).all()
    assert (jumps >= 0).all() and (jumps <= np.pi + 1e-12).all()
    # the sequences do wrap: some smooth steps cross +-pi
    smooth = jumps[:, 1:] == 0
    assert (np.abs(np.diff(pos, axis=1))[smooth] > np.pi).any()
    pos3, jumps3 = random_batch_3d(rng, 6, 200, SequenceSpec())
    assert pos3.shape == jumps3.shape == (6, 200, 3)
    assert (pos3 >= -np.pi).all() and (pos3 < np.pi).all()
    # the three axes are independent draws
    assert not np.allclose(pos3[..., 0], pos3[..., 1])
    s = random_sequence(rng, 1)
    assert s.positions.shape == (1,) and s.jump_sizes[0] == 0
    with pytest.raises(ValueError):
        random_sequence(rng, 0)
    w = wrap(np.array([np.pi, -np.pi, -1e-17 - np.pi, 4.0]))
    assert ((w >= -np.pi) & (w < np.pi)).all()


def test_jump_sizes_mark_the_abrupt_changes():
    for s in draws(300, seed=2):
        p, j, r, k = s.positions, s.jump_sizes, s.rates, s.kinds
        assert j[0] == 0
        step = wrap(np.diff(p) - r[1:])                  # the non-smooth part of each change
        np.testing.assert_allclose(np.abs(step), j[1:], atol=1e-9)
        # jumps only where a constant or jump segment starts; smooth steps have no abrupt part
        jt = np.nonzero(j > 0)[0]
        assert np.isin(k[jt], [CONSTANT, JUMP]).all()
        assert (j[k == RAMP] == 0).all() and (j[k == PAUSE] == 0).all()
        # every constant/jump segment after step 0 starts with a (nonzero) jump
        for a, b in segments(k, j):
            if a > 0 and k[a] in (CONSTANT, JUMP):
                assert j[a] > 0
            if k[a] in (CONSTANT, PAUSE):
                assert np.ptp(p[a:b]) == 0 and (r[a:b] == 0).all()


def test_segment_kinds_occur_with_the_documented_proportions():
    spec = SequenceSpec()
    samples = draws(3000, seed=3)
    kinds = np.concatenate([s.kinds for s in samples])
    share = np.bincount(kinds, minlength=4) / len(kinds)
    np.testing.assert_allclose(share, spec.probabilities(), atol=0.015)
    np.testing.assert_allclose(spec.probabilities(), [0.5, 0.15, 0.2, 0.15])
    assert len(KINDS) == 4
    # per-sequence proportions vary (the Dirichlet mix), and with mix_concentration=0 they do much less
    per_seq = np.array([np.mean(s.kinds == RAMP) for s in samples])
    fixed = np.array([np.mean(s.kinds == RAMP)
                      for s in draws(1000, seed=4, spec=SequenceSpec(mix_concentration=0))])
    assert per_seq.std() > 1.2 * fixed.std()
    assert abs(fixed.mean() - 0.5) < 0.03
    # segment durations: uniform on [10, 150] except the truncated last one
    lens = []
    for s in samples[:500]:
        segs = segments(s.kinds, s.jump_sizes)
        lens += [b - a for a, b in segs[:-1]]
    lens = np.array(lens)
    # runs of one kind may merge consecutive segments of that kind, so only the lower bound is sharp
    assert lens.min() >= 10
    assert np.mean(lens <= 150) > 0.7


def test_rates_distribution():
    spec = SequenceSpec()
    rates = []
    for s in draws(3000, seed=5):
        ramp = s.kinds == RAMP
        starts = np.nonzero(ramp & np.r_[True, (s.rates[1:] != s.rates[:-1])])[0]
        rates.append(s.rates[starts])
    rates = np.concatenate(rates)
    mag = np.abs(rates)
    assert mag.max() <= spec.max_fast_rate
    assert abs(np.mean(mag > spec.max_rate) - spec.fast_share) < 0.02         # 10 % fast
    assert abs(np.mean(mag > 0.2) - 0.05) < 0.015                               # ~5 % above 0.2 rad/step
    slow = mag[mag <= spec.max_rate]
    assert abs(slow.mean() - spec.max_rate / 2) < 0.005                         # uniform on [0, 0.1]
    assert np.mean(slow < 0.01) == pytest.approx(0.1, abs=0.02)
    assert abs(np.mean(rates > 0) - 0.5) < 0.03
    # positions follow the rates inside ramps
    s = draws(1, seed=6)[0]
    inside = (s.kinds[1:] == RAMP) & (s.jump_sizes[1:] == 0)
    np.testing.assert_allclose(wrap(np.diff(s.positions))[inside], s.rates[1:][inside], atol=1e-9)
    custom = SequenceSpec(max_rate=0.02, fast_share=0.0)
    for s in draws(200, seed=7, spec=custom):
        assert np.abs(s.rates).max() <= 0.02


def test_jump_size_distribution():
    spec = SequenceSpec()
    js, cs = [], []
    for s in draws(4000, seed=8):
        t = np.nonzero(s.jump_sizes > 0)[0]
        js.append(s.jump_sizes[t][s.kinds[t] == JUMP])
        cs.append(s.jump_sizes[t][s.kinds[t] == CONSTANT])
    js, cs = np.concatenate(js), np.concatenate(cs)
    assert js.min() >= spec.min_jump - 1e-12 and js.max() <= np.pi + 1e-12
    expect_big = (np.pi - np.pi / 2) / (spec.max_jump - spec.min_jump)        # ~0.545 above 90 deg
    assert abs(np.mean(js > np.pi / 2) - expect_big) < 0.04
    # constants jump to a uniform angle: |jump| uniform on [0, pi]
    assert abs(cs.mean() - np.pi / 2) < 0.1
    assert abs(np.mean(cs > np.pi / 2) - 0.5) < 0.04
    # a 500-step training sequence has a couple of abrupt changes, about one above 90 deg
    per_seq = np.mean([np.sum(s.jump_sizes > np.pi / 2) for s in draws(500, seed=9)])
    assert 0.4 < per_seq < 2.0


def test_scoring_mask():
    j = np.zeros(40)
    j[5] = np.pi / 2 + 0.01          # big jump: steps 5..14 are left out
    j[20] = np.pi / 2                # exactly 90 deg: not "larger than", kept
    j[30] = 0.3                      # small jump: kept
    j[36] = np.pi                    # near the end: 36..39 left out
    m = scoring_mask(j)
    assert m.dtype == bool and m.shape == (40,)
    expect = np.ones(40, bool)
    expect[5:15] = False
    expect[36:] = False
    np.testing.assert_array_equal(m, expect)
    # overlapping windows
    j2 = np.zeros(30)
    j2[[3, 8]] = 3.0
    np.testing.assert_array_equal(np.nonzero(~scoring_mask(j2))[0], np.arange(3, 18))
    assert scoring_mask(j, settle_steps=0).all()
    np.testing.assert_array_equal(scoring_mask(j, threshold_rad=0.2)[30:36], False)
    # batches: the time axis is axis 1; 3D per axis
    B = np.stack([j, np.zeros(40)])
    np.testing.assert_array_equal(scoring_mask(B), np.stack([expect, np.ones(40, bool)]))
    J3 = np.zeros((2, 40, 3))
    J3[1, :, 2] = j
    m3 = scoring_mask(J3)
    assert m3.shape == (2, 40, 3)
    np.testing.assert_array_equal(m3[1, :, 2], expect)
    assert m3[0].all() and m3[1, :, :2].all()
    np.testing.assert_array_equal(m3.all(-1)[1], expect)
    np.testing.assert_array_equal(scoring_mask(j[None, :].T, time_axis=0)[:, 0], expect)
    # with generated data: about 10 steps per big jump are excluded
    pos, jumps = random_batch(np.random.default_rng(10), 200, 500)
    m = scoring_mask(jumps)
    big = np.sum(jumps > np.pi / 2)
    assert 0.9 * 10 * big <= np.sum(~m) <= 10 * big


def test_test_length():
    rng = np.random.default_rng(11)
    n = np.array([test_length(rng) for _ in range(2000)])
    assert n.min() >= 3750 and n.max() <= 5000
    assert n.min() < 3800 and n.max() > 4950
    assert isinstance(test_length(rng), int)
    s = random_sequence(rng, test_length(rng))
    assert 3750 <= len(s.positions) <= 5000


def test_spec_validation():
    rng = np.random.default_rng(12)
    for bad in (dict(min_segment=0), dict(min_segment=20, max_segment=10), dict(max_rate=0.5),
                dict(fast_share=1.5), dict(max_jump=4.0), dict(p_ramp=0, p_constant=0, p_pause=0, p_jump=0),
                dict(p_pause=-1)):
        with pytest.raises(ValueError):
            random_sequence(rng, 10, SequenceSpec(**bad))
    only_ramps = SequenceSpec(p_constant=0, p_pause=0, p_jump=0)
    s = random_sequence(rng, 2000, only_ramps)
    assert (s.kinds == RAMP).all() and (s.jump_sizes == 0).all()
