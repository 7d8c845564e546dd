"""The final trajectory at frame resolution (``stages.frame_graph``): closed forms and the stage's use of it."""

from __future__ import annotations

import numpy as np

from pipeline.evaluate import integrate_links
from stages import expmap_graph as eg
from stages import frame_graph as fg
from stages import pose_graph as pg
from stages.expmap import ExpmapParams
from tests.test_expmap import _run, _square_loop


def test_steps_compose_to_the_maps_dead_reckoning() -> None:
    """Chained, the steps' link geometry gives the offsets the map dead-reckons from the zero pose, turns of
    more than pi and backward steps included."""
    rng = np.random.default_rng(3)
    steps = np.stack([rng.uniform(-0.3, 1.0, 200), rng.uniform(-0.4, 0.4, 200), rng.uniform(-0.1, 0.1, 200)])
    steps[1, 17] = 3.5  # a turn past pi, wrapped as the map wraps it
    local = np.zeros(4)
    expected = []
    for t, yaw, h in steps.T:
        eg.dead_reckon(local, t, yaw, h)
        expected.append(local.copy())
    xyz, yaw = integrate_links(np.zeros(3), 0.0, fg.step_geometry(steps))
    want = np.array(expected)
    np.testing.assert_allclose(xyz[1:], want[:, :3], atol=1e-9)
    np.testing.assert_allclose(np.cos(yaw[1:] - want[:, 3]), 1.0, atol=1e-12)


def _corridor() -> dict[str, np.ndarray]:
    """Records of a map driven 20 records forward, 20 back and 20 forward again at 1 unit a record (its VO
    reads 2 % long), yaw 0 throughout: nodes 1-11 made at records 1-11, a re-entry of node 10 at record 12
    (two units after it: the stretch in progress), nodes 12-18 at records 13-19; on the way back re-entries
    of node 10 at record 30 and node 5 at record 35, and on the way out again of node 6 at record 45, each
    with the offset the map kept (0.25 units ahead)."""
    n = 60
    trans = np.r_[np.ones(20), -np.ones(20), np.ones(20)] * 1.02
    steps = np.stack([trans, np.zeros(n), np.zeros(n)])
    rec_node = np.zeros(n, np.int64)
    node_record = [0]
    for r in range(1, 20):
        if r == 12:
            rec_node[r] = 10
            continue
        node_record.append(r)
        rec_node[r] = len(node_record) - 1
    rec_node[20:30] = rec_node[19]
    rec_node[30:35], rec_node[35:45], rec_node[45:] = 10, 5, 6
    rec_local = np.zeros((4, n))
    rec_local[0, [30, 35, 45]] = 0.25
    odometer = np.cumsum(np.abs(trans))
    node_odometer = np.r_[0.0, odometer[node_record[1:]]]
    return dict(steps=steps, rec_node=rec_node, rec_local=rec_local, node_record=np.array(node_record),
                node_odometer=node_odometer)


def test_each_reentry_of_an_earlier_stretch_is_one_constraint() -> None:
    c = _corridor()
    odometer = np.cumsum(np.hypot(c["steps"][0], c["steps"][2]))
    at = fg.reentries(c["rec_node"], c["node_record"], c["node_odometer"], odometer, 10.0)
    assert at.tolist() == [30, 35, 45]  # record 12's re-entry is two units back: the same stretch
    assert fg.reentries(c["rec_node"], c["node_record"], c["node_odometer"], odometer, 0.5).tolist() == [12, 30,
                                                                                                            35, 45]


