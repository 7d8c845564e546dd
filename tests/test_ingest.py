"""Ingest from folders, videos and bags: times, ground truth, original bytes, and clear refusals."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import TumData
from helpers import channel_payloads, textured, write_folder

from pipeline import codec
from pipeline.cli import main
from pipeline.errors import PipelineError
from pipeline.ingest import IngestOptions, ingest
from pipeline.recording import Recording
from schemas import CompressedImage, PoseInFrame

REPO = Path(__file__).resolve().parents[1]


def _cli(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(main, list(args))
    return r.exit_code, r.stdout, r.stderr


def _images(path: Path) -> list[CompressedImage]:
    rec = Recording(path)
    dec = rec.decoder("/camera/image")
    return [codec.from_proto(CompressedImage, dec(m.data)) for m in rec.messages(["/camera/image"])]


def test_kitti_folder_keeps_bytes_times_and_ground_truth(kitti_rec: Path, kitti_dir: Path) -> None:
    rec = Recording(kitti_rec)
    files = sorted((kitti_dir / "image_0_480x270").glob("*.png"))
    msgs = list(rec.messages(["/camera/image"]))
    assert [m.frame for m in msgs] == list(range(160))
    times = [float(t) for t in (kitti_dir / "times.txt").read_text().split()]
    assert [m.log_time for m in msgs] == [round(t * 1e9) for t in times]
    images = _images(kitti_rec)
    assert all(img.data == f.read_bytes() for img, f in zip(images, files))  # never re-encoded
    assert {img.format for img in images} == {"png"}
    gt = np.loadtxt(kitti_dir / "poses.txt").reshape(-1, 3, 4)
    dec = rec.decoder("/groundtruth/pose")
    poses = [codec.from_proto(PoseInFrame, dec(m.data)) for m in rec.messages(["/groundtruth/pose"])]
    assert len(poses) == 160
    pos = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in poses])
    np.testing.assert_allclose(pos, gt[:, :, 3], atol=0)
    # The quaternion reproduces the rotation matrix.
    q = poses[100].pose.orientation
    x, y, z, w = q.x, q.y, q.z, q.w
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(r, gt[100, :, :3], atol=1e-6)
    source = rec.metadata["pipeline.source"]
    assert source["frames"] == "160" and source["gt_frames"] == "160"
    assert source["time_source"] == "times file times.txt"


def test_tum_numeric_names_and_interpolated_ground_truth(tum: TumData, tmp_path: Path) -> None:
    out = tmp_path / "tum.mcap"
    res = ingest(tum.dir / "gray", out, IngestOptions(gt=tum.dir / "groundtruth.txt", gt_format="tum"))
    assert res.frames == tum.frames and res.width == tum.width and res.height == tum.height
    rec = Recording(out)
    assert rec.metadata["pipeline.source"]["time_source"] == "numeric file names"
    ref = np.loadtxt(tum.dir / "groundtruth_at_images.txt")
    msgs = list(rec.messages(["/camera/image"]))
    assert [m.log_time for m in msgs] == [round(t * 1e6) * 1000 for t in ref[:, 0]]
    dec = rec.decoder("/groundtruth/pose")
    got = {m.frame: codec.from_proto(PoseInFrame, dec(m.data)) for m in rec.messages(["/groundtruth/pose"])}
    assert len(got) == res.gt_frames == tum.frames
    for i in (0, tum.frames // 2, tum.frames - 1):
        p = got[i].pose
        np.testing.assert_allclose([p.position.x, p.position.y, p.position.z], ref[i, 1:4], atol=2e-6)
        q = np.array([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w])
        assert abs(abs(float(q @ ref[i, 4:8])) - 1) < 1e-5


def test_tum_times_list_picks_listed_images(tum: TumData, tmp_path: Path) -> None:
    lst = tmp_path / "rgb.txt"
    lines = (tum.dir / "images.txt").read_text().splitlines()
    lst.write_text("\n".join(lines[:2] + [ln.replace("gray/", "") for ln in lines[2:12]]) + "\n")
    res = ingest(tum.dir / "gray", tmp_path / "o.mcap", IngestOptions(times=lst))
    assert res.frames == 10


def test_natural_order_and_fps(tmp_path: Path) -> None:
    write_folder(tmp_path / "imgs", ["img10.png", "img2.png", "img1.png"])
    code, out, err = _cli("ingest", str(tmp_path / "imgs"), "--fps", "4", "-o", str(tmp_path / "o.mcap"))
    assert code == 0, err
    imgs = _images(tmp_path / "o.mcap")
    expected = [(tmp_path / "imgs" / n).read_bytes() for n in ("img1.png", "img2.png", "img10.png")]
    assert [i.data for i in imgs] == expected
    assert [i.timestamp for i in imgs] == [0, 250_000_000, 500_000_000]


def test_jpeg_and_every(tmp_path: Path) -> None:
    folder = tmp_path / "j"
    folder.mkdir()
    for i in range(6):
        cv2.imwrite(str(folder / f"{i:03d}.jpg"), cv2.cvtColor(textured(i), cv2.COLOR_GRAY2BGR))
    res = ingest(folder, tmp_path / "o.mcap", IngestOptions(fps=10, every=2))
    assert res.frames == 3
    rec = Recording(tmp_path / "o.mcap")
    assert [m.frame for m in rec.messages(["/camera/image"])] == [0, 2, 4]
    assert {i.format for i in _images(tmp_path / "o.mcap")} == {"jpeg"}


def test_video(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (480, 270))
    assert vw.isOpened()
    frames = [cv2.cvtColor(textured(i), cv2.COLOR_GRAY2BGR) for i in range(8)]
    for f in frames:
        vw.write(f)
    vw.release()
    res = ingest(path, tmp_path / "v.mcap", IngestOptions())
    assert res.frames == 8 and (res.width, res.height) == (480, 270)
    imgs = _images(tmp_path / "v.mcap")
    assert [i.timestamp for i in imgs] == [round(i * 1e9 / 5) for i in range(8)]
    decoded = cv2.imdecode(np.frombuffer(imgs[3].data, np.uint8), cv2.IMREAD_COLOR)
    cap = cv2.VideoCapture(str(path))
    for _ in range(4):
        ok, ref = cap.read()
    assert ok and np.array_equal(decoded, ref)  # lossless PNG of what OpenCV decoded


def _ros2_bag(path: Path, raw: bool, n: int = 5, two_topics: bool = False) -> list[np.ndarray]:
    from mcap_ros2.writer import Writer as Ros2Writer

    imgs = [textured(i, (60, 80)) for i in range(n)]
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        if raw:
            schema = w.register_msgdef("sensor_msgs/msg/Image", ROS_IMAGE_DEF)
        else:
            schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", ROS_COMPRESSED_DEF)
        for i, img in enumerate(imgs):
            header = {"stamp": {"sec": 100 + i, "nanosec": 5}, "frame_id": "cam"}
            if raw:
                rgb = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
                msg = {"header": header, "height": 60, "width": 80, "encoding": "rgb8", "is_bigendian": 0,
                       "step": 80 * 3, "data": rgb.tobytes()}
            else:
                msg = {"header": header, "format": "png", "data": cv2.imencode(".png", img)[1].tobytes()}
            w.write_message("/cam/image", schema, msg, log_time=10 + i, publish_time=10 + i)
            if two_topics:
                w.write_message("/cam2/image", schema, msg, log_time=10 + i, publish_time=10 + i)
        w.finish()
    return imgs


ROS_HEADER = "std_msgs/Header header\n"
ROS_DEPS = ("================================================================================\n"
            "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
            "================================================================================\n"
            "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")
ROS_COMPRESSED_DEF = ROS_HEADER + "string format\nuint8[] data\n" + ROS_DEPS
ROS_IMAGE_DEF = (ROS_HEADER + "uint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
                 "uint32 step\nuint8[] data\n" + ROS_DEPS)


@pytest.mark.parametrize("raw", [False, True])
def test_ros2_bag(tmp_path: Path, raw: bool) -> None:
    imgs = _ros2_bag(tmp_path / "bag.mcap", raw)
    res = ingest(tmp_path / "bag.mcap", tmp_path / "o.mcap", IngestOptions())
    assert res.frames == 5
    got = _images(tmp_path / "o.mcap")
    assert [g.timestamp for g in got] == [(100 + i) * 1_000_000_000 + 5 for i in range(5)]
    for g, img in zip(got, imgs):
        gray = cv2.imdecode(np.frombuffer(g.data, np.uint8), cv2.IMREAD_GRAYSCALE)
        assert np.array_equal(gray, img)
    if not raw:
        assert got[0].data == cv2.imencode(".png", imgs[0])[1].tobytes()


def test_bag_with_several_image_topics_needs_topic(tmp_path: Path) -> None:
    _ros2_bag(tmp_path / "bag.mcap", raw=False, two_topics=True)
    with pytest.raises(PipelineError, match="several image channels.*--topic"):
        ingest(tmp_path / "bag.mcap", tmp_path / "o.mcap", IngestOptions())
    res = ingest(tmp_path / "bag.mcap", tmp_path / "o.mcap", IngestOptions(topic="/cam2/image"))
    assert res.frames == 5


def test_foxglove_compressed_image_channel(kitti_run: Path, tmp_path: Path) -> None:
    res = ingest(kitti_run, tmp_path / "o.mcap", IngestOptions(topic="/camera/image"))
    assert res.frames == 160
    assert [i.data for i in _images(tmp_path / "o.mcap")] == [i.data for i in _images(kitti_run)]


# --- refusals: one line, non-zero exit, nothing written -------------------------------------------

def _refused(args: list[str], pattern: str, out: Path) -> str:
    code, _stdout, err = _cli(*args)
    assert code == 1, err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    import re

    assert re.search(pattern, err), err
    assert not out.exists() and not Path(str(out) + ".partial").exists()
    return err


def test_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "e").mkdir()
    _refused(["ingest", str(tmp_path / "e"), "--fps", "1", "-o", str(tmp_path / "o.mcap")],
             "no images found.*empty", tmp_path / "o.mcap")
    (tmp_path / "e" / "notes.txt").write_text("x")
    _refused(["ingest", str(tmp_path / "e"), "--fps", "1", "-o", str(tmp_path / "o.mcap")],
             "no images found.*1 files, none an image", tmp_path / "o.mcap")


def test_no_timestamps_suggests_fps_or_times(tmp_path: Path) -> None:
    write_folder(tmp_path / "i", ["a.png", "b.png"])
    folder = re.escape(str(tmp_path / "i"))
    _refused(["ingest", str(tmp_path / "i"), "-o", str(tmp_path / "o.mcap")],
             rf"^error: {folder}: 2 images but no timestamps: pass --fps RATE .* or --times FILE", tmp_path / "o.mcap")


def test_frame_numbered_names_are_not_taken_for_seconds(tmp_path: Path) -> None:
    """KITTI's 000000.png ... read as seconds would silently make a 1 Hz recording."""
    write_folder(tmp_path / "i", ["000000.png", "000001.png", "000002.png"])
    folder = re.escape(str(tmp_path / "i"))
    _refused(["ingest", str(tmp_path / "i"), "-o", str(tmp_path / "o.mcap")],
             rf"{folder}: 3 images named by whole numbers \(000000\.png \.\. 000002\.png\), frame numbers rather "
             rf"than times in seconds .*: pass --fps RATE .* or --times FILE", tmp_path / "o.mcap")
    code, _out, err = _cli("ingest", str(tmp_path / "i"), "--fps", "10", "-o", str(tmp_path / "o.mcap"))
    assert code == 0, err
    assert [i.timestamp for i in _images(tmp_path / "o.mcap")] == [0, 100_000_000, 200_000_000]


