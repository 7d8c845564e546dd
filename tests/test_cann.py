"""The CANN teacher against closed forms and the behaviour measured in ../shared/reference/cann-teacher.md.

Lag is checked on the even ring (``endpoint=False``), where the network is exactly rotation invariant, so
the table (2.7 / 10.5 / 24.6 / 41.6 deg) holds to a tenth of a degree and the leaky-integrator formula to
~1 deg. On BrainPy's grid the doubled +-pi neuron makes the lag wobble with position (std 1.0-1.5 deg), so
there it is only checked loosely at the faster speeds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stages.cann import (
    CANN1D,
    CANN3D,
    TEACHERS,
    _openblas_handles,
    limit_blas_threads,
    ring_encode,
    teacher_params,
    wrap_angle,
)

DEG = np.pi / 180


def brainpy_step(m: CANN1D, u: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """The BrainPy example's derivative and one Euler step, written out for one sequence."""
    r1 = np.square(u)
    r2 = 1.0 + m.k * np.sum(r1)
    r = r1 / r2
    Irec = np.dot(m.conn_mat, r)
    du = (-u + Irec + inputs) / m.tau
    return u + du * m.dt


def settle_steps(err_deg: np.ndarray, tol: float) -> int:
    """Steps after which the error stays below tol (index of the first step from which it does)."""
    bad = np.nonzero(err_deg >= tol)[0]
    return int(bad[-1] + 1) if len(bad) else 0


# -- grid, connections, input -----------------------------------------------------------------------
def test_grid_is_brainpy_linspace():
    m = CANN1D(num=37)
    assert m.x.shape == (37,)
    assert m.x[0] == -np.pi and m.x[-1] == np.pi
    np.testing.assert_allclose(np.diff(m.x), 10 * DEG, rtol=0, atol=1e-12)
    assert m.dt == 0.1 and m.tau == 1.0 and m.k == 8.1 and m.a == 0.5 and m.A == 10.0 and m.J0 == 4.0
    ring = CANN1D(num=37, endpoint=False)
    np.testing.assert_allclose(np.diff(ring.x), 2 * np.pi / 37, atol=1e-12)
    assert ring.z_range == 2 * np.pi


def test_dist_wraps_like_brainpy():
    m = CANN1D(num=37)
    d = np.array([0.0, 0.5, -0.5, np.pi, -np.pi, 3.5, -3.5, 7.0, 2 * np.pi])
    expect = np.array([0.0, 0.5, -0.5, np.pi, np.pi, 3.5 - 2 * np.pi, 2 * np.pi - 3.5, 7.0 - 2 * np.pi, 0.0])
    np.testing.assert_allclose(m.dist(d), expect, atol=1e-12)


@pytest.mark.parametrize("endpoint", [True, False])
def test_conn_mat_matches_formula(endpoint):
    m = CANN1D(num=37, endpoint=endpoint)
    J = m.conn_mat
    assert J.shape == (37, 37)
    np.testing.assert_allclose(J, J.T, rtol=0, atol=1e-13)
    diff = np.abs(m.x[:, None] - m.x[None, :])
    d = np.minimum(diff, 2 * np.pi - diff)           # angular distance, computed independently
    np.testing.assert_allclose(J, 4.0 / (np.sqrt(2 * np.pi) * 0.5) * np.exp(-d ** 2 / (2 * 0.25)), atol=1e-12)
    if endpoint:   # the doubled neuron: -pi and +pi are the same place
        assert J[0, -1] == pytest.approx(J[0, 0])


