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


@pytest.mark.parametrize("network", ["hdcn", "gcn"])
def test_shipped_weights_carry_their_training_record(network: str) -> None:
    path = shipped(network)
    record = json.loads(path.with_suffix(".train.json").read_text())
    assert record["weights_sha256"] == weights_sha256(path)
    assert record["network"] == network and len(record["val_loss"]) == record["recipe"]["epochs"]
    assert record["val_loss"][-1] < 0.1 * record["val_loss"][0]
    figures = [record["fidelity"]] if network == "hdcn" else [record["fidelity"][a] for a in "xyz"]
    for f in figures:
        assert f["sequences"] >= 20 and f["steps"] >= 20 * 3750 * 0.9
        assert f["mean_abs_deg"] <= 0.5 and f["p99_abs_deg"] <= 3.0


@pytest.mark.parametrize("network,length", [("hdcn", 1500), ("gcn", 600)])
def test_shipped_weights_replicate_the_teacher_on_fresh_sequences(network: str, length: int, tmp_path: Path) -> None:
    out = tmp_path / "f.json"
    code, stdout, err = _cli("fidelity", network, "--sequences", "3", "--length", str(length), "--seed", "11",
                             "--json", str(out))
    assert code == 0, err
    fid = json.loads(out.read_text())
    for f in ([fid] if network == "hdcn" else [fid[a] for a in "xyz"]):
        assert f["sequences"] == 3 and f["steps"] > 2.5 * length
        assert f["mean_abs_deg"] <= 0.5 and f["p99_abs_deg"] <= 3.0, f


def test_train_smoke_is_deterministic(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    shas = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.npz"
        code, stdout, err = _cli("train", "hdcn", "--epochs", "3", "--sequences", "4", "--seed", "5",
                                 "--fidelity-sequences", "1", "-o", str(out))
        assert code == 0, err
        record = json.loads(out.with_suffix(".train.json").read_text())
        assert record["recipe"]["epochs"] == 3 and len(record["train_loss"]) == 3
        assert record["weights_sha256"] == weights_sha256(out)
        shas.append(record["weights_sha256"])
    assert shas[0] == shas[1]
    code, _o, err = _cli("train", "hdcn", "--epochs", "1", "-o", str(tmp_path / "a.npz"))
    assert code == 1 and "already exists" in err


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
        x = rng.random((1, 37), dtype=np.float32)
        state, y = net.step(state, x)
        outs = sess.run(None, {in_names[0]: x, **feeds_state})
        np.testing.assert_allclose(outs[0], y, atol=1e-5)
        feeds_state = dict(zip(in_names[1:], outs[1:]))
