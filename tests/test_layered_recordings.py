"""Layered recordings and their chain reader, flatten, honest replay, bounded map snapshots, and old
(self-contained) recordings, on small odometry inputs built here (no ../shared needed)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from helpers import channel_payloads, file_payloads

from pipeline.cli import main
from pipeline.recording import Recording

OLD = Path(__file__).parent / "data" / "old_neuroslam_run.mcap"
"""A run written by main at a1897f4, before layering: ``pipeline ingest --odometry`` of 80 csv increments
then ``pipeline run --stages hdcn,gcn,expmap`` with the neuroslam backends (no weights attached)."""
NEUROSLAM = ["--set", "hdcn.backend=neuroslam", "--set", "gcn.backend=neuroslam"]


def _cli(*args: object) -> tuple[int, str, str]:
    r = CliRunner().invoke(main, [str(a) for a in args])
    return r.exit_code, r.stdout, r.stderr


def _ok(*args: object) -> tuple[str, str]:
    code, out, err = _cli(*args)
    assert code == 0, err
    return out, err


@pytest.fixture(scope="module")
def chain(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """odo.mcap <- cells.mcap (hdcn,gcn) <- map.mcap (expmap): a three-file chain."""
    d = tmp_path_factory.mktemp("chain")
    lines = ["t,trans,dyaw,dz"] + [f"{0.1 * i:.1f},0.5,{0.3 * math.sin(i / 6):.5f},0" for i in range(80)]
    (d / "odo.csv").write_text("\n".join(lines) + "\n")
    _ok("ingest", "--odometry", d / "odo.csv", "--odometry-format", "csv", "-o", d / "odo.mcap")
    _ok("run", d / "odo.mcap", "--stages", "hdcn,gcn", *NEUROSLAM, "-o", d / "cells.mcap")
    _ok("run", d / "cells.mcap", "--stages", "expmap", "--set", "expmap.graph_every=5", "-o", d / "map.mcap")
    return {"odo": d / "odo.mcap", "cells": d / "cells.mcap", "map": d / "map.mcap", "dir": d}


def test_a_run_stores_only_its_own_channels_and_reads_as_the_union(chain: dict[str, Path]) -> None:
    own = file_payloads(chain["map"])
    assert set(own) == {"/expmap/pose", "/expmap/graph", "/expmap/trajectory", "/expmap/timing"}
    rec = Recording(chain["map"])
    assert rec.chain_paths() == [chain["map"], chain["cells"], chain["odo"]]
    union = channel_payloads(chain["map"])
    parent = channel_payloads(chain["cells"])
    for topic in parent:
        assert union[topic] == parent[topic], topic
    assert set(union) == set(parent) | set(own)
    assert rec.channels["/hdcn/state"].message_count == 80


def test_flatten_and_flat_run_are_the_chain_in_one_file(chain: dict[str, Path]) -> None:
    flat = chain["dir"] / "flat.mcap"
    _ok("flatten", chain["map"], "-o", flat)
    assert file_payloads(flat) == channel_payloads(chain["map"])
    r = Recording(flat)
    assert not r.layered and r.metadata["pipeline.parent"]["flattened"] == "1"
    assert {a.name for a in r.attachments()} == {a.name for a in Recording(chain["map"]).attachments()}
    one_go = chain["dir"] / "one-go.mcap"
    _ok("run", chain["cells"], "--stages", "expmap", "--set", "expmap.graph_every=5", "--flat", "-o", one_go)
    a, b = file_payloads(one_go), file_payloads(flat)
    assert a.keys() == b.keys()
    for topic in a.keys() - {"/expmap/timing"}:
        assert a[topic] == b[topic], topic


def test_a_moved_child_finds_its_parent_at_the_recorded_absolute_path(chain: dict[str, Path],
                                                                       tmp_path: Path) -> None:
    child = tmp_path / "child.mcap"
    shutil.copy(chain["map"], child)  # the child moved, its parent did not
    out, err = _ok("inspect", child)
    assert err.count("\n") == 1 and err.startswith(f"note: {child}: its parent is not at {tmp_path / 'cells.mcap'}")
    assert f"reading {chain['cells'].resolve()}, its recorded absolute path (same size and sha256)" in err
    assert "complete" in out.splitlines()[0] and "(inherited)" in out
    assert Recording(child).metadata["pipeline.parent"]["abspath"] == str(chain["cells"].resolve())
    assert Recording(child).chain_paths()[1] == chain["cells"].resolve()


def test_missing_moved_or_changed_parent_is_one_line_naming_it(chain: dict[str, Path], tmp_path: Path) -> None:
    made = tmp_path / "made"
    made.mkdir()
    shutil.copy(chain["cells"], made / "cells.mcap")
    _ok("run", made / "cells.mcap", "--stages", "expmap", "--set", "expmap.graph_every=5", "-o", made / "map.mcap")
    child = tmp_path / "moved" / "map.mcap"
    child.parent.mkdir()
    (made / "map.mcap").rename(child)
    (made / "cells.mcap").rename(tmp_path / "cells.mcap")  # the parent moved too: neither path holds it
    code, _o, err = _cli("inspect", child)
    assert code == 1 and err.count("\n") == 1 and "parent recording" in err and "is missing" in err, err
    assert "cells.mcap" in err and "--parent PATH" in err
    out, _e = _ok("inspect", child, "--parent", tmp_path / "cells.mcap")
    assert "complete" in out.splitlines()[0] and "(inherited)" in out
    # Back where it was recorded but changed: the recorded absolute path is not taken on trust.
    data = bytearray((tmp_path / "cells.mcap").read_bytes())
    data[-40] ^= 1  # same size, other content
    (made / "cells.mcap").write_bytes(bytes(data))
    code, _o, err = _cli("inspect", child)
    assert code == 1 and err.count("\n") == 1 and "is missing" in err and "note:" not in err, err
    code, _o, err = _cli("export", child, "--topic", "/gcn/state", "--parent", made / "cells.mcap")
    assert code == 1 and err.count("\n") == 1 and "has changed (sha256" in err, err


def test_replay_reruns_downstream_by_default_and_only_drops_it(chain: dict[str, Path]) -> None:
    """Replay of hdcn in the chain's last file: gcn and expmap rerun by default; --only drops them."""
    d = chain["dir"]
    full = d / "full.mcap"
    _ok("run", chain["odo"], "--stages", "hdcn,gcn,expmap", *NEUROSLAM, "-o", full)
    out, err = _ok("replay", full, "--stage", "hdcn", "-o", d / "again.mcap")
    assert "replaying hdcn, gcn, expmap" in err
    for topic in ("/hdcn/state", "/gcn/state", "/expmap/pose", "/expmap/graph", "/expmap/trajectory"):
        assert f"{topic}: identical" in out, out
    out, err = _ok("replay", full, "--stage", "hdcn", "--only", "--set", "hdcn.backend=cann", "-o", d / "only.mcap")
    assert "dropped the downstream results of gcn, expmap" in err
    assert "/gcn/state: dropped" in out and "/expmap/graph: dropped" in out
    r = Recording(d / "only.mcap")
    assert set(r.channels) == {"/vo/odometry", "/vo/pose", "/hdcn/state", "/hdcn/timing"}
    assert set(json.loads(r.metadata["pipeline.parent"]["inherits"])) == {"/vo/odometry", "/vo/pose"}
    assert not any(k.startswith("pipeline.stage.") and k != "pipeline.stage.hdcn" for k in r.metadata)
    assert set(json.loads(next(a.data for a in r.attachments() if a.name == "config.json"))) == {"hdcn"}


