"""`pipeline eval`: closed forms of the metrics, equivalence with evo, the CLI end to end, bad input."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from pipeline import evaluate as ev
from pipeline.cli import main
from pipeline.recording import RecordingWriter
from schemas import Pose, PoseInFrame, Quaternion, StageTiming, Trajectory, Vector3

T0 = 1_000_000_000
DT = 100_000_000  # 10 Hz


def _cli(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(main, [str(a) for a in args])
    return r.exit_code, r.stdout, r.stderr


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def _quats(mats: np.ndarray) -> np.ndarray:
    return np.array([ev.matrix_to_quat(m) for m in mats])


# --- a synthetic run: truth in a forward-left-up world, ground truth written as a KITTI camera ---------

def _truth(n: int = 120) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(n)
    yaw = 0.6 * np.sin(0.05 * k) + 0.025 * k
    step = np.column_stack([np.cos(yaw), np.sin(yaw), 0.02 * np.cos(0.1 * k)])
    xyz = np.cumsum(step, axis=0) - step[0]
    return xyz, yaw


def _write_run(path: Path, *, est_scale: float = 0.4, expmap: str | None = "trajectory", expmap_noise: float = 0.0,
               gt: bool = True, vo: bool = True, backend: str | None = None, gt_shift_ns: int = 0,
               bad_trajectory: bool = False) -> Path:
    """A run recording: /groundtruth/pose as KITTI would give it (camera optical axes, metres), /vo/pose
    drifting and in VO units, the experience map as ``est_scale`` times the truth (plus noise)."""
    w, yaw = _truth()
    n = len(w)
    c = ev.OPTICAL_TO_FLU
    gt_xyz = w @ c.T  # truth seen from the first camera pose: forward-left-up -> optical coordinates
    gt_q = _quats(np.array([c @ _rot("z", a) @ c.T for a in yaw]))
    rng = np.random.default_rng(7)
    vo_yaw = np.cumsum(np.diff(yaw, prepend=0.0) * 1.08 + rng.normal(0, 0.004, n))
    vo_xyz = np.cumsum(est_scale * np.column_stack([np.cos(vo_yaw), np.sin(vo_yaw), np.zeros(n)]), axis=0)
    exp_xyz = est_scale * w + rng.normal(0, expmap_noise, (n, 3))
    exp_yaw = yaw + rng.normal(0, expmap_noise, n)
    times = T0 + DT * np.arange(n)
    with RecordingWriter(path, force=True) as out:
        if gt:
            out.add_channel("/groundtruth/pose", PoseInFrame)
        if vo:
            out.add_channel("/vo/pose", PoseInFrame)
            out.add_channel("/vo/timing", StageTiming)
        if expmap:
            out.add_channel("/expmap/timing", StageTiming)
            out.add_channel("/expmap/trajectory" if expmap == "trajectory" else "/expmap/pose",
                            Trajectory if expmap == "trajectory" else PoseInFrame)
        if backend:
            for stage in ("hdcn", "gcn"):
                out.add_metadata(f"pipeline.stage.{stage}", {"name": stage, "backend": backend})
        for k in range(n):
            t = int(times[k])
            if gt:
                out.write("/groundtruth/pose", PoseInFrame(t + gt_shift_ns, "kitti_cam0", Pose(
                    Vector3(*gt_xyz[k]), Quaternion(*gt_q[k]))), k, t + gt_shift_ns)
            if vo:
                out.write("/vo/pose", PoseInFrame(t, "odom", Pose(Vector3(*vo_xyz[k]),
                                                                   Quaternion.from_yaw(vo_yaw[k]))), k, t)
                out.write("/vo/timing", StageTiming(k, t, "vo", 2.0), k, t)
            if expmap:
                out.write("/expmap/timing", StageTiming(k, t, "expmap", 3.0), k, t)
            if expmap == "pose":
                out.write("/expmap/pose", PoseInFrame(t, "odom", Pose(Vector3(*exp_xyz[k]),
                                                                       Quaternion.from_yaw(exp_yaw[k]))), k, t)
        if expmap == "trajectory":
            yaws = tuple(float(a) for a in exp_yaw)
            out.write("/expmap/trajectory", Trajectory(
                frame=n - 1, timestamp=int(times[-1]), frames=tuple(range(n)), timestamps=tuple(int(t) for t in times),
                x=tuple(exp_xyz[:, 0]), y=tuple(exp_xyz[:, 1]), z=tuple(exp_xyz[:, 2]),
                yaw=yaws[:-1] if bad_trajectory else yaws, node_id=tuple(range(n))), n - 1, int(times[-1]))
    return path


# --- closed forms ----------------------------------------------------------------------------------

def test_sim3_recovers_a_similarity_exactly() -> None:
    w, yaw = _truth()
    rot = _rot("z", 0.7) @ _rot("x", -0.4) @ _rot("y", 1.1)
    shift, scale = np.array([3.0, -20.0, 7.5]), 2.5
    ref_r = np.array([_rot("z", a) for a in yaw])
    est = ev.series(T0 + DT * np.arange(len(w)), np.arange(len(w)), (w - shift) @ rot / scale,
                    _quats(np.einsum("ba,nbc->nac", rot, ref_r)))  # R0^T (g - t0) / s0, orientations R0^T Q
    ref = ev.series(est.times_ns, est.frames, w, _quats(ref_r))
    res = ev.evaluate(ref, est, align="sim3", by="time")
    assert res.matched == len(w)
    assert res.alignment.scale == pytest.approx(scale, rel=1e-12)
    assert np.allclose(res.alignment.rotation, rot, atol=1e-12)
    assert np.allclose(res.alignment.translation, shift, atol=1e-10)
    assert res.mte < 1e-10 and res.rpe_rmse < 1e-10
    # SE(3) cannot undo the scale: the error stays, and RPE sees the unscaled steps.
    rigid = ev.evaluate(ref, est, align="se3", by="frame")
    assert rigid.alignment.scale == 1.0 and rigid.rmse > 1.0
    assert rigid.rpe_rmse == pytest.approx(np.mean(np.linalg.norm(np.diff(w, axis=0), axis=1)) * (1 - 1 / scale),
                                           rel=0.02)


def test_constant_offset_gives_equal_mae_rmse_mte() -> None:
    # A circle 0.5 m wider than the truth: by symmetry the best rigid motion is the identity, so every
    # pose is 0.5 m off; Sim(3) scales it away instead.
    a = np.linspace(0, 2 * np.pi, 73)[:-1]
    circle = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)])
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (len(a), 1))
    ref = ev.series(T0 + DT * np.arange(len(a)), np.arange(len(a)), 10.0 * circle, quat)
    est = ev.series(ref.times_ns, ref.frames, 10.5 * circle, quat)
    rigid = ev.evaluate(ref, est, align="se3", by="frame")
    assert np.allclose(rigid.alignment.rotation, np.eye(3), atol=1e-12)
    assert rigid.mae == pytest.approx(0.5, abs=1e-12)
    assert rigid.rmse == pytest.approx(0.5, abs=1e-12)
    assert rigid.mte == pytest.approx(0.5, abs=1e-12)
    assert rigid.ate_rmse == rigid.rmse
    chord = 2 * 10.0 * math.sin(math.pi / len(a))
    assert rigid.path_length == pytest.approx((len(a) - 1) * chord, rel=1e-12)
    assert rigid.percent(rigid.mae) == pytest.approx(100 * 0.5 / rigid.path_length)
    similar = ev.evaluate(ref, est, align="sim3", by="frame")
    assert similar.alignment.scale == pytest.approx(10.0 / 10.5, rel=1e-12) and similar.mte < 1e-10


def test_error_statistics_and_rpe_closed_forms() -> None:
    # Errors of 3 and 4 m: MAE 3.5, RMSE sqrt(12.5), MTE 4.
    e = ev.translation_errors(np.array([[3.0, 0, 0], [0, 4.0, 0]]), np.zeros((2, 3)))
    assert list(e) == [3.0, 4.0] and ev.rms(e) == math.sqrt(12.5)
    # Steps of 1.1 m where the truth moves 1 m: every relative error is 0.1 m, whatever the heading.
    n = 10
    heading = np.array([_rot("z", 0.3 * k) for k in range(n)])
    ref_xyz = np.cumsum(np.einsum("nab,b->na", heading, [1.0, 0, 0]), axis=0)
    est_xyz = 1.1 * ref_xyz
    assert np.allclose(ev.rpe_translation_errors(heading, ref_xyz, heading, est_xyz), 0.1, atol=1e-12)


def test_umeyama_never_returns_a_reflection_and_refuses_a_line() -> None:
    pts = np.random.default_rng(1).normal(size=(50, 3))
    mirrored = pts * [-1.0, 1.0, 1.0]
    sim = ev.umeyama(pts, mirrored, with_scale=True)
    assert np.linalg.det(sim.rotation) == pytest.approx(1.0)
    assert np.allclose(sim.rotation.T @ sim.rotation, np.eye(3), atol=1e-12)
    line = np.outer(np.arange(10.0), [1.0, 2.0, 0.5])
    with pytest.raises(ValueError, match="collinear"):
        ev.umeyama(line, line + 1.0, with_scale=False)


def test_time_association_follows_evo_rule() -> None:
    ref = np.array([0, 100, 200, 300, 400]) * 1_000_000
    est = np.array([-20, 96, 150, 206, 250, 350, 420, 900]) * 1_000_000
    # est is longer, so ref drives: 0 ms -> -20 (20 ms off, outside 10 ms); 100 -> 96; 200 -> 206;
    # 300 -> none; 400 -> none (20 ms).
    ri, ei = ev.associate_by_time(ref, est, 10_000_000)
    assert list(ri) == [1, 2] and list(ei) == [1, 3]
    # 300 is as near to 250 as to 350: evo takes the earlier.
    ri, ei = ev.associate_by_time(ref, est, 50_000_000)
    assert list(zip(ri.tolist(), ei.tolist())) == [(0, 0), (1, 1), (2, 3), (3, 4), (4, 6)]
    # Shorter estimate: it drives, and a ground-truth pose may serve twice.
    ri, ei = ev.associate_by_time(ref, np.array([98, 102]) * 1_000_000, 10_000_000)
    assert list(ri) == [1, 1] and list(ei) == [0, 1]
    ri, ei = ev.associate_by_frame(np.array([0, 1, 2, 5]), np.array([2, 3, 5, 6]))
    assert list(ri) == [2, 3] and list(ei) == [0, 2]


def test_camera_axes_become_forward_left_up() -> None:
    c = ev.OPTICAL_TO_FLU
    assert np.allclose(c.T @ c, np.eye(3)) and np.linalg.det(c) == pytest.approx(1.0)
    assert np.allclose(c @ [1, 0, 0], [0, 0, 1])  # forward is the camera's z
    assert np.allclose(c @ [0, 0, 1], [0, -1, 0])  # up is the camera's -y
    poses = ev.series([0], [0], [[1.0, 2.0, 3.0]], [[0.0, 0.0, 0.0, 1.0]])
    out = ev.reexpress_body(poses, c)
    assert np.allclose(ev.quat_to_matrix(out.quat_xyzw)[0], c) and np.array_equal(out.xyz, poses.xyz)
    from pipeline.ingest import GT_FRAME_IDS
    from pipeline.trajectories import CAMERA_FRAME_IDS

    assert set(GT_FRAME_IDS.values()) == CAMERA_FRAME_IDS


# --- the CLI on a synthetic run ------------------------------------------------------------------------

def test_eval_synthetic_run_end_to_end(tmp_path: Path) -> None:
    run_a = _write_run(tmp_path / "ann.mcap", backend="ann")
    run_b = _write_run(tmp_path / "cann.mcap", backend="cann", expmap_noise=0.05)
    out_json, tum, png = tmp_path / "eval.json", tmp_path / "tum", tmp_path / "topdown.png"
    code, out, err = _cli("eval", run_a, run_b, "--json", out_json, "--export-tum", tum, "--plot", png)
    assert code == 0, err
    rows = json.loads(out_json.read_text())
    assert [(r["run"], r["trajectory"]) for r in rows] == [
        ("ann (ann)", "vo"), ("ann (ann)", "expmap"), ("cann (cann)", "vo"), ("cann (cann)", "expmap")]
    for r in rows:
        for key in ("frames", "path_length_m", "mae_m", "rmse_m", "mte_m", "ate_rmse_m", "rpe_rmse_m"):
            assert isinstance(r[key], (int, float)), key
        assert r["frames"] == r["matched"] == 120 and r["associate"] == "frame"
        assert r["mae_m"] <= r["rmse_m"] <= r["mte_m"] and r["ate_rmse_m"] == r["rmse_m"]
        assert r["mae_pct"] == pytest.approx(100 * r["mae_m"] / r["path_length_m"])
    truth_length = float(np.sum(np.linalg.norm(np.diff(_truth()[0], axis=0), axis=1)))
    exact = rows[1]  # the experience map is 0.4 x the truth: Sim(3) undoes it exactly, body axes and all
    assert exact["path_length_m"] == pytest.approx(truth_length, rel=1e-12)
    assert exact["scale"] == pytest.approx(2.5, rel=1e-12)
    assert exact["mte_m"] < 1e-9 and exact["rpe_rmse_m"] < 1e-9
    assert rows[3]["mae_m"] > 0.05 and rows[0]["mte_m"] > rows[3]["mte_m"]  # drifting VO is the worst
    assert rows[0]["time_cost_s"] == pytest.approx(120 * 2.0 / 1e3)  # vo's steps
    assert rows[1]["time_cost_s"] == pytest.approx(120 * 5.0 / 1e3)  # every stage's steps
    # The table: one line per row, each run named with its backend.
    lines = out.splitlines()
    assert "Sim(3)" in lines[1] and "MAE_m" in lines[2] and "RPE_m" in lines[2]
    assert len(lines) == 3 + 4 and lines[4].startswith("ann (ann)") and lines[6].startswith("cann (cann)")
    # TUM exports read back to the evaluated poses.
    assert sorted(p.name for p in tum.iterdir()) == sorted(
        f"{s}.{k}.tum" for s in ("ann", "cann") for k in ("groundtruth", "vo", "expmap"))
    exp = np.loadtxt(tum / "ann.expmap.tum")
    assert exp.shape == (120, 8) and exp[0, 0] == pytest.approx(1.0) and exp[1, 0] == pytest.approx(1.1)
    # The plot: a real figure with several coloured lines on it.
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 400
    drawn = img.reshape(-1, 3)[np.any(img.reshape(-1, 3) < 200, axis=1)]
    assert len(drawn) > 5000 and len(np.unique(drawn // 32, axis=0)) >= 5
    # Outputs are not overwritten without --force.
    code, _o, err = _cli("eval", run_a, "--json", out_json)
    assert code == 1 and "--json" in err and "--force" in err
    assert _cli("eval", run_a, "--json", out_json, "--export-tum", tum, "--force")[0] == 0


def test_camera_axes_matter_for_rpe_only(tmp_path: Path) -> None:
    run = _write_run(tmp_path / "run.mcap")
    auto, flu = tmp_path / "auto.json", tmp_path / "flu.json"
    assert _cli("eval", run, "--json", auto)[0] == 0
    assert _cli("eval", run, "--json", flu, "--gt-axes", "flu")[0] == 0
    a, f = json.loads(auto.read_text())[1], json.loads(flu.read_text())[1]
    assert a["rmse_m"] == f["rmse_m"] and a["mte_m"] == f["mte_m"]
    assert a["rpe_rmse_m"] < 1e-9 and f["rpe_rmse_m"] > 0.5  # a forward step read as a sideways one


def test_expmap_per_frame_poses_and_tum_groundtruth_file(tmp_path: Path) -> None:
    run = _write_run(tmp_path / "run.mcap", expmap="pose")
    ref_json, file_json, tum = tmp_path / "ref.json", tmp_path / "file.json", tmp_path / "tum"
    code, _o, err = _cli("eval", run, "--json", ref_json, "--export-tum", tum)
    assert code == 0, err
    ref_rows = json.loads(ref_json.read_text())
    assert ref_rows[1]["topic"] == "/expmap/pose"
    # The same ground truth from a TUM file (already forward-left-up, so --gt-axes flu), paired by time.
    code, _o, err = _cli("eval", run, "--gt", tum / "run.groundtruth.tum", "--gt-format", "tum", "--gt-axes", "flu",
                         "--json", file_json)
    assert code == 0, err
    file_rows = json.loads(file_json.read_text())
    for a, b in zip(ref_rows, file_rows):
        assert b["associate"] == "time" and b["matched"] == a["matched"]
        for key in ("mae_m", "rmse_m", "mte_m", "rpe_rmse_m", "scale", "path_length_m"):
            assert b[key] == pytest.approx(a[key], rel=1e-12, abs=1e-12), key


def test_kitti_groundtruth_file_matches_the_ingested_one(kitti_run: Path, kitti_dir: Path, tmp_path: Path) -> None:
    outs = {name: tmp_path / f"{name}.json" for name in ("rec", "frames", "times", "times-by-frame")}
    assert _cli("eval", kitti_run, "--json", outs["rec"])[0] == 0
    gt = kitti_dir / "poses.txt"
    code, _o, err = _cli("eval", kitti_run, "--gt", gt, "--gt-format", "kitti", "--json", outs["frames"])
    assert code == 0, err
    code, _o, err = _cli("eval", kitti_run, "--gt", gt, "--gt-format", "kitti", "--gt-times", kitti_dir / "times.txt",
                         "--json", outs["times"])
    assert code == 0, err
    code, _o, err = _cli("eval", kitti_run, "--gt", gt, "--gt-format", "kitti", "--gt-times", kitti_dir / "times.txt",
                         "--associate", "frame", "--json", outs["times-by-frame"])
    assert code == 0, err
    rows = {k: json.loads(p.read_text())[0] for k, p in outs.items()}
    assert rows["frames"]["associate"] == "frame" and rows["times"]["associate"] == "time"
    for other in ("frames", "times", "times-by-frame"):
        for key in ("matched", "mae_m", "rmse_m", "mte_m", "rpe_rmse_m", "path_length_m"):
            assert rows[other][key] == pytest.approx(rows["rec"][key], rel=1e-12), (other, key)
    # kitti07's first 160 frames: about 90 m of road (the poses' own path length); VO drifts by metres.
    xyz = np.loadtxt(gt).reshape(-1, 3, 4)[:, :, 3]
    assert rows["rec"]["path_length_m"] == pytest.approx(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum(), rel=1e-6)
    assert 0.5 < rows["rec"]["rmse_m"] < 10.0


# --- equivalence with evo ------------------------------------------------------------------------------

@pytest.fixture
def evo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> SimpleNamespace:
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))  # evo's first import writes $HOME/.evo/settings.json
    pytest.importorskip("evo", reason="evo is absent (pip install -e '.[eval]'): nothing to compare with")
    from evo.core import metrics, sync
    from evo.tools import file_interface

    return SimpleNamespace(metrics=metrics, sync=sync, file_interface=file_interface)


def _evo_numbers(evo: SimpleNamespace, gt_file: Path, est_file: Path, scale: bool) -> dict[str, float]:
    """What `evo_ape/evo_rpe tum GT EST -a [-s] --t_max_diff 0.01` compute, through evo's API."""
    m = evo.metrics
    ref = evo.file_interface.read_tum_trajectory_file(str(gt_file))
    est = evo.file_interface.read_tum_trajectory_file(str(est_file))
    ref, est = evo.sync.associate_trajectories(ref, est, max_diff=0.01)
    _r, _t, s = est.align(ref, correct_scale=scale)
    ape = m.APE(m.PoseRelation.translation_part)
    ape.process_data((ref, est))
    rpe = m.RPE(m.PoseRelation.translation_part, delta=1, delta_unit=m.Unit.frames, all_pairs=False)
    rpe.process_data((ref, est))
    return {"matched": ref.num_poses, "path_length_m": ref.path_length, "scale": s,
            "ate_rmse_m": ape.get_statistic(m.StatisticsType.rmse), "mae_m": ape.get_statistic(m.StatisticsType.mean),
            "mte_m": ape.get_statistic(m.StatisticsType.max), "rpe_rmse_m": rpe.get_statistic(m.StatisticsType.rmse)}


