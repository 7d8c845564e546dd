"""inspect and export: what a user reads off a recording."""

from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path

import numpy as np
from click.testing import CliRunner

from pipeline.cli import main


def _cli(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(main, list(args))
    return r.exit_code, r.stdout, r.stderr


def test_help_lists_commands() -> None:
    code, out, _ = _cli("--help")
    assert code == 0
    for cmd in ("ingest", "run", "replay", "inspect", "export", "presets"):
        assert re.search(rf"^\s+{cmd}\s", out, re.M), cmd


def test_inspect_shows_channels_stages_provenance(kitti_run: Path, kitti_dir: Path) -> None:
    code, out, err = _cli("inspect", str(kitti_run))
    assert code == 0, err
    last = float((kitti_dir / "times.txt").read_text().split()[-1])  # 16.533760 s on kitti07_f160
    assert re.search(rf"/vo/odometry\s+pipeline\.VoOdometry\s+160 msgs\s+0\.000000 \.\. {last:.6f} s", out), out
    assert "complete" in out.splitlines()[0] and "(inherited)" in out
    assert "vo v3" in out and "fov_deg = 75.0" in out
    for section in ("run:", "parent:", "source:", "attachments:", "config.json"):
        assert section in out


def test_export_csv(kitti_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "odo.csv"
    code, _o, err = _cli("export", str(kitti_run), "--topic", "/vo/odometry", "-o", str(out))
    assert code == 0, err
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 160
    header = next(csv.reader(out.open()))
    assert header[:2] == ["frame", "time"] and "trans_v" in header and "yaw_rot_v_rad" in header
    assert rows[0]["trans_v"] == "0.025"  # NeuroSLAM's first step: the zero-profile match is rejected
    assert math.isclose(float(rows[10]["time"]), float(rows[10]["timestamp"]))
    code, _o, err = _cli("export", str(kitti_run), "--topic", "/vo/pose")
    assert code == 0
    pose_rows = list(csv.DictReader(io.StringIO(_o)))
    assert "pose.position.x" in pose_rows[0] and "pose.orientation.w" in pose_rows[0]


def test_export_arrays_flag_and_tum(kitti_run: Path, tmp_path: Path) -> None:
    code, out, _ = _cli("export", str(kitti_run), "--topic", "/camera/image")
    assert "data" not in next(csv.reader(io.StringIO(out)))
    code, out, _ = _cli("export", str(kitti_run), "--topic", "/camera/image", "--arrays")
    assert "data.bytes" in next(csv.reader(io.StringIO(out)))
    tum = tmp_path / "vo.tum"
    code, _o, err = _cli("export", str(kitti_run), "--topic", "/vo/pose", "--format", "tum", "-o", str(tum))
    assert code == 0, err
    arr = np.loadtxt(tum)
    assert arr.shape == (160, 8)
    np.testing.assert_allclose(np.linalg.norm(arr[:, 4:], axis=1), 1.0, atol=1e-12)
    code, _o, err = _cli("export", str(kitti_run), "--topic", "/vo/odometry", "--format", "tum")
    assert code == 1 and "needs a pose channel" in err
    code, _o, err = _cli("export", str(kitti_run), "--topic", "/nope")
    assert code == 1 and "no channel /nope (channels: /camera/image" in err
