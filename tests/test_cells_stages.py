"""hdcn and gcn stages in the full system: learned cells against the teacher on real odometry."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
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


def test_decoded_yaw_has_no_lag_behind_the_integrated_input(cells_runs: dict[str, Path], tmp_path: Path) -> None:
    """The paper teacher and the network trained on it: the decoded yaw's lag behind the integrated VO yaw,
    by cross-correlation of the per-frame increments, is at most 0.1 frame on kitti07_f160 (the earlier
    brainpy-example teacher lagged about 10 frames)."""
    import json

    out = tmp_path / "lag.json"
    code, stdout, err = _cli("fidelity", "hdcn", "--sequences", "0", "--run", str(cells_runs["ann"]),
                             "--run", str(cells_runs["cann"]), "--json", str(out))
    assert code == 0, err
    runs = json.loads(out.read_text())["runs"]
    for path, r in runs.items():
        assert r["turned_deg"] > 60 and abs(r["lag_frames"]) <= 0.1, (path, r)
        assert r["mean_abs_deg"] < 1.0, (path, r)
    assert "lags its integrated input by" in stdout
    ann = _states(cells_runs["ann"], "/hdcn/state", HdcState)
    assert len(ann[0].yaw_activity) == 37 and max(ann[5].yaw_activity) > 5  # the learned bump, in U units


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
    assert code == 1 and "gcn.npz" in err and "hdcn needs 1 ring(s) in and 2 decode terms out" in err, err
    code, _o, err = _cli("run", str(kitti_run), "--stages", "hdcn", "-o", str(tmp_path / "o.mcap"),
                         "--set", "hdcn.weights=/nonexistent/w.npz")
    assert code == 1 and "/nonexistent/w.npz not found" in err, err
    assert not (tmp_path / "o.mcap").exists()


# --- the neuroslam backend and visual-template matches -------------------------------------------------


def _run_neuroslam(kitti_run: Path, out: Path, every: int = 1) -> Path:
    from pipeline import config
    from pipeline.runner import run_stages
    from stages.gcn import GcnStage
    from stages.hdcn import HdcnStage

    staged = [(HdcnStage, config.build_params(HdcnStage.Params, "hdcn",
                                              {"backend": "neuroslam", "activity_every": str(every)})),
              (GcnStage, config.build_params(GcnStage.Params, "gcn",
                                             {"backend": "neuroslam", "activity_every": str(every)}))]
    run_stages(Recording(kitti_run), out, staged, command="test")
    return out


@pytest.fixture(scope="module")
def neuroslam_runs(kitti_run: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("neuroslam")
    return _run_neuroslam(kitti_run, base / "a.mcap"), _run_neuroslam(kitti_run, base / "b.mcap")


def test_neuroslam_runs_are_byte_identical(neuroslam_runs: tuple[Path, Path]) -> None:
    from helpers import channel_payloads

    a, b = (channel_payloads(p) for p in neuroslam_runs)
    for topic in ("/hdcn/state", "/gcn/state"):
        assert len(a[topic]) == 160 and a[topic] == b[topic], topic


def test_neuroslam_messages_carry_cells_and_provenance(neuroslam_runs: tuple[Path, Path]) -> None:
    hd = _states(neuroslam_runs[0], "/hdcn/state", HdcState)
    gc = _states(neuroslam_runs[0], "/gcn/state", GcState)
    assert {s.backend for s in hd} == {"neuroslam"} == {s.backend for s in gc}
    for s in (hd[0], hd[-1]):
        sheet = np.array(s.sheet).reshape(s.sheet_shape)
        assert s.sheet_shape == (36, 36) and sheet.sum() == pytest.approx(1.0) and sheet.min() >= 0
        peak = np.unravel_index(int(sheet.argmax()), sheet.shape)
        assert abs((s.yaw_cells - peak[0] + 18) % 36 - 18) < 1.0  # yaw-major: the decode is near the peak
        assert 0 <= s.yaw_cells < 36 and s.yaw_rad == pytest.approx(
            (s.yaw_cells * 2 * np.pi / 36 + np.pi) % (2 * np.pi) - np.pi)
    for s in (gc[0], gc[-1]):
        assert s.cube_shape == (36, 36, 36) and len(s.active_index) == len(s.active_value) > 50
        cube = np.zeros(36**3)
        cube[list(s.active_index)] = s.active_value
        cube = cube.reshape(s.cube_shape)
        assert cube.sum() == pytest.approx(1.0, abs=1e-6) and min(s.active_value) > 0
        x, y, z = np.unravel_index(int(cube.argmax()), cube.shape)  # flat index is x*1296 + y*36 + z
        assert abs((s.x_cells - x + 18) % 36 - 18) < 1.0 and abs((s.y_cells - y + 18) % 36 - 18) < 1.0
    md = Recording(neuroslam_runs[0]).metadata
    for stage in ("hdcn", "gcn"):
        assert md[f"pipeline.stage.{stage}"]["backend"] == "neuroslam"
        assert md[f"pipeline.stage.{stage}"]["version"] == "3"


def test_neuroslam_stages_run_the_matlab_attractors_on_the_vo(neuroslam_runs: tuple[Path, Path],
                                                              kitti_run: Path) -> None:
    """The stages are the maths of stages/neuroslam_cells.py driven as NeuroSLAM's main loop drives it:
    yaw_rot_v and height_v into the sheet, trans_v along the decoded heading yaw_cells * 2 pi / 36."""
    from schemas import VoOdometry
    from stages.neuroslam_cells import CELL_RAD, GridCells3D, YawHeightHdc

    odo = _states(kitti_run, "/vo/odometry", VoOdometry)
    hd = _states(neuroslam_runs[0], "/hdcn/state", HdcState)
    gc = _states(neuroslam_runs[0], "/gcn/state", GcState)
    hdc, cube = YawHeightHdc(), GridCells3D()
    a, g = hdc.init_state(), cube.init_state()
    for o, h, c in zip(odo, hd, gc, strict=True):
        a = hdc.step(a, o.yaw_rot_v_rad, o.height_v)
        (yaw, height), _ = hdc.decode(a)
        g = cube.step(g, o.trans_v, yaw * CELL_RAD, o.height_v)
        assert (h.yaw_cells, h.height_cells) == (yaw, height)
        assert (c.x_cells, c.y_cells, c.z_cells) == tuple(cube.decode(g)[0]) and c.heading_rad == yaw * CELL_RAD
    # The drive turns through ~75 degrees and back, and the grid cells travel far: the run is not trivial.
    assert max(s.yaw_cells for s in hd) > 7 and np.ptp([s.y_cells for s in gc]) > 5


def _frame(i: int, trans_v: float = 0.0, yaw_v: float = 0.0, match: object | None = None):
    from pipeline.stage import FrameInputs
    from schemas import VoOdometry

    messages: dict[str, object] = {"/vo/odometry": VoOdometry(frame=i, trans_v=trans_v, yaw_rot_v_rad=yaw_v)}
    if match is not None:
        messages["/vt/match"] = match
    return FrameInputs(i, i * 1000, messages, "test")


def _match(inject: bool = True, **stored: float):
    from schemas import VtMatch

    return VtMatch(stored_gc_valid=True, stored_hdc_valid=True, template_id=3, inject=inject,
                   energy=0.0939 if inject else 0.0, decay=0.5, **stored)


def test_neuroslam_backends_inject_the_templates_energy() -> None:
    """Section c/d step 1: the match's energy lands at the stored cell (MATLAB rounding) before excitation."""
    from stages.gcn import GcnParams, GcnStage
    from stages.hdcn import HdcnParams, HdcnStage
    from stages.neuroslam_cells import GridCells3D, YawHeightHdc

    m = _match(hdc_yaw_cells=2.5, hdc_height_cells=35.2, gc_x_cells=15.5, gc_y_cells=19.49, gc_z_cells=17.0)
    stage = HdcnStage()
    for params, expect_inject in ((HdcnParams(backend="neuroslam"), True),
                                  (HdcnParams(backend="neuroslam", vt_inject=False), False)):
        ctx = stage.setup(params)
        st, _ = stage.step(ctx, stage.init(ctx), _frame(0, yaw_v=0.01, match=m))
        sheet = YawHeightHdc().init_state()
        if expect_inject:
            sheet[3, 35] += 0.0939  # round half away from zero: 2.5 -> 3
        np.testing.assert_array_equal(st.cells, YawHeightHdc().step(sheet, 0.01, 0.0))
    ctx = stage.setup(HdcnParams(backend="neuroslam"))
    st, _ = stage.step(ctx, stage.init(ctx), _frame(0, match=_match(inject=False, hdc_yaw_cells=9.0)))
    np.testing.assert_array_equal(st.cells, YawHeightHdc().step(YawHeightHdc().init_state(), 0.0, 0.0))
    gstage = GcnStage()
    ctx = gstage.setup(GcnParams(backend="neuroslam"))
    st, out = gstage.step(ctx, gstage.init(ctx), _frame(0, trans_v=0.3, match=m))
    cube = GridCells3D().init_state()
    cube[16, 19, 17] += 0.0939
    np.testing.assert_array_equal(st.cells, GridCells3D().step(cube, 0.3, 0.0, 0.0))
    assert out["/gcn/state"].heading_rad == 0.0  # no /hdcn/state: the VO's integrated yaw


