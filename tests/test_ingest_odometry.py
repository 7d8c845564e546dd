"""Imported odometry (``pipeline ingest --odometry``): round trips through NeuroSLAM's dead reckoning on real
ground truth, association with image times, the cells running on it, and clear refusals of bad files."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import TumData
from helpers import channel_payloads, write_folder

from pipeline import codec, config
from pipeline.cli import main
from pipeline.errors import PipelineError
from pipeline.ingest import IngestOptions, ingest
from pipeline.recording import Recording
from pipeline.runner import run_stages
from pipeline.rotations import matrix_to_quat as quaternion_from_matrix
from schemas import GcState, HdcState, PoseInFrame, VoOdometry


def _cli(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(main, list(args))
    return r.exit_code, r.stdout, r.stderr


def _read(path: Path, topic: str, cls: type) -> list:
    rec = Recording(path)
    dec = rec.decoder(topic)
    return [codec.from_proto(cls, dec(m.data)) for m in rec.messages([topic])]


def _odometry(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(frames, times, trans_v, yaw_rot_v_rad, height_v) of /vo/odometry."""
    msgs = _read(path, "/vo/odometry", VoOdometry)
    return (np.array([m.frame for m in msgs]), np.array([m.timestamp for m in msgs]),
            np.array([m.trans_v for m in msgs]), np.array([m.yaw_rot_v_rad for m in msgs]),
            np.array([m.height_v for m in msgs]))


def _dead_reckon(trans: np.ndarray, dyaw: np.ndarray, dz: np.ndarray) -> np.ndarray:
    """stages/vo.py's loop, written out: yaw += dyaw; x += v cos(yaw); y += v sin(yaw); z += dz."""
    x = y = z = yaw = 0.0
    out = []
    for v, w, h in zip(trans, dyaw, dz):
        yaw += w
        x += v * math.cos(yaw)
        y += v * math.sin(yaw)
        z += h
        out.append((x, y, z, yaw))
    return np.array(out)


def _kitti_planar(poses: Path) -> tuple[np.ndarray, np.ndarray]:
    """GT planar positions (ground x-z plane as (z, -x), up -y) relative to frame 0, and the heading of the
    camera's z axis, unwrapped, relative to frame 0. Frame 0 of kitti07 is the identity."""
    m = np.loadtxt(poses).reshape(-1, 3, 4)
    xyz = np.stack([m[:, 2, 3], -m[:, 0, 3], -m[:, 1, 3]], axis=1)
    heading = np.unwrap(np.arctan2(-m[:, 0, 2], m[:, 2, 2]))
    return xyz - xyz[0], heading - heading[0]


# --- synthetic trajectories (no /work/shared needed) -------------------------------------------------