def test_unknown_preset_lists_the_presets(tmp_path: Path) -> None:
    write_folder(tmp_path / "i", ["a.png", "b.png"])
    names = ", ".join(sorted(p.stem for p in (REPO / "configs").glob("*.toml")))
    assert names.startswith("kitti, neuroslam-qut, synth-carpark")
    _refused(["ingest", str(tmp_path / "i"), "--fps", "1", "--preset", "nope", "-o", str(tmp_path / "o.mcap")],
             rf"unknown preset 'nope' \(presets: {names}; `pipeline presets` describes them; "
             r"or give the path of a \.toml file\)", tmp_path / "o.mcap")
    _refused(["ingest", str(tmp_path / "i"), "--fps", "1", "--preset", "mine.toml", "-o", str(tmp_path / "o.mcap")],
             rf"preset file mine\.toml does not exist \(or give a preset name: {names}\)",
             tmp_path / "o.mcap")
    rec = tmp_path / "r.mcap"
    assert _cli("ingest", str(tmp_path / "i"), "--fps", "1", "-o", str(rec))[0] == 0
    _refused(["run", str(rec), "--stages", "vo", "--preset", "nope", "-o", str(tmp_path / "run.mcap")],
             r"unknown preset 'nope' \(presets: kitti, neuroslam-qut, .*tum;", tmp_path / "run.mcap")


