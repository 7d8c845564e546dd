"""hdcn and gcn stages in the full system: learned cells against the teacher on real odometry."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline import codec
from pipeline.cli import main
from pipeline.recording import Recording
from schemas import GcState, HdcState
from stages.fidelity import angle_error_deg


def _cli(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(main, list(args))
    return r.exit_code, r.stdout, r.stderr


def _states(path: Path, topic: str, cls: type) -> list:
    rec = Recording(path)
    dec = rec.decoder(topic)
    return [codec.from_proto(cls, dec(m.data)) for m in rec.messages([topic])]


@pytest.fixture(scope="module")
def cells_runs(kitti_run: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = {}
    for backend in ("ann", "cann"):
        path = tmp_path_factory.mktemp(backend) / f"{backend}.mcap"
        code, _o, err = _cli("run", str(kitti_run), "--stages", "hdcn,gcn", "-o", str(path),
                             "--set", f"hdcn.backend={backend}", "--set", f"gcn.backend={backend}")
        assert code == 0, err
        out[backend] = path
    return out


def _bounds(err: np.ndarray, what: str) -> None:
    assert err.mean() <= 0.5, f"{what}: mean {err.mean():.3f} deg"
    assert np.percentile(err, 99) <= 3.0, f"{what}: p99 {np.percentile(err, 99):.3f} deg"


def test_learned_cells_replicate_the_teacher_on_kitti_odometry(cells_runs: dict[str, Path]) -> None:
    ann = _states(cells_runs["ann"], "/hdcn/state", HdcState)
    cann = _states(cells_runs["cann"], "/hdcn/state", HdcState)
    assert len(ann) == len(cann) == 160
    assert {s.backend for s in ann} == {"ann"} and {s.backend for s in cann} == {"cann"}
    yaw = angle_error_deg([s.yaw_rad for s in ann], [s.yaw_rad for s in cann])
    _bounds(yaw, "hdcn yaw")
    # The input really moves: the drive turns through about 90 degrees and back.
    turned = np.degrees(np.ptp(np.unwrap([s.yaw_input_rad for s in ann])))
    assert turned > 60
    g_ann = _states(cells_runs["ann"], "/gcn/state", GcState)
    g_cann = _states(cells_runs["cann"], "/gcn/state", GcState)
    for axis in "xyz":
        a = np.array([getattr(s, f"{axis}_cells") for s in g_ann]) * 2 * np.pi / 36
        b = np.array([getattr(s, f"{axis}_cells") for s in g_cann]) * 2 * np.pi / 36
        _bounds(angle_error_deg(a, b), f"gcn {axis}")


def test_cells_provenance_names_backend_and_model(cells_runs: dict[str, Path]) -> None:
    md = Recording(cells_runs["ann"]).metadata
    assert md["pipeline.stage.hdcn"]["backend"] == "ann"
    assert len(md["pipeline.stage.hdcn"]["model_sha256"]) == 64
    assert md["pipeline.stage.gcn"]["backend"] == "ann"


def test_replay_gcn_is_byte_identical(cells_runs: dict[str, Path], tmp_path: Path) -> None:
    from helpers import channel_payloads

    out = tmp_path / "replay.mcap"
    code, stdout, err = _cli("replay", "--stage", "gcn", str(cells_runs["ann"]), "-o", str(out))
    assert code == 0, err
    assert "/gcn/state: identical (160 messages)" in stdout
    assert channel_payloads(out)["/gcn/state"] == channel_payloads(cells_runs["ann"])["/gcn/state"]


def test_inference_does_not_import_torch(kitti_run: Path, tmp_path: Path) -> None:
    code = (
        "import sys\n"
        "from click.testing import CliRunner\n"
        "from pipeline.cli import main\n"
        f"r = CliRunner().invoke(main, ['run', {str(kitti_run)!r}, '--stages', 'hdcn,gcn', '-o', "
        f"{str(tmp_path / 'o.mcap')!r}])\n"
        "assert r.exit_code == 0, r.output\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_bad_weights_are_named(kitti_run: Path, tmp_path: Path) -> None:
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"PK\x03\x04 not really a zip")
    code, _o, err = _cli("run", str(kitti_run), "--stages", "hdcn", "-o", str(tmp_path / "o.mcap"),
                         "--set", f"hdcn.weights={corrupt}")
    assert code == 1 and "corrupt.npz" in err and "Traceback" not in err, err
    from models import shipped

    code, _o, err = _cli("run", str(kitti_run), "--stages", "hdcn", "-o", str(tmp_path / "o.mcap"),
                         "--set", f"hdcn.weights={shipped('gcn')}")
    assert code == 1 and "gcn.npz" in err and "needs 37->2" in err, err
    code, _o, err = _cli("run", str(kitti_run), "--stages", "hdcn", "-o", str(tmp_path / "o.mcap"),
                         "--set", "hdcn.weights=/nonexistent/w.npz")
    assert code == 1 and "/nonexistent/w.npz not found" in err, err
    assert not (tmp_path / "o.mcap").exists()