def _arc(n: int = 60, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A car-like drive: 2 m/s with a turn rate that changes sign, climbing 1 cm per step; (t, xyz, heading)."""
    t = np.arange(n) * dt
    rate = 0.25 * np.sin(t)  # rad/s
    heading = 0.3 + np.concatenate([[0.0], np.cumsum(rate[1:] * dt)])
    step = 2.0 * dt
    xyz = np.zeros((n, 3))
    xyz[0] = (5.0, -3.0, 1.0)
    for i in range(1, n):
        xyz[i] = xyz[i - 1] + (step * math.cos(heading[i]), step * math.sin(heading[i]), 0.01)
    return t, xyz, heading


def _write_tum(path: Path, t: np.ndarray, xyz: np.ndarray, heading: np.ndarray) -> Path:
    """Robot-axis poses (z up, x forward) rotated by ``heading`` about z."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for ti, p, h in zip(t.tolist(), xyz.tolist(), heading.tolist()):
        lines.append(f"{ti:.6f} {p[0]!r} {p[1]!r} {p[2]!r} 0 0 {math.sin(h / 2)!r} {math.cos(h / 2)!r}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _write_kitti(path: Path, xyz: np.ndarray, heading: np.ndarray) -> Path:
    """The same poses in KITTI's camera convention: planar (X, Y, Z) = (z, -x, -y), heading about -y."""
    lines = []
    for p, h in zip(xyz.tolist(), heading.tolist()):
        c, s = math.cos(h), math.sin(h)
        m = np.array([[c, 0, -s, -p[1]], [0, 1, 0, -p[2]], [s, 0, c, p[0]]])
        lines.append(" ".join(repr(float(v)) for v in m.ravel()))
    path.write_text("\n".join(lines) + "\n")
    return path


def _write_csv_poses(path: Path, t: np.ndarray, xyz: np.ndarray, heading: np.ndarray) -> Path:
    rows = ["t,x,y,z,yaw"] + [f"{ti:.6f},{p[0]!r},{p[1]!r},{p[2]!r},{h!r}"
                              for ti, p, h in zip(t.tolist(), xyz.tolist(), heading.tolist())]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_csv_increments_round_trip_exactly(tmp_path: Path) -> None:
    rows = [("0.5", 0.3, 0.2, 0.1), ("0.6", 0.5, 0.01, 0.0), ("0.7", 0.5, -0.03, 0.02), ("0.8", -0.2, 0.0, 0.0),
            ("0.9", 0.0, 0.4, -0.01), ("1.05", 0.7, -0.2, 0.0)]
    src = tmp_path / "wheel.csv"
    src.write_text("# wheel odometry\nt, trans, dyaw, dz\n" + "".join(f"{t},{a},{b},{c}\n" for t, a, b, c in rows))
    out = tmp_path / "o.mcap"
    res = ingest(None, out, IngestOptions(odometry=src, odometry_format="csv", odometry_scale=2.0), command="t")
    assert res.frames == res.odometry_frames == 6 and res.warnings == []
    frames, times, trans, dyaw, dz = _odometry(out)
    assert frames.tolist() == list(range(6))
    assert times.tolist() == [500_000_000, 600_000_000, 700_000_000, 800_000_000, 900_000_000, 1_050_000_000]
    # Frame 0 is the origin: the first row's increments happened before the recording.
    assert (trans[0], dyaw[0], dz[0]) == (0.0, 0.0, 0.0)
    want = np.array([r[1:] for r in rows[1:]])
    np.testing.assert_allclose(trans[1:], 2.0 * want[:, 0], atol=1e-12)  # backwards stays negative
    np.testing.assert_allclose(dyaw[1:], want[:, 1], atol=1e-12)
    np.testing.assert_allclose(dz[1:], 2.0 * want[:, 2], atol=1e-12)
    # /vo/pose is the dead reckoning of /vo/odometry, as the vo stage writes it.
    poses = _read(out, "/vo/pose", PoseInFrame)
    got = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in poses])
    np.testing.assert_allclose(got, _dead_reckon(trans, dyaw, dz)[:, :3], atol=1e-12)
    assert {p.frame_id for p in poses} == {"odom"}
    rec = Recording(out)
    meta = rec.channels["/vo/odometry"].metadata
    assert meta == {"source": "import", "file": str(src), "format": "csv", "axes": "", "yaw": "heading",
                    "scale": "2.0"}
    assert rec.channels["/vo/pose"].metadata == meta
    source = rec.metadata["pipeline.source"]
    assert source["kind"] == "odometry" and source["frames"] == "6" and source["odometry_frames"] == "6"
    assert source["time_source"] == "odometry file wheel.csv" and "/camera/image" not in rec.channels