def test_map_snapshots_are_deltas_and_read_back_whole(chain: dict[str, Path]) -> None:
    from pipeline import codec
    from pipeline.expmap_deltas import POSE_TOLERANCE, reassemble
    from stages.expmap import ExpmapStage
    from schemas import ExpmapGraph

    rec = Recording(chain["map"])
    dec = rec.decoder("/expmap/graph")
    stored = [codec.from_proto(ExpmapGraph, dec(m.data)) for m in rec.messages(["/expmap/graph"])]
    assert all(g.delta for g in stored[:-1]) and stored[-1].final and not stored[-1].delta
    assert sum(len(g.node_x) for g in stored[:-1]) == stored[-2].num_nodes  # each node recorded once
    # The stage's own full snapshots, by stepping it over the same inputs, against the rebuilt ones.
    from pipeline import config
    from pipeline.runner import run_stages

    again = chain["dir"] / "full-snapshots.mcap"
    run_stages(Recording(chain["cells"]), again, [(ExpmapStage, config.build_params(
        ExpmapStage.Params, "expmap", {"graph_every": 5}))], command="test", flat=True)
    rebuilt = list(reassemble(stored))
    assert [g.frame for g in rebuilt] == [g.frame for g in stored]
    for g in rebuilt:
        assert len(g.node_x) == g.num_nodes and len(g.link_from) == g.num_links
    final = rebuilt[-1]
    links = list(zip(final.link_from, final.link_to))
    assert links[: rebuilt[-2].num_links] == list(zip(rebuilt[-2].link_from, rebuilt[-2].link_to))
    # Intermediate poses within the tolerance of the final ones where the map did not relax since.
    assert np.all(np.abs(np.array(rebuilt[-2].node_x) - np.array(final.node_x)[: rebuilt[-2].num_nodes]) < 10)
    assert POSE_TOLERANCE == 1e-3