def test_stimulus_formula_and_broadcasting():
    m = CANN1D(num=37)
    s = m.stimulus(m.x[5])
    assert s.shape == (37,) and s[5] == pytest.approx(10.0)
    diff = np.abs(m.x - 0.3)
    d = np.minimum(diff, 2 * np.pi - diff)
    np.testing.assert_allclose(m.stimulus(0.3), 10.0 * np.exp(-d ** 2 / (4 * 0.25)), atol=1e-12)
    np.testing.assert_allclose(m.stimulus(0.3 + 4 * np.pi), m.stimulus(0.3), atol=1e-12)
    pos = np.linspace(-4, 4, 12).reshape(3, 4)
    S = m.stimulus(pos)
    assert S.shape == (3, 4, 37)
    # the fast wrap equals BrainPy's remainder-based dist
    ref = 10.0 * np.exp(-0.25 * np.square(m.dist(m.x - pos[..., None]) / 0.5))
    np.testing.assert_allclose(S, ref, rtol=0, atol=1e-13)


# -- dynamics -----------------------------------------------------------------------------------------
def test_step_and_run_follow_brainpy_order():
    m = CANN1D(num=37)
    rng = np.random.default_rng(0)
    pos = rng.uniform(-np.pi, np.pi, 50)
    on = rng.random(50) > 0.2
    u = np.zeros(37)
    ref = []
    for p, o in zip(pos, on):
        u = brainpy_step(m, u, m.stimulus(p) if o else np.zeros(37))
        ref.append(u)
    U = m.run(pos, input_on=on)
    assert U.shape == (50, 37) and U.dtype == np.float64
    np.testing.assert_allclose(U, np.array(ref), rtol=1e-13, atol=1e-12)
    u1 = m.step(np.zeros(37), m.stimulus(pos[0]))
    np.testing.assert_allclose(u1, ref[0], rtol=1e-14)
    # the first step from rest is exactly dt / tau * input
    np.testing.assert_allclose(U[0], 0.1 * m.stimulus(pos[0]), rtol=1e-14)
    assert (U >= 0).all()


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_batch_equals_single_runs_and_continuation(dtype):
    m = CANN1D(num=37, dtype=dtype)
    rng = np.random.default_rng(1)
    pos = rng.uniform(-np.pi, np.pi, (5, 200))
    U = m.run(pos)
    assert U.shape == (5, 200, 37) and U.dtype == dtype
    # Batched and single runs are two code paths (BLAS may block a batch differently): equal to
    # 1e-12 relative in float64 (1e-5 in float32), not bit for bit; one path run twice is bit-identical.
    tol = 1e-12 if dtype == np.float64 else 1e-5
    scale = float(np.abs(U).max())

    def close(a, b):
        np.testing.assert_allclose(a, b, rtol=tol, atol=tol * scale)

    for b in range(5):
        close(U[b], m.run(pos[b]))
    close(U[1:3], m.run(pos[1:3]))
    first = m.run(pos[:, :120])
    rest = m.run(pos[:, 120:], u0=first[:, -1])
    np.testing.assert_array_equal(np.concatenate([first, rest], axis=1), U)
    # step() is the same kernel, batched or not
    u = U[:, 50]
    cur = m.stimulus(pos[:, 51])
    np.testing.assert_array_equal(m.step(u, cur), U[:, 51])
    close(m.step(u[2], cur[2]), U[2, 51])
    # leading axes beyond one batch axis
    close(m.run(pos[:4].reshape(2, 2, 200)).reshape(4, 200, 37), U[:4])


def test_float32_agrees_with_float64():
    rng = np.random.default_rng(2)
    pos = np.cumsum(rng.normal(0, 0.05, (4, 1000)), axis=1)
    U64 = CANN1D(num=37).run(pos)
    U32 = CANN1D(num=37, dtype=np.float32).run(pos)
    assert U32.dtype == np.float32
    assert np.abs(U32 - U64).max() < 1e-4


def test_static_input_bump():
    """cann-teacher.md section 3: peak U 10.28, recurrent term 0.28 (k sum u^2 ~ 6000); the bump stays."""
    for m in (CANN1D(num=37), CANN1D(num=37, endpoint=False)):
        z = m.x[20]
        U = m.run(np.full(300, z))
        u = U[-1]
        assert u.max() == pytest.approx(10.28, abs=0.01)
        assert np.argmax(u) == 20
        r1 = u ** 2
        irec = m.conn_mat @ (r1 / (1 + m.k * r1.sum()))
        assert irec.max() == pytest.approx(0.28, abs=0.01)
        assert 5000 < m.k * r1.sum() < 7000
        # it stays put: the last 100 steps are steady and decode to the input
        np.testing.assert_allclose(U[-100:], np.broadcast_to(u, (100, 37)), atol=1e-9)
        assert abs(wrap_angle(m.decode(u) - z)) < (1e-9 if not m.endpoint else 1e-4)