@pytest.mark.parametrize("backend", ["ann", "cann"])
def test_learned_hdcn_is_pulled_toward_the_templates_state(backend: str) -> None:
    """The learned backends' correction: stored - decoded = delta cells shifts the integrated input by
    vt_gain * delta * exp(-delta^2 / (2 sigma^2)) per injecting frame, so the decoded yaw converges on a close
    stored state and hardly notices a far one (a likely false match)."""
    from stages import learned_cells as lc
    from stages.hdcn import HdcnParams, HdcnStage

    stage = HdcnStage()
    ctx = stage.setup(HdcnParams(backend=backend, vt_rule="gaussian"))

    def settle() -> tuple[object, HdcState]:
        st, out = stage.init(ctx), None
        for i in range(20):
            st, out = stage.step(ctx, st, _frame(i))
        return st, out["/hdcn/state"]

    def pull(offset: float, frames: int) -> tuple[list[float], HdcState, HdcState]:
        st, first = settle()
        stored = (first.yaw_cells + offset) % 36
        dists, msg0 = [], None
        for i in range(20, 20 + frames):
            st, out = stage.step(ctx, st, _frame(i, match=_match(hdc_yaw_cells=stored,
                                                                  hdc_height_cells=first.height_cells)))
            msg = out["/hdcn/state"]
            msg0 = msg0 or msg
            dists.append(abs((stored - msg.yaw_cells + 18) % 36 - 18))
        return dists, first, msg0

    dists, first, msg0 = pull(2.0, 40)
    shift = lc.vt_pull((first.yaw_cells + 2.0) % 36, first.yaw_cells, 0.2, 3.0)
    assert shift == pytest.approx(0.2 * 2.0 * np.exp(-4 / 18))
    assert msg0.yaw_input_rad == pytest.approx(first.yaw_input_rad + shift * 2 * np.pi / 36, abs=1e-12)
    assert dists[-1] < 0.2 * dists[0] and dists[-1] < 0.3
    far, _, _ = pull(15.0, 40)
    assert abs(far[-1] - far[0]) < 0.01  # exp(-15^2 / 18): a far template barely pulls
    st, settled = settle()
    st, out = stage.step(ctx, st, _frame(20, match=_match(inject=False, hdc_yaw_cells=(settled.yaw_cells + 2) % 36)))
    assert out["/hdcn/state"].yaw_input_rad == settled.yaw_input_rad  # a template that does not inject


