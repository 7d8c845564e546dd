"""Per-frame cost of the experience map against its size: the score (eq. 14), relaxation (eq. 17), a whole step.

Usage: python benchmarks/expmap_speed.py [--nodes 1000,20000] [--loops 5] [--repeat 7] [--solve-nodes 20000]
       [--seeds 2,3,4,5] [--spread-nodes 5000,40000] [--gtsam-gnc]

For each size a map is built directly in the arrays (no per-frame history): a random-walk chain of nodes,
each linked from its predecessor, plus one loop-closure link from every 10th node to a random earlier node
(about 1.1 links per node, hubs of degree 3-5), with the closure links' measurements perturbed so that
relaxation has real work. Then one frame is timed, best of ``--repeat``:

* score: eq. 14 over all nodes (``expmap_graph.scores``);
* relax: ``--loops`` Jacobi sweeps over all links (``expmap_graph.relax``), per frame and per link-sweep;
* step: ``ExpmapStage.step`` with inputs that re-match the active node (so the map does not grow):
  dead reckoning, score, relaxation, the pose message (no graph snapshot);
* snapshot: building one ``/expmap/graph`` message of the whole map (written every ``graph_every`` frames).

Then the final solve on a ``--solve-nodes`` graph of 1,000-node laps with a closure onto the previous
lap every 20 nodes (20,000 nodes: 950 closures, 5 % of them planted outliers; ``solve_graph``), from two
starts: the truth perturbed per node, and the odometry's dead reckoning. Solved by the pose graph
(``stages.pose_graph``: Levenberg-Marquardt, Cauchy then Geman-McClure; and with Cauchy alone,
``expmap.redescend=false``), by least squares on the true closures only (the planted ones removed by
hand: what a perfect rejection attains), by eq. 17's fixed point (``expmap_graph.solve``, the ``relax``
solver) and, when installed, by GTSAM 4.3 (Pose2 between-factors with a Cauchy noise model,
Levenberg-Marquardt; with ``--gtsam-gnc`` also its graduated non-convexity with Geman-McClure, which takes
minutes): time, iterations, the solution's RMSE against the true node positions and the kernel weights
of the planted outliers and of the true closures. ``--seeds``: the same for more seeds and
``--spread-nodes`` sizes, one line each (the spread).
"""

from __future__ import annotations

from _bench import best_of  # first: one thread per numeric library before numpy loads

import argparse

import numpy as np

from pipeline.stage import FrameInputs
from schemas import GcState, HdcState, VoOdometry
from stages import expmap_graph as eg
from stages.expmap import ExpmapParams, ExpmapStage, ExpmapState


def build_map(n: int, seed: int = 0) -> eg.ExpMapArrays:
    """A chain of ``n`` nodes from a random walk with a closure link from every 10th node to an earlier one."""
    rng = np.random.default_rng(seed)
    m = eg.new_map(1024)
    cells = rng.uniform(0, 36, size=(n, 5))
    pose = np.zeros(4)
    eg.add_node(m, pose, cells[0], 0, 0)
    for i in range(1, n):
        local = np.array([rng.uniform(0.5, 3.0), rng.normal(0, 0.3), 0.0, rng.normal(0, 0.2)])
        geom = eg.link_geometry(local)
        pose = eg.place(m.pose[:, i - 1], geom)
        eg.add_node(m, pose, cells[i], i, 0)
        eg.add_link(m, i - 1, i, geom)
    for i in range(10, n, 10):
        j = int(rng.integers(0, i - 1))
        rel = m.pose[:, j] - m.pose[:, i]
        c, s = np.cos(m.pose[3, i]), np.sin(m.pose[3, i])
        local = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], 0.0, rel[3]])
        eg.add_link(m, i, j, eg.link_geometry(local + rng.normal(0, 0.5, size=4) * [1, 1, 0.2, 0.05]))
    return m


