"""Verified loop closure and the pose-graph solve: closed forms and a route with planted false matches."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from pipeline.evaluate import aligned_rmse
from pipeline.stage import FrameInputs
from schemas import Trajectory, VtMatch
from stages import pose_graph as pg
from stages.expmap import ExpmapParams, ExpmapStage

# --- the pose graph: closed forms ---------------------------------------------------------------


def _chain(n: int, closure_to: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nodes 0..n on the x axis, links i -> i+1 measuring +1, and closures 0 -> n measuring each value of
    ``closure_to`` (geometry rows d_xy, d_z, heading, facing; all yaws 0)."""
    pose = np.zeros((4, n + 1))
    pose[0] = np.arange(n + 1)
    lf = np.r_[np.arange(n), np.zeros(len(closure_to), np.int64)]
    lt = np.r_[np.arange(1, n + 1), np.full(len(closure_to), n)]
    geom = np.zeros((4, len(lf)))
    geom[0] = np.r_[np.ones(n), closure_to]
    closure = np.r_[np.zeros(n, bool), np.ones(len(closure_to), bool)]
    return pose, lf, lt, geom, closure


def test_pose_graph_spreads_a_closure_error_by_least_squares() -> None:
    """One closure on a straight chain: every odometric step becomes delta = (w_o + w_c m) / (w_o + w_c n),
    the minimiser of n w_o (delta - 1)^2 + w_c (n delta - m)^2, with the weights of the noise model."""
    n, m = 20, 18.0
    noise = pg.LinkNoise(kernel=0.0)
    pose, lf, lt, geom, closure = _chain(n, [m])
    x, _w, _it = pg.optimise(pose, lf, lt, geom, closure, noise)
    w_o = 1.0 / (noise.xy_per_sqrt_unit ** 2 * (1.0 + noise.floor_units))
    w_c = 1.0 / (noise.xy_per_sqrt_unit ** 2 * (m + noise.floor_units) + noise.closure_xy ** 2)
    delta = (w_o + w_c * m) / (w_o + w_c * n)
    np.testing.assert_allclose(x[0], delta * np.arange(n + 1), atol=1e-9)
    np.testing.assert_allclose(x[1:], 0.0, atol=1e-9)
    np.testing.assert_array_equal(pose[0], np.arange(n + 1))  # the input is not modified


def test_pose_graph_closes_a_square_loop_exactly_without_noise_in_between() -> None:
    """A square whose odometry turns 90 degrees + 0.05 rad at each corner, closed by node 4 = node 0: the yaw
    residuals round the loop must sum to minus the loop's yaw inconsistency (4 x 0.05 rad), each smaller
    than one corner's error, and the loop returns to its start."""
    n = 4
    yaw_err = 0.05
    pose = np.zeros((4, n + 1))
    geom = np.zeros((4, n + 1))
    for i in range(n):
        geom[:, i] = (10.0, 0.0, 0.0, math.pi / 2 + yaw_err)
        a = pose[3, i]
        pose[:, i + 1] = (pose[0, i] + 10 * math.cos(a), pose[1, i] + 10 * math.sin(a), 0.0, a + geom[3, i])
    geom[:, n] = 0.0  # closure n -> 0: same place, same yaw (mod 2 pi)
    lf, lt = np.r_[np.arange(n), n], np.r_[np.arange(1, n + 1), 0]
    closure = np.r_[np.zeros(n, bool), True]
    noise = pg.LinkNoise(kernel=0.0, yaw_per_sqrt_rad=0.0)
    x, _w, _it = pg.optimise(pose, lf, lt, geom, closure, noise, iterations=50, tol=1e-12)
    r = pg.residuals(x, lf, lt, pg.measurements(geom))
    assert float(np.sum(r[3])) == pytest.approx(-n * yaw_err, abs=1e-9)
    assert np.all(np.abs(r[3, :n]) < yaw_err)
    # The closed loop has returned near its start (the VO's end was 5.3 units off).
    assert np.hypot(x[0, n] - x[0, 0], x[1, n] - x[1, 0]) < 0.3 < 1.0 < np.hypot(pose[0, n], pose[1, n])


def test_turn_noise_puts_a_loops_excess_length_into_its_turns() -> None:
    """Ten units east, a left turn, ten units north, with the odometry reading the turn as a 1-unit chord
    (a scanline VO's turns read long) where the truth turns on the spot; a closure says where the end is
    (10, 10). With translation noise from turning (``xy_per_sqrt_rad``) the solve takes the excess out of
    the turn and keeps the straights near 10; without it, it spreads the excess over the links by length."""
    links = [(10.0, 0.0, 0.0, 0.0), (1.0, 0.0, math.pi / 4, math.pi / 2), (10.0, 0.0, 0.0, 0.0)]
    n = len(links)
    geom = np.zeros((4, n + 1))
    pose = np.zeros((4, n + 1))
    for i, g in enumerate(links):
        geom[:, i] = g
        a = pose[3, i] + g[2]
        pose[:, i + 1] = (pose[0, i] + g[0] * math.cos(a), pose[1, i] + g[0] * math.sin(a), 0.0, pose[3, i] + g[3])
    geom[:, n] = (math.hypot(10.0, 10.0), 0.0, math.pi / 4, math.pi / 2)  # closure 0 -> 3: the true end
    lf, lt = np.r_[np.arange(n), 0], np.r_[np.arange(1, n + 1), n]
    closure = np.r_[np.zeros(n, bool), True]
    turn = {}
    for b in (0.0, 1.0):
        noise = pg.LinkNoise(kernel=0.0, xy_per_sqrt_rad=b, closure_xy=0.01, closure_yaw=0.001)
        x, _w, _it = pg.optimise(pose, lf, lt, geom, closure, noise, iterations=50, tol=1e-12)
        d = np.hypot(np.diff(x[0]), np.diff(x[1]))
        turn[b] = (d[[0, 2]], d[1], math.degrees(x[3, 2]))  # the straights, the turn, the heading after it
    # Without: the turn keeps its length; the solve shortens the second straight and over-turns.
    assert turn[0.0][0][1] < 9.85 and turn[0.0][1] > 0.95 and turn[0.0][2] > 93.0
    # With: the straights keep theirs, the turn gives up nearly half its length, the heading stays square.
    assert np.all(np.abs(turn[1.0][0] - 10.0) < 0.01) and turn[1.0][1] < 0.6 and abs(turn[1.0][2] - 90.0) < 1.0
    # The sigmas add in variance: the straight's from its length alone, the turn's also from its angle.
    sig = pg.link_sigmas(geom[:, :2], np.zeros(2, bool), pg.LinkNoise(xy_per_sqrt_rad=1.0))
    a = pg.LinkNoise().xy_per_sqrt_unit
    assert sig[0, 0] == pytest.approx(a * math.sqrt(10.0 + 0.1))
    assert sig[0, 1] == pytest.approx(math.sqrt(a * a * 1.1 + math.pi / 2))