def test_learned_gcn_is_pulled_toward_the_templates_state() -> None:
    from stages.gcn import GcnParams, GcnStage

    stage = GcnStage()
    ctx = stage.setup(GcnParams(backend="ann", vt_rule="gaussian"))
    st = stage.init(ctx)
    for i in range(20):
        st, out = stage.step(ctx, st, _frame(i))
    start = out["/gcn/state"]
    target = np.array([start.x_cells + 2.0, start.y_cells - 1.5, start.z_cells + 1.0]) % 36
    m = _match(gc_x_cells=target[0], gc_y_cells=target[1], gc_z_cells=target[2])
    gaps = []
    for i in range(20, 60):
        st, out = stage.step(ctx, st, _frame(i, match=m))
        s = out["/gcn/state"]
        gaps.append(np.abs((target - [s.x_cells, s.y_cells, s.z_cells] + 18) % 36 - 18))
    assert np.all(gaps[-1] < 0.2 * gaps[0]) and gaps[-1].max() < 0.3


@pytest.mark.parametrize("backend", ["ann", "cann"])
def test_learned_hdcn_follows_the_authors_closure_rule(backend: str) -> None:
    """The default rule (authors-code.md section 3): x = stored - decoded in NeuroSLAM cells over (yaw,
    height); the input shifts by m / (1 + m) x with m = 0.2 exp(-|x|^2 / 9.1), nothing beyond 9 cells."""
    from stages import learned_cells as lc
    from stages.hdcn import HdcnParams, HdcnStage

    stage = HdcnStage()
    p = HdcnParams(backend=backend)
    assert p.vt_rule == "authors"
    ctx = stage.setup(p)
    st, out = stage.init(ctx), None
    for i in range(20):
        st, out = stage.step(ctx, st, _frame(i, yaw_v=0.01))
    here = out["/hdcn/state"]
    for dy, dh in ((1.0, 0.0), (2.0, 1.0), (5.0, 0.0), (6.0, 7.0)):
        m = _match(hdc_yaw_cells=(here.yaw_cells + dy) % 36, hdc_height_cells=(here.height_cells + dh) % 36)
        moved, _ = stage.step(ctx, st, _frame(20, yaw_v=0.01, match=m))
        plain, _ = stage.step(ctx, st, _frame(20, yaw_v=0.01))
        r2 = dy * dy + dh * dh
        k = 0.0 if r2 > 81 else 0.2 * np.exp(-r2 / 9.1) / (1 + 0.2 * np.exp(-r2 / 9.1))
        assert moved.yaw_in - plain.yaw_in == pytest.approx(k * dy * 2 * np.pi / 36, abs=1e-9)
        assert moved.height_in - plain.height_in == pytest.approx(k * dh * 2 * np.pi / 36, abs=1e-9)
    assert lc.vt_shift((1.0,), (0.0,), p)[0] == pytest.approx(0.1520, abs=1e-3)  # 0.15 cells at 1 cell
    assert lc.vt_shift((5.0,), (0.0,), p)[0] == pytest.approx(0.0633, abs=1e-3)  # 0.06 at 5


