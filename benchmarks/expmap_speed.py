"""Per-frame cost of the experience map against its size: the score (eq. 14), relaxation (eq. 17), a whole step.

Usage: python benchmarks/expmap_speed.py [--nodes 1000,20000] [--loops 5] [--repeat 7]

For each size a map is built directly in the arrays (no per-frame history): a random-walk chain of nodes,
each linked from its predecessor, plus one loop-closure link from every 10th node to a random earlier node
(about 1.1 links per node, hubs of degree 3-5), with the closure links' measurements perturbed so that
relaxation has real work. Then one frame is timed, best of ``--repeat``:

* score: eq. 14 over all nodes (``expmap_graph.scores``);
* relax: ``--loops`` Jacobi sweeps over all links (``expmap_graph.relax``), per frame and per link-sweep;
* step: ``ExpmapStage.step`` with inputs that re-match the active node (so the map does not grow):
  dead reckoning, score, relaxation, the pose message (no graph snapshot);
* snapshot: building one ``/expmap/graph`` message of the whole map (written every ``graph_every`` frames).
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
                        rec_local=np.zeros((4, 1024)))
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", default="1000,20000", help="comma-separated map sizes [1000,20000]")
    parser.add_argument("--loops", type=int, default=5, help="relaxation sweeps per frame [5]")
    parser.add_argument("--repeat", type=int, default=7, help="timing repeats, best taken [7]")
    args = parser.parse_args(argv)
    rows = [measure(int(n), args.loops, args.repeat) for n in args.nodes.split(",")]
    print(f"experience map, per frame ({args.loops} relaxation sweeps, best of {args.repeat})")
    print(f"{'nodes':>7} {'links':>7} {'score us':>9} {'relax ms':>9} {'ns/link/sweep':>14} "
          f"{'step ms':>8} {'snapshot ms':>12}")
    for r in rows:
        print(f"{r['nodes']:>7d} {r['links']:>7d} {r['score_us']:>9.1f} {r['relax_ms']:>9.3f} "
              f"{r['ns_per_link_sweep']:>14.1f} {r['step_ms']:>8.3f} {r['snapshot_ms']:>12.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