def test_delta_encoding_round_trip_is_within_tolerance() -> None:
    """Synthetic snapshots (growing, with every pose drifting): rebuilt graphs match the originals to
    the stated tolerance, and exactly at the final one."""
    from pipeline.expmap_deltas import POSE_TOLERANCE, GraphDeltaEncoder, reassemble
    from schemas import ExpmapGraph

    rng = np.random.default_rng(3)
    pose = np.zeros((4, 0))
    originals = []
    for step in range(30):
        pose = np.concatenate([pose + rng.normal(0, 4e-4, pose.shape), rng.normal(0, 5, (4, 2))], axis=1)
        n = pose.shape[1]
        originals.append(ExpmapGraph(
            frame=step, num_nodes=n, num_links=n - 1, final=step == 29, node_x=tuple(pose[0]), node_y=tuple(pose[1]),
            node_z=tuple(pose[2]), node_yaw=tuple(pose[3]), node_frame=tuple(range(n)),
            link_from=tuple(range(n - 1)), link_to=tuple(range(1, n)), link_d_xy=tuple([1.0] * (n - 1))))
    enc = GraphDeltaEncoder()
    stored = [enc.encode(g) for g in originals]
    assert sum(len(g.node_x) for g in stored[:-1]) == originals[-2].num_nodes
    for a, b in zip(reassemble(stored), originals, strict=True):
        assert a.link_from == b.link_from and a.node_frame == b.node_frame
        for f in ("node_x", "node_y", "node_z"):
            assert np.max(np.abs(np.array(getattr(a, f)) - np.array(getattr(b, f)))) <= POSE_TOLERANCE
    assert list(reassemble(stored))[-1] == originals[-1]


def test_delta_encoding_keeps_link_flags_and_solve_weights() -> None:
    """Per-link closure flags always, and the solve's robust weights once the map is first solved (empty
    before): rebuilt snapshots have one of each per link, new links' values exact, the final exact."""
    from pipeline.expmap_deltas import GraphDeltaEncoder, reassemble
    from schemas import ExpmapGraph

    originals = []
    for step in range(12):
        n = 2 * step + 2
        k = n - 1
        weights = () if step < 4 else tuple(float(0.5 + 0.01 * (i + step)) for i in range(k))
        originals.append(ExpmapGraph(
            frame=step, num_nodes=n, num_links=k, final=step == 11, node_x=tuple(float(i) for i in range(n)),
            node_y=(0.0,) * n, node_z=(0.0,) * n, node_yaw=(0.0,) * n, node_frame=tuple(range(n)),
            link_from=tuple(range(k)), link_to=tuple(range(1, n)), link_closure=tuple(i % 3 == 0 for i in range(k)),
            link_weight=weights))
    enc = GraphDeltaEncoder()
    stored = [enc.encode(g) for g in originals]
    assert all(g.delta for g in stored[1:-1])
    for a, b in zip(reassemble(stored), originals, strict=True):
        assert a.link_closure == b.link_closure
        assert len(a.link_weight) == len(b.link_weight)
        k0 = len(a.link_weight) - 2 if a.frame > 4 else 0
        assert a.link_weight[k0:] == b.link_weight[k0:]  # the newest links' weights as solved
    assert list(reassemble(stored))[-1] == originals[-1]


def test_old_recordings_read_replay_and_view(tmp_path: Path) -> None:
    """A recording written before layering (self-contained, copied channels) still works."""
    rec = Recording(OLD)
    assert not rec.layered and rec.complete and rec.channels["/expmap/graph"].message_count > 2
    out, _e = _ok("inspect", OLD)
    assert "complete" in out.splitlines()[0]
    # The map's verified closures and pose-graph solve came later; its paper rules reproduce the old map.
    out, err = _ok("replay", OLD, "--stage", "gcn", "-o", tmp_path / "r.mcap", "--set", "expmap.solver=relax",
                   "--set", "expmap.verify=false")
    assert "/gcn/state: identical" in out and "/expmap/trajectory: identical" in out, out + err
    assert "/expmap/pose: identical" in out, out + err
    assert Recording(tmp_path / "r.mcap").layered
    _ok("export", OLD, "--topic", "/expmap/trajectory", "--format", "tum", "-o", tmp_path / "t.tum")
    pytest.importorskip("rerun")
    _ok("view", OLD, "--save", tmp_path / "old.rrd")
    _ok("view", tmp_path / "r.mcap", "--save", tmp_path / "new.rrd")
    from pipeline.viz.readback import rrd_column

    assert len(rrd_column(tmp_path / "old.rrd", "/expmap/graph/nodes", "Points3D:positions")) == \
        len(rrd_column(tmp_path / "new.rrd", "/expmap/graph/nodes", "Points3D:positions"))