def test_neuroslam_parameters_are_checked() -> None:
    from pipeline import config
    from stages.gcn import GcnStage
    from stages.hdcn import HdcnStage

    with pytest.raises(config.ConfigError, match="cells_per_ring must be 36 for backend neuroslam"):
        config.build_params(HdcnStage.Params, "hdcn", {"backend": "neuroslam", "cells_per_ring": "37"})
    with pytest.raises(config.ConfigError, match="vt_gain must be in"):
        config.build_params(GcnStage.Params, "gcn", {"vt_gain": "1.5"})
    with pytest.raises(config.ConfigError, match="vt_sigma_cells must be positive"):
        config.build_params(GcnStage.Params, "gcn", {"vt_sigma_cells": "0"})
    with pytest.raises(config.ConfigError, match="vt_rule must be one of authors, gaussian"):
        config.build_params(GcnStage.Params, "gcn", {"vt_rule": "other"})


def test_backend_blocks_are_nested_recorded_and_overridable() -> None:
    """Each backend's own parameters sit in a nested block: --set hdcn.neuroslam.excit_sigma=2 reaches the
    attractor, the canonical JSON records the block, and a recorded JSON builds the same parameters."""
    from pipeline import config
    from stages.gcn import GcnStage
    from stages.hdcn import HdcnStage
    from stages.neuroslam_cells import YawHeightHdc

    p = config.build_params(HdcnStage.Params, "hdcn", {"backend": "neuroslam", "neuroslam.excit_sigma": "2.0",
                                                       "neuroslam.packet": "4"})
    assert p.neuroslam == YawHeightHdc(excit_sigma=2.0, packet=4)
    recorded = config.canonical_json(p)
    assert '"neuroslam":{"excit_sigma":2.0,' in recorded and '"cann":{"cells":37,"teacher":"paper"}' in recorded
    assert config.params_from_json(HdcnStage.Params, "hdcn", recorded) == p
    stage = HdcnStage()
    ctx = stage.setup(p)
    st, _ = stage.step(ctx, stage.init(ctx), _frame(0, yaw_v=0.05))
    np.testing.assert_array_equal(st.cells, YawHeightHdc(excit_sigma=2.0, packet=4).step(
        YawHeightHdc().init_state(), 0.05, 0.0))
    g = config.build_params(GcnStage.Params, "gcn", {"backend": "cann", "cann.teacher": "brainpy-example",
                                                     "cann.cells": "25"})
    prov = GcnStage().provenance(GcnStage().setup(g))
    assert prov["teacher"] == "brainpy-example" and prov["cells"] == "25" and '"J0": 4.0' in prov["teacher_params"]
    with pytest.raises(config.ConfigError, match="stage hdcn.neuroslam has no parameter bogus"):
        config.build_params(HdcnStage.Params, "hdcn", {"neuroslam.bogus": "1"})