def test_train_without_torch_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` now raises ImportError
    monkeypatch.delitem(sys.modules, "pipeline.training", raising=False)
    import pipeline

    # `from pipeline import training` finds the package attribute a previous import left behind.
    monkeypatch.delattr(pipeline, "training", raising=False)
    _refused(["train", "hdcn", "--epochs", "1", "--sequences", "2", "-o", str(tmp_path / "w.npz")],
             r"training needs the train extra: pip install -e '\.\[train\]'", tmp_path / "w.npz")


def test_corrupt_image_named_and_skip_bad(tmp_path: Path) -> None:
    paths = write_folder(tmp_path / "i", [f"{i}.png" for i in range(4)])
    paths[2].write_bytes(paths[2].read_bytes()[:300])
    _refused(["ingest", str(tmp_path / "i"), "--fps", "2", "-o", str(tmp_path / "o.mcap")],
             r"2\.png \(frame 2\): truncated PNG.*--skip-bad", tmp_path / "o.mcap")
    code, out, err = _cli("ingest", str(tmp_path / "i"), "--fps", "2", "--skip-bad", "-o", str(tmp_path / "o.mcap"))
    assert code == 0, err
    assert "skipped 1 unreadable (2.png)" in out
    rec = Recording(tmp_path / "o.mcap")
    assert [m.frame for m in rec.messages(["/camera/image"])] == [0, 1, 3]
    skipped = json.loads(rec.metadata["pipeline.source"]["skipped"])
    assert skipped == [{"index": 2, "name": "2.png", "reason": "truncated PNG (no IEND chunk)"}]
    paths[1].write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 100 + b"IEND\xaeB`\x82")
    _refused(["ingest", str(tmp_path / "i"), "--fps", "2", "-o", str(tmp_path / "p.mcap")],
             r"1\.png \(frame 1\): not a decodable image", tmp_path / "p.mcap")