def _compare_with_evo(evo: SimpleNamespace, runs: list[Path], tmp_path: Path) -> float:
    worst = 0.0
    for align in ("sim3", "se3"):
        out_json, tum = tmp_path / f"{align}.json", tmp_path / f"tum-{align}"
        code, _o, err = _cli("eval", *runs, "--align", align, "--json", out_json, "--export-tum", tum)
        assert code == 0, err
        for row in json.loads(out_json.read_text()):
            stem = Path(row["recording"]).stem
            theirs = _evo_numbers(evo, tum / f"{stem}.groundtruth.tum", tum / f"{stem}.{row['trajectory']}.tum",
                                  scale=align == "sim3")
            assert row["matched"] == theirs.pop("matched")
            for key, value in theirs.items():
                assert abs(row[key] - value) <= 1e-6, (align, row["trajectory"], key, row[key], value)
                worst = max(worst, abs(row[key] - value))
    return worst


def test_ape_rpe_equal_evo_on_kitti(evo: SimpleNamespace, kitti_run: Path, tmp_path: Path) -> None:
    assert _compare_with_evo(evo, [kitti_run], tmp_path) <= 1e-6


def test_ape_rpe_equal_evo_on_an_experience_map(evo: SimpleNamespace, tmp_path: Path) -> None:
    run = _write_run(tmp_path / "noisy.mcap", expmap_noise=0.3)
    assert _compare_with_evo(evo, [run], tmp_path) <= 1e-6