def test_weights_are_attached_and_replay_uses_them_when_the_file_changed(kitti_run: Path, tmp_path: Path) -> None:
    """Architecture (provenance): the weights are an attachment, so a recording replays on a machine
    that has only the recording, even after the weights file it names was replaced."""
    import shutil

    from click.testing import CliRunner

    from helpers import channel_payloads
    from models import shipped
    from pipeline import config, provenance
    from pipeline.cli import main
    from pipeline.recording import Recording
    from pipeline.runner import run_stages
    from stages import HdcnStage
    from stages.cellnet import weights_sha256

    own = tmp_path / "my-hdcn.npz"
    shutil.copy(shipped("hdcn"), own)
    run = tmp_path / "run.mcap"
    run_stages(Recording(kitti_run), run, [(HdcnStage, config.build_params(HdcnStage.Params, "hdcn",
                                                                            {"weights": str(own)}))], command="t")
    sha = weights_sha256(own)
    names = [a.name for a in Recording(run).attachments()]
    assert names.count(provenance.model_attachment_name(sha)) == 1
    own.write_bytes(shipped("gcn").read_bytes())  # the file the run names now holds other weights
    out = tmp_path / "replayed.mcap"
    result = CliRunner().invoke(main, ["replay", "--stage", "hdcn", str(run), "-o", str(out), "--viz", "none"])
    assert result.exit_code == 0, result.output
    assert "replays with the weights attached to the recording" in result.output
    assert channel_payloads(out)["/hdcn/state"] == channel_payloads(run)["/hdcn/state"]


def test_each_cell_stage_uses_only_its_own_stored_group() -> None:
    """A run with vt and only one cell stage (e.g. vo,vt,hdcn) stores a real head-direction state but no
    grid state: hdcn still takes the template, gcn ignores it (review: one flag for both muted hdcn)."""
    from stages.gcn import GcnParams, GcnStage
    from stages.hdcn import HdcnParams, HdcnStage
    from stages.neuroslam_cells import GridCells3D, YawHeightHdc

    m = replace(_match(hdc_yaw_cells=2.0, gc_x_cells=15.0, gc_y_cells=19.0, gc_z_cells=17.0), stored_gc_valid=False)
    stage = HdcnStage()
    ctx = stage.setup(HdcnParams(backend="neuroslam"))
    st, _ = stage.step(ctx, stage.init(ctx), _frame(0, match=m))
    sheet = YawHeightHdc().init_state()
    sheet[2, 0] += 0.0939
    np.testing.assert_array_equal(st.cells, YawHeightHdc().step(sheet, 0.0, 0.0))
    gstage = GcnStage()
    ctx = gstage.setup(GcnParams(backend="neuroslam"))
    st, _ = gstage.step(ctx, gstage.init(ctx), _frame(0, trans_v=0.3, match=m))
    np.testing.assert_array_equal(st.cells, GridCells3D().step(GridCells3D().init_state(), 0.3, 0.0, 0.0))


