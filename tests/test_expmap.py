"""The experience map (eq. 13-17): score, relaxation, matching rules, and the stage on real KITTI cells."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from pipeline import codec, config
from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.runner import run_stages
from pipeline.stage import FrameInputs, StageError
from schemas import ExpmapGraph, GcState, HdcState, PoseInFrame, Trajectory, VoOdometry, VtMatch
from stages import expmap_graph as eg
from stages.expmap import ExpmapParams, ExpmapStage, ExpmapState

# --- helpers ------------------------------------------------------------------------------------


def _inputs(frame: int, cells: tuple[float, float, float, float, float], trans_v: float = 0.0,
            yaw_rot: float = 0.0, vt: VtMatch | None = None) -> FrameInputs:
    gx, gy, gz, yaw, height = cells
    msgs: dict[str, object] = {
        "/vo/odometry": VoOdometry(frame, frame, trans_v=trans_v, yaw_rot_v_rad=yaw_rot),
        "/hdcn/state": HdcState(frame, frame, yaw_cells=yaw % 36.0, height_cells=height % 36.0),
        "/gcn/state": GcState(frame, frame, x_cells=gx % 36.0, y_cells=gy % 36.0, z_cells=gz % 36.0)}
    if vt is not None:
        msgs["/vt/match"] = vt
    return FrameInputs(frame, frame * 100_000_000, msgs, "expmap")


def _run(frames: list[FrameInputs], **params: object) -> tuple[ExpmapState, dict[str, object]]:
    stage = ExpmapStage()
    ctx = stage.setup(ExpmapParams(**params))  # type: ignore[arg-type]
    state = stage.init(ctx)
    for f in frames:
        state, _out = stage.step(ctx, state, f)
    return state, stage.finish(ctx, state)


def square_moves() -> list[tuple[float, float]]:
    """(trans_v, yaw change) per frame of a 20 x 20-cell square at 0.4 cells/frame, with in-place
    90-degree turns over 15 frames, starting mid-side and driving 16 cells past the start."""
    v, turn = 0.4, 15
    moves: list[tuple[float, float]] = []
    for k, length in enumerate((10.0, 20.0, 20.0, 20.0, 26.0)):
        moves += [(v, 0.0)] * int(round(length / v))
        if k < 4:
            moves += [(0.0, math.pi / 2 / turn)] * turn
    return moves


def _square_loop(bias: float = 0.002) -> tuple[np.ndarray, list[FrameInputs]]:
    """A 20 x 20-cell square driven at 0.4 cells/frame with in-place 90-degree turns, starting mid-side,
    back through the start and 16 cells on. The VO yaw carries ``bias`` rad/frame; the cells decode the
    TRUE pose (mod 36), so the start is recognised when it is revisited. Returns truth (x, y, yaw) and inputs."""
    moves = square_moves()
    x = y = yaw = 0.0
    truth, frames = [], []
    for i, (dv, dyaw) in enumerate(moves):
        yaw += dyaw
        x += dv * math.cos(yaw)
        y += dv * math.sin(yaw)
        truth.append((x, y, yaw))
        frames.append(_inputs(i, (x + 5.0, y + 7.0, 3.0, yaw / (2 * math.pi) * 36.0, 0.0),
                              trans_v=dv, yaw_rot=dyaw + bias))
    return np.array(truth), frames


def _dead_reckon(frames: list[FrameInputs]) -> np.ndarray:
    """The VO trajectory (the vo stage's rule): yaw += dyaw; x += v cos(yaw); y += v sin(yaw)."""
    x = y = yaw = 0.0
    out = []
    for f in frames:
        o = f.messages["/vo/odometry"]
        yaw += o.yaw_rot_v_rad
        x += o.trans_v * math.cos(yaw)
        y += o.trans_v * math.sin(yaw)
        out.append((x, y))
    return np.array(out)


def _aligned_rmse(p: np.ndarray, q: np.ndarray) -> float:
    """RMSE of p against q after the best rigid 2-D alignment (Kabsch), as ATE is computed."""
    pc, qc = p - p.mean(0), q - q.mean(0)
    u, _s, vt = np.linalg.svd(pc.T @ qc)
    r = (u @ np.diag([1.0, np.sign(np.linalg.det(u @ vt))]) @ vt).T
    return float(np.sqrt(np.mean(np.sum((pc @ r.T - qc) ** 2, axis=1))))


def _pairwise_scores(cells: np.ndarray, p: ExpmapParams) -> np.ndarray:
    return np.stack([eg.scores(cells, cells[:, i], p.mu_gc, p.mu_hdc, p.cells_per_ring)
                     for i in range(cells.shape[1])])


# --- parameters ---------------------------------------------------------------------------------


@pytest.mark.parametrize("field,value", [("threshold", -1.0), ("threshold", 0.0), ("mu_gc", -0.5),
                                         ("correction", 0.0), ("correction", 1.0), ("loops", 0),
                                         ("graph_every", -1), ("capacity", 0), ("cells_per_ring", 0.0),
                                         ("threshold", float("nan"))])
def test_bad_parameters_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        ExpmapParams(**{field: value})  # type: ignore[arg-type]
    with pytest.raises(config.ConfigError, match=f"stage expmap: {field}"):
        config.build_params(ExpmapParams, "expmap", {field: str(value)})


def test_score_weights_cannot_both_be_zero() -> None:
    with pytest.raises(ValueError, match="mu_gc and mu_hdc are both 0"):
        ExpmapParams(mu_gc=0.0, mu_hdc=0.0)


# --- eq. 14 -------------------------------------------------------------------------------------


def test_score_is_weighted_sum_of_circular_group_norms() -> None:
    nodes = np.array([[35.5, 0.0, 0.0, 1.0, 0.0],     # x wraps: 1 cell; same head direction
                      [3.5, 4.0, 0.0, 35.0, 0.0],     # gc (3, 4, 0): 5 cells; yaw wraps: 35 -> 1 is 2 cells
                      [18.0, 18.0, 18.0, 18.0, 18.0]]).T
    cells = np.array([0.5, 0.0, 0.0, 1.0, 0.0])
    s = eg.scores(nodes, cells, 2.0, 3.0, 36.0)
    far = 2.0 * math.sqrt(17.5**2 + 18**2 + 18**2) + 3.0 * math.sqrt(17**2 + 18**2)
    np.testing.assert_allclose(s, [2.0 * 1.0 + 0.0, 2.0 * 5.0 + 3.0 * 2.0, far], rtol=1e-12)


# --- eq. 17 -------------------------------------------------------------------------------------


def _loop_graph(closure_error: tuple[float, float]) -> eg.ExpMapArrays:
    """A 12-node ring (a square of side 3 nodes) with two chords making degree-3 and -4 hubs; all yaws 0
    and consistent; the closure link 11 -> 0 and the chords measure the truth plus ``closure_error``."""
    truth = np.array([(i, 0) for i in range(4)] + [(3, j) for j in range(1, 4)] + [(i, 3) for i in (2, 1, 0)]
                     + [(0, 2), (0, 1)], dtype=float)
    m = eg.new_map(2)
    dr = np.zeros(2)
    for i, p in enumerate(truth):
        if i:
            dr += p - truth[i - 1]
        eg.add_node(m, np.array([dr[0], dr[1], 0.0, 0.0]), np.zeros(5), i, 0)
    links = [(i, i + 1) for i in range(11)] + [(11, 0), (1, 8), (1, 5), (0, 6)]
    for a, b in links:
        d = truth[b] - truth[a] + (closure_error if b != a + 1 else (0.0, 0.0))
        eg.add_link(m, a, b, eg.link_geometry(np.array([d[0], d[1], 0.0, 0.0])))
    return m


@pytest.mark.parametrize("alpha", [0.5, 0.9])
def test_relaxation_converges_on_a_loop_to_the_least_squares_map(alpha: float) -> None:
    m = _loop_graph((0.6, -0.4))
    n, k = m.num_nodes, m.num_links
    assert m.degree[:n].max() >= 4  # nodes of degree >= 3, where eq. 17's plain sum would oscillate
    centroid = (m.pose[:2, :n] * m.degree[:n]).sum(1) / m.degree[:n].sum()

    def residual() -> float:
        return float(np.linalg.norm(eg.link_errors(m.pose[:, :n], m.link_from[:k], m.link_to[:k], m.geom[:, :k])))

    history = [residual()]
    for _ in range(300):
        eg.relax(m, alpha, 1)
        history.append(residual())
    assert history[-1] < 0.5 * history[0]
    # The residual is a least-squares objective that each sweep lowers: no oscillation.
    assert all(b <= a + 1e-12 for a, b in zip(history, history[1:]))
    # Closed form: minimise sum |p_b - p_a - d_ab|^2 (yaws stay 0), fixing the degree-weighted centroid,
    # which the degree-normalised sweep conserves.
    a_mat = np.zeros((k + 1, n))
    a_mat[np.arange(k), m.link_to[:k]] += 1.0
    a_mat[np.arange(k), m.link_from[:k]] -= 1.0
    a_mat[k] = m.degree[:n] / m.degree[:n].sum()
    for axis in (0, 1):
        d = m.geom[eg.D_XY, :k] * (np.cos(m.geom[eg.HEADING, :k]) if axis == 0 else np.sin(m.geom[eg.HEADING, :k]))
        want = np.linalg.lstsq(a_mat, np.append(d, centroid[axis]), rcond=None)[0]
        np.testing.assert_allclose(m.pose[axis, :n], want, atol=1e-6)
    np.testing.assert_allclose(m.pose[eg.YAW, :n], 0.0, atol=1e-12)


def test_final_solve_reaches_the_least_squares_fixed_point_of_the_sweeps() -> None:
    """``solve`` (conjugate gradients) lands where endless eq. 17 sweeps would, in one call."""
    m = _loop_graph((0.6, -0.4))
    n, k = m.num_nodes, m.num_links
    m.geom[eg.FACING, 11] = 0.3  # a yaw closure error too, so the yaw and position solves both matter
    swept = m.copy()
    for _ in range(100):
        eg.relax(swept, 0.5, 100)
    eg.solve(m)
    err = eg.link_errors(m.pose[:, :n], m.link_from[:k], m.link_to[:k], m.geom[:, :k])
    # The fixed point of eq. 17: every node's link errors sum to zero.
    net = np.stack([np.bincount(m.link_from[:k], e, n) - np.bincount(m.link_to[:k], e, n) for e in err])
    assert np.abs(net[:2]).max() < 1e-8 and np.abs(net[eg.YAW]).max() < 1e-8
    # The same map as the converged sweeps, up to the whole map's placement (neither pins a node).
    for axis in (eg.X, eg.Y, eg.YAW):
        a, b = m.pose[axis, :n], swept.pose[axis, :n]
        np.testing.assert_allclose(a - a.mean(), b - b.mean(), atol=1e-6)


def test_final_solve_improves_the_square_loop_beyond_the_per_frame_sweeps() -> None:
    """With ``final_solve`` the relaxed trajectory is closer to the truth than the sweeps alone leave it."""
    truth, frames = _square_loop()
    t = truth[:, :2]
    err = {}
    for solve in (False, True):
        traj: Trajectory = _run(frames, final_solve=solve, solver="relax",  # type: ignore[assignment]
                                cells_far=True)[1]["/expmap/trajectory"]
        err[solve] = _aligned_rmse(np.c_[traj.x, traj.y], t)
    assert err[True] < err[False], err


def test_relaxation_spreads_a_yaw_closure_error_evenly() -> None:
    """A ring whose facings sum to 2*pi + 0.3: at the fixed point every link carries -0.3/12 of yaw error."""
    m = eg.new_map(4)
    n = 12
    step = 2 * math.pi / n + 0.3 / n
    for i in range(n):
        eg.add_node(m, np.array([0.0, 0.0, 0.0, float(eg.wrap_angle(i * step))]), np.zeros(5), i, 0)
    for i in range(n):
        eg.add_link(m, i, (i + 1) % n, np.array([1.0, 0.0, 0.0, step]))
    eg.relax(m, 0.5, 2000)
    err = eg.link_errors(m.pose[:, :n], m.link_from[:n], m.link_to[:n], m.geom[:, :n])[eg.YAW]
    np.testing.assert_allclose(err, -0.3 / n, atol=1e-9)
    assert np.all((m.pose[eg.YAW, :n] > -math.pi) & (m.pose[eg.YAW, :n] <= math.pi))


# --- the stage on synthetic inputs --------------------------------------------------------------


def test_square_loop_with_yaw_bias_is_corrected_by_the_loop_closure() -> None:
    """The cells here decode the true pose, a cue from outside the odometry (``cells_far``): their far
    match at the start closes the loop. By default cell states never close from afar (real cells integrate
    the map's own odometry), so the same route keeps the VO's shape, the far matches refused."""
    truth, frames = _square_loop()
    plain, plain_out = _run(frames)
    assert plain.accepted == 0 and plain.rejected > 0
    np.testing.assert_allclose(np.c_[plain_out["/expmap/trajectory"].x, plain_out["/expmap/trajectory"].y],  # type: ignore[attr-defined]
                               _dead_reckon(frames), atol=1e-9)
    state, out = _run(frames, cells_far=True)
    traj: Trajectory = out["/expmap/trajectory"]  # type: ignore[assignment]
    graph: ExpmapGraph = out["/expmap/graph"]  # type: ignore[assignment]
    m, odo, t = np.c_[traj.x, traj.y], _dead_reckon(frames), truth[:, :2]
    assert len(traj.x) == len(frames) and graph.final
    # Exactly one closure link (onto the start, once three successive matches agreed), then the second
    # pass re-activates known nodes.
    assert graph.num_links == graph.num_nodes and graph.closures_accepted == 1
    closure = int(np.flatnonzero(np.diff(traj.node_id) < 0)[0]) + 1
    assert traj.node_id[closure] <= 3 and 240 <= closure < 265
    assert graph.loop_closures >= 2

    # The solve reshapes the whole loop, not only the end: the aligned trajectory error is at least halved.
    assert _aligned_rmse(m, t) <= 0.5 * _aligned_rmse(odo, t)


def test_cells_that_integrate_the_odometry_never_move_the_map() -> None:
    """Real cells integrate the map's own odometry: here they decode the VO's pose, and the VO's square
    (0.001 rad/frame of yaw bias) comes back within 0.1 unit of its start, where the cells match the
    first nodes. Without templates that is no evidence: no earlier visit's node is re-entered, near or
    far, and the map is the VO (the eighth release re-entered 8 of them and ended 4.5 units off it). With
    ``cells_far`` (cells with an outside cue) the same matches do re-enter the start."""
    x = y = yaw = 0.0
    frames = []
    for i, (dv, dyaw) in enumerate(square_moves()):
        yaw += dyaw + 0.001
        x += dv * math.cos(yaw)
        y += dv * math.sin(yaw)
        frames.append(_inputs(i, (x + 5.0, y + 7.0, 3.0, yaw / (2 * math.pi) * 36.0, 0.0),
                              trans_v=dv, yaw_rot=dyaw + 0.001))
    odo = _dead_reckon(frames)
    assert np.hypot(*(odo[200:, None, :] - odo[None, :40, :]).transpose(2, 0, 1)).min() < 0.1
    state, out = _run(frames)
    traj: Trajectory = out["/expmap/trajectory"]  # type: ignore[assignment]
    g = state.graph
    assert state.loop_closures == 0 and g.num_links == g.num_nodes - 1 and state.rejected > 0
    np.testing.assert_allclose(np.c_[traj.x, traj.y], odo, atol=1e-9)
    told, _out = _run(frames, cells_far=True)
    assert told.loop_closures > 0 and told.graph.num_links >= told.graph.num_nodes


@pytest.mark.parametrize("verify", [False, True])
def test_without_loop_closure_the_map_is_the_odometry(verify: bool) -> None:
    """A spiral that never revisits: the graph is a chain and the relaxed trajectory equals the
    dead-reckoned VO (the map shares the odometry's frame). The paper's rule creates a node whenever every
    node scores >= threshold; the verified map also whenever the pose leaves ``near_xy`` of its node."""
    frames, x, y, yaw = [], 0.0, 0.0, 0.0
    for i in range(150):
        yaw += 0.03
        x += 0.4 * math.cos(yaw)
        y += 0.4 * math.sin(yaw)
        frames.append(_inputs(i, (x + 5.0, y + 7.0, 0.0, yaw / (2 * math.pi) * 36, 0.0), trans_v=0.4, yaw_rot=0.03))
    state, out = _run(frames, threshold=2.0, capacity=1, verify=verify)
    traj: Trajectory = out["/expmap/trajectory"]  # type: ignore[assignment]
    g = state.graph
    assert g.num_links == g.num_nodes - 1 and state.loop_closures == 0
    np.testing.assert_array_equal(g.link_from[: g.num_links], np.arange(g.num_nodes - 1))
    np.testing.assert_allclose(np.c_[traj.x, traj.y], _dead_reckon(frames), atol=1e-9)
    pair = _pairwise_scores(g.cells[:, : g.num_nodes], ExpmapParams(threshold=2.0))
    if verify:
        hops = np.hypot(*np.diff(g.pose[:2, : g.num_nodes], axis=1))
        assert hops.max() <= ExpmapParams().near_xy_cells + 0.4 + 1e-9  # near_xy_cells (no vt) plus one step
    else:
        assert pair[np.triu_indices(g.num_nodes, 1)].min() >= 2.0


def test_capacity_doubling_and_state_copy_do_not_change_results() -> None:
    _truth, frames = _square_loop()
    _s1, big = _run(frames, capacity=4096)
    _s2, tiny = _run(frames, capacity=1)
    assert codec.encode(big["/expmap/trajectory"]) == codec.encode(tiny["/expmap/trajectory"])
    assert codec.encode(big["/expmap/graph"]) == codec.encode(tiny["/expmap/graph"])
    stage = ExpmapStage()
    ctx = stage.setup(ExpmapParams())
    state = stage.init(ctx)
    for f in frames[:30]:
        state, _o = stage.step(ctx, state, f)
    snap = state.copy()
    for f in frames[30:]:
        state, _o = stage.step(ctx, state, f)
    assert snap.num_frames == 30 and snap.graph.num_nodes < state.graph.num_nodes


def test_template_gated_matching_follows_neuroslam() -> None:
    """neuroslam.md section e, steps 3-4, with hand-built /vt/match messages (only gc x and hdc yaw vary)."""
    stage = ExpmapStage()
    ctx = stage.setup(ExpmapParams(template_threshold=3.0, graph_every=0, verify=False, solver="relax"))
    state = stage.init(ctx)
    frame = iter(range(100))

    def feed(x: float, template: int, created: bool = False, yaw: float = 0.0) -> None:
        nonlocal state
        f = next(frame)
        vt = VtMatch(f, f, stored_gc_valid=True, stored_hdc_valid=True, template_id=template, created=created)
        state, out = stage.step(ctx, state, _inputs(f, (x, 0, 0, yaw, 0), trans_v=0.1, vt=vt))
        assert out["/expmap/pose"].frame_id == "map"  # type: ignore[attr-defined]

    feed(0.0, 1, created=True)  # template 1 has no node yet: node 1 (node 0 is the origin)
    assert (state.graph.num_nodes, state.current) == (2, 1)
    feed(0.2, 1)                # same template, close: stay, dead reckoning goes on
    assert state.current == 1 and state.local[0] == pytest.approx(0.1)
    feed(1.0, 2, created=True)  # new template: node 2
    feed(0.5, 1)                # template 1 re-entered, node 1 scores 0.5: loop closure 2 -> 1
    assert state.current == 1 and state.loop_closures == 1 and eg.has_link(state.graph, 2, 1)
    assert np.all(state.local == 0.0)
    feed(3.5, 2)                # template 2 re-entered but 3.5 from the active node 1: new node 3 (template 2)
    assert state.current == 3 and state.graph.template[3] == 2
    feed(2.25, 1)               # template 1: node 1 scores 2.25: closure 3 -> 1
    assert state.current == 1 and state.loop_closures == 2
    feed(2.25, 2)               # template 2: nodes 2 and 3 both score 1.25: hash collision, nothing happens
    assert state.hash_collisions == 1 and state.current == 1 and state.local[0] == pytest.approx(0.1)
    feed(2.25, 1)               # template 1 again: its node is the active one, dead reckoning is kept
    assert state.current == 1 and state.local[0] == pytest.approx(0.2)
    feed(2.25, 2, yaw=18.0)     # 18 yaw cells from the active node: new node 4 under template 2
    assert state.current == 4 and state.graph.template[4] == 2
    feed(2.5, 1, yaw=18.0)      # template 1 re-entered, its node 1 scores 20.5: search fails, new node 5
    assert state.current == 5 and state.graph.template[5] == 1 and state.loop_closures == 2
    out = stage.finish(ctx, state)
    graph: ExpmapGraph = out["/expmap/graph"]  # type: ignore[assignment]
    assert graph.node_template == (0, 1, 2, 2, 2, 1) and graph.hash_collisions == 1 and graph.loop_closures == 2
    assert (graph.link_from, graph.link_to) == ((0, 1, 2, 1, 3, 1, 4), (1, 2, 1, 3, 1, 4, 5))


def test_bad_input_values_are_named() -> None:
    stage = ExpmapStage()
    ctx = stage.setup(ExpmapParams())
    state = stage.init(ctx)
    bad = _inputs(3, (0, 0, 0, 0, 0), trans_v=float("nan"))
    with pytest.raises(StageError, match=r"/vo/odometry at frame 3 has trans_v=nan"):
        stage.step(ctx, state, bad)
    vt = VtMatch(4, 4, stored_gc_valid=True, stored_hdc_valid=True, template_id=0)
    with pytest.raises(StageError, match=r"/vt/match at frame 4 has template_id 0"):
        stage.step(ctx, state, _inputs(4, (0, 0, 0, 0, 0), vt=vt))


# --- the stage on real data: vo, hdcn (ann), gcn (ann), expmap on kitti07_f160 ----------------------


def _read(path: Path, topic: str, cls: type) -> list:
    rec = Recording(path)
    dec = rec.decoder(topic)
    return [codec.from_proto(cls, dec(m.data)) for m in rec.messages([topic])]


def _staged(*classes: type) -> list[tuple[type, object]]:
    return [(cls, config.build_params(cls.Params, cls.name, {})) for cls in classes]


@pytest.fixture(scope="module")
def kitti_map(kitti_rec: Path, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    from stages import GcnStage, HdcnStage, VoStage

    paths = []
    for run in ("a", "b"):
        out = tmp_path_factory.mktemp("expmap") / f"{run}.mcap"
        run_stages(Recording(kitti_rec), out, _staged(VoStage, HdcnStage, GcnStage, ExpmapStage), command="test")
        paths.append(out)
    return paths


def test_kitti_map_is_deterministic_and_consistent(kitti_map: list[Path]) -> None:
    from helpers import channel_payloads

    a, b = channel_payloads(kitti_map[0]), channel_payloads(kitti_map[1])
    for topic in ("/expmap/pose", "/expmap/graph", "/expmap/trajectory"):
        assert a[topic] == b[topic], topic
    (traj,) = _read(kitti_map[0], "/expmap/trajectory", Trajectory)
    graphs = _read(kitti_map[0], "/expmap/graph", ExpmapGraph)
    poses = _read(kitti_map[0], "/expmap/pose", PoseInFrame)
    assert len(traj.x) == len(traj.frames) == len(poses) == 160 and traj.frames == tuple(range(160))
    xyz = np.c_[traj.x, traj.y, traj.z, traj.yaw]
    assert np.isfinite(xyz).all() and {p.frame_id for p in poses} == {"map"}
    assert [g.frame for g in graphs] == [0, 20, 40, 60, 80, 100, 120, 140, 159]
    assert [g.final for g in graphs] == [False] * 8 + [True]
    final = graphs[-1]
    assert final.current_id == traj.node_id[-1] and max(traj.node_id) == final.num_nodes - 1
    assert len(final.node_x) == final.num_nodes and len(final.link_from) == final.num_links
    # At the frame a node is created the trajectory is exactly at that node (zero offset).
    node = np.array(traj.node_id)
    created = np.flatnonzero(np.diff(node) != 0) + 1
    np.testing.assert_array_equal(node[created], np.arange(1, final.num_nodes))
    np.testing.assert_array_equal(np.array(final.node_frame)[1:], created)
    nodes = np.c_[final.node_x, final.node_y, final.node_z][node[created]]
    np.testing.assert_allclose(xyz[created, :3], nodes, atol=1e-9)


def test_kitti_map_follows_the_vo_without_spurious_loop_closures(kitti_map: list[Path]) -> None:
    """kitti07_f160 never revisits a place (though the grid torus wraps once in y): no closures, a chain
    of nodes, and the map trajectory is the VO trajectory."""
    (traj,) = _read(kitti_map[0], "/expmap/trajectory", Trajectory)
    final = _read(kitti_map[0], "/expmap/graph", ExpmapGraph)[-1]
    vo = _read(kitti_map[0], "/vo/pose", PoseInFrame)
    assert final.loop_closures == 0 and final.num_links == final.num_nodes - 1
    assert final.link_from == tuple(range(final.num_nodes - 1))
    vo_xyz = np.array([(p.pose.position.x, p.pose.position.y, p.pose.position.z) for p in vo])
    np.testing.assert_allclose(np.c_[traj.x, traj.y, traj.z], vo_xyz, atol=1e-9)
    # Nodes whenever the cells move 3 cells or the pose leaves near_xy_cells = 1 VO unit of its node (53 measured;
    # 23 with the paper's rule alone).
    assert 15 <= final.num_nodes <= 80
    # No place matched from far away passed verification.
    assert final.closures_accepted == 0


def test_kitti_template_gating_activates_the_experiences_the_port_does(kitti_map: list[Path],
                                                                       reference_dir: Path) -> None:
    """Fed the NeuroSLAM port's template ids on kitti07 (its odometry.csv vt_id) with our cells, the gated rule
    creates one node per new template and follows the port's active experience frame by frame, including
    its four spurious re-entries of templates 3 and 4 at frames 5-8 (our node i is the port's experience i)."""
    import csv

    with open(reference_dir / "odometry.csv") as f:
        rows = list(csv.DictReader(f))
    vo = _read(kitti_map[0], "/vo/odometry", VoOdometry)
    hd = _read(kitti_map[0], "/hdcn/state", HdcState)
    gc = _read(kitti_map[0], "/gcn/state", GcState)
    stage = ExpmapStage()
    ctx = stage.setup(ExpmapParams(verify=False, solver="relax"))
    state = stage.init(ctx)
    seen: set[int] = set()
    for i, row in enumerate(rows):
        t = int(row["vt_id"])
        vt = VtMatch(i, i, stored_gc_valid=True, stored_hdc_valid=True, template_id=t, created=t not in seen)
        seen.add(t)
        msgs = {"/vo/odometry": vo[i], "/hdcn/state": hd[i], "/gcn/state": gc[i], "/vt/match": vt}
        state, _out = stage.step(ctx, state, FrameInputs(i, i, msgs, "expmap"))
    assert state.graph.num_nodes == 1 + len(seen) == 130
    assert state.rec_node[: state.num_frames].tolist() == [int(r["cur_exp_id"]) for r in rows]
    assert state.loop_closures == 4 and state.hash_collisions == 0


def test_missing_cell_channels_are_named(kitti_run: Path, kitti_rec: Path, tmp_path: Path) -> None:
    from stages import HdcnStage, VoStage

    with pytest.raises(PipelineError, match=r"/hdcn/state \(for expmap\), /gcn/state \(for expmap\)"):
        run_stages(Recording(kitti_run), tmp_path / "a.mcap", _staged(ExpmapStage), command="test")
    with pytest.raises(PipelineError, match=r"lacks input channels: /gcn/state \(for expmap\)"):
        run_stages(Recording(kitti_rec), tmp_path / "b.mcap", _staged(VoStage, HdcnStage, ExpmapStage),
                   command="test")


def test_replay_reports_the_trajectory_error_change(kitti_map: list[Path], tmp_path: Path) -> None:
    """`pipeline replay --stage expmap` with a changed parameter prints each trajectory's error against
    the recording's ground truth before and after (architecture: replay prints what changed)."""
    from click.testing import CliRunner

    from pipeline.cli import main

    out = tmp_path / "replayed.mcap"
    result = CliRunner().invoke(main, ["replay", "--stage", "expmap", str(kitti_map[0]), "--set",
                                       "expmap.threshold=0.5", "-o", str(out), "--viz", "none"])
    assert result.exit_code == 0, result.output
    lines = [ln for ln in result.output.splitlines() if "trajectory error" in ln]
    assert [ln.split()[0] for ln in lines] == ["vo", "expmap"], result.output
    # kitti07_f160's VO against its ground truth, Sim(3): 3.970 m (the figure `pipeline eval` prints).
    assert re.search(r"(\d+\.\d{4}) m -> \1 m \(\+0\.0000 m", lines[0]), lines[0]


def test_replay_downstream_reruns_the_consumers(kitti_map: list[Path], tmp_path: Path) -> None:
    """`replay --stage hdcn --downstream` reruns gcn and expmap on the new head direction (closed loop),
    and leaves vo's recorded channels as they were."""
    from click.testing import CliRunner

    from helpers import channel_payloads
    from pipeline.cli import main

    out = tmp_path / "down.mcap"
    result = CliRunner().invoke(main, ["replay", "--stage", "hdcn", str(kitti_map[0]), "--downstream", "--set",
                                       "hdcn.backend=cann", "--set", "gcn.backend=cann", "-o", str(out),
                                       "--viz", "none"])
    assert result.exit_code == 0, result.output
    assert "replaying hdcn, gcn, expmap" in result.output
    rec = Recording(out)
    assert json_backend(rec, "hdcn") == "cann" and json_backend(rec, "gcn") == "cann"
    old, new = channel_payloads(kitti_map[0]), channel_payloads(out)
    assert old["/vo/odometry"] == new["/vo/odometry"]
    assert old["/gcn/state"] != new["/gcn/state"] and "/gcn/state: changed" in result.output


def json_backend(rec: Recording, stage: str) -> str:
    import json

    return json.loads(rec.metadata[f"pipeline.stage.{stage}"]["params"])["backend"]


def test_export_writes_the_final_trajectory_as_tum(kitti_map: list[Path], tmp_path: Path) -> None:
    """`pipeline export --topic /expmap/trajectory --format tum`: one line per frame, the map's poses."""
    from click.testing import CliRunner

    from pipeline.cli import main

    out = tmp_path / "map.tum"
    result = CliRunner().invoke(main, ["export", str(kitti_map[0]), "--topic", "/expmap/trajectory",
                                       "--format", "tum", "-o", str(out)])
    assert result.exit_code == 0, result.output
    rows = np.loadtxt(out)
    (traj,) = _read(kitti_map[0], "/expmap/trajectory", Trajectory)
    assert rows.shape == (160, 8)
    np.testing.assert_array_equal(rows[:, 1], traj.x)
    np.testing.assert_allclose(2 * np.arctan2(rows[:, 6], rows[:, 7]), traj.yaw, atol=1e-12)