def test_static_decode_bias():
    """Decoding with the true x: on BrainPy's grid up to 2.8 deg (mean 0.95), on the even ring 0."""
    ps = np.linspace(-np.pi, np.pi, 72, endpoint=False) + 0.013
    m = CANN1D(num=37)
    err = np.abs(wrap_angle(m.decode(m.run(np.repeat(ps[:, None], 150, 1))[:, -1]) - ps)) / DEG
    assert err.max() < 3.0
    assert 0.7 < err.mean() < 1.2
    ring = CANN1D(num=37, endpoint=False)
    err = np.abs(wrap_angle(ring.decode(ring.run(np.repeat(ps[:, None], 150, 1))[:, -1]) - ps)) / DEG
    assert err.max() < 1e-3


def test_lag_grows_with_speed_like_a_leaky_integrator():
    """Steady lag on the even ring: the table (2.7 / 10.5 / 24.6 / 41.6 deg) and, within 1.5 deg, the
    discrete leaky integrator atan2(0.9 sin v, 1 - 0.9 cos v)."""
    vs = np.array([0.005, 0.02, 0.05, 0.1])
    table = np.array([2.7, 10.5, 24.6, 41.6])
    pos = 0.4 + vs[:, None] * np.arange(1000)[None, :]
    ring = CANN1D(num=37, endpoint=False)
    lag = wrap_angle(pos - ring.decode(ring.run(pos)))[:, -400:] / DEG
    mean = lag.mean(axis=1)
    assert (np.diff(mean) > 0).all()
    np.testing.assert_allclose(mean, table, atol=0.15)
    formula = np.arctan2(0.9 * np.sin(vs), 1 - 0.9 * np.cos(vs)) / DEG
    assert np.abs(mean - formula).max() < 1.5
    assert lag.std(axis=1).max() < 0.01          # steady on the even ring
    # BrainPy's grid: same mean lag at the faster speeds, with a position-dependent wobble
    bp = CANN1D(num=37)
    fast = pos[1:]
    lag_bp = wrap_angle(fast - bp.decode(bp.run(fast)))[:, -400:] / DEG
    np.testing.assert_allclose(lag_bp.mean(axis=1), table[1:], atol=1.5)
    assert (lag_bp.std(axis=1) > 0.5).all()


@pytest.mark.parametrize("endpoint,expect", [(False, 24), (True, 22)])
def test_ninety_degree_jump_response(endpoint, expect):
    """The table in cann-teacher.md: within 5 deg after 24 steps (ring) / 22 (BrainPy grid), 45 deg at ~7."""
    m = CANN1D(num=37, endpoint=endpoint)
    z0, z1 = 0.3, 0.3 + np.pi / 2
    pos = np.r_[np.full(200, z0), np.full(100, z1)]
    dec = m.decode(m.run(pos)[200:])
    err = np.abs(wrap_angle(dec - z1)) / DEG
    n5 = settle_steps(err, 5.0)
    assert abs(n5 - expect) <= 1
    assert 15 <= n5 <= 26 and err[14] > 5.0
    halfway = int(np.argmax(err < 45.0))
    assert 5 <= halfway <= 8
    # it slides through intermediate angles, at no more than ~7 deg per step
    assert np.abs(np.diff(np.unwrap(dec))).max() < 8 * DEG


