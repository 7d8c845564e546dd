"""The vo stage end to end (ingest -> run -> recorded channels) against NeuroSLAM's Python port."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from pipeline import codec
from pipeline.recording import Recording
from schemas import PoseInFrame, VoOdometry


def _channel(path: Path, topic: str, cls: type) -> list:
    rec = Recording(path)
    dec = rec.decoder(topic)
    return [codec.from_proto(cls, dec(m.data)) for m in rec.messages([topic])]


def test_recorded_odometry_matches_the_port(kitti_run: Path, reference_dir: Path) -> None:
    ref = list(csv.DictReader((reference_dir / "odometry.csv").open()))
    odo = _channel(kitti_run, "/vo/odometry", VoOdometry)
    assert [o.frame for o in odo] == [int(r["image_index"]) for r in ref]
    col = {k: np.array([float(r[k]) for r in ref]) for k in ("trans_v", "yaw_rot_v_rad", "height_v", "odo_x",
                                                               "odo_y", "odo_yaw_rad")}
    yaw = np.array([o.yaw_rot_v_rad for o in odo])
    trans = np.array([o.trans_v for o in odo])
    assert (np.abs(yaw - col["yaw_rot_v_rad"]) <= 1e-9).mean() >= 0.98
    assert (np.abs(trans - col["trans_v"]) <= 1e-6 * np.abs(col["trans_v"])).mean() >= 0.98
    # Beyond the tolerances above: with the default precision="float32" (the port's arithmetic) both
    # match the reference bit for bit on every frame.
    assert np.array_equal(yaw, col["yaw_rot_v_rad"]) and np.array_equal(trans, col["trans_v"])
    assert np.degrees(np.abs(np.cumsum(yaw) - np.cumsum(col["yaw_rot_v_rad"]))).max() <= 1.0
    # Dead reckoning as NeuroSLAM's main loop does it.
    poses = _channel(kitti_run, "/vo/pose", PoseInFrame)
    xy = np.array([[p.pose.position.x, p.pose.position.y] for p in poses])
    np.testing.assert_allclose(xy[:, 0], col["odo_x"], atol=1e-4)
    np.testing.assert_allclose(xy[:, 1], col["odo_y"], atol=1e-4)
    q = poses[-1].pose.orientation
    assert abs(2 * np.arctan2(q.z, q.w) - col["odo_yaw_rad"][-1]) < 1e-9


def test_recorded_odometry_and_pose_agree(kitti_run: Path) -> None:
    """On any frames (the real kitti07 or the synthetic stand-in): the raw diagnostics give the values
    (yaw = offset * 75/240 degrees when accepted), a level drive is mode 0 with no height, and /vo/pose
    is NeuroSLAM's dead reckoning of /vo/odometry (heading first, then x += v cos, y += v sin)."""
    odo = _channel(kitti_run, "/vo/odometry", VoOdometry)
    assert all(o.height_v == 0.0 and o.mode == 0 for o in odo)
    accepted = [o for o in odo if o.yaw_accepted]
    assert accepted
    for o in accepted:
        assert abs(o.yaw_rot_v_rad - np.radians(o.yaw_offset_px * 75 / 240)) < 1e-12
    yaw = np.cumsum([o.yaw_rot_v_rad for o in odo])
    trans = np.array([o.trans_v for o in odo])
    poses = _channel(kitti_run, "/vo/pose", PoseInFrame)
    assert len(poses) == len(odo)
    xy = np.array([[p.pose.position.x, p.pose.position.y] for p in poses])
    np.testing.assert_allclose(xy[:, 0], np.cumsum(trans * np.cos(yaw)), rtol=0, atol=1e-9)
    np.testing.assert_allclose(xy[:, 1], np.cumsum(trans * np.sin(yaw)), rtol=0, atol=1e-9)
    heading = np.array([2 * np.arctan2(p.pose.orientation.z, p.pose.orientation.w) for p in poses])
    np.testing.assert_allclose(np.angle(np.exp(1j * (heading - yaw))), 0, atol=1e-9)