def test_cauchy_kernel_rejects_an_outlier_closure() -> None:
    """A second closure 42 units off: least squares is dragged, the Cauchy kernel keeps the true closure's
    answer and gives the outlier a near-zero weight."""
    n = 20
    good = pg.optimise(*_chain(n, [18.0]), pg.LinkNoise(kernel=0.0))[0]
    dragged = pg.optimise(*_chain(n, [18.0, 60.0]), pg.LinkNoise(kernel=0.0))[0]
    robust, weights, _it = pg.optimise(*_chain(n, [18.0, 60.0]), pg.LinkNoise(kernel=3.0, redescend=False),
                                       iterations=30)
    assert abs(dragged[0, n] - good[0, n]) > 5.0
    assert abs(robust[0, n] - good[0, n]) < 0.5
    assert weights[-1] < 0.01 and weights[-1] < 0.05 * weights[-2]


def _laps(laps: int, side: int, every: int, outliers: int, seed: int
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Laps round a square (``side`` 1-unit steps a side, 90-degree corners, rising 0.02 a step) with exact
    odometric links and, from every ``every``-th node of each lap after the first, an exact closure onto
    the same place one lap earlier; then ``outliers`` closures that claim the same about a node 10-40 steps
    off. Returns the truth (4, n), a start (the truth plus 0.3 units and 3 degrees of noise per node, node
    0 exact), links from, to, geometry, closure flags and which links are planted."""
    from stages import expmap_graph as eg

    rng = np.random.default_rng(seed)
    lap = 4 * side
    n = laps * lap
    truth = np.zeros((4, n))
    for i in range(1, n):
        step = np.array([1.0, 0.0, 0.02, math.pi / 2 if i % side == 0 else 0.0])
        truth[:, i] = eg.place(truth[:, i - 1], eg.link_geometry(step))

    def claim(i: int, j: int) -> np.ndarray:
        """The link geometry from node i to the true pose of node j."""
        rel = truth[:, j] - truth[:, i]
        c, s = math.cos(truth[3, i]), math.sin(truth[3, i])
        return eg.link_geometry(np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2],
                                          eg.wrap_angle(rel[3])]))

    lf, lt, geom = list(range(n - 1)), list(range(1, n)), [claim(i, i + 1) for i in range(n - 1)]
    closures = list(range(lap, n, every))
    for i in closures:
        lf.append(i), lt.append(i - lap), geom.append(claim(i, i - lap))
    for i in rng.choice(closures, outliers, replace=False):
        off = int(rng.integers(20, 41)) * (1 if rng.uniform() < 0.5 else -1)
        j = int(i) - lap + off if int(i) - lap + off >= 0 else int(i) - lap - off
        lf.append(int(i)), lt.append(j), geom.append(claim(int(i), int(i) - lap))
    k = len(lf)
    closure = np.arange(k) >= n - 1
    planted = np.arange(k) >= k - outliers
    start = truth + np.stack([rng.normal(0, 0.3, n), rng.normal(0, 0.3, n), rng.normal(0, 0.3, n),
                              rng.normal(0, math.radians(3), n)])
    start[:, 0] = truth[:, 0]
    return truth, start, np.array(lf), np.array(lt), np.array(geom).T, closure, planted


def test_robust_solve_reaches_the_truth_despite_planted_outliers() -> None:
    """Four laps of 60 nodes with exact odometry and 45 exact closures plus 8 planted false ones onto
    places 20-40 units off: the truth is the optimum once the false ones stop pulling. The solve (Cauchy,
    then Geman-McClure) must put every node within 5e-3 units and 5e-4 rad of the truth (what is left is
    the planted closures' redescended pull, ~c^4 / e^3 each), give every planted closure a weight below
    1e-3 and every true one above 0.999. Under Cauchy alone the rejected closures still pull (c^2 / e
    each): the map stays more than 0.05 units off, which is why the solve redescends."""
    truth, start, lf, lt, geom, closure, planted = _laps(4, 15, 4, 8, seed=3)
    noise = pg.LinkNoise(kernel=5.0)
    x, w, it = pg.optimise(start, lf, lt, geom, closure, noise, iterations=30)
    err = np.abs(x - truth)
    err[3] = np.abs(np.angle(np.exp(1j * (x[3] - truth[3]))))
    assert float(np.max(err[:3])) < 5e-3 and float(np.max(err[3])) < 5e-4, (err.max(axis=1), it)
    assert float(np.max(w[planted])) < 1e-3
    assert float(np.min(w[closure & ~planted])) > 0.999
    cauchy = pg.optimise(start, lf, lt, geom, closure, pg.LinkNoise(kernel=5.0, redescend=False), iterations=30)[0]
    assert float(np.max(np.hypot(*(cauchy[:2] - truth[:2])))) > 0.05
    # The solve converged: restarting it from its answer moves nothing further.
    again = pg.optimise(x, lf, lt, geom, closure, noise, iterations=30)[0]
    np.testing.assert_allclose(again, x, atol=1e-6)


# --- a route with known revisits and planted false template matches -----------------------------


def _route(plants: dict[int, int]) -> tuple[np.ndarray, np.ndarray, list[FrameInputs]]:
    """The 20 x 20 square of tests/test_expmap.py driven 1.2 times, cells decoding the true pose, a yaw bias
    of 0.002 rad/frame, and a template per metre of the lap (so the second pass re-enters the first lap's
    templates). ``plants`` replaces the template of frame k by that of the place at lap position
    ``plants[k]`` metres. Returns the truth (x, y, yaw), the lap position per frame and the inputs."""
    from tests.test_expmap import _inputs, square_moves

    moves = square_moves()
    x = y = yaw = s = 0.0
    truth, lap_s, frames, seen = [], [], [], set()
    for i, (dv, dyaw) in enumerate(moves):
        yaw += dyaw
        x += dv * math.cos(yaw)
        y += dv * math.sin(yaw)
        s += dv
        place = (s % 80.0) if i not in plants else plants[i]
        t = 1 + int(place // 1.0)
        vt = VtMatch(i, i, template_id=t, created=t not in seen)
        seen.add(t)
        truth.append((x, y, yaw))
        lap_s.append(s)
        frames.append(_inputs(i, (x + 5.0, y + 7.0, 3.0, yaw / (2 * math.pi) * 36.0, 0.0), trans_v=dv,
                              yaw_rot=dyaw + 0.002, vt=vt))
    return np.array(truth), np.array(lap_s), frames


def _lap_frame(lap_s: np.ndarray, s: float) -> int:
    return int(np.searchsorted(lap_s, s))


def _plants(lap_s: np.ndarray) -> dict[int, int]:
    """Single-frame false matches, and two runs of consecutive false templates (SeqSLAM's case): one from
    the side before (90 degrees off), one from 12 m back on the same side (the heading agrees)."""
    out = {_lap_frame(lap_s, 35.0): 8, _lap_frame(lap_s, 45.5): 20, _lap_frame(lap_s, 58.0): 33}
    for s in np.arange(60.0, 63.0, 0.4):
        out[_lap_frame(lap_s, float(s))] = int(s - 15.0)
    for s in np.arange(66.0, 69.0, 0.4):
        out[_lap_frame(lap_s, float(s))] = int(s - 12.0)
    return out


def _run(frames: list[FrameInputs], **params: object) -> tuple[object, Trajectory]:
    stage = ExpmapStage()
    ctx = stage.setup(ExpmapParams(**params))  # type: ignore[arg-type]
    state = stage.init(ctx)
    for f in frames:
        state, _out = stage.step(ctx, state, f)
    out = stage.finish(ctx, state)
    return state, out["/expmap/trajectory"]  # type: ignore[return-value]


def _long_links(state: object, truth: np.ndarray, gap: int = 30) -> list[tuple[int, int, float]]:
    """(from frame, to frame, true distance) of every link joining nodes made more than ``gap`` frames apart."""
    g = state.graph  # type: ignore[attr-defined]
    k = g.num_links
    fa, fb = g.frame[g.link_from[:k]], g.frame[g.link_to[:k]]
    out = []
    for a, b in zip(fa.tolist(), fb.tolist(), strict=True):
        if abs(a - b) > gap:
            out.append((a, b, float(np.hypot(*(truth[a, :2] - truth[b, :2])))))
    return out


def test_verified_map_rejects_every_planted_match_and_keeps_the_true_ones() -> None:
    truth, lap_s, clean = _route({})
    plants = _plants(lap_s)
    _t, _s, frames = _route(plants)
    state, traj = _run(frames)
    links = _long_links(state, truth)
    # The true revisit is found (the second pass starts at lap position 80) and every closure is true.
    assert state.accepted >= 1 and links  # type: ignore[attr-defined]
    assert all(d < 2.0 for _a, _b, d in links), links
    # Each joins the second pass to the first (none joins two first-lap places, as the plants would).
    assert all(max(a, b) >= _lap_frame(lap_s, 80.0) - 1 for a, b, _d in links), links
    # Through the whole first lap (plants included) the map stays on nodes it made moments before.
    end = _lap_frame(lap_s, 80.0)
    made = state.graph.frame[np.asarray(traj.node_id[:end])]  # type: ignore[attr-defined]
    assert np.all(made >= np.arange(end) - 30)
    assert state.rejected >= 3  # type: ignore[attr-defined]
    # The same route without plants closes the same way.
    clean_state, _ = _run(clean)
    assert clean_state.accepted >= 1 and all(d < 2.0 for *_x, d in _long_links(clean_state, truth))


def _with_messages(frames: list[FrameInputs], topic: str, by_frame: dict[int, object]) -> list[FrameInputs]:
    """``frames`` with the ``topic`` message of each frame in ``by_frame`` replaced."""
    return [replace(f, messages={**f.messages, topic: by_frame[f.frame]}) if f.frame in by_frame else f
            for f in frames]


def test_alternate_templates_hold_the_map_on_the_earlier_visit() -> None:
    """After the loop has closed, the second pass's views are planted to fit best a template of the far
    side of the square (another repetition of the view, as a door down a corridor), with the true place's
    template only an alternate (``alternate_ids``) that fits nearly as well (score 2.6 against 2.5). With
    ``near_alternates`` the map stays on the first lap's nodes, closing onto the true places only;
    without it, or when the alternate fits much worse than the best (3.5: beyond ``alternate_ratio``),
    it leaves them for new nodes."""
    truth, lap_s, frames = _route({})
    start = _lap_frame(lap_s, 86.0)
    vts, poor = {}, {}
    for f in frames[start:]:
        vt = f.messages["/vt/match"]
        far = 1 + int(((lap_s[f.frame] + 40.0) % 80.0) // 1.0)  # the opposite side: beyond any gate
        vts[f.frame] = replace(vt, template_id=far, created=False, score=2.5, alternate_ids=(vt.template_id,),
                               alternate_scores=(2.6,))
        poor[f.frame] = replace(vts[f.frame], alternate_scores=(3.5,))
    lap1_end = _lap_frame(lap_s, 80.0)

    def on_lap1(state: object, traj: Trajectory) -> np.ndarray:
        return state.graph.frame[np.asarray(traj.node_id[start:])] < lap1_end  # type: ignore[attr-defined]

    clean = on_lap1(*_run(frames))
    assert clean.sum() >= 10  # the unplanted map holds the first lap's nodes here (up to the next corner)
    for planted, near_alternates in ((vts, True), (vts, False), (poor, True)):
        state, traj = _run(_with_messages(frames, "/vt/match", planted), near_alternates=near_alternates)
        held = on_lap1(state, traj)[clean]
        assert all(d < 2.0 for *_x, d in _long_links(state, truth))
        if near_alternates and planted is vts:
            assert held.all()
        else:
            assert held.mean() < 0.2, held
    # A poor alternate counts again once the ratio admits it.
    state, traj = _run(_with_messages(frames, "/vt/match", poor), alternate_ratio=0.5)
    assert on_lap1(state, traj)[clean].all()


def test_alternates_without_their_scores_are_refused() -> None:
    from pipeline.stage import StageError

    _truth, lap_s, frames = _route({})
    k = _lap_frame(lap_s, 30.0)
    vt = frames[k].messages["/vt/match"]
    bad = _with_messages(frames, "/vt/match", {k: replace(vt, alternate_ids=(1, 2), alternate_scores=(0.0,))})
    with pytest.raises(StageError, match=rf"/vt/match at frame {frames[k].frame} has 2 alternate_ids but 1"):
        _run(bad)


def test_alternates_from_the_stretch_just_behind_change_nothing() -> None:
    """On the first lap each view also fits the template of the metre just behind (an alternate whose
    nodes the map made moments ago): re-entering those would hold the map back, so the map is the one
    made without alternates, node for node."""
    truth, lap_s, frames = _route({})
    vts = {}
    for f in frames[: _lap_frame(lap_s, 80.0)]:
        vt = f.messages["/vt/match"]
        if vt.template_id > 1:
            vts[f.frame] = replace(vt, alternate_ids=(vt.template_id - 1,), alternate_scores=(vt.score,))
    plain_state, plain = _run(frames)
    alt_state, alt = _run(_with_messages(frames, "/vt/match", vts))
    assert alt.node_id == plain.node_id  # type: ignore[attr-defined]
    assert alt_state.graph.num_nodes == plain_state.graph.num_nodes  # type: ignore[attr-defined]
    # Without the age rule the same alternates would be re-entered: the check above can fail.
    young, _t = _run(_with_messages(frames, "/vt/match", vts), min_loop=0.0)
    assert young.graph.num_nodes < plain_state.graph.num_nodes  # type: ignore[attr-defined]


def test_a_vo_whose_turns_are_a_fifth_short_still_closes() -> None:
    """The square route with the VO's turns 20 % short and no other yaw error (a camera field of view set
    15 % off, on top of the scanline VO's own 7 %): back at the start the map's yaw is 72 degrees off
    after 288 degrees turned. The default odometric gate (``corr_turn_rate`` 0.35) takes the true
    closure; the earlier 0.15 allowed 10 + 0.15 x 288 = 53 degrees and refused it."""
    truth, lap_s, frames = _route({})
    odo = {f.frame: f.messages["/vo/odometry"] for f in frames}
    short = _with_messages(frames, "/vo/odometry",  # _route's 0.002 rad/frame bias removed
                           {k: replace(o, yaw_rot_v_rad=0.8 * (o.yaw_rot_v_rad - 0.002)) for k, o in odo.items()})
    state, _traj = _run(short)
    links = _long_links(state, truth)
    assert state.accepted >= 1 and links  # type: ignore[attr-defined]
    assert all(d < 2.0 for _a, _b, d in links), links
    narrow, _ = _run(short, corr_turn_rate=0.15)
    assert narrow.accepted == 0  # type: ignore[attr-defined]


def _ring_walk(sides: tuple[float, ...]) -> list[tuple[int, float, float, int, int, np.ndarray]]:
    """A 20 x 20 square driven from mid-side at 0.4 units per frame, turning right angles in place over 15
    frames between ``sides`` (their lengths). Per frame: its index, trans_v, the yaw change, where it is
    (side index, or -1 - the corner's), its index within that side or turn, and the true (x, y, yaw,
    path length) after it."""
    v, turn = 0.4, 15
    moves: list[tuple[float, float, int]] = []
    for k, length in enumerate(sides):
        moves += [(v, 0.0, k)] * int(round(length / v))
        if k < len(sides) - 1:
            moves += [(0.0, math.pi / 2 / turn, -1 - k)] * turn
    x = y = yaw = s = 0.0
    out, within = [], 0
    for i, (dv, dyaw, where) in enumerate(moves):
        within = within + 1 if i and moves[i - 1][2] == where else 0
        yaw += dyaw
        x += dv * math.cos(yaw)
        y += dv * math.sin(yaw)
        s += dv
        out.append((i, dv, dyaw, where, within, np.array([x, y, yaw, s])))
    return out


def _ring_inputs(i: int, pose: np.ndarray, trans_v: float, dyaw: float, vt: VtMatch) -> FrameInputs:
    """One frame of ``_ring_walk`` with cells decoding the true pose."""
    from tests.test_expmap import _inputs

    x, y, yaw = pose[:3]
    return _inputs(i, (x + 5.0, y + 7.0, 3.0, yaw / (2 * math.pi) * 36.0, 0.0), trans_v=trans_v, yaw_rot=dyaw,
                   vt=vt)


def _aliased_ring(side2: float) -> tuple[np.ndarray, list[int], list[FrameInputs]]:
    """A corridor-like ring: the square of ``_ring_walk`` whose sides all look alike (a door every 4 units,
    four templates repeating along every side), with distinctive corners (a template per corner and turn
    frame), driven from mid-side once round, through the start, round the first corner again and 12
    units on. The VO's yaw is exact but its length on the second side is ``side2`` times the truth, so
    at the revisit the map is off by (side2 - 1) x 20 units across the start's side. Returns the truth
    (x, y, yaw), the frames of the second pass's first-corner turn, and the inputs."""
    truth, corner, frames, seen = [], [], [], set()
    for i, dv, dyaw, where, within, pose in _ring_walk((10.0, 20.0, 20.0, 20.0, 20.0, 12.0)):
        if where >= 0:
            t = 1 + int((pose[3] % 4.0) // 1.0)
        else:
            t = 100 + 15 * ((-1 - where) % 4) + within  # corners 0 and 4 are the same place
        if where == -5:
            corner.append(i)
        vt = VtMatch(i, i, template_id=t, created=t not in seen)
        seen.add(t)
        truth.append(pose[:3])
        frames.append(_ring_inputs(i, pose, dv * (side2 if where == 1 else 1.0), dyaw, vt))
    return np.array(truth), corner, frames


def test_a_repeated_corridor_closes_at_the_corner_that_sets_it_apart() -> None:
    """Along the sides every view fits a place every 4 units, so each repetition within the odometric gate
    is a rival hypothesis and no closure is taken there (nor, on the first lap, onto the same side a few
    doors back); the first corner's views fit one place only, and three of them in a row close the loop,
    onto the true place. Side 2's VO is 30 % long (6 units of drift), more than the earlier 5 % length
    gate allowed: with that gate (``corr_rate=0.05``) the same route does not close."""
    truth, corner, frames = _aliased_ring(1.3)
    state, _traj = _run(frames)
    links = _long_links(state, truth)
    assert state.accepted == 1 and links  # type: ignore[attr-defined]
    assert all(d < 2.0 for _a, _b, d in links), links
    # The closure is made during the second pass's turn at the first corner, not along the sides.
    assert all(corner[0] <= max(a, b) <= corner[-1] + 40 for a, b, _d in links), (links, corner)
    assert min(max(a, b) for a, b, _d in links) <= corner[-1]
    assert state.rejected > 0  # type: ignore[attr-defined]
    narrow, _ = _run(frames, corr_rate=0.05)
    assert narrow.accepted == 0  # type: ignore[attr-defined]


def _corridor_once(origin_score: float, door_score: float = 2.5) -> tuple[np.ndarray, list[FrameInputs]]:
    """The plain corridor's case: the ring of ``_aliased_ring`` driven once from mid-side and 8 units on
    past the start, so the only revisit is the start's stretch, entered past a corner the first lap never
    saw. Along the sides ``vt`` reuses the four templates made in the first 4 units wherever the view
    repeats (a door every 4 units), fitting them there with score 2.5; at the templates' own place the
    view fits with 1.0 on the first lap and ``origin_score`` on the revisit, and the doors beyond it fit
    with ``door_score`` on the revisit. Side 2's VO is 30 % long (6 units of drift: every repetition is
    within the odometric gate). Returns the truth and the inputs."""
    truth, frames, seen = [], [], set()
    for i, dv, dyaw, where, within, pose in _ring_walk((10.0, 20.0, 20.0, 20.0, 18.0)):
        s = pose[3]
        t = 1 + int((s % 4.0) // 1.0)
        home = s % 80.0 < 4.0  # the templates' own place: the start's first 4 units
        score = (2.5 if s < 80.0 else door_score) if not home else (1.0 if s < 80.0 else origin_score)
        truth.append(pose[:3])
        frames.append(_door_frame(i, pose, dv, dyaw, where, within, (t, score), seen))
    return np.array(truth), frames


def _door_frame(i: int, pose: np.ndarray, dv: float, dyaw: float, where: int, within: int,
                side: tuple[int, float], seen: set[int]) -> FrameInputs:
    """One frame of the door rings: on a side, the template and score ``side``; in a turn, a template of its
    own per frame (score 1.0). A template not in ``seen`` is created here (score 0). Side 2's VO is 30 %
    long."""
    t, score = side if where >= 0 else (100 + 15 * (-1 - where) + within, 1.0)
    vt = VtMatch(i, i, template_id=t, created=t not in seen, score=0.0 if t not in seen else score)
    seen.add(t)
    return _ring_inputs(i, pose, dv * (1.3 if where == 1 else 1.0), dyaw, vt)


def test_a_template_reused_at_repetitions_closes_at_its_own_place() -> None:
    """``vt`` reused the start's templates at every door, so each template's nodes are one door apart; on
    the revisit the view fits the template far better at its own place (1.5) than the doors did (2.5),
    which singles that place out (``fit_ratio``): the loop closes there, onto the true place. Where the
    revisit fits no better than the doors (2.4), or with every node of a template a candidate
    (``fit_ratio=0``, as before), every door is a rival and no closure is taken."""
    truth, frames = _corridor_once(1.5)
    state, _traj = _run(frames)
    links = _long_links(state, truth)
    assert state.accepted >= 1 and links  # type: ignore[attr-defined]
    assert all(d < 2.0 for _a, _b, d in links), links
    for run in (_run(frames, fit_ratio=0.0)[0], _run(_corridor_once(2.4)[1])[0]):
        assert run.accepted == 0 and not _long_links(run, truth)  # type: ignore[attr-defined]
        assert run.rejected > 0  # type: ignore[attr-defined]


def test_a_poorer_fit_still_re_enters_the_node_the_map_is_at() -> None:
    """The fit only decides what may close from afar. Past the closure the revisit's views fit the doors'
    template better (1.8) than the first lap's did (2.5), as the same place's scores on two visits
    sometimes differ by half; the map, already on the first lap's nodes, still re-enters them there."""
    truth, frames = _corridor_once(1.5, door_score=1.8)
    state, traj = _run(frames)
    assert state.accepted >= 1  # type: ignore[attr-defined]
    assert all(d < 2.0 for _a, _b, d in _long_links(state, truth))
    lap = len(frames) - int(round(8.0 / 0.4))  # the first frame past the start
    made = state.graph.frame[np.asarray(traj.node_id)][lap:]  # type: ignore[attr-defined]
    on_first = made < 30  # nodes of the first lap's first 12 units: the place revisited
    closed = int(np.argmax(on_first))
    assert on_first.any() and closed < 12
    assert np.mean(on_first[closed:]) > 0.9


def _corridor_interleaved() -> tuple[np.ndarray, int, list[FrameInputs]]:
    """``_corridor_once`` with two families of door templates, A (templates 1-4) and B (5-8), made at the start's
    first and second 4 units and reused at every other door (score 2.5). On the revisit the start's views
    fit their own templates at 1.5, but every other frame of the first 4 units is a view of a door that
    matches B (2.5): B's nodes, one door on and beyond, are rival places at those frames (the plain
    corridor's seed 4 at 630-656). Returns the truth, the revisit's first frame and the inputs."""
    truth, frames, seen, first = [], [], set(), -1
    for i, dv, dyaw, where, within, pose in _ring_walk((10.0, 20.0, 20.0, 20.0, 20.0, 18.0)):
        s = pose[3]
        k = int((s % 4.0) // 1.0)
        t = 1 + k + (4 if int(s // 4.0) % 2 else 0)
        home = s % 80.0 < 8.0  # the templates' own places
        score = 2.5 if not home else (1.0 if s < 80.0 else 1.5)
        if s >= 80.0:
            first = i if first < 0 else first
            if s % 80.0 < 4.0 and i % 2 and where >= 0:
                t, score = 5 + k, 2.5
        truth.append(pose[:3])
        frames.append(_door_frame(i, pose, dv, dyaw, where, within, (t, score), seen))
    return np.array(truth), first, frames


def test_a_poorly_fitting_view_does_not_break_the_run_of_a_good_match() -> None:
    """On the revisit the start's views fit their templates at 1.5 and every other frame, a door view fitting
    at 2.5, makes the doors one template family away rival places. Those views fit too poorly to speak
    about the hypothesis confirmed at 1.5 (``weak_view_ratio``: 2.5 > 1.3 x 1.5), so its run of unique
    matches goes on and the loop closes within the start's first 4 units (10 frames); when every far match
    counts (``weak_view_ratio=0``), each door view restarts the run and the closure waits until the door
    views stop."""
    truth, first, frames = _corridor_interleaved()

    def closed_at(state: object) -> int:
        links = [(a, b, d) for a, b, d in _long_links(state, truth) if max(a, b) >= first]
        assert links and all(d < 2.0 for _a, _b, d in links), links
        return min(max(a, b) for a, b, _d in links) - first

    assert closed_at(_run(frames)[0]) < 10
    assert closed_at(_run(frames, weak_view_ratio=0.0)[0]) >= 10


def _second_lap_alias(ahead: int) -> tuple[np.ndarray, list[FrameInputs]]:
    """The square of ``_ring_walk`` driven 1.6 times from mid-side with an exact VO and a template every two
    frames of the lap (260 frames), so from the revisit on the map re-enters the first lap's nodes one
    after another; on the second lap's third side, from 46 units past the start for 10 frames, the views
    match the place ``ahead`` frames further on instead (a repeated segment). Returns the truth and the
    inputs."""
    truth, frames, seen = [], [], set()
    for i, dv, dyaw, _where, _within, pose in _ring_walk((10.0, 20.0, 20.0, 20.0, 20.0, 20.0, 20.0)):
        place = i % 260 + (ahead if 375 <= i < 385 else 0)
        t = 1 + place // 2
        vt = VtMatch(i, i, template_id=t, created=t not in seen)
        seen.add(t)
        truth.append(pose[:3])
        frames.append(_ring_inputs(i, pose, dv, dyaw, vt))
    return np.array(truth), frames


def test_re_entering_the_first_lap_narrows_the_gate_for_a_repeated_segment() -> None:
    """On the second lap the map re-enters the first lap's nodes, so it is where they are; 46 units on, views
    of the place 8 units ahead are a repeated segment, not drift. Re-entry restarts the odometric gate
    (``reentry_anchors``), which then refuses them; counted only from the last verified closure (here: the
    start), the gate had grown to 30 units and took them (corridor-twice seed 1 with ``vo.equal_angle``:
    10 false closures one 12 m segment off; none with re-entry anchoring)."""
    truth, frames = _second_lap_alias(20)
    state, traj = _run(frames)
    links = _long_links(state, truth)
    assert links and all(d < 2.0 for _a, _b, d in links), links
    assert state.accepted == 0 and state.rejected > 0  # type: ignore[attr-defined]
    made = state.graph.frame[np.asarray(traj.node_id)][260:]  # type: ignore[attr-defined]
    assert np.mean(made < 260) > 0.9  # the second lap stays on the first lap's nodes
    loose, _ = _run(frames, reentry_anchors=False)
    assert loose.accepted >= 1 and any(d > 6.0 for _a, _b, d in _long_links(loose, truth))  # type: ignore[attr-defined]


def _reused_template_nearby() -> list[FrameInputs]:
    """The square of ``_ring_walk`` driven 1.6 times from mid-side, a template every two frames of the lap and
    an exact VO, except that on the first lap's third side the view at frame 122 matched the template made
    at frame 120 (fitting it at 3.0) instead of making its own, so that template holds two nodes 0.8 units
    apart; on the second lap the view at frame 381 (the place of frame 121) fits it at 1.0 and the VO reads
    that frame 0.05 units long, so the poorly fitting node made at 122 is the nearer (0.35 against 0.45)."""
    frames, seen = [], set()
    for i, dv, dyaw, _where, _within, pose in _ring_walk((10.0, 20.0, 20.0, 20.0, 20.0, 20.0, 20.0)):
        t, score = 1 + (i % 260) // 2, 0.0
        if i == 122:
            t, score = 61, 3.0
        elif i == 381:
            score, dv = 1.0, dv + 0.05
        vt = VtMatch(i, i, template_id=t, created=t not in seen, score=0.0 if t not in seen else score)
        seen.add(t)
        frames.append(_ring_inputs(i, pose, dv, dyaw, vt))
    return frames


def test_near_re_entry_prefers_the_node_the_template_fits() -> None:
    """Where a template holds two near nodes of an earlier visit, the map re-enters the one whose view the
    template fitted as well as it fits this view (``near_fit``), not the nearer one it fitted poorly
    (carpark-loops seed 2 with ``vo.trans_band``: the map re-entered a node 2.4 m from its place, one the
    template had fitted at 3.28 while the view fitted it at 0.33)."""
    frames = _reused_template_nearby()
    for near_fit, made in ((True, 120), (False, 122)):
        state, traj = _run(frames, near_fit=near_fit)
        node = int(np.asarray(traj.node_id)[381])
        assert int(state.graph.frame[node]) == made, (near_fit, int(state.graph.frame[node]))  # type: ignore[attr-defined]


def _rounded_square(laps: float = 1.6, side: float = 12.0, radius: float = 3.0, v: float = 0.25,
                    bias: float = 0.002) -> tuple[np.ndarray, list[FrameInputs]]:
    """Laps of a square with arcs of ``radius`` for corners, ``v`` per frame (4.8 degrees a frame on the
    arcs), the VO's yaw biased by ``bias`` rad/frame, the cells decoding the true pose and a template per
    metre of the lap, whose ``view_yaw_rad`` is the true heading's difference from the heading at the
    template's first frame (what vt reads from the columns' shift). On the arcs a metre is 19 degrees of
    heading, so the second lap re-enters nodes whose views face up to that far from its own."""
    from tests.test_expmap import _inputs

    lap = 4 * (side + 0.5 * math.pi * radius)
    x = y = yaw = 0.0
    truth, frames, first_yaw = [], [], {}
    for i in range(int(laps * lap / v)):
        s = (i * v) % lap
        along = s % (side + 0.5 * math.pi * radius)
        dyaw = v / radius if along >= side else 0.0
        yaw += dyaw
        x += v * math.cos(yaw)
        y += v * math.sin(yaw)
        t = 1 + int(s // 1.0)
        created = t not in first_yaw
        first_yaw.setdefault(t, yaw)
        vt = VtMatch(i, i, template_id=t, created=created, score=0.5,
                     view_yaw_rad=0.0 if created else yaw - first_yaw[t])
        truth.append((x, y, yaw))
        frames.append(_inputs(i, (x + 5.0, y + 7.0, 3.0, yaw / (2 * math.pi) * 36.0, 0.0), trans_v=v,
                              yaw_rot=dyaw + bias, vt=vt))
    return np.array(truth), frames


def test_a_re_entered_node_faces_as_its_view_did() -> None:
    """Where the second lap re-enters a node mid-arc, its view faces up to 19 degrees from the node's. With
    ``view_yaw`` every link between the laps says how the node faces to within the VO's bias since the
    node it starts from (0.002 rad a frame); without it, as the map's pose faces, 5 degrees off or more on
    the arcs. The map that knows is nearer the truth."""
    truth, frames = _rounded_square()
    err, rmse = {}, {}
    for view_yaw in (True, False):
        state, traj = _run(frames, view_yaw=view_yaw)
        g = state.graph  # type: ignore[attr-defined]
        k = g.num_links
        fa, fb = g.frame[g.link_from[:k]], g.frame[g.link_to[:k]]
        long = np.abs(fa - fb) > 30
        assert long.sum() >= 20
        want = truth[fb[long], 2] - truth[fa[long], 2]
        err[view_yaw] = np.degrees(np.abs(np.angle(np.exp(1j * (g.geom[3, :k][long] - want)))))
        est = np.array([traj.x, traj.y, np.zeros(len(traj.x))]).T  # type: ignore[attr-defined]
        ref = np.c_[truth[np.asarray(traj.frames), :2], np.zeros(len(est))]  # type: ignore[attr-defined]
        rmse[view_yaw] = aligned_rmse(est, ref, "se3")
    assert err[True].max() < 0.5, err[True]
    assert err[False].max() > 5.0
    assert rmse[True] < 0.95 * rmse[False], rmse  # measured 0.170 against 0.187


def test_climbing_links_take_the_yaw_correction() -> None:
    """A square loop whose second side climbs 4 units and fourth side descends them again, the VO's yaw
    biased by 0.1 rad on each climbing side only. Closed at its start, the solve with yaw noise from
    climbing (``yaw_per_sqrt_climb``) puts the correction on the climbing sides: their yaw residuals carry
    over 90 % of it; without it the flat sides, as long, take more than 40 %."""
    n_side, step = 10, 1.0
    geom = []
    for side in range(4):
        dz = 0.4 if side == 1 else -0.4 if side == 3 else 0.0
        bias = 0.1 / n_side if side in (1, 3) else 0.0  # 0.1 rad over each climbing side
        for k in range(n_side):
            turn = math.pi / 2 if k == n_side - 1 else 0.0
            geom.append((step, dz, 0.0, turn + bias))  # d_xy, d_z, heading, facing
    geom_a = np.array(geom).T
    n = len(geom)
    pose = np.zeros((4, n + 1))
    for i in range(n):
        a = pose[3, i]
        pose[:, i + 1] = (pose[0, i] + step * math.cos(a), pose[1, i] + step * math.sin(a), pose[2, i] + geom_a[1, i],
                          a + geom_a[3, i])
    lf, lt = np.r_[np.arange(n), n], np.r_[np.arange(1, n + 1), 0]
    geom_c = np.c_[geom_a, np.zeros(4)]
    closure = np.r_[np.zeros(n, bool), True]
    climbing = np.abs(geom_c[1, :n]) > 0
    share = {}
    for climb in (0.0, 0.5):
        noise = pg.LinkNoise(kernel=0.0, yaw_per_sqrt_climb=climb)
        x, _w, _it = pg.optimise(pose, lf, lt, geom_c, closure, noise, iterations=50, tol=1e-12)
        r = pg.residuals(x, lf, lt, pg.measurements(geom_c))[3, :n]
        share[climb] = float(np.sum(r[climbing]) / np.sum(r))
    assert share[0.5] > 0.9 > 0.6 > share[0.0]


def test_the_papers_rule_takes_the_planted_matches() -> None:
    """The same inputs under NeuroSLAM's template gating (verify=false): the plants become false closures,
    so the test above can fail."""
    truth, lap_s, _clean = _route({})
    _t, _s, frames = _route(_plants(lap_s))
    state, _traj = _run(frames, verify=False, solver="relax")
    assert any(d > 5.0 for *_x, d in _long_links(state, truth))


def _ramp_frames(plan: list[tuple[float, float, float, float | None]]) -> list[FrameInputs]:
    """Inputs for a plan of (trans_v, yaw change, height change, place) per frame: a place ``s`` gives the
    template of metre ``int(s)`` (identical decks share them), ``None`` a new template."""
    from tests.test_expmap import _inputs

    frames, seen = [], set()
    for i, (dv, dyaw, dz, place) in enumerate(plan):
        t = 1 + int(place) if place is not None else 100 + i
        vt = VtMatch(i, i, template_id=t, created=t not in seen)
        seen.add(t)
        f = _inputs(i, (i * 0.4 % 36, 0.0, 0.0, 0.0, 0.0), trans_v=dv, yaw_rot=dyaw, vt=vt)
        f.messages["/vo/odometry"] = type(f.messages["/vo/odometry"])(i, i, trans_v=dv, yaw_rot_v_rad=dyaw,
                                                                     height_v=dz)
        frames.append(f)
    return frames


@pytest.mark.parametrize("deck", [3.0, -3.0])
def test_height_gate_refuses_a_match_on_another_deck(deck: float) -> None:
    """A straight run, a climb of ``deck`` units, and a return over the first run's places one deck up:
    the templates match (identical decks) but the map never closes across the decks."""
    plan = [(0.4, 0.0, 0.0, s) for s in np.arange(0.0, 30.0, 0.4)]  # out, templates 1..30
    plan += [(0.0, math.pi / 15, 0.0, None)] * 15  # turn round
    plan += [(0.4, 0.0, deck / 25, None)] * 25  # ramp: 10 units, new templates
    plan += [(0.0, math.pi / 15, 0.0, None)] * 15  # turn round
    plan += [(0.4, 0.0, 0.0, s) for s in np.arange(0.0, 30.0, 0.4)]  # over the same places, one deck off
    frames = _ramp_frames(plan)
    state, _traj = _run(frames, corr_xy=1000.0, corr_yaw_deg=360.0)  # only the height gate can refuse
    assert state.accepted == 0 and state.rejected >= 1  # type: ignore[attr-defined]
    flat, _ = _run(frames, corr_xy=1000.0, corr_yaw_deg=360.0, height_gate=100.0)
    assert flat.accepted >= 1  # type: ignore[attr-defined]


def test_height_gate_allows_the_drift_of_the_ramps_in_between() -> None:
    """Up a 3-unit ramp and down again, the VO's descent 40 % short, then the first run's places again (by
    their templates; only the height gate can refuse): the map is 1.2 units high there, beyond
    ``height_gate``, but within ``height_rate`` x the 4.8 units the VO climbed and descended since those
    places were made, so the true return closes; with no allowance for the ramps (``height_rate=0``) it is
    refused as another deck."""
    plan = [(0.4, 0.0, 0.0, s) for s in np.arange(0.0, 30.0, 0.4)]  # out, templates 1..30
    plan += [(0.4, 0.0, 3.0 / 25, None)] * 25 + [(0.0, math.pi / 15, 0.0, None)] * 15  # up, turn round
    plan += [(0.4, 0.0, -0.6 * 3.0 / 25, None)] * 25 + [(0.0, math.pi / 15, 0.0, None)] * 15  # down
    plan += [(0.4, 0.0, 0.0, s) for s in np.arange(0.0, 30.0, 0.4)]  # over the same places
    frames = _ramp_frames(plan)
    state, _traj = _run(frames, corr_xy=1000.0, corr_yaw_deg=360.0)
    assert state.accepted >= 1  # type: ignore[attr-defined]
    flat, _ = _run(frames, corr_xy=1000.0, corr_yaw_deg=360.0, height_rate=0.0)
    assert flat.accepted == 0 and flat.rejected >= 1  # type: ignore[attr-defined]


def test_viewer_colours_closures_kept_and_rejected() -> None:
    """Links between nodes made more than 30 frames apart are drawn as closures: green when the solve kept
    them, orange and thin when its kernel weight fell below 0.1; odometric links are not among them."""
    from pipeline.viz.painters import CLOSURE_COLORS, closure_segments
    from schemas import ExpmapGraph

    pos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 1.0, 0.0], [0.1, 0.1, 0.0]])
    g = ExpmapGraph(frame=99, num_nodes=4, node_frame=(0, 1, 2, 80), link_from=(0, 1, 2, 3, 3),
                    link_to=(1, 2, 3, 0, 1), link_weight=(1.0, 1.0, 1.0, 0.9, 0.01))
    seg, colours, radii = closure_segments(g, pos)
    np.testing.assert_array_equal(seg, [[pos[2], pos[3]], [pos[3], pos[0]], [pos[3], pos[1]]])
    assert [tuple(c) for c in colours] == [CLOSURE_COLORS[0], CLOSURE_COLORS[0], CLOSURE_COLORS[1]]
    assert radii[0] == radii[1] > radii[2]
    unsolved = ExpmapGraph(frame=99, num_nodes=4, node_frame=(0, 1, 2, 80), link_from=(3,), link_to=(0,))
    assert [tuple(c) for c in closure_segments(unsolved, pos)[1]] == [CLOSURE_COLORS[0]]
