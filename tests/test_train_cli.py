"""The learned-cell commands: train (smoke), fidelity of the shipped weights, ONNX export."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from models import shipped
from pipeline.cli import main
from stages.cellnet import weights_sha256


def _cli(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(main, list(args))
    return r.exit_code, r.stdout, r.stderr


# The fidelity targets against the paper teacher (20 sequences of 3,750-5,000 steps, 37 cells):
# decode (mean, p99) in degrees per ring or axis, and the activity correlation.
TARGETS = {"hdcn": (0.1, 0.5), "gcn": (0.2, 1.0)}


def _figures(network: str, fid: dict) -> list[dict]:
    return [fid] if network == "hdcn" else [fid[a] for a in "xyz"]


@pytest.mark.parametrize("network", ["hdcn", "gcn"])
def test_shipped_weights_carry_their_training_record(network: str) -> None:
    """The default weights: trained stage-wise on the paper teacher at 37 cells, the teacher and the
    sequence generator recorded in the weights and the record, and the fidelity targets met."""
    from stages.cann import teacher_params
    from stages.cellnet import load_weights

    path = shipped(network)
    record = json.loads(path.with_suffix(".train.json").read_text())
    assert record["weights_sha256"] == weights_sha256(path)
    assert record["network"] == network and record["teacher"] == teacher_params("paper").to_dict()
    assert record["sequence_generator"]["max_rate"] > 0 and record["recipe"]["teacher"] == "paper"
    stages = record["recipe"]["epochs_input"] + record["recipe"]["epochs"] + record["recipe"]["epochs_joint"]
    assert len(record["val_loss"]) == stages and record["val_loss"][-1] < 0.05 * max(record["val_loss"])
    meta = load_weights(path).meta
    assert json.loads(meta["teacher"]) == record["teacher"]
    assert json.loads(meta["sequences"]) == record["sequence_generator"]
    mean, p99 = TARGETS[network]
    for f in _figures(network, record["fidelity"]):
        assert f["sequences"] == 20 and f["steps"] >= 20 * 3750 * 0.9
        assert f["mean_abs_deg"] <= mean and f["p99_abs_deg"] <= p99, f
    assert record["fidelity"]["activity_corr"] >= 0.99


@pytest.mark.parametrize("network,length", [("hdcn", 1500), ("gcn", 600)])
def test_shipped_weights_replicate_the_teacher_on_fresh_sequences(network: str, length: int, tmp_path: Path) -> None:
    out = tmp_path / "f.json"
    code, stdout, err = _cli("fidelity", network, "--sequences", "3", "--length", str(length), "--seed", "11",
                             "--json", str(out))
    assert code == 0, err
    assert "teacher paper, 37 cells" in stdout
    fid = json.loads(out.read_text())
    mean, p99 = TARGETS[network]
    for f in _figures(network, fid):
        assert f["sequences"] == 3 and f["steps"] > 2.5 * length
        assert f["mean_abs_deg"] <= 2 * mean and f["p99_abs_deg"] <= 2 * p99, f
    assert fid["activity_corr"] >= 0.99


def test_old_weights_stay_available_under_their_teacher(tmp_path: Path) -> None:
    """The earlier end-to-end weights, by variant name: measured against the teacher they were trained
    on (recorded as brainpy-example), they still replicate it; against the paper teacher they do not."""
    code, stdout, err = _cli("fidelity", "hdcn", "--weights", "brainpy-example", "--sequences", "2",
                             "--length", "1500", "--json", str(tmp_path / "old.json"))
    assert code == 0, err
    assert "teacher brainpy-example, 37 cells" in stdout and "activity correlation n/a" in stdout
    old = json.loads((tmp_path / "old.json").read_text())
    assert old["mean_abs_deg"] <= 0.5
    code, stdout, err = _cli("fidelity", "hdcn", "--weights", "brainpy-example", "--teacher", "paper",
                             "--sequences", "2", "--length", "1500", "--json", str(tmp_path / "vs.json"))
    assert code == 0, err
    assert json.loads((tmp_path / "vs.json").read_text())["mean_abs_deg"] > 5  # the old teacher lags
    code, _o, err = _cli("fidelity", "hdcn", "--weights", "nope")
    assert code == 1 and "hdcn-nope.npz not found" in err


def test_fidelity_plot_draws_the_papers_figures(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    code, stdout, err = _cli("fidelity", "hdcn", "--sequences", "1", "--length", "800", "--plot", str(tmp_path))
    assert code == 0, err
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert names == ["fig6_decoded.png", "fig7_errors.png", "fig8_network_activity.png",
                     "fig9_teacher_activity.png"]
    assert all((tmp_path / n).stat().st_size > 5000 for n in names)


def test_train_smoke_is_deterministic(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    shas = []
    f = tmp_path / "mine.toml"
    f.write_text("[teacher]\nJ0 = 0.5\n")
    for name in ("a", "b"):
        out = tmp_path / f"{name}.npz"
        code, stdout, err = _cli("train", "hdcn", "--teacher", str(f), "--cells", "25", "--epochs-input", "1",
                                 "--epochs", "2", "--epochs-joint", "1", "--sequences", "5", "--seed", "5",
                                 "--fidelity-sequences", "1", "-o", str(out))
        assert code == 0, err
        record = json.loads(out.with_suffix(".train.json").read_text())
        assert record["recipe"]["epochs"] == 2 and len(record["train_loss"]) == 4
        assert record["teacher"]["name"] == "mine" and record["teacher"]["J0"] == 0.5 and record["teacher"]["num"] == 25
        assert record["architecture"]["input_size"] == 25 and record["architecture"]["output_size"] == 25 + 2
        assert record["weights_sha256"] == weights_sha256(out)
        shas.append(record["weights_sha256"])
    assert shas[0] == shas[1]
    code, _o, err = _cli("train", "hdcn", "--epochs", "1", "-o", str(tmp_path / "a.npz"))
    assert code == 1 and "already exists" in err
    code, _o, err = _cli("train", "hdcn", "--teacher", "nope", "-o", str(tmp_path / "c.npz"))
    assert code == 1 and "unknown teacher 'nope'" in err


def test_export_onnx_matches_numpy_runtime(tmp_path: Path) -> None:
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("torch")
    from pipeline.training import onnx_names
    from stages.cellnet import CellNet, load_weights

    out = tmp_path / "hdcn.onnx"
    code, _o, err = _cli("export-onnx", "hdcn", "-o", str(out))
    assert code == 0, err
    net = CellNet(load_weights(shipped("hdcn")))
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    in_names, _out_names = onnx_names(net.config.lstm_layers)
    rng = np.random.default_rng(0)
    state = net.init_state(1)
    feeds_state = {n: np.zeros((1, net.config.lstm_size), np.float32) for n in in_names[1:]}
    for _ in range(5):
        x = rng.random((1, net.config.input_size), dtype=np.float32)
        state, y = net.step(state, x)
        outs = sess.run(None, {in_names[0]: x, **feeds_state})
        np.testing.assert_allclose(outs[0], y, atol=1e-5)
        feeds_state = dict(zip(in_names[1:], outs[1:]))


def test_shipped_variants_carry_their_teacher_and_cell_count() -> None:
    """models/NETWORK-paper-N.npz: trained on the paper teacher at N cells, recorded as such, loadable by
    variant name, and scored against that teacher (activity correlation >= 0.99)."""
    from stages.cellnet import load_weights
    from stages.learned_cells import cells_of, load_net

    variants = sorted(shipped("hdcn").parent.glob("*-paper-*.npz"))
    assert variants, "no shipped cell-count variants"
    for path in variants:
        network, _teacher, cells = path.stem.split("-")
        record = json.loads(path.with_suffix(".train.json").read_text())
        assert record["weights_sha256"] == weights_sha256(path)
        assert record["teacher"]["name"] == "paper" and record["teacher"]["num"] == int(cells)
        assert json.loads(load_weights(path).meta["teacher"])["num"] == int(cells)
        net, _sha = load_net(network, f"paper-{cells}")
        assert cells_of(net, network) == int(cells)
        assert record["fidelity"]["activity_corr"] >= 0.99 and record["fidelity"]["cells"] == int(cells)
