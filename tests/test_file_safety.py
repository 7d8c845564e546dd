"""The fault and bad-input battery of issue 12: one test per numbered defect (and its parts), on small
inputs built here (a 12-frame image folder, a 40-pose odometry file), so it runs without ../shared.

Every test failed before its fix; the docstring names the defect."""

from __future__ import annotations

import json
import math
import os
import resource
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
from click.testing import CliRunner
from helpers import textured, write_folder

from pipeline.cli import main
from pipeline.recording import Recording, RecordingWriter

REPO = Path(__file__).resolve().parents[1]
FRAMES = 12


def _cli(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(main, [str(a) for a in args])
    return r.exit_code, r.stdout, r.stderr


def _one_line_error(code: int, err: str, pattern: str = "") -> None:
    assert code != 0, err
    assert "Traceback" not in err and err.startswith("error: ") and err.count("\n") == 1, err
    if pattern:
        assert pattern in err, err


def _subprocess(*args: str, fsize: int | None = None, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """The CLI in a child process (a file-size limit, concurrency); its stderr as a user sees it."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}

    def limit() -> None:
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    return subprocess.run([sys.executable, "-m", "pipeline.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, preexec_fn=limit, cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def images(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("imgs") / "seq"
    write_folder(folder, [f"{i:06d}.png" for i in range(FRAMES)])
    return folder


@pytest.fixture(scope="module")
def rec(images: Path) -> Path:
    out = images.parent / "rec.mcap"
    code, _o, err = _cli("ingest", images, "--fps", "10", "-o", out)
    assert code == 0, err
    return out


@pytest.fixture(scope="module")
def vo_run(rec: Path) -> Path:
    out = rec.parent / "vo.mcap"
    code, _o, err = _cli("run", rec, "--stages", "vo", "-o", out)
    assert code == 0, err
    return out


@pytest.fixture(scope="module")
def odo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """40 poses of planar odometry as a csv increments file, recorded."""
    folder = tmp_path_factory.mktemp("odo")
    lines = ["t,trans,dyaw,dz"] + [f"{0.1 * i:.1f},0.5,{0.05 * math.sin(i / 5):.5f},0" for i in range(40)]
    (folder / "odo.csv").write_text("\n".join(lines) + "\n")
    out = folder / "odo.mcap"
    code, _o, err = _cli("ingest", "--odometry", folder / "odo.csv", "--odometry-format", "csv", "-o", out)
    assert code == 0, err
    return out


@pytest.fixture(scope="module")
def cells_run(odo: Path) -> Path:
    out = odo.parent / "cells.mcap"
    code, _o, err = _cli("run", odo, "--stages", "hdcn,gcn", "-o", out)
    assert code == 0, err
    return out


def _copy_with(src: Path, out: Path, metadata: dict[str, dict[str, str]] | None = None,
               schema_data: dict[str, bytes] | None = None, extra_attachment: tuple[str, bytes] | None = None) -> Path:
    """A flat copy of ``src`` (its whole chain) with some metadata records or schema records replaced."""
    from pipeline import codec

    r = Recording(src)
    with RecordingWriter(out, force=True) as w:
        for topic, info in r.channels.items():
            data = (schema_data or {}).get(topic, info.schema_data)
            w.add_channel(topic, codec.SchemaDef(info.schema_name, info.schema_encoding, data),
                          message_encoding=info.message_encoding, metadata=info.metadata)
        for name, data in r.metadata.items():
            if name != "pipeline.parent":
                w.add_metadata(name, (metadata or {}).get(name, data))
        for name, data in (metadata or {}).items():
            if name not in r.metadata:
                w.add_metadata(name, data)
        for a in r.attachments():
            w.add_attachment(a.name, a.media_type, a.data)
        if extra_attachment:
            w.add_attachment(extra_attachment[0], "application/x-npz", extra_attachment[1])
        for m in r.messages():
            w.write_raw(m.topic, m.data, m.frame, m.log_time)
    return out


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith((".partial", ".tmp")))


# --- 1. path traversal ----------------------------------------------------------------------------

@pytest.mark.parametrize("sha", ["../../escaped", "ABSOLUTE"])
def test_1_recorded_model_sha256_cannot_become_a_path(cells_run: Path, tmp_path: Path, sha: str) -> None:
    """Defect 1: replay built <out>/.models/<model_sha256>.npz from metadata unchecked."""
    if sha == "ABSOLUTE":
        sha = str(tmp_path / "absolute-escape")
    r = Recording(cells_run)
    stage = dict(r.metadata["pipeline.stage.hdcn"])
    stage["model_sha256"] = sha
    params = json.loads(stage["params"])
    params["weights"] = str(tmp_path / "gone.npz")  # not there: replay would extract the attachment
    stage["params"] = json.dumps(params)
    crafted = _copy_with(cells_run, tmp_path / "crafted.mcap", {"pipeline.stage.hdcn": stage},
                         extra_attachment=(f"models/{sha}.npz", b"not weights"))
    (tmp_path / "out").mkdir()
    code, _o, err = _cli("replay", crafted, "--stage", "hdcn", "-o", tmp_path / "out" / "r.mcap")
    _one_line_error(code, err, "is not a sha256 (64 hex digits)")
    assert not (tmp_path / "escaped.npz").exists() and not Path(sha + ".npz").exists()
    assert not (tmp_path / "out" / ".models").exists()


# --- 2. concurrent --force ------------------------------------------------------------------------

def test_2_two_forced_writers_of_one_output_do_not_share_a_file(tmp_path: Path) -> None:
    """Defect 2: two --force runs on one output shared NAME.partial (a corrupt file reported as written,
    a traceback in the other)."""
    from schemas import StageTiming

    out = tmp_path / "o.mcap"
    a, b = RecordingWriter(out, force=True), RecordingWriter(out, force=True)
    for w, n in ((a, 30), (b, 50)):
        w.add_channel("/x/timing", StageTiming)
        for i in range(n):
            w.write("/x/timing", StageTiming(i, i, "x", float(i)), i, i)
    a.close()
    assert Recording(out).channels["/x/timing"].message_count == 30 and Recording(out).complete
    b.close()
    assert Recording(out).channels["/x/timing"].message_count == 50 and Recording(out).complete
    assert _leftovers(tmp_path) == []


def test_2_concurrent_forced_runs_both_finish_with_a_complete_file(rec: Path, tmp_path: Path) -> None:
    """Defect 2, as users meet it: two `pipeline run --force` processes at once on one output."""
    out = tmp_path / "same.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "pipeline.cli", "run", str(rec), "--stages", "vo", "-o", str(out), "--force"]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [p.communicate(timeout=300) for p in procs]
    for p, (_o, err) in zip(procs, results):
        assert p.returncode == 0 and "Traceback" not in err, err
    r = Recording(out)
    assert r.complete and r.channels["/vo/odometry"].message_count == FRAMES
    assert len(list(r.messages(["/vo/odometry"]))) == FRAMES
    assert _leftovers(tmp_path) == []


# --- 3. / 4. integrity ----------------------------------------------------------------------------

def _chunk_of(path: Path, topic: str) -> tuple[int, int]:
    """(start, length) of the first chunk holding ``topic``, from the file's index."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    cid = next(c for c, ch in s.channels.items() if ch.topic == topic)
    idx = next(c for c in sorted(s.chunk_indexes, key=lambda c: c.chunk_start_offset) if cid in c.message_index_offsets)
    return idx.chunk_start_offset, idx.chunk_length


def test_3_a_flipped_bit_is_caught_by_the_crc(rec: Path, tmp_path: Path) -> None:
    """Defect 3: chunk CRCs were never checked; a flipped bit changed values and inspect said complete."""
    data = bytearray(rec.read_bytes())
    start, length = _chunk_of(rec, "/camera/image")
    data[start + length - 200] ^= 0x10  # inside the (incompressible, stored) image bytes
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    code, out, err = _cli("inspect", bad)
    assert code == 0, err
    assert "complete" not in out.splitlines()[0] and "recovered" in out.splitlines()[0]
    assert f"damaged chunk at bytes {start}-{start + length}" in err and "/camera/image" in err
    assert "CRC" in err
    code, _o, err = _cli("inspect", bad, "--strict")
    _one_line_error(code, err, "damaged chunk at bytes")


def test_4_a_damaged_chunk_is_reported_and_what_precedes_it_recovered(vo_run: Path, rec: Path, tmp_path: Path
                                                                      ) -> None:
    """Defect 4: damaged zstd data gave a traceback in every command."""
    flat = tmp_path / "flat.mcap"
    code, _o, err = _cli("flatten", vo_run, "-o", flat)
    assert code == 0, err
    data = bytearray(flat.read_bytes())
    start, length = _chunk_of(flat, "/vo/odometry")
    data[start + 80:start + 140] = b"\xab" * 60  # the compressed bytes of a chunk
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    for args in (["inspect", bad], ["export", bad, "--topic", "/vo/pose", "-o", tmp_path / "p.csv"],
                 ["run", bad, "--stages", "vo", "-o", tmp_path / "r.mcap"],
                 ["replay", bad, "--stage", "vo", "-o", tmp_path / "rp.mcap"],
                 ["eval", bad], ["flatten", bad, "-o", tmp_path / "f.mcap"],
                 ["view", bad, "--save", tmp_path / "v.rrd"]):
        code, _o, err = _cli(*args)
        assert "Traceback" not in err, (args, err)
        if code != 0:  # eval may find too little left to align; still one line
            _one_line_error(code, err)
        else:
            assert "damaged chunk at bytes" in err, (args, err)
    code, _o, err = _cli("run", bad, "--stages", "vo", "-o", tmp_path / "strict.mcap", "--strict")
    _one_line_error(code, err, "damaged chunk")
    assert not (tmp_path / "strict.mcap").exists()


# --- 5. / 6. links and in-place writes ------------------------------------------------------------

@pytest.mark.parametrize("force", [False, True])
@pytest.mark.parametrize("dangling", [False, True])
def test_5_a_planted_partial_link_is_never_written_through(rec: Path, tmp_path: Path, force: bool,
                                                           dangling: bool) -> None:
    """Defect 5: a planted NAME.partial link was written through, with or without --force, even dangling."""
    target = tmp_path / "victim.txt"
    if not dangling:
        target.write_text("precious")
    out = tmp_path / "o.mcap"
    (tmp_path / "o.mcap.partial").symlink_to(target)
    code, _o, err = _cli("run", rec, "--stages", "vo", "-o", out, *(["--force"] if force else []))
    assert "Traceback" not in err
    if dangling:
        assert not target.exists()
    else:
        assert target.read_text() == "precious"
    if force:
        assert code == 0 and Recording(out).complete
    else:
        _one_line_error(code, err, "left by an interrupted run")


def test_5_outputs_that_are_links_are_refused(vo_run: Path, tmp_path: Path) -> None:
    """Defect 5: `view --save` onto a link overwrote its target (and so would any output)."""
    target = tmp_path / "victim.rrd"
    target.write_bytes(b"precious")
    link = tmp_path / "link.rrd"
    link.symlink_to(target)
    code, _o, err = _cli("view", vo_run, "--save", link, "--force")
    _one_line_error(code, err, "symbolic link")
    link2 = tmp_path / "link.csv"
    link2.symlink_to(target)
    code, _o, err = _cli("export", vo_run, "--topic", "/vo/pose", "-o", link2, "--force")
    _one_line_error(code, err, "symbolic link")
    assert target.read_bytes() == b"precious"


def test_6_a_failed_view_keeps_the_good_rrd(vo_run: Path, tmp_path: Path) -> None:
    """Defect 6: `view --save` wrote in place: a failed view replaced a good .rrd with a 3 KB stub."""
    good = tmp_path / "good.rrd"
    code, _o, err = _cli("view", vo_run, "--save", good)
    assert code == 0, err
    before = good.read_bytes()
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"not a recording")
    code, _o, err = _cli("view", vo_run, bogus, "--save", good, "--force")
    _one_line_error(code, err, "not a readable MCAP recording")
    assert good.read_bytes() == before and _leftovers(tmp_path) == []


# --- 7. replay over its own input -----------------------------------------------------------------

def test_7_replay_refuses_to_overwrite_its_own_input_chain(vo_run: Path, rec: Path, tmp_path: Path) -> None:
    """Defect 7: `replay -o <its own input> --force` destroyed the input and reported "identical"."""
    before_run, before_rec = vo_run.read_bytes(), rec.read_bytes()
    for target in (vo_run, rec):
        code, _o, err = _cli("replay", vo_run, "--stage", "vo", "-o", target, "--force")
        _one_line_error(code, err, "input chain")
    assert vo_run.read_bytes() == before_run and rec.read_bytes() == before_rec


# --- 8. one-line errors ---------------------------------------------------------------------------

def test_8_negative_and_huge_times_are_one_line_errors(images: Path, tmp_path: Path) -> None:
    """Defect 8: negative or huge times (--times, --fps 1e-12, odometry csv) gave tracebacks."""
    times = tmp_path / "times.txt"
    times.write_text("\n".join(["-1.0"] + [f"{i}.0" for i in range(FRAMES - 1)]) + "\n")
    code, _o, err = _cli("ingest", images, "--times", times, "-o", tmp_path / "a.mcap")
    _one_line_error(code, err, "is negative")
    code, _o, err = _cli("ingest", images, "--fps", "1e-12", "-o", tmp_path / "b.mcap")
    _one_line_error(code, err, "beyond what a recording holds")
    for t0 in ("-0.5", "1e20"):
        csv = tmp_path / f"odo{t0}.csv"
        csv.write_text(f"t,trans,dyaw,dz\n{t0},1,0,0\n{1e21 if t0 == '1e20' else 3.0},1,0,0\n")
        code, _o, err = _cli("ingest", "--odometry", csv, "--odometry-format", "csv", "-o", tmp_path / "c.mcap")
        _one_line_error(code, err, f"{csv}:2" if t0 == "1e20" else f"{csv}: pose 1: time -0.5 s is negative")
    assert _leftovers(tmp_path) == [] and not list(tmp_path.glob("*.mcap"))


def test_8_read_only_folder_and_full_disk_are_one_line_errors(rec: Path, vo_run: Path, tmp_path: Path) -> None:
    """Defect 8 (and 9): a read-only output folder or a full disk (ulimit -f) gave tracebacks and left
    .partial files from run, ingest, export and eval."""
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() != 0:  # root writes into read-only folders; the error path is the same one
        ro.chmod(0o555)
        code, _o, err = _cli("run", rec, "--stages", "vo", "-o", ro / "x.mcap")
        _one_line_error(code, err, "cannot write")
        ro.chmod(0o755)
    small = tmp_path / "small"
    small.mkdir()
    images_dir = Path(Recording(rec).metadata["pipeline.source"]["path"])
    for args, fsize in ((["run", rec, "--stages", "vo", "--flat", "-o", small / "r.mcap"], 20_000),
                        (["ingest", images_dir, "--fps", "10", "-o", small / "i.mcap"], 20_000),
                        (["export", rec, "--topic", "/camera/image", "-o", small / "e.csv"], 300)):
        p = _subprocess(*args, fsize=fsize)
        assert p.returncode != 0 and "Traceback" not in p.stderr, (args, p.stderr)
        assert p.stderr.startswith("error: ") and p.stderr.count("\n") == 1, p.stderr
        assert "file-size limit" in p.stderr or "File too large" in p.stderr, p.stderr
    assert sorted(p.name for p in small.iterdir()) == []


def test_8_garbage_schema_record_is_one_line(vo_run: Path, tmp_path: Path) -> None:
    """Defect 8: a garbage schema record gave a traceback."""
    bad = _copy_with(vo_run, tmp_path / "garbage.mcap", schema_data={"/vo/pose": b"\x0a\xff\xff\xff garbage"})
    code, _o, err = _cli("export", bad, "--topic", "/vo/pose")
    _one_line_error(code, err, "unusable schema record")


def test_8_corrupt_message_in_replays_diff_is_one_line(vo_run: Path, tmp_path: Path) -> None:
    """Defect 8: a corrupt message met by replay's diff gave a traceback; and (9) a failed export left
    NAME.csv.partial behind, which the next export blamed on an interrupted run."""
    r = Recording(vo_run)
    with RecordingWriter(tmp_path / "corrupt.mcap") as w:
        for topic, info in r.channels.items():
            w.add_channel(topic, info.schema, message_encoding=info.message_encoding, metadata=info.metadata)
        for name, data in r.metadata.items():
            if name != "pipeline.parent":
                w.add_metadata(name, data)
        for a in r.attachments():
            w.add_attachment(a.name, a.media_type, a.data)
        for m in r.messages():
            data = b"\xff\xff\xff\xff\xff" if (m.topic == "/vo/odometry" and m.frame == 5) else m.data
            w.write_raw(m.topic, data, m.frame, m.log_time)
    code, _o, err = _cli("replay", tmp_path / "corrupt.mcap", "--stage", "vo", "--set", "vo.fov_deg=80",
                         "-o", tmp_path / "rp.mcap")
    _one_line_error(code, err, "at frame 5")
    code, _o, err = _cli("export", tmp_path / "corrupt.mcap", "--topic", "/vo/odometry", "-o", tmp_path / "o.csv")
    _one_line_error(code, err, "at frame 5")
    assert _leftovers(tmp_path) == [] and not (tmp_path / "o.csv").exists()
    code, _o, err = _cli("export", vo_run, "--topic", "/vo/odometry", "-o", tmp_path / "o.csv")
    assert code == 0, err  # no "interrupted run" left to blame


# --- 9. partial files -----------------------------------------------------------------------------

def test_9_eval_writes_nothing_when_export_tum_fails(tmp_path: Path, vo_run: Path) -> None:
    """Defect 9: eval wrote --json and then failed on --export-tum."""
    gt = tmp_path / "gt.txt"  # ground truth: the VO's own poses (the eval must pass to reach the writes)
    code, out, err = _cli("export", vo_run, "--topic", "/vo/pose", "--format", "tum", "-o", gt)
    assert code == 0, err
    folder = tmp_path / "tum"
    folder.mkdir()
    (folder / "vo.vo.tum").write_text("keep")
    code, _o, err = _cli("eval", vo_run, "--gt", gt, "--gt-format", "tum", "--json", tmp_path / "e.json",
                         "--export-tum", folder)
    _one_line_error(code, err, "already exists")
    assert not (tmp_path / "e.json").exists() and (folder / "vo.vo.tum").read_text() == "keep"
    assert _leftovers(tmp_path) == [] and _leftovers(folder) == []


# --- 10. smaller ----------------------------------------------------------------------------------

def test_10_skip_bad_skips_unreadable_files(images: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Defect 10: --skip-bad did not skip unreadable files."""
    real = Path.read_bytes

    def read_bytes(self: Path) -> bytes:
        if self.name == "000003.png":
            raise PermissionError(13, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(Path, "read_bytes", read_bytes)
    code, out, err = _cli("ingest", images, "--fps", "10", "--skip-bad", "-o", tmp_path / "s.mcap")
    assert code == 0, err
    assert "skipped 1 unreadable (000003.png)" in out
    skipped = json.loads(Recording(tmp_path / "s.mcap").metadata["pipeline.source"]["skipped"])
    assert skipped == [{"index": 3, "name": "000003.png", "reason": "unreadable (Permission denied)"}]
    code, _o, err = _cli("ingest", images, "--fps", "10", "-o", tmp_path / "t.mcap")
    _one_line_error(code, err, "000003.png: cannot read (Permission denied); pass --skip-bad")


def test_10_fps_zero_and_every_zero_are_refused(images: Path, tmp_path: Path) -> None:
    """Defect 10: --fps 0 said "pass --fps"; --every 0 was accepted."""
    code, _o, err = _cli("ingest", images, "--fps", "0", "-o", tmp_path / "a.mcap")
    _one_line_error(code, err, "--fps must be a positive number")
    code, _o, err = _cli("ingest", images, "--fps", "10", "--every", "0", "-o", tmp_path / "b.mcap")
    _one_line_error(code, err, "--every must be at least 1, got 0")


def test_10_interrupted_partial_is_not_complete_and_message_does_not_stutter(tmp_path: Path) -> None:
    """Defect 10: inspect called a .partial kept after Ctrl-C "complete"; the Ctrl-C message stuttered."""
    from schemas import StageTiming

    out = tmp_path / "o.mcap"
    with pytest.raises(KeyboardInterrupt) as info, RecordingWriter(out) as w:
        w.add_channel("/x/timing", StageTiming)
        w.write("/x/timing", StageTiming(0, 0, "x", 1.0), 0, 0)
        raise KeyboardInterrupt
    assert str(info.value) == f"what was recorded so far is in {out}.partial"
    code, stdout, err = _cli("inspect", f"{out}.partial")
    assert code == 0, err
    assert stdout.splitlines()[0].endswith("partial (interrupted run)")


def test_10_no_stray_libpng_lines(images: Path, tmp_path: Path) -> None:
    """Defect 10: libpng printed stray lines for a corrupt PNG."""
    folder = tmp_path / "bad"
    write_folder(folder, [f"{i:06d}.png" for i in range(3)])
    data = bytearray((folder / "000001.png").read_bytes())
    data[60:70] = b"\x00" * 10  # inside the image data chunk
    (folder / "000001.png").write_bytes(bytes(data))
    p = _subprocess("ingest", folder, "--fps", "10", "--skip-bad", "-o", tmp_path / "b.mcap")
    assert p.returncode == 0, p.stderr
    assert "libpng" not in p.stderr and p.stderr == "", p.stderr
    assert "skipped 1 unreadable (000001.png)" in p.stdout


def test_10_half_truncated_video_warns(tmp_path: Path) -> None:
    """Defect 10: a half-truncated video ingested with no warning."""
    video = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 120))
    assert writer.isOpened()
    for i in range(20):
        writer.write(cv2.cvtColor(textured(i, (120, 160)), cv2.COLOR_GRAY2BGR))
    writer.release()
    data = video.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    code, out, err = _cli("ingest", cut, "-o", tmp_path / "v.mcap")
    assert code == 0, err
    frames = Recording(tmp_path / "v.mcap").channels["/camera/image"].message_count
    assert 0 < frames < 20
    assert f"announces 20 frames but only {frames} decode" in err


def test_10_inspect_prints_no_terminal_escapes(vo_run: Path, tmp_path: Path) -> None:
    """Defect 10: inspect printed terminal escape sequences stored in metadata."""
    evil = _copy_with(vo_run, tmp_path / "evil.mcap", {"note\x1b]0;owned\x07": {"k\x1b[2J": "v\x1b[31mred"}})
    code, out, err = _cli("inspect", evil)
    assert code == 0, err
    assert "\x1b" not in out and "\x07" not in out and "v?[31mred" in out


def test_10_kitti_groundtruth_that_is_not_a_rotation_is_refused(images: Path, tmp_path: Path) -> None:
    """Defect 10: a KITTI ground-truth matrix that is not a rotation was accepted."""
    rows = ["1 0 0 0 0 1 0 0 0 0 1 0"] * FRAMES
    rows[4] = "2 0 0 1 0 1 0 0 0 0 1 0"  # scaled x axis
    gt = tmp_path / "poses.txt"
    gt.write_text("\n".join(rows) + "\n")
    code, _o, err = _cli("ingest", images, "--fps", "10", "--gt", gt, "--gt-format", "kitti", "-o", tmp_path / "g.mcap")
    _one_line_error(code, err, f"{gt}: pose 5: the 3x3 block is not a rotation")


def test_10_run_of_a_truncated_input_records_it(vo_run: Path, tmp_path: Path) -> None:
    """Defect 10: run/replay of a truncated input did not record that their parent was incomplete."""
    flat = tmp_path / "flat.mcap"
    assert _cli("flatten", vo_run, "-o", flat)[0] == 0
    data = flat.read_bytes()
    start, length = _chunk_of(flat, "/camera/image")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: start + length + 100])  # the first chunk whole, the rest lost
    for args in (["run", cut, "--stages", "vo", "-o", tmp_path / "r.mcap"],
                 ["replay", cut, "--stage", "vo", "-o", tmp_path / "rp.mcap"]):
        code, _o, err = _cli(*args)
        assert code == 0, err
        out = Path(args[-1])
        r = Recording(out)
        assert "incomplete" in r.metadata["pipeline.run.summary"]["parent_incomplete"]
        assert r.metadata["pipeline.parent"]["complete"] == "0"


def test_10_ring_coordinates_wrap_in_replays_delta(cells_run: Path, tmp_path: Path) -> None:
    """Defect 10: replay's max |delta| ignored wrap-around on ring coordinates (35.9996 cells reported on
    a 36-cell ring for two positions 0.0004 cells apart across the ring's seam)."""
    from pipeline import codec
    from pipeline.compare import diff_channel
    from schemas import GcState

    r = Recording(cells_run)
    decode = r.decoder("/gcn/state")
    info = r.channels["/gcn/state"]

    def with_z(path: Path, z: float) -> Recording:
        with RecordingWriter(path) as w:
            w.add_channel("/gcn/state", info.schema, metadata=info.metadata)
            for name, data in r.metadata.items():
                if name != "pipeline.parent":
                    w.add_metadata(name, data)
            for m in r.messages(["/gcn/state"]):
                s = codec.from_proto(GcState, decode(m.data))
                w.write("/gcn/state", GcState(**{**s.__dict__, "z_cells": z}), m.frame, m.log_time)
        return Recording(path)

    d = diff_channel(with_z(tmp_path / "a.mcap", 0.0002), with_z(tmp_path / "b.mcap", 35.9998), "/gcn/state")
    z = next(f for f in d.fields if f.field == "z_cells")
    assert z.max_abs == pytest.approx(0.0004, abs=1e-9) and z.frames_differing == 40


# --- the writers beyond recordings: figures, tables, weights, synthetic folders ---------------------
# Each wrote a fixed NAME.partial (or, for synth, moved the old folder to a fixed .NAME.old-PID) and
# renamed it without an fsync; they now go through pipeline.atomic.

def _plant(out: Path) -> Path:
    """A link at the fixed temporary name the old writers used, pointing at a file of someone else's."""
    victim = out.parent / "victim.txt"
    victim.write_text("precious")
    out.with_name(out.name + ".partial").symlink_to(victim)
    return victim


def _write_plot(out: Path) -> None:
    import numpy as np

    from pipeline.plot import Curve, plot_topdown

    xyz = np.c_[np.arange(5.0), np.arange(5.0) ** 2, np.zeros(5)]
    plot_topdown(out, [Curve("gt", xyz, "gt"), Curve("vo", xyz + 0.1, "vo")], "test")


def _write_demo_table(out: Path) -> None:
    from pipeline.commands.demo import _write_table

    _write_table(out, [{"run": "r", "trajectory": "vo", "rmse_m": 1.5}])


def _write_sweep_table(out: Path) -> None:
    from pipeline.sweep.results import _atomic

    _atomic(out, "trial,status\n")


WRITERS = {"plot.png": _write_plot, "results.md": _write_demo_table, "trials.csv": _write_sweep_table}


@pytest.mark.parametrize("name", sorted(WRITERS))
def test_5_figures_and_tables_never_write_through_a_planted_link(tmp_path: Path, name: str) -> None:
    out = tmp_path / name
    victim = _plant(out)
    WRITERS[name](out)
    assert victim.read_text() == "precious"
    assert out.is_file() and not out.is_symlink() and out.stat().st_size > 0
    assert _leftovers(tmp_path) == []  # the planted link was superseded (removed, not followed)


@pytest.mark.parametrize("name", sorted(WRITERS))
def test_9_a_failed_figure_or_table_write_leaves_nothing(tmp_path: Path, name: str,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The disk filling at the fsync before the rename: a one-line error, the old file kept, no
    temporary file left."""
    from pipeline.errors import PipelineError

    out = tmp_path / name
    out.write_text("the old one")

    def full(_fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(PipelineError, match="the disk is full"):
        WRITERS[name](out)
    assert out.read_text() == "the old one"
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]


@pytest.mark.parametrize("name", sorted(WRITERS))
def test_2_two_writers_of_one_figure_or_table_do_not_share_a_temporary_file(
        tmp_path: Path, name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """A second writer runs start to end while the first is about to rename (they shared NAME.partial:
    the first then renamed a file that was gone)."""
    alone = tmp_path / "alone" / name
    alone.parent.mkdir()
    WRITERS[name](alone)
    out = tmp_path / name
    real_replace = os.replace
    interleaved: list[str] = []

    def second_writer_first(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        if not interleaved:
            interleaved.append(str(src))
            WRITERS[name](out)
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", second_writer_first)
    WRITERS[name](out)
    assert interleaved and out.read_bytes() == alone.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["alone", name])


def test_5_training_never_writes_its_weights_through_a_planted_link(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    out = tmp_path / "w.npz"
    victim = _plant(out)
    code, _o, err = _cli("train", "hdcn", "--cells", "25", "--epochs-input", "1", "--epochs", "1",
                         "--epochs-joint", "1", "--sequences", "3", "--fidelity-sequences", "1", "--force",
                         "-o", out)
    assert code == 0, err
    assert victim.read_text() == "precious"
    from stages.cellnet import load_weights

    assert load_weights(out).config.input_size == 25
    assert _leftovers(tmp_path) == []


def test_5_synth_replaces_a_folder_without_following_planted_names(tmp_path: Path) -> None:
    """The old folder was moved to the fixed .NAME.old-PID: anything planted there broke the write."""
    from pipeline.synth.sequence import make_sequence
    from pipeline.synth.writer import write_sequence

    out = tmp_path / "world"
    write_sequence(make_sequence("figure8", 2), out)
    planted = tmp_path / f".world.old-{os.getpid()}"
    planted.mkdir()
    (planted / "keep.txt").write_text("precious")
    write_sequence(make_sequence("figure8", 3), out, force=True)
    assert len(list(out.glob("frame_*.png"))) == 3
    assert (planted / "keep.txt").read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == [planted.name, "world"]
    link = tmp_path / "link"
    link.symlink_to(out)
    code, _o, err = _cli("synth", "--route", "figure8", "--frames", "2", "-o", link, "--force")
    _one_line_error(code, err, "is a symbolic link")
    assert len(list(out.glob("frame_*.png"))) == 3 and link.is_symlink()


def test_9_synth_fsyncs_every_file_and_a_failure_leaves_the_old_folder(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from pipeline.errors import PipelineError
    from pipeline.synth.sequence import make_sequence
    from pipeline.synth.writer import write_sequence

    synced: list[str] = []
    real_fsync = os.fsync

    def count(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}") if os.path.exists("/proc/self/fd") else str(fd))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", count)
    out = tmp_path / "world"
    write_sequence(make_sequence("figure8", 3), out)
    names = {Path(s).name for s in synced}
    assert {"frame_000000.png", "frame_000002.png", "times.txt", "meta.json"} <= names

    def full(_fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(PipelineError, match="the disk is full"):
        write_sequence(make_sequence("figure8", 4), out, force=True)
    assert len(list(out.glob("frame_*.png"))) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["world"]