@pytest.mark.parametrize("yaw", ["heading", "motion"])
def test_tum_kitti_and_csv_of_one_trajectory_agree(tmp_path: Path, yaw: str) -> None:
    t, xyz, heading = _arc()
    files = {"tum": _write_tum(tmp_path / "a.txt", t, xyz, heading),
             "kitti": _write_kitti(tmp_path / "b.txt", xyz, heading),
             "csv": _write_csv_poses(tmp_path / "c.csv", t, xyz, heading)}
    (tmp_path / "times.txt").write_text("".join(f"{ti:.6f}\n" for ti in t))
    results = {}
    for fmt, path in files.items():
        out = tmp_path / f"{fmt}.mcap"
        ingest(None, out, IngestOptions(odometry=path, odometry_format=fmt, odometry_yaw=yaw, odometry_scale=0.5,
                                        times=tmp_path / "times.txt" if fmt == "kitti" else None))
        results[fmt] = _odometry(out)
    for fmt in ("kitti", "csv"):
        for a, b in zip(results["tum"], results[fmt]):
            np.testing.assert_allclose(a, b, atol=1e-12, err_msg=fmt)
    _frames, _times, trans, dyaw, dz = results["tum"]
    # The drive moves along its heading, so both yaw modes reproduce the path (scaled, in frame 0's axes).
    track = _dead_reckon(trans, dyaw, dz)
    c, s = math.cos(heading[0]), math.sin(heading[0])
    rel = xyz - xyz[0]
    want = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1) * 0.5
    np.testing.assert_allclose(track[:, :3], want, atol=1e-9)
    np.testing.assert_allclose(track[:, 3], heading - heading[0], atol=1e-12)


def test_motion_mode_follows_travel_and_heading_mode_the_body(tmp_path: Path) -> None:
    """A body that crabs sideways at 30 degrees to its heading: motion mode still retraces the path."""
    t = np.arange(40) * 0.1
    heading = 0.02 * np.arange(40)
    travel = heading + math.radians(30)
    xyz = np.zeros((40, 3))
    for i in range(1, 40):
        xyz[i] = xyz[i - 1] + (0.3 * math.cos(travel[i]), 0.3 * math.sin(travel[i]), 0.0)
    src = _write_tum(tmp_path / "crab.txt", t, xyz, heading)
    tracks = {}
    for yaw in ("heading", "motion"):
        out = tmp_path / f"{yaw}.mcap"
        ingest(None, out, IngestOptions(odometry=src, odometry_format="tum", odometry_yaw=yaw))
        _f, _t, trans, dyaw, dz = _odometry(out)
        tracks[yaw] = _dead_reckon(trans, dyaw, dz)
        np.testing.assert_allclose(trans[1:], 0.3, atol=1e-12)
    np.testing.assert_allclose(tracks["heading"][:, 3], heading, atol=1e-12)  # the body's orientation
    np.testing.assert_allclose(tracks["motion"][:, :2], xyz[:, :2], atol=1e-9)  # the path itself
    assert np.abs(tracks["heading"][-1, :2] - xyz[-1, :2]).max() > 1.0


def test_association_with_image_times(tmp_path: Path) -> None:
    write_folder(tmp_path / "imgs", [f"im{i}.png" for i in range(6)], shape=(60, 80))
    # 100 Hz odometry offset by 3 ms, so every image (0.0 .. 0.5 s at --fps 10) falls between two poses:
    # straight at 2 m/s along x while the body turns at 0.3 rad/s, both linear in time.
    t = -0.047 + 0.01 * np.arange(62)
    xyz = np.stack([2.0 * t, np.zeros_like(t), 0.1 * t], axis=1)
    src = _write_tum(tmp_path / "odo.txt", t, xyz, 0.3 * t)
    out = tmp_path / "o.mcap"
    res = ingest(tmp_path / "imgs", out, IngestOptions(fps=10, odometry=src, odometry_format="tum",
                                                       odometry_scale=3.0))
    assert res.frames == res.odometry_frames == 6 and res.warnings == []
    frames, times, trans, dyaw, dz = _odometry(out)
    assert frames.tolist() == list(range(6))
    assert times.tolist() == [m.log_time for m in Recording(out).messages(["/camera/image"])]
    np.testing.assert_allclose(trans[1:], 3.0 * 2.0 * 0.1, atol=1e-9)
    np.testing.assert_allclose(dyaw[1:], 0.3 * 0.1, atol=1e-9)
    np.testing.assert_allclose(dz[1:], 3.0 * 0.1 * 0.1, atol=1e-9)
    assert Recording(out).metadata["pipeline.source"]["kind"] == "image_folder"

    # Partial overlap: images before the odometry starts carry no odometry, and the CLI says so.
    late = _write_tum(tmp_path / "late.txt", t[30:], xyz[30:], 0.3 * t[30:])
    code, stdout, err = _cli("ingest", str(tmp_path / "imgs"), "--fps", "10", "--odometry", str(late),
                             "--odometry-format", "tum", "-o", str(tmp_path / "p.mcap"))
    assert code == 0, err
    assert "6 frames 80x60, odometry at 3" in stdout
    assert re.search(r"warning: .*late\.txt covers 0\.253000 \.\. 0\.563000 s: 3 of 6 images fall outside", err)
    assert _odometry(tmp_path / "p.mcap")[0].tolist() == [3, 4, 5]

    # No overlap at all: refused, naming both time ranges.
    far = _write_tum(tmp_path / "far.txt", t + 100.0, xyz, t)
    with pytest.raises(PipelineError, match=r"far\.txt covers 99\.953000 \.\. 100\.563000 s but the images "
                                            r"cover 0\.000000 \.\. 0\.500000 s \(--fps 10\)"):
        ingest(tmp_path / "imgs", tmp_path / "q.mcap", IngestOptions(fps=10, odometry=far, odometry_format="tum"))
    assert not (tmp_path / "q.mcap").exists() and not (tmp_path / "q.mcap.partial").exists()