def test_mixed_sizes(tmp_path: Path) -> None:
    write_folder(tmp_path / "i", ["0.png", "1.png"])
    write_folder(tmp_path / "j", ["2.png"], shape=(100, 200))
    (tmp_path / "i" / "2.png").write_bytes((tmp_path / "j" / "2.png").read_bytes())
    _refused(["ingest", str(tmp_path / "i"), "--fps", "2", "-o", str(tmp_path / "o.mcap")],
             r"mixed image sizes: 0\.png is 480x270, 2\.png \(frame 2\) is 200x100", tmp_path / "o.mcap")


@pytest.mark.parametrize("stamps,word", [("0.0\n0.1\n0.1\n", "duplicate"), ("0.0\n0.2\n0.1\n", "decreasing")])
def test_bad_timestamps(tmp_path: Path, stamps: str, word: str) -> None:
    write_folder(tmp_path / "i", ["0.png", "1.png", "2.png"])
    (tmp_path / "t.txt").write_text(stamps)
    _refused(["ingest", str(tmp_path / "i"), "--times", str(tmp_path / "t.txt"), "-o", str(tmp_path / "o.mcap")],
             rf"{word} timestamps: 2\.png \(frame 2\)", tmp_path / "o.mcap")
    (tmp_path / "t.txt").write_text("0.0\n0.1\n")
    _refused(["ingest", str(tmp_path / "i"), "--times", str(tmp_path / "t.txt"), "-o", str(tmp_path / "o.mcap")],
             "has 2 timestamps but .* has 3 images", tmp_path / "o.mcap")