def measure(n: int, loops: int, repeat: int) -> dict[str, float]:
    m = build_map(n)
    cells = m.cells[:, n - 1].copy()
    t_score = best_of(lambda: eg.scores(m.cells[:, :n], cells, 1.0, 1.0, 36.0), repeat)
    work = m.copy()
    t_relax = best_of(lambda: eg.relax(work, 0.5, loops), repeat)

    stage = ExpmapStage()
    ctx = stage.setup(ExpmapParams(loops=loops, graph_every=0))
    state = ExpmapState(m.copy(), current=n - 1, rec_frame=np.zeros(1024, np.int64),
                        rec_time=np.zeros(1024, np.int64), rec_node=np.zeros(1024, np.int64),
                        rec_local=np.zeros((4, 1024)), node_odometer=np.zeros(n))
    msgs = {"/vo/odometry": VoOdometry(trans_v=0.0),
            "/hdcn/state": HdcState(yaw_cells=float(cells[3]), height_cells=float(cells[4])),
            "/gcn/state": GcState(x_cells=float(cells[0]), y_cells=float(cells[1]), z_cells=float(cells[2]))}
    frame = iter(range(1, 10**9))

    def one_step() -> None:
        stage.step(ctx, state, FrameInputs(next(frame), 0, msgs, "expmap"))

    t_step = best_of(one_step, repeat)
    assert state.graph.num_nodes == n, "the benchmark step should re-match the active node"
    t_snap = best_of(lambda: stage._graph(state, 0, 0, final=False), max(1, repeat // 2))
    return {"nodes": n, "links": m.num_links, "score_us": t_score * 1e6, "relax_ms": t_relax * 1e3,
            "ns_per_link_sweep": t_relax * 1e9 / (m.num_links * loops), "step_ms": t_step * 1e3,
            "snapshot_ms": t_snap * 1e3}


def solve_graph(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                  np.ndarray, np.ndarray]:
    """A route of laps round a square block (1,000 nodes a lap, 1 unit apart, 90-degree corners), odometric
    links with 1 % length noise and 0.1 degree yaw noise per step, and from every 20th node of each lap
    after the first a closure onto the same place one lap earlier; 5 % of the closures are planted
    outliers onto a place 30-300 nodes away. The solve starts from the truth perturbed by 0.5 units and
    1 degree per node (the online solves keep the map near its optimum; a dead-reckoned start after 20 laps
    would be a different problem). Returns (truth, start, from, to, geometry, closure flags, outliers)."""
    rng = np.random.default_rng(seed)
    lap = 1000 if n >= 4000 else max(n // 4, 40)
    side = lap // 4
    truth = np.zeros((4, n))
    steps = np.zeros((n, 4))
    steps[:, 0] = 1.0
    steps[np.arange(n) % side == side - 1, 3] = np.pi / 2
    for i in range(1, n):
        truth[:, i] = eg.place(truth[:, i - 1], eg.link_geometry(steps[i]))
    lf, lt, geom, closure, outlier = [], [], [], [], []
    for i in range(1, n):
        noisy = steps[i] * [1.0 + rng.normal(0, 0.01), 1.0, 1.0, 1.0] + [0.0, 0.0, 0.0, rng.normal(0, 0.0017)]
        lf.append(i - 1), lt.append(i), geom.append(eg.link_geometry(noisy)), closure.append(False)
        outlier.append(False)
    for i in range(lap, n, 20):
        bad = rng.uniform() < 0.05
        off = int(rng.integers(30, 300)) * (1 if rng.uniform() < 0.5 else -1) if bad else 0
        # An outlier before the first node goes the other way (clamped to node 0 it would be the true place).
        j = min(i - lap + (off if i - lap + off >= 0 else -off), i - 30)
        # A closure claims the pose one lap earlier; an outlier makes the same claim about the wrong node.
        rel = truth[:, i - lap] - truth[:, i]
        c, s = np.cos(truth[3, i]), np.sin(truth[3, i])
        local = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], 0.0, rel[3]])
        local += [rng.normal(0, 0.1), rng.normal(0, 0.1), 0.0, rng.normal(0, 0.01)]
        lf.append(i), lt.append(j), geom.append(eg.link_geometry(local)), closure.append(True), outlier.append(bad)
    start = truth + np.stack([rng.normal(0, 0.5, n), rng.normal(0, 0.5, n), np.zeros(n), rng.normal(0, 0.017, n)])
    start[:, 0] = truth[:, 0]
    return (truth, start, np.array(lf), np.array(lt), np.array(geom).T, np.array(closure), np.array(outlier))