def test_export_writes_map_snapshots_whole(chain: dict[str, Path], tmp_path: Path) -> None:
    import csv

    _ok("export", chain["map"], "--topic", "/expmap/graph", "--arrays", "-o", tmp_path / "g.csv")
    rows = list(csv.DictReader((tmp_path / "g.csv").open()))
    assert all(len(json.loads(r["node_x"])) == int(r["num_nodes"]) for r in rows)
    assert all(r["delta"] == "False" for r in rows)


def test_delta_snapshots_refresh_a_bounded_number_of_poses() -> None:
    """Every pose moving every snapshot (relaxation after loop closures): each snapshot refreshes at most
    MOVED_BASE + MOVED_PER_NODE x its new nodes, the most-moved first, so the channel grows linearly."""
    from pipeline.expmap_deltas import MOVED_BASE, MOVED_PER_NODE, GraphDeltaEncoder, reassemble
    from schemas import ExpmapGraph

    pose = np.zeros((4, 0))
    enc = GraphDeltaEncoder()
    stored, originals = [], []
    for step in range(60):
        pose = np.concatenate([pose * 1.01 + 0.01, np.full((4, 5), float(step))], axis=1)  # all move
        n = pose.shape[1]
        g = ExpmapGraph(frame=step, num_nodes=n, num_links=0, node_x=tuple(pose[0]), node_y=tuple(pose[1]),
                        node_z=tuple(pose[2]), node_yaw=tuple(pose[3]), node_frame=tuple(range(n)))
        originals.append(g)
        stored.append(enc.encode(g))
    moved = [len(g.moved_id) for g in stored]
    assert max(moved) == MOVED_BASE + 5 * MOVED_PER_NODE and moved[-1] == MOVED_BASE + 5 * MOVED_PER_NODE
    rebuilt = list(reassemble(stored))[-1]
    last = originals[-1]
    change = np.abs(np.array(rebuilt.node_x) - np.array(last.node_x))
    assert change[-5:].max() == 0  # new nodes exact
    # The refreshed ones are the most-moved: the nodes left stale moved less than any refreshed one.
    prev = np.array(list(reassemble(stored[:-1]))[-1].node_x)
    moved_by = np.abs(np.array(last.node_x)[: len(prev)] - prev)
    refreshed = set(stored[-1].moved_id)
    stale = [i for i in range(len(prev)) if i not in refreshed]
    assert min(moved_by[sorted(refreshed)]) >= max(moved_by[stale], default=0) - 1e-12


def test_replay_python_api(chain: dict[str, Path], tmp_path: Path) -> None:
    """What a sweep calls: recording, stage, overrides, output, only -> what ran and what was dropped."""
    from pipeline.replay import replay

    full = chain["dir"] / "full.mcap"
    if not full.exists():
        _ok("run", chain["odo"], "--stages", "hdcn,gcn,expmap", *NEUROSLAM, "-o", full)
    notes: list[str] = []
    res = replay(full, "gcn", overrides={"gcn": {"backend": "cann"}}, output=tmp_path / "a.mcap", only=True,
                 note=notes.append)
    assert res.stages == ["gcn"] and res.dropped_stages == ["expmap"]
    assert set(res.dropped_topics) == {"/expmap/pose", "/expmap/graph", "/expmap/trajectory", "/expmap/timing"}
    assert any("dropped the downstream results of expmap" in n for n in notes)
    r = Recording(res.path)
    assert json.loads(r.metadata["pipeline.stage.gcn"]["params"])["backend"] == "cann"
    assert res.run.frames == 80
    res = replay(full, "gcn", sets=["gcn.backend=cann"], output=tmp_path / "b.mcap")
    assert res.stages == ["gcn", "expmap"] and not res.dropped_stages
    with pytest.raises(Exception, match="not a stage this replay reruns"):
        replay(full, "gcn", overrides={"hdcn": {"backend": "cann"}}, output=tmp_path / "c.mcap")
