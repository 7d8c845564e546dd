"""Running stages, replaying one, determinism, provenance, and recordings cut short."""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner
from helpers import channel_payloads, file_payloads

from pipeline.cli import main
from pipeline.recording import Recording

TIMING = {"/vo/timing"}


def _cli(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(main, list(args))
    return r.exit_code, r.stdout, r.stderr


def _refused(args: list[str], pattern: str) -> str:
    code, _out, err = _cli(*args)
    assert code != 0
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    assert re.search(pattern, err), err
    return err


def test_run_writes_outputs_provenance_and_layers_on_its_parent(kitti_rec: Path, kitti_run: Path) -> None:
    rec = Recording(kitti_run)
    assert set(rec.channels) == {"/camera/image", "/groundtruth/pose", "/vo/odometry", "/vo/pose", "/vo/timing"}
    assert rec.channels["/vo/odometry"].message_count == 160
    assert rec.metadata["pipeline.parent"]["sha256"] == Recording(kitti_rec).sha256()
    stage = rec.metadata["pipeline.stage.vo"]
    assert stage["version"] == "3" and json.loads(stage["params"])["fov_deg"] == 75.0
    assert rec.metadata["pipeline.source"] == Recording(kitti_rec).metadata["pipeline.source"]
    config = json.loads(next(a.data for a in rec.attachments() if a.name == "config.json"))
    assert config["vo"]["fov_deg"] == 75.0
    parent = channel_payloads(kitti_rec)
    child = channel_payloads(kitti_run)
    assert child["/camera/image"] == parent["/camera/image"]  # read through the chain, byte for byte
    assert set(file_payloads(kitti_run)) == {"/vo/odometry", "/vo/pose", "/vo/timing"}  # the file: own only
    link = rec.metadata["pipeline.parent"]
    assert link["layered"] == "1" and link["relpath"] == os.path.relpath(kitti_rec, kitti_run.parent)
    assert int(link["size"]) == kitti_rec.stat().st_size
    assert json.loads(link["inherits"]) == ["/camera/image", "/groundtruth/pose"]
    # log_time and sequence are the sensor time and the frame index
    assert [(f, t) for f, t, _ in child["/vo/odometry"]] == [(f, t) for f, t, _ in parent["/camera/image"]]


def test_run_is_deterministic(kitti_rec: Path, kitti_run: Path, tmp_path: Path) -> None:
    # NeuroSLAM's translation (the fixture's) and the default, the floor's: each twice, the same bytes.
    code, _o, err = _cli("run", str(kitti_rec), "-o", str(tmp_path / "again.mcap"), "--stages", "vo",
                         "--set", "vo.trans_source=profile")
    assert code == 0, err
    pairs = [(kitti_run, tmp_path / "again.mcap")]
    for name in ("ground1.mcap", "ground2.mcap"):
        code, _o, err = _cli("run", str(kitti_rec), "-o", str(tmp_path / name), "--stages", "vo")
        assert code == 0, err
    pairs.append((tmp_path / "ground1.mcap", tmp_path / "ground2.mcap"))
    for first, second in pairs:
        a, b = channel_payloads(first), channel_payloads(second)
        assert a.keys() == b.keys()
        for topic in a.keys() - TIMING:
            assert a[topic] == b[topic], topic
    assert channel_payloads(kitti_run)["/vo/odometry"] != channel_payloads(tmp_path / "ground1.mcap")["/vo/odometry"]


def test_replay_without_override_is_byte_identical(kitti_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "replay.mcap"
    code, stdout, err = _cli("replay", "--stage", "vo", str(kitti_run), "-o", str(out))
    assert code == 0, err
    assert "/vo/odometry: identical (160 messages)" in stdout
    assert "/vo/pose: identical" in stdout
    a, b = channel_payloads(kitti_run), channel_payloads(out)
    for topic in a.keys() - TIMING:
        assert a[topic] == b[topic], topic
    new = Recording(out)
    assert new.metadata["pipeline.parent"]["sha256"] == Recording(kitti_run).sha256()
    assert new.metadata["pipeline.stage.vo"] == Recording(kitti_run).metadata["pipeline.stage.vo"]


def test_replay_with_override_reports_changes(kitti_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "fov.mcap"
    code, stdout, err = _cli("replay", "--stage", "vo", str(kitti_run), "--set", "vo.fov_deg=81", "-o", str(out))
    assert code == 0, err
    assert "/vo/odometry: changed" in stdout
    m = re.search(r"yaw_rot_v_rad\s+max \|delta\| (\S+)", stdout)
    assert m and float(m.group(1)) > 0
    assert "trans_v" not in stdout  # the field of view scales yaw only
    assert json.loads(Recording(out).metadata["pipeline.stage.vo"]["params"])["fov_deg"] == 81.0


def test_set_errors(kitti_rec: Path, tmp_path: Path) -> None:
    out = str(tmp_path / "o.mcap")
    _refused(["run", str(kitti_rec), "-o", out, "--set", "hdcn.x=1"], r"no stage 'hdcn' in this run \(stages: vo\)")
    _refused(["run", str(kitti_rec), "-o", out, "--set", "vo.fov=81"],
             r"stage vo has no parameter fov \(parameters: .*fov_deg")
    _refused(["run", str(kitti_rec), "-o", out, "--set", "vo.fov_deg=wide"],
             r"vo\.fov_deg: expected a number, got 'wide'")
    _refused(["run", str(kitti_rec), "-o", out, "--set", "vo.shift_match_hori=2.5"], r"expected an integer")
    _refused(["run", str(kitti_rec), "-o", out, "--set", "fov_deg"], r"expected STAGE\.PARAM=VALUE")
    _refused(["run", str(kitti_rec), "-o", out, "--stages", "nope"],
             r"unknown stage 'nope' \(stages: expmap, gcn, hdcn, vo, vt\)")
    _refused(["run", str(kitti_rec), "-o", out, "--preset", "nope"], r"unknown preset 'nope' \(presets: .*kitti")
    assert not Path(out).exists()


def test_replay_missing_inputs_are_listed(kitti_run: Path, tmp_path: Path) -> None:
    # Keep everything but the images: the vo stage cannot be replayed.
    from pipeline.recording import RecordingWriter

    src = Recording(kitti_run)
    stripped = tmp_path / "stripped.mcap"
    with RecordingWriter(stripped) as w:
        for topic, info in src.channels.items():
            if topic != "/camera/image":
                w.add_channel(topic, info.schema, message_encoding=info.message_encoding)
        for name, data in src.metadata.items():
            if name != "pipeline.parent":  # a self-contained file, not a layer over the run's parent
                w.add_metadata(name, data)
        for m in src.messages():
            if m.topic != "/camera/image":
                w.write_raw(m.topic, m.data, m.frame, m.log_time)
    _refused(["replay", "--stage", "vo", str(stripped), "-o", str(tmp_path / "o.mcap")],
             r"lacks input channels: /camera/image \(for vo\) \(channels: /groundtruth/pose, /vo/odometry")
    _refused(["replay", "--stage", "gcn", str(stripped), "-o", str(tmp_path / "o.mcap")],
             r"no recorded stage 'gcn' \(recorded: vo\)")


def test_outputs_are_not_clobbered(kitti_rec: Path, kitti_run: Path, tmp_path: Path) -> None:
    target = tmp_path / "keep.mcap"
    shutil.copy(kitti_run, target)
    before = target.read_bytes()
    _refused(["run", str(kitti_rec), "-o", str(target)], r"already exists; pass --force")
    _refused(["replay", "--stage", "vo", str(kitti_run), "-o", str(target)], r"already exists; pass --force")
    assert target.read_bytes() == before


@pytest.mark.parametrize("keep", [0.5, 0.93])
def test_truncated_recording_is_recovered(kitti_run: Path, tmp_path: Path, keep: float) -> None:
    flat = tmp_path / "flat.mcap"
    code, _o, err = _cli("flatten", str(kitti_run), "-o", str(flat))
    assert code == 0, err
    data = flat.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    code, stdout, err = _cli("inspect", str(cut))
    assert code == 0, err
    m = re.search(r"warning: .* is incomplete .*recovered (\d+) complete messages on \d+ channels, up to frame (\d+)",
                  err)
    assert m, err
    recovered, last = int(m.group(1)), int(m.group(2))
    assert 0 < recovered < 5 * 160 and 0 < last < 159
    assert "partial" in stdout.splitlines()[0] and "pipeline.stage.vo" not in stdout and "vo v3" in stdout
    out = tmp_path / "replayed.mcap"
    code, stdout, err = _cli("replay", "--stage", "vo", str(cut), "-o", str(out))
    assert code == 0, err
    assert "warning:" in err
    # The frames that survived replay exactly as they were recorded.
    rec = Recording(cut)
    frames = {m.frame for m in rec.messages(["/camera/image"])}
    replayed = channel_payloads(out)["/vo/odometry"]
    assert {f for f, _, _ in replayed} == frames
    original = {f: d for f, _, d in channel_payloads(kitti_run)["/vo/odometry"]}
    assert all(original[f] == d for f, _, d in replayed)


def test_interrupted_writer_leaves_no_final_file(kitti_rec: Path, tmp_path: Path) -> None:
    from pipeline.recording import RecordingWriter
    from schemas import StageTiming

    out = tmp_path / "o.mcap"
    with pytest.raises(RuntimeError), RecordingWriter(out) as w:
        w.add_channel("/x/timing", StageTiming)
        w.write("/x/timing", StageTiming(0, 0, "x", 1.0), 0, 0)
        raise RuntimeError("boom")
    assert not out.exists() and not Path(str(out) + ".partial").exists()
    with pytest.raises(KeyboardInterrupt), RecordingWriter(out) as w:
        w.add_channel("/x/timing", StageTiming)
        for i in range(10):
            w.write("/x/timing", StageTiming(i, i, "x", 1.0), i, i)
        raise KeyboardInterrupt
    assert not out.exists()
    kept = Recording(Path(str(out) + ".partial"))
    assert kept.channels["/x/timing"].message_count == 10


def test_killed_writer_leaves_a_readable_partial_that_is_not_clobbered(tmp_path: Path) -> None:
    """A process killed mid-write: its .partial holds every flushed chunk and is read back."""
    from pipeline.recording import RecordingWriter, partial_path
    from schemas import StageTiming

    out = tmp_path / "o.mcap"
    w = RecordingWriter(out, flush_every=100)
    w.add_channel("/x/timing", StageTiming)
    for i in range(350):
        w.write("/x/timing", StageTiming(i, i, "x", float(i)), i, i)
    snapshot = tmp_path / "crashed.mcap"
    snapshot.write_bytes(w._tmp.path.read_bytes())  # what a SIGKILL now would leave
    rec = Recording(snapshot)
    assert rec.recovery is not None and "recovered" in rec.recovery
    frames = [m.frame for m in rec.messages(["/x/timing"])]
    assert frames == list(range(len(frames))) and len(frames) >= 300
    # A second writer of the same output never shares the first one's temporary file.
    other = RecordingWriter(out, force=True)
    assert other._tmp.path != w._tmp.path and other._tmp.path.name.endswith(".partial")
    other.abort()
    assert not partial_path(out).exists()
    w.close()
    assert Recording(out).channels["/x/timing"].message_count == 350


def test_recovery_of_a_file_that_is_not_mcap(tmp_path: Path) -> None:
    bogus = tmp_path / "x.mcap"
    bogus.write_bytes(b"not an mcap file at all")
    _refused(["inspect", str(bogus)], r"x\.mcap: not a readable MCAP recording")