def test_bad_ground_truth(kitti_dir: Path, tmp_path: Path) -> None:
    imgs = kitti_dir / "image_0_480x270"
    times = kitti_dir / "times.txt"
    short = tmp_path / "short.txt"
    short.write_text("\n".join((kitti_dir / "poses.txt").read_text().splitlines()[:150]) + "\n")
    out = tmp_path / "o.mcap"
    _refused(["ingest", str(imgs), "--times", str(times), "--gt", str(short), "--gt-format", "kitti", "-o", str(out)],
             "has 150 poses but the source has 160 images", out)
    _refused(["ingest", str(imgs), "--times", str(times), "--gt", str(kitti_dir / "poses.txt"), "--gt-format", "tum",
              "-o", str(out)], r"poses\.txt:1: a TUM pose line has 8 numbers, this one has 12", out)
    _refused(["ingest", str(imgs), "--times", str(times), "--gt", str(kitti_dir / "poses.txt"), "-o", str(out)],
             "--gt needs --gt-format", out)


def test_never_overwrites_without_force(tmp_path: Path) -> None:
    write_folder(tmp_path / "i", ["0.png", "1.png"])
    out = tmp_path / "o.mcap"
    out.write_bytes(b"precious")
    code, _o, err = _cli("ingest", str(tmp_path / "i"), "--fps", "1", "-o", str(out))
    assert code == 1 and "already exists; pass --force" in err
    assert out.read_bytes() == b"precious"
    code, _o, err = _cli("ingest", str(tmp_path / "i"), "--fps", "1", "-o", str(out), "--force")
    assert code == 0, err
    assert len(_images(out)) == 2


def test_ingest_is_deterministic(kitti_dir: Path, kitti_rec: Path, tmp_path: Path) -> None:
    again = tmp_path / "again.mcap"
    ingest(kitti_dir / "image_0_480x270", again, IngestOptions(
        times=kitti_dir / "times.txt", gt=kitti_dir / "poses.txt", gt_format="kitti"), command="other")
    assert channel_payloads(again) == channel_payloads(kitti_rec)
    a, b = Recording(again).metadata, Recording(kitti_rec).metadata
    assert a["pipeline.source"] == b["pipeline.source"]


def test_real_process_prints_one_line_for_a_corrupt_image(tmp_path: Path) -> None:
    """OpenCV's own log lines go to the process's stderr directly; the CLI silences them."""
    import subprocess
    import sys

    paths = write_folder(tmp_path / "i", ["0.png", "1.png"])
    data = paths[1].read_bytes()
    paths[1].write_bytes(data[:8] + b"\0" * 100 + data[-12:])
    exe = Path(sys.executable).with_name("pipeline")
    proc = subprocess.run([str(exe), "ingest", str(tmp_path / "i"), "--fps", "1", "-o", str(tmp_path / "o.mcap")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr == ("error: 1.png (frame 1): not a decodable image (its PNG chunks are damaged); pass "
                           "--skip-bad to leave it out\n")
