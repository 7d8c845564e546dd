"""Training and export (pipeline.training, torch): a smoke run on a synthetic stand-in for the teacher,
byte-identical weights from one seed, and the ONNX step model against the numpy runtime."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from pipeline import training  # noqa: E402
from stages.cellnet import HDCN_CONFIG, CellNet, save_weights  # noqa: E402

NUM = 37
ANGLES = 2 * np.pi * np.arange(NUM) / NUM


def ring_code(theta: np.ndarray) -> np.ndarray:
    """(..., ) angles -> (..., 37) one-hot with linear interpolation between neighbouring cells."""
    pos = np.mod(theta, 2 * np.pi) / (2 * np.pi) * NUM
    lo = np.floor(pos).astype(int) % NUM
    frac = (pos - np.floor(pos))[..., None]
    cells = np.arange(NUM)
    return ((cells == lo[..., None]) * (1 - frac) + (cells == ((lo + 1) % NUM)[..., None]) * frac).astype(np.float32)


def synthetic_batch(length: int, decay: float = 0.8) -> training.MakeBatch:
    """A stand-in for the CANN teacher: a random walk on the ring (random rates, pauses), its ring code
    as input, and as labels the sine and cosine sums of an exponential moving average of the code (a bump
    that lags the input, like the CANN's)."""

    def make(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
        rate = rng.uniform(-0.15, 0.15, (count, length // 25 + 1)).repeat(25, axis=1)[:, :length]
        rate *= rng.random((count, length)) < 0.9
        x = ring_code(rng.uniform(0, 2 * np.pi, (count, 1)) + np.cumsum(rate, axis=1))
        bump = np.empty_like(x)
        bump[:, 0] = x[:, 0]
        for t in range(1, length):
            bump[:, t] = decay * bump[:, t - 1] + (1 - decay) * x[:, t]
        labels = np.stack([bump @ np.sin(ANGLES), bump @ np.cos(ANGLES)], axis=-1)
        return x, labels.astype(np.float32)

    return make


def small_run(epochs: int, seed: int = 0) -> training.TrainResult:
    make = synthetic_batch(100)
    val_x, val_y = make(np.random.default_rng(12345), 3)
    return training.train(HDCN_CONFIG, make, epochs=epochs, sequences_per_epoch=12, val_inputs=val_x,
                          val_labels=val_y, seed=seed, lr=3e-3, batch_size=1, label_scale=0.02,
                          meta={"test": "yes"})


def test_smoke_run_learns() -> None:
    calls: list[int] = []
    make = synthetic_batch(100)
    val_x, val_y = make(np.random.default_rng(12345), 3)
    result = training.train(HDCN_CONFIG, make, epochs=12, sequences_per_epoch=12, val_inputs=val_x,
                            val_labels=val_y, seed=0, lr=3e-3, batch_size=1, progress=calls.append)
    assert calls == [1] * 12
    assert len(result.train_loss) == len(result.val_loss) == 12
    assert result.val_loss[-1] < 0.5 * result.val_loss[0], result.val_loss
    assert result.threads == training.DEFAULT_THREADS and result.seed == 0 and result.wall_s > 0
    # the exported weights are the trained model: the numpy runtime reproduces its validation loss
    y, _ = CellNet(result.weights).run(val_x)
    assert abs(float(np.mean((y - val_y) ** 2)) - result.val_loss[-1]) < 1e-5


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    a, b, c = small_run(3), small_run(3), small_run(3, seed=1)
    for name, arr in a.weights.arrays.items():
        assert arr.tobytes() == b.weights.arrays[name].tobytes(), name
    assert a.train_loss == b.train_loss and a.val_loss == b.val_loss
    assert any(arr.tobytes() != c.weights.arrays[k].tobytes() for k, arr in a.weights.arrays.items())
    save_weights(tmp_path / "a.npz", a.weights)
    save_weights(tmp_path / "b.npz", b.weights)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    assert a.weights.label_scale == 0.02 and a.weights.meta["test"] == "yes" and a.weights.meta["seed"] == "0"


def test_export_and_import_are_inverse() -> None:
    torch.manual_seed(3)
    model = training.build_torch_model(HDCN_CONFIG)
    weights = training.export_weights(model, HDCN_CONFIG)
    again = training.export_weights(training.torch_from_weights(weights), HDCN_CONFIG)
    for name, arr in weights.arrays.items():
        np.testing.assert_array_equal(again.arrays[name], arr)
    b_sum = (model.lstm.bias_ih_l1 + model.lstm.bias_hh_l1).detach().numpy()
    np.testing.assert_allclose(weights.arrays["lstm.1.bias"], b_sum, rtol=0, atol=1e-7)


def test_onnx_step_matches_numpy(tmp_path: Path) -> None:
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    torch.manual_seed(7)
    weights = training.export_weights(training.build_torch_model(HDCN_CONFIG), HDCN_CONFIG, label_scale=0.02)
    path = training.export_onnx(weights, tmp_path / "hdcn.onnx")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hdcn.onnx"]  # one file, no external data
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    names_in, names_out = training.onnx_names(HDCN_CONFIG.lstm_layers)
    assert [i.name for i in session.get_inputs()] == names_in
    assert [o.name for o in session.get_outputs()] == names_out
    net = CellNet(weights)
    rng = np.random.default_rng(0)
    for batch in (1, 2):  # the exported batch axis is dynamic
        state = net.init_state(batch)
        feed = [np.zeros((batch, HDCN_CONFIG.lstm_size), np.float32) for _ in range(2 * HDCN_CONFIG.lstm_layers)]
        for _ in range(25):
            x = ring_code(rng.uniform(0, 2 * np.pi, batch))
            state, y = net.step(state, x)
            out = session.run(None, dict(zip(names_in, [x, *feed])))
            feed = out[1:]
            np.testing.assert_allclose(out[0], y, rtol=0, atol=1e-5)
            for layer in range(HDCN_CONFIG.lstm_layers):
                np.testing.assert_allclose(out[1 + 2 * layer], state.h[layer].T, rtol=0, atol=1e-5)
                np.testing.assert_allclose(out[2 + 2 * layer], state.c[layer].T, rtol=0, atol=1e-5)