def _rmse(x: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((x[:2] - truth[:2]) ** 2, axis=0))))


def dead_reckoning(start: np.ndarray, lf: np.ndarray, lt: np.ndarray, geom: np.ndarray,
                   closure: np.ndarray) -> np.ndarray:
    """The odometric links composed from node 0 (eq. 16), as the map would be without any closure."""
    out = np.zeros_like(start)
    out[:, 0] = start[:, 0]
    for k in np.flatnonzero(~closure):
        out[:, lt[k]] = eg.place(out[:, lf[k]], geom[:, k])
    return out


def _gtsam(start: np.ndarray, lf: np.ndarray, lt: np.ndarray, geom: np.ndarray, closure: np.ndarray,
           noise: object, gnc: bool = False) -> tuple[np.ndarray, int, np.ndarray]:
    """GTSAM's solve of the same graph (x, y, yaw; z is separate and exact here): Levenberg-Marquardt with
    a Cauchy noise model on closures, or (``gnc``) GNC with Geman-McClure, the odometry known inliers.
    Returns the poses, iterations (0 for GNC) and each link's final weight."""
    import gtsam

    from stages import pose_graph as pg

    meas = pg.measurements(geom)
    sig = pg.link_sigmas(geom, closure, noise)  # type: ignore[arg-type]
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i in range(start.shape[1]):
        values.insert(i, gtsam.Pose2(start[0, i], start[1, i], start[3, i]))
    graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(start[0, 0], start[1, 0], start[3, 0]),
                                     gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    for k in range(len(lf)):
        base = gtsam.noiseModel.Diagonal.Sigmas(np.array([sig[0, k], sig[1, k], sig[3, k]]))
        model = (gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(noise.kernel), base)
                 if closure[k] and not gnc else base)  # type: ignore[attr-defined]
        graph.add(gtsam.BetweenFactorPose2(int(lf[k]), int(lt[k]), gtsam.Pose2(meas[0, k], meas[1, k], meas[3, k]),
                                           model))
    if gnc:
        params = gtsam.GncLMParams()
        params.setLossType(gtsam.GncLossType.GM)
        params.setKnownInliers([0] + [k + 1 for k in np.flatnonzero(~closure).tolist()])
        opt = gtsam.GncLMOptimizer(graph, values, params)
        result, iterations = opt.optimize(), 0
        weight = np.asarray(opt.getWeights())[1:]
    else:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(30)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        result, iterations = opt.optimize(), int(opt.iterations())
        weight = np.ones(len(lf))
        for k in np.flatnonzero(closure):
            e = graph.at(k + 1).unwhitenedError(result) / sig[[0, 1, 3], k]  # whitened, before the kernel
            weight[k] = 1.0 / (1.0 + float(np.dot(e, e)) / noise.kernel ** 2)  # type: ignore[attr-defined]
    out = np.zeros_like(start)
    for i in range(start.shape[1]):
        p = result.atPose2(i)
        out[:, i] = (p.x(), p.y(), 0.0, p.theta())
    return out, iterations, weight


Row = tuple[str, float, int, float, str]


def _verdict(w: np.ndarray, closure: np.ndarray, outlier: np.ndarray) -> str:
    """How many planted outliers the solve rejected (weight < 0.1) and true closures it kept (> 0.5)."""
    kept = w[closure]
    bad = outlier[closure]
    out, kept_in = int(np.sum(kept[bad] < 0.1)), int(np.sum(kept[~bad] > 0.5))
    return f"{out}/{int(bad.sum())} out, {kept_in}/{int((~bad).sum())} in"