def test_time_association_equals_evo(evo: SimpleNamespace) -> None:
    rng = np.random.default_rng(3)
    for n_ref, n_est in ((200, 150), (150, 200), (100, 100)):
        # Microsecond stamps: evo compares float seconds, so a difference of exactly 10 ms may fall
        # either side of its bound; we compare integer nanoseconds exactly.
        ref = np.cumsum(rng.integers(5_000, 40_000, n_ref)) * 1_000
        est = np.sort(rng.choice(np.arange(-100_000, int(ref[-1] / 1e3) + 100_000), n_est, replace=False)) * 1_000
        ours = ev.associate_by_time(ref, est, 10_000_000)
        traj = evo.sync.PoseTrajectory3D
        a = traj(positions_xyz=np.zeros((n_ref, 3)), orientations_quat_wxyz=np.tile([1.0, 0, 0, 0], (n_ref, 1)),
                 timestamps=ref / 1e9)
        b = traj(positions_xyz=np.zeros((n_est, 3)), orientations_quat_wxyz=np.tile([1.0, 0, 0, 0], (n_est, 1)),
                 timestamps=est / 1e9)
        short, long = (a, b) if n_est > n_ref else (b, a)
        s_idx, l_idx = evo.sync.matching_time_indices(short.timestamps, long.timestamps, 0.01)
        theirs = (s_idx, l_idx) if n_est > n_ref else (l_idx, s_idx)
        assert len(ours[0]) > 10
        assert list(ours[0]) == list(theirs[0]) and list(ours[1]) == list(theirs[1])