def test_hdcn_and_gcn_run_on_imported_odometry(tmp_path: Path) -> None:
    from stages.gcn import GcnStage
    from stages.hdcn import HdcnStage

    t, xyz, heading = _arc(80)
    rec_path = tmp_path / "odo.mcap"
    ingest(None, rec_path, IngestOptions(odometry=_write_tum(tmp_path / "a.txt", t, xyz, heading),
                                         odometry_format="tum"))
    out = tmp_path / "cells.mcap"
    staged = [(HdcnStage, config.build_params(HdcnStage.Params, "hdcn", {})),
              (GcnStage, config.build_params(GcnStage.Params, "gcn", {"heading": "vo"}))]
    result = run_stages(Recording(rec_path), out, staged, command="test")
    assert result.frames == 80
    _f, _t, trans, dyaw, dz = _odometry(rec_path)
    track = _dead_reckon(trans, dyaw, dz)
    hd = _read(out, "/hdcn/state", HdcState)
    gc = _read(out, "/gcn/state", GcState)
    assert [s.frame for s in hd] == [s.frame for s in gc] == list(range(80))
    wrap = np.angle(np.exp(1j * track[:, 3]))
    np.testing.assert_allclose([s.yaw_input_rad for s in hd], wrap, atol=1e-9)
    cells = np.mod(track[:, 0] * 2 * np.pi / 36 + np.pi, 2 * np.pi) - np.pi
    got = np.angle(np.exp(1j * 2 * np.pi / 36 * np.array([s.input_x_cells for s in gc])))
    np.testing.assert_allclose(np.angle(np.exp(1j * (got - cells))), 0.0, atol=1e-6)
    # The imported channels are copied byte for byte into the run.
    assert channel_payloads(out)["/vo/odometry"] == channel_payloads(rec_path)["/vo/odometry"]


def test_import_is_deterministic(tmp_path: Path) -> None:
    t, xyz, heading = _arc()
    src = _write_tum(tmp_path / "a.txt", t, xyz, heading)
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    ingest(None, a, IngestOptions(odometry=src, odometry_format="tum"), command="one")
    ingest(None, b, IngestOptions(odometry=src, odometry_format="tum"), command="two")
    assert channel_payloads(a) == channel_payloads(b)
    assert Recording(a).metadata["pipeline.source"] == Recording(b).metadata["pipeline.source"]