def test_learned_pull_reads_the_stored_state_in_the_stages_own_cell_units() -> None:
    """With cells_per_ring = 72 the stored cells (this stage's own output) are rescaled to NeuroSLAM's 36
    before the pull: a template stored at the decoded state itself pulls nothing."""
    from stages.hdcn import HdcnParams, HdcnStage

    stage = HdcnStage()
    ctx = stage.setup(HdcnParams(backend="cann", cells_per_ring=72.0))
    st, out = stage.init(ctx), None
    for i in range(20):
        st, out = stage.step(ctx, st, _frame(i, yaw_v=0.02))
    here = out["/hdcn/state"]
    st2, _ = stage.step(ctx, st, _frame(20, match=_match(hdc_yaw_cells=here.yaw_cells,
                                                          hdc_height_cells=here.height_cells)))
    st3, _ = stage.step(ctx, st, _frame(20))
    assert abs(st2.yaw_in - st3.yaw_in) < 1e-9 and abs(st2.height_in - st3.height_in) < 1e-9


def test_compare_teacher_records_and_paints_both_bumps() -> None:
    """ann with compare_teacher: the teacher runs on the same input; both activities are recorded, agree
    (correlation >= 0.99, decoded yaw within a degree) and are painted side by side in the ring view."""
    pytest.importorskip("rerun")
    from pipeline.viz.painters import HdcPainter, Style
    from stages.hdcn import HdcnParams, HdcnStage

    stage = HdcnStage()
    ctx = stage.setup(HdcnParams(compare_teacher=True))
    st, msgs = stage.init(ctx), []
    for i in range(60):
        st, out = stage.step(ctx, st, _frame(i, yaw_v=0.03))
        msgs.append(out["/hdcn/state"])
    a = np.array([m.yaw_activity for m in msgs])
    t = np.array([m.teacher_yaw_activity for m in msgs])
    assert a.shape == t.shape == (60, 37)
    assert np.corrcoef(a.ravel(), t.ravel())[0, 1] >= 0.99
    assert angle_error_deg([m.yaw_rad for m in msgs], [m.teacher_yaw_rad for m in msgs]).max() < 1.0
    paints = HdcPainter("/hdcn/state", Style()).paint(np.arange(60), np.arange(60) * 1000, msgs)
    entities = {p.entity for p in paints}
    assert {"/hdcn/state/rings", "/hdcn/state/teacher_rings"} <= entities
    ctx = stage.setup(HdcnParams())
    st, out = stage.step(ctx, stage.init(ctx), _frame(0))
    assert out["/hdcn/state"].teacher_yaw_activity == () and len(out["/hdcn/state"].yaw_activity) == 37


def test_ring_tracking_rms_removes_the_offset_and_wraps() -> None:
    """Closed forms: a constant offset (across the wrap) is no error; +-e about it gives e; half the
    samples 0.6 of a turn ahead (that is 0.4 behind) sit 0.2 of a turn either side of the circular mean
    offset, so the RMS is 0.2 of a turn, not the 0.3 an unwrapped difference would give."""
    import math

    from stages.fidelity import ring_tracking_rms

    ref = np.linspace(0.0, 100.0, 400)
    assert ring_tracking_rms((ref + 17.0) % 36.0, ref % 36.0, 36.0) == pytest.approx(0.0, abs=1e-9)
    wiggle = np.where(np.arange(400) % 2 == 0, 0.5, -0.5)
    assert ring_tracking_rms((ref + 35.0 + wiggle) % 36.0, ref, 36.0) == pytest.approx(0.5, abs=1e-9)
    ahead = np.where(np.arange(400) % 2 == 0, 0.6, 0.0) * 2 * np.pi
    assert math.degrees(ring_tracking_rms(ref + ahead, ref, 2 * np.pi)) == pytest.approx(72.0, abs=1e-6)
    assert math.isnan(ring_tracking_rms(np.zeros(0), np.zeros(0), 36.0))