# --- bad input ------------------------------------------------------------------------------------------

def test_recording_without_trajectories_or_groundtruth(kitti_rec: Path, tmp_path: Path) -> None:
    code, _o, err = _cli("eval", kitti_rec)
    assert code == 1 and "no trajectory to evaluate" in err and "/vo/pose" in err and "/expmap/trajectory" in err
    no_gt = _write_run(tmp_path / "nogt.mcap", gt=False)
    code, _o, err = _cli("eval", no_gt)
    assert code == 1 and "/groundtruth/pose" in err and "--gt" in err
    code, _o, err = _cli("eval", tmp_path / "missing.mcap")
    assert code == 1 and "missing.mcap: no such recording" in err
    broken = _write_run(tmp_path / "broken.mcap", bad_trajectory=True)
    code, _o, err = _cli("eval", broken)
    assert code == 1 and "/expmap/trajectory" in err and "unequal" in err and "yaw 119" in err


def test_groundtruth_that_does_not_overlap_in_time(tmp_path: Path) -> None:
    run = _write_run(tmp_path / "run.mcap")
    tum = tmp_path / "tum"
    assert _cli("eval", run, "--export-tum", tum)[0] == 0
    shifted = tmp_path / "late.txt"
    rows = np.loadtxt(tum / "run.groundtruth.tum")
    rows[:, 0] += 1000.0
    np.savetxt(shifted, rows, fmt="%.9f")
    code, _o, err = _cli("eval", run, "--gt", shifted, "--gt-format", "tum")
    assert code == 1 and str(shifted) in err and "1001.000..1012.900 s" in err and "have 0 poses" in err
    # A recording whose ground truth is off by 0.55 s: frame indices still pair; times do not.
    late = _write_run(tmp_path / "late.mcap", gt_shift_ns=550_000_000)
    assert _cli("eval", late)[0] == 0
    code, _o, err = _cli("eval", late, "--associate", "time")
    assert code == 1 and "--max-diff 0.01 s" in err and "/vo/pose" in err
    assert _cli("eval", late, "--associate", "time", "--max-diff", "0.06")[0] == 0
    code, _o, err = _cli("eval", run, "--gt", shifted, "--gt-format", "tum", "--associate", "frame")
    assert code == 1 and "no frame indices" in err