def test_speed_and_axes_warnings(tmp_path: Path) -> None:
    t, xyz, heading = _arc()
    src = _write_tum(tmp_path / "a.txt", t, xyz, heading)
    code, _o, err = _cli("ingest", "--odometry", str(src), "--odometry-format", "tum", "--odometry-scale", "20",
                         "-o", str(tmp_path / "fast.mcap"))
    assert code == 0 and re.search(r"fastest frame moves 4 cells \(0\.70 rad .* smaller --odometry-scale", err), err
    # A body whose x axis points sideways to its travel (its forward axis is y): robot axes do not fit.
    side = _write_tum(tmp_path / "side.txt", t, xyz, heading + math.pi / 2)
    code, _o, err = _cli("ingest", "--odometry", str(side), "--odometry-format", "tum", "-o", str(tmp_path / "s.mcap"))
    assert code == 0, err
    assert re.search(r"moves mostly sideways to its heading \(0% .* --odometry-axes robot right", err), err
    code, _o, err = _cli("ingest", "--odometry", str(src), "--odometry-format", "tum", "-o", str(tmp_path / "a.mcap"))
    assert code == 0 and err == "", err


# --- refusals --------------------------------------------------------------------------------------

def _refused(tmp_path: Path, text: str, fmt: str, pattern: str, **extra: object) -> None:
    src = tmp_path / f"odo.{'csv' if fmt == 'csv' else 'txt'}"
    src.write_text(text)
    out = tmp_path / "o.mcap"
    with pytest.raises(PipelineError, match=pattern):
        ingest(None, out, IngestOptions(odometry=src, odometry_format=fmt, **extra))  # type: ignore[arg-type]
    assert not out.exists() and not (tmp_path / "o.mcap.partial").exists()


GOOD_TUM = "0.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 1\n"


@pytest.mark.parametrize("fmt,text,pattern", [
    ("tum", GOOD_TUM + "0.2 1 0 0 0 0 1\n", r"odo\.txt:3: a TUM odometry line has 8 values \(t x y z qx qy qz qw\), "
                                           r"this one has 7"),
    ("tum", "# header\n" + GOOD_TUM + "0.2 1 0 0 0 abc 0 1\n", r"odo\.txt:4: 'abc' is not a number \(column qy\)"),
    ("tum", GOOD_TUM + "0.1 2 0 0 0 0 0 1\n", r"odo\.txt:3: time 0\.1 s does not come after 0\.1 s \(line 2\)"),
    ("tum", GOOD_TUM + "x 2 0 0 0 0 0 1\n", r"odo\.txt:3: 'x' is not a time in seconds"),
    ("tum", GOOD_TUM + "0.2 2 0 0 0 0 0 0\n", r"odo\.txt:3: the quaternion is zero"),
    ("tum", GOOD_TUM + "0.2 2 0 0 0 nan 0 1\n", r"odo\.txt:3: 'nan' is not a finite number \(column qy\)"),
    ("tum", "# nothing\n", r"odo\.txt: no poses in the file"),
    ("kitti", "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0\n", r"odo\.txt:2: a KITTI odometry line has 12 values"),
    ("csv", "time,x,y\n0,0,0\n", r"odo\.csv:1: a csv odometry file starts with the header 't,x,y,z,yaw' \(poses\) "
                                 r"or 't,trans,dyaw,dz' \(increments\), got 'time,x,y'"),
    ("csv", "t,x,y,z,yaw\n0,0,0,0,0\n0.1,1,0,0\n", r"odo\.csv:3: a csv odometry line has 5 values"),
    ("tum", GOOD_TUM, r"unknown odometry format 'nope' \(formats: tum, kitti, csv\)"),
])
def test_bad_odometry_files_name_file_and_line(tmp_path: Path, fmt: str, text: str, pattern: str) -> None:
    if "nope" in pattern:
        fmt = "nope"
    _refused(tmp_path, text, fmt, pattern)


