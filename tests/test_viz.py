"""Seeing runs in rerun: live streaming from `run`/`replay`, bulk painting with `view`, the blueprint, and
rerun's own MCAP loader. Every .rrd is saved to a file and read back; no viewer is ever spawned."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from helpers import channel_payloads

from pipeline import codec
from pipeline.cli import main
from pipeline.errors import PipelineError
from pipeline.recording import Recording, RecordingWriter
from pipeline.runner import run_stages
from pipeline.viz import Target, VizSpec, default_spec, parse_viz
from pipeline.viz.readback import mcap_loader_contents, rrd_column, rrd_contents, rrd_time_type, rrd_views
from schemas import (ExpmapGraph, GcState, HdcState, Pose, PoseInFrame, Quaternion, Trajectory, Vector3,
                     VtMatch)

REPO = Path(__file__).resolve().parents[1]
CELLS = ["--stages", "vo,hdcn,gcn", "--set", "hdcn.backend=cann", "--set", "hdcn.activity_every=4",
         "--set", "gcn.backend=cann", "--set", "gcn.activity_every=8"]


def _cli(*args: Any) -> tuple[int, str, str]:
    r = CliRunner().invoke(main, [str(a) for a in args])
    return r.exit_code, r.stdout, r.stderr


@pytest.fixture(scope="module")
def cells_run(kitti_rec: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """vo + hdcn + gcn (CANN teacher, activity recorded) over kitti07, streamed live into an .rrd."""
    d = tmp_path_factory.mktemp("viz_run")
    code, _out, err = _cli("run", kitti_rec, "-o", d / "run.mcap", *CELLS, "--viz", f"save={d / 'live.rrd'}")
    assert code == 0, err
    return d / "run.mcap", d / "live.rrd"


def _rows(contents: dict, entity: str, archetype: str, timeline: str = "frame") -> int:
    return contents.get(entity, {}).get(archetype, {}).get(timeline, 0)


# --- --viz values -------------------------------------------------------------------------------

def test_viz_values_parse_and_default_to_none_when_headless(monkeypatch: pytest.MonkeyPatch) -> None:
    assert parse_viz("none") == VizSpec()
    assert parse_viz("connect").targets == (Target("connect", "rerun+http://127.0.0.1:9876/proxy"),)
    assert parse_viz("spawn, save=a.rrd").targets == (Target("spawn"), Target("save", "a.rrd"))
    assert parse_viz("serve=9999").targets == (Target("serve", "9999"),)
    for bad, why in (("show", "unknown target"), ("save=a.mcap", "end in .rrd"), ("save", "needs a file"),
                     ("connect=http://x:1/proxy", "not a rerun gRPC URL"), ("serve=abc", "port number"),
                     ("spawn=1", "no value"), ("save=a.rrd,save=a.rrd", "twice")):
        with pytest.raises(PipelineError, match=why):
            parse_viz(bad)
    monkeypatch.setattr(sys.stdout, "isatty", lambda: True)
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.setenv("DISPLAY", ":0")
    assert default_spec().targets == (Target("spawn"),)
    monkeypatch.setenv("CI", "1")
    assert not default_spec().enabled
    monkeypatch.delenv("CI")
    monkeypatch.delenv("DISPLAY")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert not default_spec().enabled


def test_rerun_is_not_imported_without_a_viewer() -> None:
    code = ("import sys; from click.testing import CliRunner; from pipeline.cli import main; "
            "r = CliRunner().invoke(main, ['--help']); assert r.exit_code == 0; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rerun', 'rerun_bindings')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


# --- the runner's sink hook ---------------------------------------------------------------------

class _Recorder:
    def __init__(self) -> None:
        self.channels: dict[str, type] = {}
        self.frames: list[tuple[int, int, dict[str, Any]]] = []
        self.closed = 0

    def open(self, channels: dict[str, type]) -> set[str]:
        self.channels = channels
        return {"/groundtruth/pose"}

    def frame(self, frame: int, t_ns: int, messages: dict[str, Any]) -> None:
        self.frames.append((frame, t_ns, messages))

    def close(self) -> None:
        self.closed += 1


def test_runner_feeds_a_sink_decoded_frames_and_always_closes_it(kitti_rec: Path, tmp_path: Path) -> None:
    from pipeline import config
    from stages.vo import VoStage

    staged = [(VoStage, config.build_params(VoStage.Params, "vo", {}))]
    sink = _Recorder()
    run_stages(Recording(kitti_rec), tmp_path / "a.mcap", staged, command="test", sink=sink)
    assert sink.closed == 1
    assert {"/camera/image", "/groundtruth/pose", "/vo/pose", "/vo/odometry", "/vo/timing"} <= set(sink.channels)
    assert len(sink.frames) == 160
    recorded = Recording(tmp_path / "a.mcap")
    gt = [codec.from_proto(PoseInFrame, recorded.decoder("/groundtruth/pose")(m.data))
          for m in recorded.messages(["/groundtruth/pose"])]
    vo = [codec.from_proto(PoseInFrame, recorded.decoder("/vo/pose")(m.data)) for m in recorded.messages(["/vo/pose"])]
    # Only the copied channel it asked for is decoded for it; the stage outputs come as written.
    assert all("/camera/image" not in msgs for _f, _t, msgs in sink.frames)
    assert [msgs["/groundtruth/pose"] for _f, _t, msgs in sink.frames] == gt
    assert [msgs["/vo/pose"] for _f, _t, msgs in sink.frames] == vo
    assert [f for f, _t, _m in sink.frames] == list(range(160))

    failing = _Recorder()
    with pytest.raises(PipelineError, match="already exists"):
        run_stages(Recording(kitti_rec), tmp_path / "a.mcap", staged, command="test", sink=failing)
    assert failing.closed == 1


# --- live streaming from a run ------------------------------------------------------------------

def test_run_streams_every_channel_and_leaves_the_recording_unchanged(kitti_rec: Path, cells_run: tuple[Path, Path],
                                                                     tmp_path: Path) -> None:
    run, live = cells_run
    code, _out, err = _cli("run", kitti_rec, "-o", tmp_path / "plain.mcap", *CELLS, "--viz", "none")
    assert code == 0, err
    with_viz, without = channel_payloads(run), channel_payloads(tmp_path / "plain.mcap")
    timing = {t for t in with_viz if t.endswith("/timing")}
    assert set(with_viz) == set(without)
    assert {t: v for t, v in with_viz.items() if t not in timing} == {t: v for t, v in without.items()
                                                                    if t not in timing}

    c = rrd_contents(live)
    for entity, archetype in (("/camera/image", "EncodedImage"), ("/vo/pose/trail", "LineStrips3D"),
                              ("/vo/pose/current", "Arrows3D"), ("/groundtruth/pose/trail", "LineStrips3D"),
                              ("/vo/pose/yaw", "Scalars"), ("/hdcn/state/yaw", "Scalars"),
                              ("/groundtruth/pose/yaw", "Scalars"), ("/hdcn/state/decoded", "Scalars"),
                              ("/gcn/state/decoded", "Scalars"), ("/vo/odometry/motion", "Scalars"),
                              ("/hdcn/state/heading", "Arrows2D"),
                              ("/vo/timing", "Scalars"), ("/hdcn/timing", "Scalars"), ("/gcn/timing", "Scalars")):
        assert _rows(c, entity, archetype, "frame") == 160, (entity, c.get(entity))
        assert _rows(c, entity, archetype, "time") == 160, entity
    assert _rows(c, "/hdcn/state/rings", "LineStrips2D") == 40  # activity every 4th frame
    assert _rows(c, "/gcn/state/rings", "LineStrips2D") == 20  # every 8th
    assert "log_time" not in {t for e in c.values() for a in e.values() for t in a}
    assert not any(e.startswith(("/expmap", "/vt", "/gcn/state/cube", "/hdcn/state/sheet")) for e in c)

    # The images are the recorded bytes, on the recording's frame and sensor-time timelines.
    images = channel_payloads(run)["/camera/image"]
    rows = rrd_column(live, "/camera/image", "EncodedImage:blob")
    dec = Recording(run).decoder("/camera/image")
    assert [(f, t) for f, t, _b in rows] == [(f, t) for f, t, _d in images]
    assert bytes(rows[57][2][0]) == dec(images[57][2]).data  # one blob per row
    assert rrd_time_type(live, "/camera/image") == "duration[ns]"  # KITTI times count from 0


def test_live_trails_and_yaw_follow_the_recorded_poses(cells_run: tuple[Path, Path]) -> None:
    run, live = cells_run
    rec = Recording(run)
    vo = [codec.from_proto(PoseInFrame, rec.decoder("/vo/pose")(m.data)) for m in rec.messages(["/vo/pose"])]
    trail = rrd_column(live, "/vo/pose/trail", "LineStrips3D:strips")
    p = vo[100].pose.position
    start, end = trail[100][2][0]
    assert np.allclose(end, [p.x, p.y, p.z], atol=1e-5)
    q = vo[99].pose.position
    assert np.allclose(start, [q.x, q.y, q.z], atol=1e-5)  # one segment per frame, from the previous pose
    # Yaw plot: the VO heading, unwrapped (no jump of 2 pi between frames).
    yaw = np.array([v[0] for _f, _t, v in rrd_column(live, "/vo/pose/yaw", "Scalars:scalars")])
    o = vo[-1].pose.orientation
    assert math.isclose(math.remainder(yaw[-1] - 2 * math.atan2(o.z, o.w), 2 * math.pi), 0.0, abs_tol=1e-6)
    assert np.abs(np.diff(yaw)).max() < math.pi
    # Ground truth is turned from KITTI's camera frame (z forward) to x forward, z up like the VO.
    gt = [codec.from_proto(PoseInFrame, rec.decoder("/groundtruth/pose")(m.data))
          for m in rec.messages(["/groundtruth/pose"])]
    gt_end = rrd_column(live, "/groundtruth/pose/trail", "LineStrips3D:strips")[-1][2][0][1]
    g = gt[-1].pose.position
    assert np.allclose(gt_end, [g.z, -g.x, -g.y], atol=1e-5)


def test_blueprint_shows_what_the_run_has(cells_run: tuple[Path, Path]) -> None:
    views = {v["name"]: v for v in rrd_views(cells_run[1])}
    assert views["camera"]["origin"] == "/camera/image" and views["camera"]["kind"] == "2D"
    world = views["trajectories and experience map"]
    assert world["kind"] == "3D"
    assert set(world["contents"]) == {"/vo/pose/trail", "/vo/pose/current", "/groundtruth/pose/trail",
                                      "/groundtruth/pose/current"}
    assert world.get("time_ranges")  # the trails accumulate up to the cursor
    yaw = next(v for n, v in views.items() if n.startswith("yaw"))
    assert set(yaw["contents"]) == {"/vo/pose/yaw", "/hdcn/state/yaw", "/groundtruth/pose/yaw"}
    assert set(views["stage ms / frame"]["contents"]) == {"/vo/timing", "/hdcn/timing", "/gcn/timing"}
    assert "head-direction rings (yaw, height)" in views and "grid cells (x, y, z)" in views
    assert "grid-cell cube" not in views and "yaw x height sheet" not in views and "templates" not in views


# --- bulk painting ------------------------------------------------------------------------------

def test_view_paints_the_same_rows_as_the_live_run(cells_run: tuple[Path, Path], tmp_path: Path) -> None:
    run, live = cells_run
    code, out, err = _cli("view", run, "--save", tmp_path / "view.rrd")
    assert code == 0, err
    assert "painted 1 recording" in out
    assert rrd_contents(tmp_path / "view.rrd") == rrd_contents(live)
    code, _out, err = _cli("view", run, "--save", tmp_path / "view.rrd")
    assert code == 1 and "already exists" in err and err.count("\n") == 1


def test_view_puts_a_replay_beside_its_parent(cells_run: tuple[Path, Path], tmp_path: Path) -> None:
    run, _live = cells_run
    replay = tmp_path / "ann.mcap"
    code, _out, err = _cli("replay", run, "--stage", "hdcn", "--set", "hdcn.backend=ann", "-o", replay,
                           "--viz", f"save={tmp_path / 'replay.rrd'}")
    assert code == 0, err
    replay_live = rrd_contents(tmp_path / "replay.rrd")
    assert _rows(replay_live, "/hdcn/state/yaw", "Scalars") == 160
    assert _rows(replay_live, "/hdcn/state/rings", "LineStrips2D") == 40  # the network's own bumps, every 4th

    code, _out, err = _cli("view", run, replay, "--save", tmp_path / "both.rrd")
    assert code == 0, err
    c = rrd_contents(tmp_path / "both.rrd")
    for root in ("/run", "/ann"):
        assert _rows(c, f"{root}/camera/image", "EncodedImage") == 160
        assert _rows(c, f"{root}/hdcn/state/yaw", "Scalars") == 160
        assert _rows(c, f"{root}/vo/pose/trail", "LineStrips3D") == 160
    assert _rows(c, "/run/hdcn/state/rings", "LineStrips2D") == 40
    assert _rows(c, "/ann/hdcn/state/rings", "LineStrips2D") == 40  # learned activity beside the teacher's
    views = rrd_views(tmp_path / "both.rrd")
    world = next(v for v in views if v["kind"] == "3D" and v["name"].startswith("trajectories"))
    assert {"/run/vo/pose/trail", "/ann/vo/pose/trail"} <= set(world["contents"])
    yaw = next(v for v in views if v["name"].startswith("yaw"))
    assert {"/run/hdcn/state/yaw", "/ann/hdcn/state/yaw"} <= set(yaw["contents"])
    assert {"run: head-direction rings (yaw, height)", "ann: head-direction rings (yaw, height)"} <= {
        v["name"] for v in views}


N = 12
T0 = 1_300_000_000 * 10**9  # epoch-based sensor time, as TUM's


def _handmade(path: Path) -> None:
    """The channels other helpers are writing (vt, expmap, NeuroSLAM backends), made by hand: the map
    gains a node per frame along a circle and is pulled toward the origin (relaxation) as it grows."""
    with RecordingWriter(path) as out:
        for topic, schema in (("/vt/match", VtMatch), ("/expmap/graph", ExpmapGraph), ("/hdcn/state", HdcState),
                              ("/gcn/state", GcState), ("/expmap/trajectory", Trajectory),
                              ("/expmap/pose", PoseInFrame)):
            out.add_channel(topic, schema)
        for k in range(N):
            t = T0 + k * 100_000_000
            a = np.linspace(0, k * 0.3, k + 1)
            shrink = 1.0 - 0.01 * k
            out.write("/vt/match", VtMatch(k, t, stored_gc_valid=True, stored_hdc_valid=True, template_id=1 + k % 4,
                                           created=k < 4, score=0.5 * k, num_templates=min(k + 1, 4),
                                           alternate_ids=tuple(range(1, k % 3 + 1))), k, t)
            out.write("/expmap/graph", ExpmapGraph(
                k, t, current_id=k, num_nodes=k + 1, num_links=k,
                node_x=tuple(10 * shrink * np.cos(a)), node_y=tuple(10 * shrink * np.sin(a)),
                node_z=tuple(0.0 * a), node_yaw=tuple(a), node_frame=tuple(range(k + 1)),
                link_from=tuple(range(k)), link_to=tuple(range(1, k + 1))), k, t)
            out.write("/expmap/pose", PoseInFrame(t, "odom", Pose(Vector3(float(k), 0.0, 0.0),
                                                                   Quaternion.from_yaw(0.1 * k))), k, t)
            sheet = np.zeros((36, 36))
            sheet[k % 36, (2 * k) % 36] = 1.0
            out.write("/hdcn/state", HdcState(k, t, "neuroslam", yaw_rad=0.1 * k, sheet=tuple(sheet.ravel()),
                                              sheet_shape=(36, 36)) if k % 2 == 0 else
                      HdcState(k, t, "neuroslam", yaw_rad=0.1 * k), k, t)
            active = np.arange(k + 1) * 1000 + 7
            out.write("/gcn/state", GcState(k, t, "neuroslam", x_cells=k, active_index=tuple(int(i) for i in active),
                                            active_value=tuple(np.linspace(0.1, 1.0, k + 1)),
                                            cube_shape=(36, 36, 36)), k, t)
        t_last = T0 + (N - 1) * 100_000_000
        out.write("/expmap/trajectory", Trajectory(N - 1, t_last, frames=tuple(range(N)), x=tuple(range(N)),
                                                   y=tuple([0.0] * N), z=tuple([0.0] * N)), N - 1, t_last)


def test_view_paints_map_templates_and_neuroslam_activity(tmp_path: Path) -> None:
    rec = tmp_path / "handmade.mcap"
    _handmade(rec)
    code, _out, err = _cli("view", rec, "--save", tmp_path / "h.rrd")
    assert code == 0, err
    c = rrd_contents(tmp_path / "h.rrd")
    assert _rows(c, "/expmap/graph/nodes", "Points3D") == N
    assert _rows(c, "/expmap/graph/links", "LineStrips3D") == N
    assert _rows(c, "/expmap/graph/current", "Points3D") == N
    assert _rows(c, "/expmap/trajectory/path", "LineStrips3D") == 1
    assert _rows(c, "/expmap/pose/trail", "LineStrips3D") == N
    assert _rows(c, "/vt/match/decoded", "Scalars") == N
    vt = rrd_column(tmp_path / "h.rrd", "/vt/match/decoded", "Scalars:scalars")
    assert vt[5][2] == [2.0, 4.0, 2.5, 2.0]  # template_id, num_templates, score, alternates: one series each
    size = rrd_column(tmp_path / "h.rrd", "/expmap/graph/size", "Scalars:scalars")
    assert [v for _f, _t, v in size][-1] == [N, N - 1]  # nodes, links
    assert _rows(c, "/hdcn/state/sheet", "Image") == N // 2
    assert _rows(c, "/gcn/state/cube", "Points3D") == N
    assert not any(e.startswith(("/camera", "/groundtruth", "/vo")) for e in c)

    nodes = rrd_column(tmp_path / "h.rrd", "/expmap/graph/nodes", "Points3D:positions")
    assert [len(v) for _f, _t, v in nodes] == list(range(1, N + 1))  # grows a node per frame
    k = N - 1
    a = np.linspace(0, k * 0.3, k + 1)
    assert np.allclose(nodes[-1][2], np.stack([10 * (1 - 0.01 * k) * np.cos(a), 10 * (1 - 0.01 * k) * np.sin(a),
                                                0 * a], axis=1), atol=1e-4)  # the relaxed positions
    links = rrd_column(tmp_path / "h.rrd", "/expmap/graph/links", "LineStrips3D:strips")
    assert np.allclose(links[-1][2][3], nodes[-1][2][3:5], atol=1e-5)  # link 3 joins nodes 3 and 4
    cube = rrd_column(tmp_path / "h.rrd", "/gcn/state/cube", "Points3D:positions")
    assert np.allclose(cube[5][2][2], np.unravel_index(2007, (36, 36, 36)))  # flat index x*36*36 + y*36 + z
    sheet = rrd_column(tmp_path / "h.rrd", "/hdcn/state/sheet", "Image:buffer")
    img = np.asarray(sheet[2][2], dtype=np.uint8).reshape(36, 36)
    assert img[4, 8] == 255 and img.sum() == 255  # frame 4: yaw cell 4, height cell 8 (yaw-major)
    assert rrd_time_type(tmp_path / "h.rrd", "/vt/match/decoded") == "timestamp[ns]"

    views = {v["name"]: v for v in rrd_views(tmp_path / "h.rrd")}
    assert {"grid-cell cube", "yaw x height sheet", "templates", "experience map"} <= set(views)
    assert "camera" not in views and not any(n.startswith("stage ms") for n in views)
    assert set(views["trajectories and experience map"]["contents"]) >= {
        "/expmap/graph/nodes", "/expmap/graph/links", "/expmap/trajectory/path", "/expmap/pose/trail"}


def test_view_colours_closures_true_and_false_from_ground_truth(tmp_path: Path) -> None:
    """With ground truth in the recording the viewer colours each closure by eval's rule (within 2 m and
    30 degrees at the two nodes' creation frames): green true, red false; a closure the solve
    down-weighted stays thin."""
    from pipeline.viz.painters import CLOSURE_RADII, TRUTH_COLORS

    rec = tmp_path / "gt.mcap"
    # Nodes 0..3 made at frames 0, 1, 2, 80. Ground truth: frame 80 is back at frame 0's place, facing
    # the same way, and 20 m from frame 1's and frame 2's.
    gt_pos = {0: (0.0, 0.0, 0.0), 1: (0.0, 0.0, 20.0), 2: (20.0, 0.0, 20.0), 80: (0.5, 0.0, 0.3)}
    with RecordingWriter(rec) as out:
        out.add_channel("/groundtruth/pose", PoseInFrame)
        out.add_channel("/expmap/graph", ExpmapGraph)
        for f in range(81):
            p = gt_pos.get(f, (float(f), 0.0, 0.0))
            out.write("/groundtruth/pose", PoseInFrame(T0 + f, "kitti_cam0", Pose(Vector3(*p), Quaternion(0, 0, 0, 1))),
                      f, T0 + f)
        out.write("/expmap/graph", ExpmapGraph(
            80, T0 + 80, current_id=3, num_nodes=4, num_links=5, node_x=(0.0, 1.0, 2.0, 0.1), node_y=(0.0,) * 4,
            node_z=(0.0,) * 4, node_yaw=(0.0,) * 4, node_frame=(0, 1, 2, 80), link_from=(0, 1, 2, 3, 3),
            link_to=(1, 2, 3, 0, 1), link_weight=(1.0, 1.0, 1.0, 0.9, 0.01)), 80, T0 + 80)
    code, _out, err = _cli("view", rec, "--save", tmp_path / "gt.rrd")
    assert code == 0, err
    colours = rrd_column(tmp_path / "gt.rrd", "/expmap/graph/closures", "LineStrips3D:colors")
    radii = rrd_column(tmp_path / "gt.rrd", "/expmap/graph/closures", "LineStrips3D:radii")

    def rgb(packed: int) -> tuple[int, int, int]:
        return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255

    # Closures 2-3 (20 m apart), 3-0 (0.6 m, same heading) and 3-1 (20 m, and down-weighted).
    assert [rgb(c) for c in colours[-1][2]] == [TRUTH_COLORS[1], TRUTH_COLORS[0], TRUTH_COLORS[1]]
    assert np.allclose(radii[-1][2], [CLOSURE_RADII[0], CLOSURE_RADII[0], CLOSURE_RADII[1]])


def test_view_refuses_clearly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    code, _out, err = _cli("view", tmp_path / "missing.mcap", "--save", tmp_path / "x.rrd")
    assert code == 1 and err == f"error: {tmp_path / 'missing.mcap'}: no such recording\n"
    (tmp_path / "a.mcap").write_bytes(b"")
    monkeypatch.setenv("CI", "1")
    code, _out, err = _cli("view", tmp_path / "a.mcap")
    assert code == 1 and "pass --save FILE.rrd or --connect URL" in err and err.count("\n") == 1


# --- viewers that are not there -----------------------------------------------------------------

def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_viewer_is_one_warning_and_the_run_goes_on(kitti_rec: Path, tmp_path: Path) -> None:
    url = f"rerun+http://127.0.0.1:{_closed_port()}/proxy"
    code, out, err = _cli("run", kitti_rec, "-o", tmp_path / "r.mcap", "--viz", f"connect={url}")
    assert code == 0, err
    assert err.count("\n") == 1 and err.startswith(f"warning: viewer: cannot reach {url}"), err
    assert "wrote" in out
    assert Recording(tmp_path / "r.mcap").channels["/vo/pose"].message_count == 160
    code, _out, err = _cli("view", tmp_path / "r.mcap", "--connect", url)
    assert code == 1 and err.startswith(f"error: viewer: cannot reach {url}") and err.count("\n") == 1


def _rerun_exe() -> Path:
    exe = Path(sys.executable).with_name("rerun")
    if not exe.is_file():
        pytest.skip(f"{exe} is absent")
    return exe


def _rerun(args: list[str], home: Path) -> subprocess.Popen:
    """The rerun binary in its own process group (its launcher runs the real binary as a child), with
    analytics off (CI=1) and a scratch HOME for its config."""
    env = {**os.environ, "CI": "1", "HOME": str(home), "TELEMETRY_ENABLED": "false"}
    return subprocess.Popen([str(_rerun_exe()), *args], env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _end(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, 9)
    except ProcessLookupError:
        pass
    proc.communicate()


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_a_run_streams_to_a_listening_server(kitti_rec: Path, tmp_path: Path) -> None:
    """--viz connect against a headless `rerun --save` server (no window): it receives the whole run."""
    port = _closed_port()
    server = _rerun(["--bind", "127.0.0.1", "--port", str(port), "--save", str(tmp_path / "got.rrd")], tmp_path)
    try:
        for _ in range(100):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        code, _out, err = _cli("run", kitti_rec, "-o", tmp_path / "r.mcap", "--viz",
                               f"connect=rerun+http://127.0.0.1:{port}/proxy")
        assert code == 0 and err == "", err
        got: dict = {}
        for _ in range(100):  # the server writes what it received on its own schedule
            try:
                got = rrd_contents(tmp_path / "got.rrd")
            except Exception:  # noqa: BLE001 - a file still being written
                got = {}
            if _rows(got, "/vo/timing", "Scalars") == 160 and _rows(got, "/camera/image", "EncodedImage") == 160:
                break
            time.sleep(0.1)
    finally:
        _end(server)
    assert _rows(got, "/camera/image", "EncodedImage") == 160
    assert _rows(got, "/vo/pose/trail", "LineStrips3D") == 160


# --- rerun's own MCAP loader (`rerun RUN.mcap`) -------------------------------------------------

def test_rerun_loads_our_recordings_natively(kitti_flat_run: Path) -> None:
    c = mcap_loader_contents(kitti_flat_run)  # rerun reads one file: the flattened chain
    assert _rows(c, "/camera/image", "EncodedImage", "message_log_time") == 160
    assert _rows(c, "/vo/pose", "InstancePoses3D", "message_log_time") == 160
    assert _rows(c, "/groundtruth/pose", "InstancePoses3D", "message_log_time") == 160


def test_rerun_cli_converts_a_recording(kitti_flat_run: Path, tmp_path: Path) -> None:
    """The `rerun` binary of this environment (what `rerun RUN.mcap` runs) converts it headless."""
    proc = _rerun(["mcap", "convert", str(kitti_flat_run), "-o", str(tmp_path / "c.rrd")], tmp_path)
    try:
        proc.wait(timeout=120)
    finally:
        _end(proc)
    assert proc.returncode == 0
    c = rrd_contents(tmp_path / "c.rrd")
    assert _rows(c, "/camera/image", "EncodedImage", "message_log_time") == 160
    assert _rows(c, "/vo/pose", "InstancePoses3D", "message_log_time") == 160