@pytest.mark.parametrize("args, message", [
    (["--gt-format", "tum"], "--gt-format needs --gt FILE"),
    (["--gt", "GT"], "--gt-format tum|kitti"),
    (["--gt", "GT", "--gt-format", "tum", "--gt-times", "GT"], "--gt-times is for KITTI"),
    (["--max-diff", "0"], "--max-diff must be a positive number"),
    (["--max-diff", "nan"], "--max-diff must be a positive number"),
    (["--plot", "PLOT.jpg"], "must end in .png"),
    (["--export-tum", "GT"], "--export-tum"),
])
def test_bad_options(tmp_path: Path, args: list[str], message: str) -> None:
    run = _write_run(tmp_path / "run.mcap")
    gt = tmp_path / "gt.txt"
    gt.write_text("0 0 0 0 0 0 0 1\n")
    args = [str(gt) if a == "GT" else str(tmp_path / a) if a.startswith("PLOT") else a for a in args]
    code, _o, err = _cli("eval", run, *args)
    assert code == 1 and message in err, err
    assert not (tmp_path / "PLOT.jpg").exists()


def test_plot_without_matplotlib_says_what_to_install(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run = _write_run(tmp_path / "run.mcap")
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)  # None in sys.modules: the import fails
    code, out, err = _cli("eval", run, "--plot", tmp_path / "p.png", "--json", tmp_path / "r.json")
    assert code == 1 and "pip install -e '.[plot]'" in err
    assert out == "" and not (tmp_path / "p.png").exists() and not (tmp_path / "r.json").exists()  # refused first