def test_kitti_odometry_needs_times(tmp_path: Path) -> None:
    text = "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 1\n"
    _refused(tmp_path, text, "kitti", r"KITTI poses have no times: pass --times FILE .* or --fps RATE")
    (tmp_path / "times.txt").write_text("0.0\n0.1\n0.2\n")
    _refused(tmp_path, text, "kitti", r"odo\.txt has 2 poses but times file times\.txt gives 3 times",
             times=tmp_path / "times.txt")
    (tmp_path / "odo.txt").write_text(text)
    res = ingest(None, tmp_path / "f.mcap", IngestOptions(odometry=tmp_path / "odo.txt", odometry_format="kitti",
                                                          fps=4.0))
    assert res.frames == 2
    frames, times, trans, _dyaw, dz = _odometry(tmp_path / "f.mcap")
    assert times.tolist() == [0, 250_000_000] and trans.tolist() == [0.0, 1.0] and dz.tolist() == [0.0, 0.0]


def test_bad_options(tmp_path: Path) -> None:
    (tmp_path / "odo.txt").write_text(GOOD_TUM)
    _refused(tmp_path, GOOD_TUM, "tum", r"--odometry-scale must be a positive number of cells per metre, got 0",
             odometry_scale=0.0)
    _refused(tmp_path, GOOD_TUM, "tum", r"tum odometry carries its own times; --times and --fps are for images",
             fps=10.0)
    _refused(tmp_path, "t,x,y,z,yaw\n0,0,0,0,0\n", "csv", r"--odometry-axes does not apply to csv",
             odometry_axes="robot")
    with pytest.raises(PipelineError, match=r"--odometry needs --odometry-format tum, kitti, csv"):
        ingest(None, tmp_path / "o.mcap", IngestOptions(odometry=tmp_path / "odo.txt"))
    code, _o, err = _cli("ingest", "-o", str(tmp_path / "o.mcap"))
    assert code == 1 and "nothing to ingest: give a SOURCE" in err and "--odometry FILE" in err, err
    code, _o, err = _cli("ingest", "--odometry", str(tmp_path / "odo.txt"), "--odometry-format", "nope")
    assert code == 2 and "'nope' is not one of 'tum', 'kitti', 'csv'" in err, err
    code, _o, err = _cli("ingest", "--odometry", str(tmp_path / "missing.txt"), "--odometry-format", "tum",
                         "-o", str(tmp_path / "o.mcap"))
    assert code == 1 and "missing.txt: cannot read odometry" in err, err


def test_kitti_odometry_with_images_needs_one_pose_per_image(tmp_path: Path) -> None:
    write_folder(tmp_path / "imgs", [f"im{i}.png" for i in range(3)], shape=(60, 80))
    (tmp_path / "odo.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 1\n")
    with pytest.raises(PipelineError, match=r"odo\.txt has 2 poses but .*imgs has 3 images; KITTI odometry needs "
                                            r"one pose per image"):
        ingest(tmp_path / "imgs", tmp_path / "o.mcap", IngestOptions(fps=5, odometry=tmp_path / "odo.txt",
                                                                     odometry_format="kitti"))


# --- real ground truth ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def kitti_odometry(kitti_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """kitti07's ground truth imported as odometry without images, in both yaw modes, 0.5 cells per metre."""
    base = tmp_path_factory.mktemp("kitti_odo")
    out = {}
    for yaw in ("heading", "motion"):
        out[yaw] = base / f"{yaw}.mcap"
        ingest(None, out[yaw], IngestOptions(odometry=kitti_dir / "poses.txt", odometry_format="kitti",
                                             times=kitti_dir / "times.txt", odometry_yaw=yaw, odometry_scale=0.5,
                                             gt=kitti_dir / "poses.txt", gt_format="kitti"), command="test")
    return out