def test_input_off_decays_to_free_bump():
    """Input removed: u decays (0.9 per step) to the tiny free bump (peak ~0.19 at N = 37), which stays near
    0.3 rad but drifts from 2.0 rad towards the doubled neuron at pi (2.09 after 100 steps, 3.13 after 500)."""
    m = CANN1D(num=37)
    on = np.r_[np.ones(300, bool), np.zeros(500, bool)]
    U = m.run(np.full(800, 0.3), input_on=on)
    peak = U.max(axis=1)
    assert peak[299] > 10
    assert (np.diff(peak[300:350]) < 0).all()
    assert peak[300 + 30] < 0.1 * peak[299]
    assert 0.15 < peak[-1] < 0.25
    assert abs(m.decode(U[-1]) - 0.3) < 1 * DEG
    U = m.run(np.full(800, 2.0), input_on=on)
    assert m.decode(U[399]) == pytest.approx(2.09, abs=0.03)
    assert m.decode(U[799]) == pytest.approx(3.13, abs=0.03)
    # on the even ring the free bump stays put
    ring = CANN1D(num=37, endpoint=False)
    assert ring.decode(ring.run(np.full(800, 2.0), input_on=on)[-1]) == pytest.approx(2.0, abs=1e-6)


def test_decode_terms():
    m = CANN1D(num=37)
    rng = np.random.default_rng(3)
    U = rng.random((2, 5, 37))
    s, c = m.decode_terms(U)
    assert s.shape == c.shape == (2, 5)
    np.testing.assert_allclose(s, (U * np.sin(m.x)).sum(-1))
    np.testing.assert_allclose(c, (U * np.cos(m.x)).sum(-1))
    th = m.decode(U)
    assert ((th > -np.pi) & (th <= np.pi)).all()
    np.testing.assert_allclose(th, np.arctan2(s, c))
    assert m.decode(m.stimulus(np.pi)) == pytest.approx(np.pi)       # -pi maps to +pi


# -- helpers ------------------------------------------------------------------------------------------
def test_wrap_angle():
    t = np.array([0.0, np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 7.0, -1e-17 - np.pi, np.pi - 1e-12])
    w = wrap_angle(t)
    assert ((w >= -np.pi) & (w < np.pi)).all()
    np.testing.assert_allclose(np.cos(w), np.cos(t), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(t), atol=1e-9)
    assert wrap_angle(np.pi) == -np.pi and isinstance(wrap_angle(1.0), float)


def test_ring_encode():
    x = CANN1D(num=37).x
    V = ring_encode(x[:-1])                   # on-grid angles: one-hot
    np.testing.assert_allclose(V, np.eye(37)[:-1], atol=1e-12)
    v = ring_encode(-np.pi + 2.5 * 10 * DEG)  # halfway between neurons 2 and 3
    np.testing.assert_allclose(v[[2, 3]], [0.5, 0.5])
    assert v.sum() == pytest.approx(1.0)
    v = ring_encode(np.pi - 2 * DEG)          # between neuron 35 (170 deg) and the doubled 180 deg neuron
    np.testing.assert_allclose(v[[35, 36]], [0.2, 0.8])
    np.testing.assert_array_equal(ring_encode(np.pi), ring_encode(-np.pi))   # +pi wraps to -pi: neuron 0
    assert ring_encode(np.pi)[0] == 1.0
    np.testing.assert_allclose(ring_encode(0.7 + 2 * np.pi), ring_encode(0.7), atol=1e-12)
    rng = np.random.default_rng(4)
    th = rng.uniform(-10, 10, (4, 6))
    V = ring_encode(th)
    assert V.shape == (4, 6, 37)
    np.testing.assert_allclose(V.sum(-1), 1.0)
    assert ((V > 0).sum(-1) <= 2).all()
    # interpolation centroid on the linspace grid recovers the wrapped angle
    np.testing.assert_allclose(V @ x, wrap_angle(th), atol=1e-12)
    assert ring_encode(0.0, num=9).shape == (9,)