def test_click_rejects_unknown_choices(tmp_path: Path) -> None:
    run = _write_run(tmp_path / "run.mcap")
    code, _o, err = _cli("eval", run, "--align", "sim2")
    assert code == 2 and "--align" in err and "sim3" in err
    code, _o, err = _cli("eval")
    assert code == 2 and "RUNS" in err


# --- loop closure scores (pipeline.evaluate 6-7) ---------------------------------------------------

LAP = 50  # frames per lap, 1 m per frame: a 50 m circle driven twice


def _two_laps() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    k = np.arange(2 * LAP)
    ang = 2 * math.pi * k / LAP
    radius = LAP / (2 * math.pi)
    xyz = np.column_stack([radius * np.sin(ang), radius * (1 - np.cos(ang)), np.zeros(len(k))])
    return k, xyz, _quats(np.array([_rot("z", a) for a in ang]))


def _two_lap_map() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nodes 0..49 made on lap 1 (frames 0..49); lap 2 re-uses nodes 0..24 at frames 50..74, then makes
    nodes 50..74 at frames 75..99. Closures: 49->0 and 24->50 (true), 10->60 (frame 10 vs 85: 25 m of
    arc apart, false); 0->20 joins frames only 20 apart (not a closure at the default gap)."""
    node_frame = np.concatenate([np.arange(LAP), np.arange(75, 100)])
    chain = [(i, i + 1) for i in range(LAP - 1)] + [(i, i + 1) for i in range(50, 74)]
    links = chain + [(49, 0), (24, 50), (10, 60), (0, 20)]
    lf, lt = (np.array(c) for c in zip(*links, strict=True))
    active = np.concatenate([np.arange(LAP), np.arange(25), np.arange(50, 75)])
    return node_frame, lf, lt, active


def test_closure_scores_closed_form() -> None:
    frames, xyz, quat = _two_laps()
    node_frame, lf, lt, active = _two_lap_map()
    s = ev.score_closures(node_frame, lf, lt, frames, active, frames, xyz, quat)
    assert (s.closures, s.false_closures) == (3, 1)
    assert s.closure_precision == pytest.approx(2 / 3)
    assert sorted(zip(s.link_from.tolist(), s.true.tolist())) == [(10, False), (24, True), (49, True)]
    # Revisit frames: lap 2 (50 m of path after lap 1, same place and heading) and frame 49 (1 m of chord
    # and 7.2 degrees from frame 0, 49 m later); the map is on a lap-1 node at frames 50..74 only.
    assert s.revisit_frames == LAP + 1
    assert s.revisit_recall == pytest.approx(25 / 51)
    # A smaller gap makes 0->20 a closure too, a false one (20 m of arc apart).
    s10 = ev.score_closures(node_frame, lf, lt, frames, active, frames, xyz, quat, gap=10)
    assert (s10.closures, s10.false_closures) == (4, 2)


def test_closure_needs_the_same_heading() -> None:
    frames, xyz, quat = _two_laps()
    node_frame, lf, lt, active = _two_lap_map()
    turned = quat.copy()
    turned[LAP:] = _quats(np.array([_rot("z", 2 * math.pi * k / LAP + math.radians(40)) for k in range(LAP, 2 * LAP)]))
    s = ev.score_closures(node_frame, lf, lt, frames, active, frames, xyz, turned)
    # 24->50 now joins poses 40 degrees apart: false; lap 2 no longer revisits lap 1 (20-degree limit):
    # only each lap's last frame revisits that lap's first (1 m, 7.2 degrees, 49 m later).
    assert (s.closures, s.false_closures) == (3, 2)
    assert np.flatnonzero(ev.revisit_mask(xyz, ev.forward_axes(turned))).tolist() == [49, 99]
    assert s.revisit_frames == 2 and s.recalled_frames == 0


def test_eval_reports_closures_from_the_final_graph(tmp_path: Path) -> None:
    from schemas import ExpmapGraph

    frames, xyz, quat = _two_laps()
    node_frame, lf, lt, active = _two_lap_map()
    n = len(frames)
    times = T0 + DT * frames
    path = tmp_path / "loops.mcap"
    with RecordingWriter(path, force=True) as out:
        out.add_channel("/groundtruth/pose", PoseInFrame)
        out.add_channel("/expmap/graph", ExpmapGraph)
        out.add_channel("/expmap/trajectory", Trajectory)
        for k in range(n):
            out.write("/groundtruth/pose", PoseInFrame(int(times[k]), "world", Pose(
                Vector3(*xyz[k]), Quaternion(*quat[k]))), k, int(times[k]))
        # An early partial snapshot with a false closure only: eval must read the last (final) graph.
        out.write("/expmap/graph", ExpmapGraph(frame=60, num_nodes=75, node_frame=tuple(node_frame.tolist()),
                                               link_from=(10,), link_to=(60,)), 60, int(times[60]))
        out.write("/expmap/graph", ExpmapGraph(frame=n - 1, num_nodes=75, final=True,
                                               node_frame=tuple(node_frame.tolist()),
                                               link_from=tuple(lf.tolist()), link_to=tuple(lt.tolist())),
                  n - 1, int(times[-1]))
        noisy = xyz + 0.01 * np.sin(np.arange(n))[:, None]
        out.write("/expmap/trajectory", Trajectory(
            frame=n - 1, timestamp=int(times[-1]), frames=tuple(frames.tolist()),
            timestamps=tuple(int(t) for t in times), x=tuple(noisy[:, 0]), y=tuple(noisy[:, 1]),
            z=tuple(noisy[:, 2]), yaw=tuple(2 * math.pi * frames / LAP), node_id=tuple(active.tolist())),
            n - 1, int(times[-1]))
    js = tmp_path / "m.json"
    code, stdout, stderr = _cli("eval", path, "--json", js)
    assert code == 0, stderr
    row = json.loads(js.read_text())[0]
    assert (row["closures"], row["false_closures"]) == (3, 1)
    assert row["closure_precision"] == pytest.approx(2 / 3) and row["revisit_recall"] == pytest.approx(25 / 51)
    assert "precision" in stdout and "recall" in stdout
    code, _o, stderr = _cli("eval", path, "--json", js, "--force", "--closure-gap", "10")
    assert code == 0, stderr
    assert json.loads(js.read_text())[0]["closures"] == 4
    pytest.importorskip("matplotlib")
    code, _o, stderr = _cli("eval", path, "--plot", tmp_path / "p.png")
    assert code == 0, stderr
    assert (tmp_path / "p.png").stat().st_size > 0


# --- the oracle bound (pipeline.evaluate 8) ------------------------------------------------------------

def test_chain_links_place_the_poses_back() -> None:
    from stages import expmap_graph as eg

    rng = np.random.default_rng(3)
    xyz = np.cumsum(rng.normal(0, 1, (40, 3)), axis=0)
    yaw = np.cumsum(rng.normal(0, 0.8, 40))
    geom = ev.chain_links(xyz, yaw)
    pose = np.array([*xyz[0], yaw[0]])
    for k in range(39):
        pose = eg.place(pose, geom[:, k])
        np.testing.assert_allclose(pose[:3], xyz[k + 1], atol=1e-9)
        assert abs(eg.wrap_angle(float(pose[3] - yaw[k + 1]))) < 1e-9


def test_link_classes_split_climbs_turns_and_level_straights() -> None:
    # 1 m steps east, then a 3 % ramp, then a 90 degree turn over 5 steps (18 degrees per metre), a spin
    # on the spot, a stop, and a 1 % grade (level: under CLIMB_GRADE) with a 2 degree drift over 1 m.
    steps = [(1.0, 0.0, 0.0, 0.0)] * 3 + [(1.0, 0.0, 0.03, 0.0)] * 2 + [(1.0, 0.0, 0.0, 18.0)] * 5
    steps += [(0.0, 0.0, 0.0, 30.0), (0.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.01, 2.0)]
    xyz, yaw = [np.zeros(3)], [0.0]
    for dx, dy, dz, turn in steps:
        c, s = math.cos(yaw[-1]), math.sin(yaw[-1])
        xyz.append(xyz[-1] + np.array([c * dx - s * dy, s * dx + c * dy, dz]))
        yaw.append(yaw[-1] + math.radians(turn))
    got = ev.link_classes(np.array(xyz), np.array(yaw))
    names = [ev.LINK_CLASSES[c] for c in got]
    assert names == ["level_straight"] * 3 + ["climbing"] * 2 + ["turning"] * 6 + ["level_straight"] * 2


def test_integrate_links_inverts_chain_links() -> None:
    rng = np.random.default_rng(5)
    xyz = np.cumsum(rng.normal(0, 1, (40, 3)), axis=0)
    yaw = np.cumsum(rng.normal(0, 0.8, 40))
    got_xyz, got_yaw = ev.integrate_links(xyz[0], yaw[0], ev.chain_links(xyz, yaw))
    np.testing.assert_allclose(got_xyz, xyz, atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (got_yaw - yaw))), 0.0, atol=1e-9)


def test_oracle_closes_every_revisit_onto_its_first_visit() -> None:
    frames, xyz, quat = _two_laps()
    later, earlier = ev.oracle_closures(frames, xyz, ev.forward_axes(quat))
    # Lap 2 lies on lap 1 (0 m); frame 49 is 1 m of chord and 7.2 degrees from frame 0, 49 frames later.
    assert later.tolist() == [49, *range(LAP, 2 * LAP)]
    assert earlier.tolist() == [0, *range(LAP)]
    # Facing the other way is no closure (lap 2 reversed: only each lap's end onto its own start).
    back = _quats(np.array([_rot("z", 2 * math.pi * k / LAP + (math.pi if k >= LAP else 0.0)) for k in frames]))
    assert ev.oracle_closures(frames, xyz, ev.forward_axes(back))[0].tolist() == [49, 99]
    # Nor is a pose closer in time than the gap: at 60 frames, only frame 99 onto frame 0 (1 m, 99 later).
    later, earlier = ev.oracle_closures(frames, xyz, ev.forward_axes(quat), gap=60)
    assert (later.tolist(), earlier.tolist()) == ([99], [0])


def _oracle_run(path: Path, turn_gain: float, stretch: float = 1.0) -> Path:
    """Two laps of the circle as ground truth; the VO at half scale turning ``turn_gain`` times the truth
    (so its laps drift apart) and reading the steps of each lap's second quarter ``stretch`` times long;
    the map is the VO."""
    frames, xyz, quat = _two_laps()
    yaw = turn_gain * 2 * math.pi * frames / LAP
    chord = np.linalg.norm(xyz[1] - xyz[0])  # each step is a chord, along the mean of its two headings
    mid = 0.5 * (yaw[:-1] + yaw[1:])
    steps = 0.5 * chord * np.column_stack([np.cos(mid), np.sin(mid), np.zeros(len(mid))])
    steps[(frames[1:] % LAP >= LAP // 4) & (frames[1:] % LAP < LAP // 2)] *= stretch
    vo = np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])
    times = T0 + DT * frames
    with RecordingWriter(path, force=True) as out:
        for topic in ("/groundtruth/pose", "/vo/pose"):
            out.add_channel(topic, PoseInFrame)
        out.add_channel("/expmap/trajectory", Trajectory)
        for k in frames:
            t = int(times[k])
            out.write("/groundtruth/pose", PoseInFrame(t, "world", Pose(Vector3(*xyz[k]), Quaternion(*quat[k]))), k, t)
            out.write("/vo/pose", PoseInFrame(t, "odom", Pose(Vector3(*vo[k]), Quaternion.from_yaw(yaw[k]))), k, t)
        out.write("/expmap/trajectory", Trajectory(
            frame=int(frames[-1]), timestamp=int(times[-1]), frames=tuple(frames.tolist()),
            timestamps=tuple(int(t) for t in times), x=tuple(vo[:, 0]), y=tuple(vo[:, 1]), z=tuple(vo[:, 2]),
            yaw=tuple(yaw.tolist()), node_id=tuple(frames.tolist())), int(frames[-1]), int(times[-1]))
    return path


def test_eval_oracle_solves_the_vo_with_ground_truth_closures(tmp_path: Path) -> None:
    js = tmp_path / "o.json"
    # A VO that is the truth at half scale: with the closures it is still the truth (Sim(3) RMSE 0).
    code, stdout, stderr = _cli("eval", _oracle_run(tmp_path / "exact.mcap", 1.0), "--oracle", "--json", js)
    assert code == 0, stderr
    o = [r for r in json.loads(js.read_text()) if r["trajectory"] == "expmap"][0]["oracle"]
    assert (o["nodes"], o["closures"]) == (2 * LAP, LAP + 1)
    assert o["rmse_m"] < 1e-3 and o["vo_rmse_m"] < 1e-6
    assert "oracle exact" in stdout and f"{LAP + 1} ground-truth closures" in stdout
    # Turning 10 % short, the VO's second lap spirals off; closing each revisit brings it back.
    code, stdout, stderr = _cli("eval", _oracle_run(tmp_path / "short.mcap", 0.9), "--oracle", "--json", js, "--force")
    assert code == 0, stderr
    rows = json.loads(js.read_text())
    vo, m = [r for r in rows if r["trajectory"] == "vo"][0], [r for r in rows if r["trajectory"] == "expmap"][0]
    o = m["oracle"]
    assert o["vo_rmse_m"] == pytest.approx(vo["rmse_m"]) and o["map_rmse_m"] == pytest.approx(m["rmse_m"])
    assert vo["rmse_m"] > 1.0 and o["rmse_m"] < 0.25 * vo["rmse_m"]
    # Its lengths are right, so the variant with the ground truth's lengths changes little.
    assert o["gt_length_rmse_m"] == pytest.approx(o["rmse_m"], rel=0.25)
    code, stdout, stderr = _cli("eval", _oracle_run(tmp_path / "long.mcap", 1.0, 1.4), "--oracle", "--json", js,
                                "--force")
    assert code == 0, stderr
    o = [r for r in json.loads(js.read_text()) if r["trajectory"] == "expmap"][0]["oracle"]
    # Turning right but reading a quarter of each lap 40 % long, the closures cannot make that quarter
    # short again: the ground truth's lengths make the oracle exact, its turns change nothing.
    assert o["rmse_m"] > 0.2 and o["gt_length_rmse_m"] < 1e-6
    assert o["gt_turn_rmse_m"] == pytest.approx(o["rmse_m"], rel=1e-6)
    assert "with the ground truth's link lengths" in stdout
    # Every link of the circle turns (7.2 degrees per 1 m step), so the turning class alone is exact, and
    # the classes with no link leave the oracle as it is.
    by = o["gt_length_by_class"]
    assert set(by) == {"climbing", "turning", "level_straight"}
    assert by["turning"]["share"] == 1.0 and by["turning"]["rmse_m"] < 1e-6
    for name in ("climbing", "level_straight"):
        assert by[name]["share"] == 0.0 and by[name]["rmse_m"] == pytest.approx(o["rmse_m"], rel=1e-6)
    assert "turning (100% of links) 0.000 m" in stdout
    # Without the flag nothing is solved; without revisits the oracle is the VO itself.
    code, stdout, _e = _cli("eval", tmp_path / "short.mcap")
    assert code == 0 and "oracle short" not in stdout
    code, stdout, stderr = _cli("eval", _write_run(tmp_path / "once.mcap"), "--oracle", "--json", js, "--force")
    assert code == 0, stderr
    rows = json.loads(js.read_text())
    o = [r for r in rows if r["trajectory"] == "expmap"][0]["oracle"]
    assert o["closures"] == 0 and o["rmse_m"] == pytest.approx(o["vo_rmse_m"], rel=1e-6)