def test_kitti_ground_truth_round_trip(kitti_dir: Path, kitti_odometry: dict[str, Path]) -> None:
    gt_xyz, gt_heading = _kitti_planar(kitti_dir / "poses.txt")
    path_m = float(np.hypot(*np.diff(gt_xyz[:, :2], axis=0).T).sum())
    times = [round(float(t) * 1e9) for t in (kitti_dir / "times.txt").read_text().split()]
    for yaw, rec_path in kitti_odometry.items():
        frames, stamps, trans, dyaw, dz = _odometry(rec_path)
        assert frames.tolist() == list(range(160)) and stamps.tolist() == times
        track = _dead_reckon(trans, dyaw, dz)
        np.testing.assert_allclose(track[:, 2], 0.5 * gt_xyz[:, 2], atol=1e-9)  # height: -y, scaled
        if yaw == "motion":
            # Dead reckoning along the direction of travel retraces the ground-truth path, scaled.
            np.testing.assert_allclose(track[:, :2], 0.5 * gt_xyz[:, :2], atol=1e-6)
            assert abs(trans.sum() - 0.5 * path_m) < 1e-6
        else:
            # Heading mode turns with the camera: its heading exactly, the path within the camera's sideways
            # drift (1.1 m at most over the 90.6 m drive).
            np.testing.assert_allclose(track[:, 3], gt_heading, atol=1e-9)
            err = np.hypot(*(track[:, :2] - 0.5 * gt_xyz[:, :2]).T).max() / 0.5
            assert 0.1 < err < 0.02 * path_m
        assert len(_read(rec_path, "/groundtruth/pose", PoseInFrame)) == 160
    # The left turn around frame 40 (-86 deg in the README's clockwise convention) is a positive yaw here.
    if kitti_dir.name == "kitti07_f160":  # the real drive (a synthetic stand-in turns differently)
        assert math.degrees(gt_heading[50]) == pytest.approx(95.9, abs=0.1)


def test_kitti_with_images_matches_the_odometry_only_import(kitti_dir: Path, kitti_odometry: dict[str, Path],
                                                           tmp_path: Path) -> None:
    out = tmp_path / "img.mcap"
    res = ingest(kitti_dir / "image_0_480x270", out, IngestOptions(
        times=kitti_dir / "times.txt", odometry=kitti_dir / "poses.txt", odometry_format="kitti",
        odometry_scale=0.5), command="test")
    assert res.frames == res.odometry_frames == 160
    ours, theirs = channel_payloads(out), channel_payloads(kitti_odometry["heading"])
    assert ours["/vo/odometry"] == theirs["/vo/odometry"] and ours["/vo/pose"] == theirs["/vo/pose"]
    assert Recording(out).metadata["pipeline.source"]["odometry_time_source"] == "one pose per image"


def test_kitti_ground_truth_as_tum_and_csv(kitti_dir: Path, kitti_odometry: dict[str, Path], tmp_path: Path) -> None:
    m = np.loadtxt(kitti_dir / "poses.txt").reshape(-1, 3, 4)
    times = (kitti_dir / "times.txt").read_text().split()
    tum = tmp_path / "kitti.tum"
    tum.write_text("".join(f"{t} {' '.join(repr(float(v)) for v in r[:, 3])} "
                           f"{' '.join(repr(float(v)) for v in quaternion_from_matrix(r[:, :3]))}\n"
                           for t, r in zip(times, m)))
    xyz, heading = _kitti_planar(kitti_dir / "poses.txt")
    csv = tmp_path / "kitti.csv"
    csv.write_text("t,x,y,z,yaw\n" + "".join(f"{t},{p[0]!r},{p[1]!r},{p[2]!r},{h!r}\n"
                                             for t, p, h in zip(times, xyz.tolist(), heading.tolist())))
    ref = _odometry(kitti_odometry["heading"])
    for path, fmt, axes, tol in ((tum, "tum", "camera", 1e-6), (csv, "csv", None, 1e-12)):
        out = tmp_path / f"{fmt}.mcap"
        ingest(None, out, IngestOptions(odometry=path, odometry_format=fmt, odometry_axes=axes, odometry_scale=0.5))
        got = _odometry(out)
        assert got[0].tolist() == ref[0].tolist() and got[1].tolist() == ref[1].tolist()
        for a, b in zip(got[2:], ref[2:]):
            np.testing.assert_allclose(a, b, atol=tol, err_msg=fmt)


