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


# --- stage-wise training (the authors' recipe) -------------------------------------------------------


def _stagewise_data(count: int, seed: int):
    from stages import cell_data
    from stages.cann import teacher_params
    from stages.sequences import random_batch

    tp = teacher_params("paper", 13)
    pos, _ = random_batch(np.random.default_rng(seed), count, 60)
    return tp, training.StagewiseData(*cell_data.stagewise_hdcn(tp, pos))


def test_stagewise_export_is_the_torch_model_and_decodes_its_activity() -> None:
    """The numpy runtime of the exported weights (W2 folded into the LSTM, [identity; readout] out) equals
    the torch model's LSTM output, and its last two outputs are eq. 7 over that activity."""
    from stages import cell_data

    tp, data = _stagewise_data(6, 1)
    readout = cell_data.readout(tp, 1)
    result = training.train_stagewise(data, data, readout, layers=2, epochs_input=3, epochs_lstm=3, epochs_joint=2,
                                      seed=2, label_scale=cell_data.HDCN_ACTIVITY_SCALE)
    w = result.weights
    assert w.meta["activity_size"] == "13" and w.config.output_size == 15 and w.config.fc_sizes == (13,)
    assert len(result.val_loss) == 8 and result.val_loss[-1] < result.val_loss[3]  # the LSTM stages learn
    y, _ = CellNet(w).run(data.inputs)
    act, terms = cell_data.split_outputs(np.asarray(y, np.float64), 13)
    np.testing.assert_allclose(terms, act @ readout.T, rtol=1e-5, atol=1e-6)
    again = training.train_stagewise(data, data, readout, layers=2, epochs_input=3, epochs_lstm=3, epochs_joint=2,
                                     seed=2, label_scale=cell_data.HDCN_ACTIVITY_SCALE)
    for name, arr in w.arrays.items():
        np.testing.assert_array_equal(arr, again.weights.arrays[name])


def test_stagewise_fold_of_the_input_net_is_exact() -> None:
    """W_ih (W2 relu(W1 x)) == (W_ih W2) relu(W1 x): the runtime's activity equals the torch model's."""
    from stages import cell_data

    tp, data = _stagewise_data(3, 4)
    torch.manual_seed(3)
    model = training.StagewiseModule(13, 13, 13, 2)
    w = training.export_stagewise(model, cell_data.readout(tp, 1))
    y, _ = CellNet(w).run(data.inputs)
    with torch.no_grad():
        ref = model(torch.from_numpy(data.inputs)).numpy()
    np.testing.assert_allclose(np.asarray(y)[..., :13], ref, atol=2e-6)