def test_limit_blas_threads_restores():
    handles = _openblas_handles()
    before = [get() for get, _ in handles]
    with limit_blas_threads(1):
        assert all(get() == 1 for get, _ in handles)
        with limit_blas_threads(None):
            assert all(get() == 1 for get, _ in handles)
    assert [get() for get, _ in handles] == before
    # the thread count does not change results
    pos = np.random.default_rng(9).uniform(-np.pi, np.pi, (8, 50))
    np.testing.assert_array_equal(CANN1D(num=37).run(pos), CANN1D(num=37, blas_threads=None).run(pos))


# -- 3D -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("endpoint", [True, False])
def test_cann3d_separable_equals_dense(endpoint):
    c = CANN3D(num=9, endpoint=endpoint)
    J = c.dense_conn()
    assert J.shape == (729, 729)
    rng = np.random.default_rng(5)
    u = rng.random((2, 9, 9, 9)) * 3
    p = rng.uniform(-4, 4, (2, 3))
    g = np.stack(np.meshgrid(c.x, c.x, c.x, indexing="ij"), axis=-1).reshape(-1, 3)
    new = c.step(u, p)
    assert new.shape == u.shape
    for b in range(2):
        v = u[b].ravel()
        r1 = np.square(v)
        r = r1 / (1.0 + c.k * r1.sum())
        d = c.dist(g - p[b])
        inp = c.A * np.exp(-0.25 * np.sum(np.square(d), axis=-1) / c.a ** 2)
        ref = v + (-v + J @ r + inp) / c.tau * c.dt
        np.testing.assert_allclose(new[b].ravel(), ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(c.stimulus(p[b]).ravel(), inp, atol=1e-12)
    np.testing.assert_allclose(c.step(u[1], p[1]), new[1], rtol=1e-14)   # unbatched
    off = c.step(u, p, input_on=np.array([False, True]))
    np.testing.assert_allclose(off[1], new[1], rtol=1e-14)
    assert (off[0] < new[0]).all()


def test_cann3d_run_marginals_batch_and_state():
    c = CANN3D(num=9)
    rng = np.random.default_rng(6)
    pos = rng.uniform(-np.pi, np.pi, (3, 40, 3))
    on = rng.random((3, 40)) > 0.1
    M, u = c.run(pos, input_on=on, return_state=True)
    assert M.shape == (3, 40, 3, 9) and u.shape == (3, 9, 9, 9)
    np.testing.assert_allclose(M[:, -1], c.marginals_of(u), rtol=1e-12)
    # step-by-step equals run
    v = c.init_state(3)
    assert v.shape == (3, 9, 9, 9) and not v.any() and c.init_state().shape == (9, 9, 9)
    for t in range(40):
        v = c.step(v, pos[:, t], input_on=on[:, t])
    np.testing.assert_allclose(v, u, rtol=1e-12)
    # batch equals per-item runs, and a continued run equals one run
    for b in range(3):
        np.testing.assert_array_equal(c.run(pos[b], input_on=on[b]), M[b])
    M1, u1 = c.run(pos[:, :25], input_on=on[:, :25], return_state=True)
    M2 = c.run(pos[:, 25:], input_on=on[:, 25:], u0=u1)
    np.testing.assert_allclose(np.concatenate([M1, M2], axis=1), M, rtol=1e-13)
    terms = c.decode_terms(M)
    assert terms.shape == (3, 40, 3, 2)
    np.testing.assert_allclose(terms[..., 0], M @ np.sin(c.x))
    np.testing.assert_allclose(terms[..., 1], M @ np.cos(c.x))
    assert c.decode(M).shape == (3, 40, 3)


def test_cann3d_float32_matches_float64():
    rng = np.random.default_rng(7)
    pos = np.cumsum(rng.normal(0, 0.05, (2, 60, 3)), axis=1)
    M64 = CANN3D(num=15).run(pos)
    M32 = CANN3D(num=15, dtype=np.float32).run(pos)
    assert M32.dtype == np.float32
    assert np.abs(M32 - M64).max() < 1e-5 * np.abs(M64).max()


def test_cann3d_marginal_decode_matches_three_rings():
    """cann-teacher.md section 4: per-axis decoding of the full 37^3 net agrees with three independent N = 37
    rings on smooth motion (<= 0.05 rad/step): mean 0.15-0.3 deg, max <= 1.1 deg."""
    rng = np.random.default_rng(8)
    T = 400
    rates = rng.uniform(-0.05, 0.05, (3, 4))            # 4 segments of 100 steps per axis
    steps = np.repeat(rates, T // 4, axis=1)
    pos = wrap_angle(rng.uniform(-np.pi, np.pi, (3, 1)) + np.cumsum(steps, axis=1))     # (3 axes, T)
    c3 = CANN3D(num=37, dtype=np.float32)
    M = c3.run(pos.T)                                    # (T, 3, 37)
    assert M.shape == (T, 3, 37)
    d3 = c3.decode(M)                                    # (T, 3)
    c1 = CANN1D(num=37)
    d1 = c1.decode(c1.run(pos)).T                        # (T, 3)
    err = np.abs(wrap_angle(d3 - d1)) / DEG
    assert 0.05 < err.mean() < 0.4
    assert err.max() < 1.5
    assert np.abs(c3.decode_terms(M)).max() > 1000      # the 3D labels are large: normalise before training


# --- the paper's teacher (authors-code.md section 1) ---------------------------------------------------

_TRACES = Path(__file__).with_name("reference") / "brainpy_paper_traces.npz"


def test_paper_teacher_one_euler_step_with_dt_tau_is_irec_plus_input():
    """dt = tau: u + dt (-u + Irec + I) / tau = Irec + I, whatever u was (the state is rebuilt each step)."""
    t = teacher_params("paper").ring()
    assert t.tau == t.dt == 0.1 and t.J0 == 0.4 and t.rho == 37 / (2 * np.pi)
    rng = np.random.default_rng(3)
    u = rng.uniform(0, 5, (4, 37))
    inp = t.stimulus(rng.uniform(-np.pi, np.pi, 4))
    r = u ** 2 / (1 + 8.1 * t.rho * (u ** 2).sum(-1, keepdims=True))
    kernel = 0.4 / (np.sqrt(2 * np.pi) * 0.5) * np.exp(-0.5 * (t.dist(t.x[:, None] - t.x[None, :]) / 0.5) ** 2)
    irec = t.rho * r @ kernel.T
    np.testing.assert_allclose(t.step(u, inp), irec + inp, rtol=1e-12, atol=1e-12)


def test_paper_teacher_static_bump_and_recurrent_share():
    """A held input: the bump settles at once on u* = I + rho J r(u*), peak at the input, and the recurrent
    term is about 0.3 % of the peak (k rho sum u^2 is far above critical, so r ~ u^2 / (k rho sum u^2))."""
    t = teacher_params("paper").ring()
    pos = np.full(30, 0.9)
    U = t.run(pos)
    inp = t.stimulus(0.9)
    np.testing.assert_allclose(U[-1], U[-2], rtol=1e-12)  # a fixed point after a handful of steps
    share = (U[-1].max() - inp.max()) / U[-1].max()
    assert 0.002 < share < 0.004, share
    # the closed form of the share: rho J u^2 / (k rho sum u^2) at u ~ I, over the peak (conn_mat holds rho J)
    approx = (t.conn_mat @ inp ** 2).max() / (8.1 * t.rho * (inp ** 2).sum()) / U[-1].max()
    assert share == pytest.approx(approx, rel=0.02)
    assert abs(np.degrees(t.decode(U[-1]) - 0.9)) < 0.01  # no static bias with the duplicate neuron dropped
    # the 3D torus shares the parameters but leaves rho out of its recurrence: a far smaller share
    # (measured 2.4e-4 of the marginals' peak)
    t3 = teacher_params("paper").torus(np.float64)
    m = t3.run(np.full((5, 3), 0.9))
    i3 = t3.marginals_of(t3.stimulus(np.full(3, 0.9)))
    assert 1e-5 < (m[-1].max() - i3.max()) / m[-1].max() < 1e-3


def test_paper_teacher_has_no_tracking_lag():
    """Ramps of 1.2-2.4 degrees a step (the authors' data): the decoded bump trails the input by under
    0.01 steps (the BrainPy example trails by about 10)."""
    for deg in (1.2, 2.4):
        v = np.radians(deg)
        pos = np.remainder(v * np.arange(400) + np.pi, 2 * np.pi) - np.pi
        for name, most in (("paper", 0.01), ("brainpy-example", None)):
            t = teacher_params(name).ring()
            err = np.degrees(np.abs(np.remainder(t.decode(t.run(pos))[100:] - pos[100:] + np.pi, 2 * np.pi) - np.pi))
            lag_steps = err.mean() / deg
            if most is not None:
                assert lag_steps < most, (name, deg, lag_steps)
            else:
                assert 8 < lag_steps < 11, (name, deg, lag_steps)


@pytest.mark.skipif(not _TRACES.is_file(), reason="tests/reference/brainpy_paper_traces.npz is absent")
def test_paper_teacher_matches_brainpy_traces():
    """U after every step against BrainPy 2.8.2 running the authors' model (make_brainpy_paper_traces.py):
    relative to the peak, within 1e-4 (measured: 5e-7, float32 and float64 alike)."""
    ref = np.load(_TRACES, allow_pickle=False)
    assert str(ref["brainpy_version"]).startswith("2.")
    for num in (25, 37):
        for name in ("hold", "ramp", "jumps"):
            want = ref[f"U_{num}_{name}"]
            for dtype in (np.float32, np.float64):
                got = teacher_params("paper", num).ring(dtype=dtype).run(ref[f"pos_{name}"])
                assert np.abs(got - want).max() <= 1e-4 * np.abs(want).max(), (num, name, dtype)


def test_teachers_by_name_file_and_fields(tmp_path: Path):
    assert set(TEACHERS) == {"paper", "brainpy-example"}
    old = teacher_params("brainpy-example")
    assert (old.tau, old.J0, old.rho_norm, old.rho_rec) == (1.0, 4.0, False, False)
    assert teacher_params("brainpy-example").ring().conn_mat.max() == pytest.approx(4.0 / (np.sqrt(2 * np.pi) * 0.5))
    f = tmp_path / "slow.toml"
    f.write_text("[teacher]\ntau = 1.0\nJ0 = 4.0\nnum = 25\n")
    tp = teacher_params(str(f))
    assert (tp.name, tp.tau, tp.J0, tp.num, tp.rho_norm) == ("slow", 1.0, 4.0, 25, True)
    assert teacher_params(str(f), cells=49).num == 49
    assert teacher_params(tp.to_dict()) == tp  # the recorded dict gives the teacher back
    f.write_text("tau = 1.0\nbogus = 2\n")
    with pytest.raises(ValueError, match="slow.toml: teacher: unknown field bogus"):
        teacher_params(str(f))
    with pytest.raises(ValueError, match="unknown teacher 'nope'"):
        teacher_params("nope")
    with pytest.raises(ValueError, match="num .cells. must be an integer >= 9"):
        teacher_params("paper", cells=5)


def test_ring_encode_small_inputs_equal_the_array_path():
    """The scalar fast path (<= 8 angles, a stage's frame) gives the array path's values bit for bit,
    edges included (+-pi, a hair below pi, -0.0, multiples of 2 pi)."""
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 10, 3000), [np.pi, -np.pi, np.nextafter(np.pi, 0), 3 * np.pi, -1e-17, 0.0]])
    big = ring_encode(np.concatenate([x, x]), 37)[:len(x)]  # > 8 angles: the array path
    small = np.concatenate([ring_encode(x[i:i + 3], 37) for i in range(0, len(x), 3)])
    np.testing.assert_array_equal(big, small)
    assert ring_encode(0.25, 25).shape == (25,) and ring_encode(np.zeros((2, 3)), 9).shape == (2, 3, 9)