def test_kitti_odometry_drives_the_learned_head_direction_cells(kitti_odometry: dict[str, Path],
                                                                tmp_path: Path) -> None:
    from stages.gcn import GcnStage
    from stages.hdcn import HdcnStage

    out = tmp_path / "cells.mcap"
    staged = [(HdcnStage, config.build_params(HdcnStage.Params, "hdcn", {})),
              (GcnStage, config.build_params(GcnStage.Params, "gcn", {}))]
    assert run_stages(Recording(kitti_odometry["heading"]), out, staged, command="test").frames == 160
    hd = _read(out, "/hdcn/state", HdcState)
    err = np.degrees(np.abs(np.angle(np.exp(1j * np.array([s.yaw_rad - s.yaw_input_rad for s in hd])))))
    # The learned ring lags the car's turns (up to 26 deg mid-turn) but follows the ground-truth heading.
    assert np.median(err) < 10.0 and err.max() < 40.0
    assert len(_read(out, "/gcn/state", GcState)) == 160


def _tum_heading(q: np.ndarray) -> np.ndarray:
    """Heading of the camera's optical axis in TUM's z-up world: rotate (0, 0, 1) by q (x, y, z, w)."""
    v = np.array([0.0, 0.0, 1.0])
    u, w = q[:, :3], q[:, 3:]
    t = 2 * np.cross(u, v)
    f = v + w * t + np.cross(u, t)
    return np.unwrap(np.arctan2(f[:, 1], f[:, 0]))


def test_tum_ground_truth_without_images(tum: TumData, tmp_path: Path) -> None:
    out = tmp_path / "tum.mcap"
    code, stdout, err = _cli("ingest", "--odometry", str(tum.dir / "groundtruth.txt"), "--odometry-format", "tum",
                             "--odometry-axes", "zup-camera", "-o", str(out))
    assert code == 0, err
    assert f"{tum.gt_poses} frames of odometry" in stdout and "(no images)" in stdout
    gt = np.loadtxt(tum.dir / "groundtruth.txt")
    frames, stamps, trans, dyaw, dz = _odometry(out)
    assert frames.tolist() == list(range(tum.gt_poses))
    assert stamps.tolist() == [round(t * 1e4) * 100_000 for t in gt[:, 0]]
    track = _dead_reckon(trans, dyaw, dz)
    q = gt[:, 4:8] / np.linalg.norm(gt[:, 4:8], axis=1, keepdims=True)
    heading = _tum_heading(q)
    np.testing.assert_allclose(track[:, 3], heading - heading[0], atol=1e-9)
    np.testing.assert_allclose(track[:, 2], gt[:, 3] - gt[0, 3], atol=1e-9)
    assert Recording(out).channels["/vo/odometry"].metadata["axes"] == "zup-camera"


def test_tum_ground_truth_at_image_times(tum: TumData, tmp_path: Path) -> None:
    out = tmp_path / "tum.mcap"
    res = ingest(tum.dir / "gray", out, IngestOptions(odometry=tum.dir / "groundtruth.txt", odometry_format="tum",
                                                      odometry_axes="zup-camera", gt=tum.dir / "groundtruth.txt",
                                                      gt_format="tum"))
    assert res.frames == res.odometry_frames == res.gt_frames == tum.frames
    ref = np.loadtxt(tum.dir / "groundtruth_at_images.txt")  # linear position, slerp orientation, 6 digits
    frames, stamps, trans, dyaw, dz = _odometry(out)
    assert frames.tolist() == list(range(tum.frames))
    assert stamps.tolist() == [round(t * 1e6) * 1000 for t in ref[:, 0]]
    track = _dead_reckon(trans, dyaw, dz)
    np.testing.assert_allclose(track[:, 2], ref[:, 3] - ref[0, 3], atol=2e-6)
    heading = _tum_heading(ref[:, 4:8] / np.linalg.norm(ref[:, 4:8], axis=1, keepdims=True))
    # Linear heading between 100 Hz poses vs slerp: within 0.03 deg over pans of 125 deg.
    np.testing.assert_allclose(track[:, 3], heading - heading[0], atol=1e-3)
    assert np.ptp(track[:, 3]) > math.radians(tum.min_pan_deg)
    source = Recording(out).metadata["pipeline.source"]
    assert source["odometry_frames"] == str(tum.frames) and source["odometry_format"] == "tum"