def measure_solve(n: int, seed: int = 1, *, gtsam: bool = True, gnc: bool = False,
                  starts: tuple[str, ...] = ("perturbed truth", "dead reckoning")) -> list[Row]:
    """(solver, seconds, iterations, RMSE, outliers rejected / true closures kept) of the final solve on
    ``solve_graph(n, seed)`` from each start."""
    import dataclasses
    import time

    import scipy.sparse.linalg  # noqa: F401  (imported before the clock starts: a process pays it once)

    from stages import pose_graph as pg

    truth, perturbed, lf, lt, geom, closure, outlier = solve_graph(n, seed)
    params = ExpmapParams()
    noise = params.noise()
    rows: list[Row] = []
    for name in starts:
        start = perturbed if name == "perturbed truth" else dead_reckoning(perturbed, lf, lt, geom, closure)
        rows.append((f"start: {name}", 0.0, 0, _rmse(start, truth), ""))
        for label, nz in (("pose graph, Cauchy then Geman-McClure (default)", noise),
                          ("pose graph, Cauchy alone (redescend=false)", dataclasses.replace(noise, redescend=False))):
            t0 = time.perf_counter()
            x, w, it = pg.optimise(start, lf, lt, geom, closure, nz, iterations=params.final_iterations)
            rows.append((label, time.perf_counter() - t0, it, _rmse(x, truth), _verdict(w, closure, outlier)))
        if name == starts[0]:
            keep = ~outlier
            t0 = time.perf_counter()
            x, _w, it = pg.optimise(start, lf[keep], lt[keep], geom[:, keep], closure[keep],
                                    dataclasses.replace(noise, kernel=0.0), iterations=params.final_iterations)
            rows.append(("least squares on the true closures only (reference)", time.perf_counter() - t0, it,
                         _rmse(x, truth), ""))
            m = eg.new_map(n)
            for i in range(n):
                eg.add_node(m, start[:, i], np.zeros(5), i, 0)
            for k in range(len(lf)):
                eg.add_link(m, int(lf[k]), int(lt[k]), geom[:, k], bool(closure[k]))
            t0 = time.perf_counter()
            eg.solve(m)
            rows.append(("eq. 17 fixed point (expmap.solver=relax)", time.perf_counter() - t0, 3,
                         _rmse(m.pose[:, :n], truth), ""))
        if not gtsam:
            continue
        try:
            for label, use_gnc in (("GTSAM 4.3 Pose2 + Cauchy, Levenberg-Marquardt", False),
                                   ("GTSAM 4.3 Pose2, GNC Geman-McClure", True)):
                if use_gnc and not (gnc and name == starts[0]):
                    continue
                t0 = time.perf_counter()
                g, it, w = _gtsam(start, lf, lt, geom, closure, noise, gnc=use_gnc)
                rows.append((label, time.perf_counter() - t0, it, _rmse(g, truth), _verdict(w, closure, outlier)))
        except ImportError:
            rows.append(("GTSAM: not installed (pip install '.[gtsam]')", float("nan"), 0, float("nan"), ""))
    return rows