def test_frame_solve_is_the_least_squares_fit_of_steps_and_reentries() -> None:
    """With every yaw 0 the solve is linear: x minimises the whitened squares of the steps (x_{r+1} - x_r =
    the VO's step, pose r + 1 the record r) and of the re-entries (x_{r+1} - x_node = 0.25, the node's
    pose its creation record's), with the noise model's sigmas (closure noise on the re-entries)."""
    c = _corridor()
    noise = pg.LinkNoise(kernel=0.0)
    n = c["steps"].shape[1]
    start = np.zeros((4, n + 1))
    start[0, 1:] = np.cumsum(c["steps"][0])
    sol = fg.solve_frames(c["steps"], c["rec_node"], c["rec_local"], c["node_record"], c["node_odometer"], start,
                          noise, 30, 10.0)
    assert sol is not None and sol.reentries == 3

    step_geom = fg.step_geometry(c["steps"])
    node_pose = c["node_record"] + 1
    node_pose[0] = 0
    rows_from = np.r_[np.arange(n), node_pose[[10, 5, 6]]]
    rows_to = np.r_[np.arange(1, n + 1), np.array([30, 35, 45]) + 1]
    offset = np.r_[c["steps"][0], [0.25, 0.25, 0.25]]
    geom = np.concatenate([step_geom, np.tile([[0.25], [0.0], [0.0], [0.0]], 3)], axis=1)
    sigma = pg.link_sigmas(geom, np.arange(n + 3) >= n, noise)[0]
    a = np.zeros((n + 3, n + 1))
    a[np.arange(n + 3), rows_to] += 1.0
    a[np.arange(n + 3), rows_from] -= 1.0
    w = 1.0 / sigma
    x = np.linalg.lstsq((a * w[:, None])[:, 1:], offset * w, rcond=None)[0]  # pose 0 held at 0
    np.testing.assert_allclose(sol.pose[0], x, atol=1e-8)
    np.testing.assert_allclose(sol.pose[1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(sol.node_pose[0, 1:], x[c["node_record"][1:]], atol=1e-8)
    # Without those three re-entries the chain alone is the answer: no solve, the caller's trajectory stays.
    c["rec_node"][30:] = c["rec_node"][19]
    assert fg.solve_frames(c["steps"], c["rec_node"], c["rec_local"], c["node_record"], c["node_odometer"], start,
                           noise, 30, 10.0) is None


def test_the_stage_puts_the_final_nodes_at_their_frames_poses() -> None:
    """On the square loop closed by cells that decode the true pose (``cells_far``), the final trajectory
    is the frame solve's: each node made after the first frame sits at the trajectory's pose of the frame
    that made it, the re-entries hold the second pass to the first (each within a closure's noise of its
    node), and with ``frame_solve`` false the trajectory is the node graph's again."""
    _truth, frames = _square_loop()
    _state, out = _run(frames, cells_far=True)
    traj = out["/expmap/trajectory"]
    graph = out["/expmap/graph"]
    pose = np.array([traj.x, traj.y, traj.z, traj.yaw])  # type: ignore[attr-defined]
    made = np.searchsorted(np.asarray(traj.frames), np.asarray(graph.node_frame)[1:])  # type: ignore[attr-defined]
    nodes = np.array([graph.node_x, graph.node_y, graph.node_z, graph.node_yaw])[:, 1:]  # type: ignore[attr-defined]
    np.testing.assert_allclose(nodes[:3], pose[:3, made], atol=1e-12)
    np.testing.assert_allclose(np.cos(nodes[3] - pose[3, made]), 1.0, atol=1e-12)
    node_id = np.asarray(traj.node_id)  # type: ignore[attr-defined]
    back = np.flatnonzero(np.r_[False, node_id[1:] != node_id[:-1]] & (np.asarray(graph.node_frame)[node_id]  # type: ignore[attr-defined]
                                                                       < np.asarray(traj.frames) - 60))  # type: ignore[attr-defined]
    assert len(back) >= 2
    at_node = np.array([graph.node_x, graph.node_y])[:, node_id[back]]  # type: ignore[attr-defined]
    assert np.hypot(*(pose[:2, back] - at_node)).max() < 3 * ExpmapParams().closure_xy
    _s, plain = _run(frames, cells_far=True, frame_solve=False)
    node_traj = eg.compose(_s.graph.pose[:, node_id], _s.rec_local[:, : len(node_id)])
    np.testing.assert_allclose(np.c_[plain["/expmap/trajectory"].x, plain["/expmap/trajectory"].y],  # type: ignore[attr-defined]
                               node_traj[:2].T, atol=1e-12)
    assert np.abs(pose[:2] - node_traj[:2]).max() > 1e-3


def test_link_weights_at_a_solution_are_the_solves_own() -> None:
    """``pose_graph.link_weights`` at ``optimise``'s solution gives the weights it returned: the true
    closure kept near 1, the planted one (12 units off on a 20-unit chain) near 0."""
    n = 20
    lf = np.r_[np.arange(n), 0, 5]
    lt = np.r_[np.arange(1, n + 1), n, 15]
    geom = np.zeros((4, n + 2))
    geom[0] = np.r_[np.ones(n), 20.3, 22.0]
    closure = np.r_[np.zeros(n, bool), True, True]
    start = np.zeros((4, n + 1))
    start[0] = np.arange(n + 1)
    noise = pg.LinkNoise()
    pose, w, _it = pg.optimise(start, lf, lt, geom, closure, noise, iterations=50)
    got = pg.link_weights(pose, lf, lt, geom, closure, noise)
    np.testing.assert_allclose(got, w, atol=1e-12)
    assert got[n] > 0.5 and got[n + 1] < 0.05 and np.all(got[:n] == 1.0)


def _laps(planted: list[int], seed: int = 4) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Five laps of a 50 x 50-unit square, a unit a frame, the VO 1 % long and 0.1 degree a frame off in
    yaw. The first lap makes a node a frame; the later laps re-enter the first lap's node at their place
    every 10 frames (the truth's offset), dead-reckoning in between, except at the records in ``planted``,
    which re-enter a node 80 frames on. Returns (inputs, truth (4, n + 1), the map's trajectory as the
    stage would start from: the first lap's nodes at the truth, every later frame at its node's pose plus
    its dead reckoning)."""
    rng = np.random.default_rng(seed)
    lap, n = 200, 1000
    true_steps = np.zeros((3, n))
    true_steps[0] = 1.0
    true_steps[1, np.arange(n) % 50 == 49] = np.pi / 2
    truth = np.zeros((4, n + 1))
    for r, g in enumerate(fg.step_geometry(true_steps).T):
        truth[:, r + 1] = eg.place(truth[:, r], g)
    steps = true_steps.copy()
    steps[0] *= 1.01
    steps[1] += rng.normal(0.0, 0.0017, n)
    rec_node = np.r_[np.arange(lap), np.zeros(n - lap, np.int64)]
    rec_local = np.zeros((4, n))
    local = np.zeros(4)
    for r in range(lap, n):
        if r % 10:
            rec_node[r] = rec_node[r - 1]
            eg.dead_reckon(local, float(steps[0, r]), float(steps[1, r]), 0.0)
        else:
            node = max(r % lap, 1)
            a, b = truth[:, node + 1], truth[:, r + 1]
            c, s = np.cos(a[3]), np.sin(a[3])
            d = b[:2] - a[:2]
            local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], 0.0, float(eg.wrap_angle(b[3] - a[3]))])
            rec_node[r] = (node + 80) % lap if r in planted else node
        rec_local[:, r] = local
    odometer = np.cumsum(steps[0])
    inputs = dict(steps=steps, rec_node=rec_node, rec_local=rec_local, node_record=np.arange(lap),
                  node_odometer=np.r_[0.0, odometer[1:lap]])
    start = np.zeros((4, n + 1))
    start[:, 1:lap + 1] = truth[:, 1:lap + 1]
    start[:, lap + 1:] = eg.compose(start[:, rec_node[lap:] + 1], rec_local[:, lap:])
    return inputs, truth, start


def test_a_reentry_that_slipped_through_is_outvoted() -> None:
    """Three re-entries planted 80 frames off among 80 true ones: the map's trajectory jumps 50-110 units
    there for 10 frames each, yet the solve lands where it lands without them (within 0.05 units RMS),
    because frames that follow a re-entry beyond the kernel's width start from their own dead reckoning."""
    def rms(planted: list[int]) -> tuple[float, float]:
        c, truth, start = _laps(planted)
        sol = fg.solve_frames(c["steps"], c["rec_node"], c["rec_local"], c["node_record"], c["node_odometer"],
                              start, pg.LinkNoise(), 30, 10.0)
        assert sol is not None and sol.reentries == 80
        err = lambda x: float(np.sqrt(np.mean(np.sum((x[:2] - truth[:2, 1:]) ** 2, axis=0))))  # noqa: E731
        return err(sol.pose), err(start[:, 1:])

    clean, _ = rms([])
    planted, start = rms([330, 570, 810])
    assert start > 5.0 and clean < 1.0
    assert abs(planted - clean) < 0.05, (planted, clean)