def frame_route(n: int, every: int, seed: int = 1, planted: float = 0.05
                ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """The frame solve's inputs (``stages.frame_graph.solve_frames``) on ``solve_graph``'s route, a frame a
    unit: the first lap makes a node every frame, and each later lap re-enters the first lap's node at the
    same place every ``every`` frames (a share ``planted`` of them onto a node 30-300 frames off, drawn
    after the noise so the other re-entries stay as they are), with the truth's offset plus 0.1 units and
    0.6 degrees of noise, dead-reckoning from it in between; the VO's steps carry 1 % length and 0.1
    degree yaw noise. Returns (inputs, truth (4, n + 1) with pose 0 the origin, start): the start is what
    the stage starts from, the map's trajectory, here with the first lap's nodes at the truth perturbed
    by 0.5 units and 1 degree each and every later frame at its node's pose plus its dead reckoning."""
    from stages import frame_graph as fg
    from stages.expmap_graph import wrap_angle

    rng = np.random.default_rng(seed)
    lap, side = 1000, 250
    true_steps = np.zeros((3, n))
    true_steps[0] = 1.0
    true_steps[1, np.arange(n) % side == side - 1] = np.pi / 2
    truth = np.zeros((4, n + 1))
    for r, g in enumerate(fg.step_geometry(true_steps).T):
        truth[:, r + 1] = eg.place(truth[:, r], g)
    steps = true_steps * np.array([[1.0], [1.0], [0.0]])
    steps[0] *= 1.0 + rng.normal(0, 0.01, n)
    steps[1] += rng.normal(0, 0.0017, n)
    rec_node = np.zeros(n, np.int64)
    rec_local = np.zeros((4, n))
    rec_node[:lap] = np.arange(lap)
    local = np.zeros(4)
    for r in range(lap, n):
        if r % every:
            rec_node[r] = rec_node[r - 1]
            eg.dead_reckon(local, float(steps[0, r]), float(steps[1, r]), float(steps[2, r]))
            rec_local[:, r] = local
            continue
        node = max(r % lap, 1)  # node k sits at pose k + 1 (node 0 is the zero pose before the first frame)
        a, b = truth[:, node + 1], truth[:, r + 1]
        c, s = np.cos(a[3]), np.sin(a[3])
        d = b[:2] - a[:2]
        rec_local[:, r] = [c * d[0] + s * d[1] + rng.normal(0, 0.1), -s * d[0] + c * d[1] + rng.normal(0, 0.1), 0.0,
                           float(wrap_angle(b[3] - a[3] + rng.normal(0, 0.01)))]
        local = rec_local[:, r].copy()
        off = int(rng.integers(30, 300)) * (1 if rng.uniform() < 0.5 else -1)
        # A planted re-entry makes the same claim about the wrong node.
        rec_node[r] = int(np.clip(node + off, 1, lap - 1)) if rng.uniform() < planted else node
    odometer = np.cumsum(np.abs(steps[0]))
    inputs = dict(steps=steps, rec_node=rec_node, rec_local=rec_local, node_record=np.arange(lap),
                  node_odometer=np.r_[0.0, odometer[1:lap]])
    start = np.zeros((4, n + 1))
    start[:, 1:lap + 1] = truth[:, 1:lap + 1] + np.stack([rng.normal(0, 0.5, lap), rng.normal(0, 0.5, lap),
                                                          np.zeros(lap), rng.normal(0, 0.017, lap)])
    start[:, lap + 1:] = eg.compose(start[:, rec_node[lap:] + 1], rec_local[:, lap:])
    return inputs, truth, start


def measure_frame_solve(n: int, every: int, seed: int = 1) -> list[tuple[float, int, float, float]]:
    """Per route, 5 % of the re-entries planted and none: (seconds, re-entries, RMSE against the truth, the
    start's RMSE) of ``expmap.frame_solve``'s solve on ``frame_route(n, every, seed, planted)``."""
    import time

    import scipy.sparse.linalg  # noqa: F401  (imported before the clock starts: a process pays it once)

    from stages import frame_graph as fg

    params = ExpmapParams()
    out = []
    for planted in (0.05, 0.0):
        inputs, truth, start = frame_route(n, every, seed, planted)
        t0 = time.perf_counter()
        sol = fg.solve_frames(inputs["steps"], inputs["rec_node"], inputs["rec_local"], inputs["node_record"],
                              inputs["node_odometer"], start, params.noise(), params.final_iterations,
                              params.min_loop)
        assert sol is not None
        out.append((time.perf_counter() - t0, sol.reentries, _rmse(sol.pose, truth[:, 1:]), _rmse(start, truth)))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", default="1000,20000", help="comma-separated map sizes [1000,20000]")
    parser.add_argument("--loops", type=int, default=5, help="relaxation sweeps per frame [5]")
    parser.add_argument("--repeat", type=int, default=7, help="timing repeats, best taken [7]")
    parser.add_argument("--solve-nodes", type=int, default=20000, help="nodes of the final-solve graph [20000]")
    parser.add_argument("--seeds", default="2,3,4,5", help="more seeds of the final-solve graph for the spread "
                        "(comma-separated; empty: none) [2,3,4,5]")
    parser.add_argument("--spread-nodes", default="5000,40000", help="more sizes for the spread, seed 1 "
                        "(comma-separated; empty: none) [5000,40000]")
    parser.add_argument("--gtsam-gnc", action="store_true", help="also GTSAM's GNC (minutes at 20,000 nodes)")
    parser.add_argument("--frame-solve", default="20000:20,20000:4,40000:4", help="frame solves (expmap.frame_solve) "
                        "as FRAMES:EVERY, a re-entry every EVERY frames after the first lap (empty: none) "
                        "[20000:20,20000:4,40000:4]")
    args = parser.parse_args(argv)
    rows = [measure(int(n), args.loops, args.repeat) for n in args.nodes.split(",") if n]
    print(f"experience map, per frame ({args.loops} relaxation sweeps, best of {args.repeat})")
    print(f"{'nodes':>7} {'links':>7} {'score us':>9} {'relax ms':>9} {'ns/link/sweep':>14} "
          f"{'step ms':>8} {'snapshot ms':>12}")
    for r in rows:
        print(f"{r['nodes']:>7d} {r['links']:>7d} {r['score_us']:>9.1f} {r['relax_ms']:>9.3f} "
              f"{r['ns_per_link_sweep']:>14.1f} {r['step_ms']:>8.3f} {r['snapshot_ms']:>12.2f}")
    solve = measure_solve(args.solve_nodes, 1, gnc=args.gtsam_gnc)
    print(f"\nfinal solve, {args.solve_nodes} nodes, laps of 1,000 nodes, a closure per 20 nodes (5 % outliers), "
          "seed 1")
    print(f"{'solver':<56} {'s':>7} {'iter':>5} {'RMSE vs truth':>14}  planted outliers rejected, true kept")
    for name, sec, it, err, verdict in solve:
        if name.startswith("start"):
            print(f"{name:<56} {'':>7} {'':>5} {err:>14.3f}")
        elif np.isnan(sec):
            print(name)
        else:
            print(f"  {name:<54} {sec:>7.2f} {it:>5d} {err:>14.3f}  {verdict}")
    frame_cases = [tuple(int(v) for v in c.split(":")) for c in args.frame_solve.split(",") if c]
    if frame_cases:
        print("\nfinal trajectory at frame resolution (expmap.frame_solve), laps of 1,000 frames, from the map's "
              "trajectory; 5 % of the re-entries planted | none")
        print(f"{'frames':>7} {'every':>6} {'re-entries':>11} {'s':>6} {'RMSE':>7} {'start':>7} | {'s':>6} "
              f"{'RMSE':>7} {'start':>7}")
    for n, every in frame_cases:
        (sec, k, err, err0), (sec1, _k, err1, err01) = measure_frame_solve(n, every)
        print(f"{n:>7d} {every:>6d} {k:>11d} {sec:>6.2f} {err:>7.3f} {err0:>7.3f} | {sec1:>6.2f} {err1:>7.3f} "
              f"{err01:>7.3f}", flush=True)
    cases = [(args.solve_nodes, int(s)) for s in args.seeds.split(",") if s]
    cases += [(int(n), 1) for n in args.spread_nodes.split(",") if n]
    if cases:
        print("\nspread, from the perturbed truth: default solve (s, RMSE, verdict) | true closures only | GTSAM LM")
        print(f"{'nodes':>6} {'seed':>4} {'s':>6} {'RMSE':>7} {'verdict':>22} | {'RMSE':>7} | {'s':>6} {'RMSE':>7}")
    for n, seed in cases:
        r = measure_solve(n, seed, starts=("perturbed truth",))
        ours, ref = r[1], r[3]
        gt = next((x for x in r if x[0].startswith("GTSAM 4.3")), None)
        tail = f"{gt[1]:>6.2f} {gt[3]:>7.3f}" if gt else "   --      --"
        print(f"{n:>6d} {seed:>4d} {ours[1]:>6.2f} {ours[3]:>7.3f} {ours[4]:>22} | {ref[3]:>7.3f} | {tail}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
