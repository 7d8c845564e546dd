"""The learned cells' numpy runtime (stages.cellnet): step/run agreement, agreement with torch, the
weights file (round trip, reproducible bytes, every kind of bad file), and that it never imports torch."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from stages.cellnet import (
    GCN_CONFIG,
    HDCN_CONFIG,
    CellNet,
    CellNetConfig,
    CellNetState,
    CellNetWeights,
    WeightsError,
    expected_shapes,
    load_weights,
    save_weights,
    weights_sha256,
)

REPO = Path(__file__).resolve().parents[1]
TINY = CellNetConfig(input_size=5, fc_sizes=(7,), lstm_size=6, lstm_layers=2, head_sizes=(4, 3),
                     head_activation="tanh", output_size=2)
CONFIGS = {
    "hdcn": HDCN_CONFIG,
    "gcn": GCN_CONFIG,
    "hdcn-relu-head": dataclasses.replace(HDCN_CONFIG, head_activation="relu"),
    "tiny-tanh-head": TINY,
    "no-fc-no-head": CellNetConfig(4, (), 5, 1, (), "linear", 3),
}


def random_weights(config: CellNetConfig, seed: int = 0, scale: float = 1.0) -> CellNetWeights:
    """Weights of torch's default scale (uniform within 1/sqrt(fan_in))."""
    rng = np.random.default_rng(seed)
    arrays = {}
    for name, shape in expected_shapes(config).items():
        fan_in = shape[1] if len(shape) == 2 else config.lstm_size
        bound = scale / np.sqrt(fan_in)
        arrays[name] = rng.uniform(-bound, bound, shape).astype(np.float32)
    return CellNetWeights(config, arrays, label_scale=0.02, meta={"made_by": "test"})


def random_state(net: CellNet, batch: int, seed: int = 1) -> CellNetState:
    rng = np.random.default_rng(seed)
    shape = (net.config.lstm_layers, batch, net.config.lstm_size)
    return CellNetState.from_torch(rng.uniform(-0.5, 0.5, shape), rng.uniform(-1, 1, shape))


def inputs(config: CellNetConfig, batch: int, steps: int, seed: int = 2) -> np.ndarray:
    return np.random.default_rng(seed).random((batch, steps, config.input_size)).astype(np.float32)


def stepped(net: CellNet, state: CellNetState, x: np.ndarray) -> tuple[np.ndarray, CellNetState]:
    ys = []
    for t in range(x.shape[1]):
        state, y = net.step(state, x[:, t])
        ys.append(y)
    if not ys:
        return np.zeros((x.shape[0], 0, net.config.output_size), net.dtype), state
    return np.stack(ys, axis=1), state


# --- the runtime --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(CONFIGS))
@pytest.mark.parametrize("batch", [1, 2])
def test_step_and_run_agree(name: str, batch: int) -> None:
    config = CONFIGS[name]
    net = CellNet(random_weights(config, scale=2.0))
    x = inputs(config, batch, 200)
    start = random_state(net, batch)
    y_run, s_run = net.run(x, start)
    y_step, s_step = stepped(net, start, x)
    assert y_run.shape == (batch, 200, config.output_size)
    np.testing.assert_allclose(y_run, y_step, rtol=0, atol=1e-6)
    np.testing.assert_allclose(s_run.h, s_step.h, rtol=0, atol=1e-6)
    np.testing.assert_allclose(s_run.c, s_step.c, rtol=0, atol=1e-6)


@pytest.mark.parametrize("steps", [0, 1, 2, 3, 5])
def test_run_short_sequences_and_chunks(steps: int) -> None:
    """Fewer steps than layers (the wavefront's prologue and epilogue overlap), and chunked runs."""
    net = CellNet(random_weights(HDCN_CONFIG, scale=2.0), chunk=2)
    x = inputs(HDCN_CONFIG, 2, steps)
    start = random_state(net, 2)
    y_run, s_run = net.run(x, start)
    y_step, s_step = stepped(net, start, x)
    assert y_run.shape == (2, steps, 2)
    np.testing.assert_allclose(y_run, y_step, rtol=0, atol=1e-6)
    np.testing.assert_allclose(s_run.c, s_step.c, rtol=0, atol=1e-6)


def test_run_continues_from_its_state() -> None:
    net = CellNet(random_weights(GCN_CONFIG, scale=2.0))
    x = inputs(GCN_CONFIG, 1, 120)
    y_all, s_all = net.run(x)
    y_a, s_a = net.run(x[:, :70])
    y_b, s_b = CellNet(net.weights, chunk=16).run(x[:, 70:], s_a)
    np.testing.assert_allclose(np.concatenate([y_a, y_b], axis=1), y_all, rtol=0, atol=1e-6)
    np.testing.assert_allclose(s_b.h, s_all.h, rtol=0, atol=1e-6)


def test_states_are_values() -> None:
    """A state is never written to; stepping twice from one state gives the same result; states are read-only."""
    net = CellNet(random_weights(HDCN_CONFIG))
    s0 = net.init_state(2)
    assert s0.h.shape == (3, 37, 2) and s0.batch == 2 and not s0.h.any()
    x = inputs(HDCN_CONFIG, 2, 3)
    s1, y1 = net.step(s0, x[:, 0])
    s2, _ = net.step(s1, x[:, 1])
    s1b, y1b = net.step(s0, x[:, 0])  # back to an old state
    assert not s0.h.any() and not s0.c.any()
    np.testing.assert_array_equal(y1, y1b)
    np.testing.assert_array_equal(s1.h, s1b.h)
    s2b, _ = net.step(s1, x[:, 1])
    np.testing.assert_array_equal(s2.c, s2b.c)
    with pytest.raises(ValueError):
        s1.h[0, 0, 0] = 1.0
    # torch layout helpers
    h, c = s2.torch_layout()
    assert h.shape == (3, 2, 37)
    back = CellNetState.from_torch(h, c)
    np.testing.assert_array_equal(back.h, s2.h)


def test_bad_inputs_are_refused() -> None:
    net = CellNet(random_weights(HDCN_CONFIG))
    with pytest.raises(ValueError, match="x must have shape"):
        net.step(net.init_state(2), np.zeros((2, 36), np.float32))
    with pytest.raises(ValueError, match="state"):
        net.step(CellNetState(np.zeros((2, 37, 2)), np.zeros((2, 37, 2))), np.zeros((2, 37), np.float32))
    with pytest.raises(ValueError, match="x_seq"):
        net.run(np.zeros((5, 37), np.float32))
    with pytest.raises(ValueError, match="batch"):
        net.run(np.zeros((1, 5, 37), np.float32), net.init_state(2))
    with pytest.raises(ValueError, match="head_activation"):
        dataclasses.replace(HDCN_CONFIG, head_activation="gelu")


def test_float64_runtime_matches_float32() -> None:
    weights = random_weights(GCN_CONFIG)
    x = inputs(GCN_CONFIG, 1, 50)
    y32, _ = CellNet(weights).run(x)
    y64, _ = CellNet(weights, dtype=np.float64).run(x)
    assert y64.dtype == np.float64
    np.testing.assert_allclose(y32, y64, rtol=0, atol=1e-5)


@pytest.mark.parametrize("name", ["hdcn", "gcn", "hdcn-relu-head", "tiny-tanh-head"])
def test_matches_torch(name: str) -> None:
    torch = pytest.importorskip("torch")
    from pipeline.training import build_torch_model, export_weights, torch_from_weights

    config = CONFIGS[name]
    torch.set_num_threads(1)  # two threads collapse when the other core is busy
    torch.manual_seed(0)
    model = build_torch_model(config).eval()
    weights = export_weights(model, config, label_scale=0.5, meta={"k": "v"})
    net = CellNet(weights)
    batch, steps = 2, 300
    x = inputs(config, batch, steps)
    start = random_state(net, batch)
    h0, c0 = (torch.from_numpy(a) for a in start.torch_layout())
    with torch.no_grad():
        y_ref, (h_ref, c_ref) = model(torch.from_numpy(x), (h0, c0))
        y_back, _ = torch_from_weights(weights)(torch.from_numpy(x), (h0, c0))
    y_run, s_run = net.run(x, start)
    y_step, s_step = stepped(net, start, x)
    np.testing.assert_allclose(y_run, y_ref.numpy(), rtol=0, atol=1e-5)
    np.testing.assert_allclose(y_step, y_ref.numpy(), rtol=0, atol=1e-5)
    np.testing.assert_allclose(y_back.numpy(), y_ref.numpy(), rtol=0, atol=1e-6)
    for state in (s_run, s_step):
        h, c = state.torch_layout()
        np.testing.assert_allclose(h, h_ref.numpy(), rtol=0, atol=1e-5)
        np.testing.assert_allclose(c, c_ref.numpy(), rtol=0, atol=1e-5)


# --- the weights file ---------------------------------------------------------------------------------


def test_npz_round_trip_and_reproducible_bytes(tmp_path: Path) -> None:
    weights = random_weights(GCN_CONFIG)
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    save_weights(a, weights)
    save_weights(b, load_weights(a))
    assert a.read_bytes() == b.read_bytes()
    assert weights_sha256(a) == weights_sha256(b) and len(weights_sha256(a)) == 64
    back = load_weights(a, GCN_CONFIG)
    assert back.config == GCN_CONFIG and back.label_scale == 0.02 and dict(back.meta) == {"made_by": "test"}
    for name, arr in weights.arrays.items():
        assert back.arrays[name].dtype == np.float32
        np.testing.assert_array_equal(back.arrays[name], arr)
    with zipfile.ZipFile(a) as z:  # plain arrays only: the config is a JSON string array
        assert "config.npy" in z.namelist()
    x = inputs(GCN_CONFIG, 1, 20)
    np.testing.assert_array_equal(CellNet(back).run(x)[0], CellNet(weights).run(x)[0])


def _arrays(weights: CellNetWeights) -> dict[str, np.ndarray]:
    return {"format": np.array("cellnet/1"), "config": np.array(weights.config.to_json()),
            "label_scale": np.array(1.0), "meta": np.array("{}"), **weights.arrays}


def _write(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def _refused(path: Path, *needles: str) -> str:
    with pytest.raises(WeightsError) as info:
        load_weights(path)
    msg = str(info.value)
    assert str(path) in msg, msg
    assert "\n" not in msg
    for needle in needles:
        assert needle in msg, msg
    return msg


def test_missing_file_is_named(tmp_path: Path) -> None:
    _refused(tmp_path / "nope.npz", "no such file")


def test_wrong_shape_is_named(tmp_path: Path) -> None:
    arrays = _arrays(random_weights(HDCN_CONFIG))
    arrays["lstm.1.weight_hh"] = np.zeros((148, 36), np.float32)
    _refused(_write(tmp_path / "shape.npz", arrays), "lstm.1.weight_hh", "(148, 36)", "(148, 37)")


def test_missing_key_is_named(tmp_path: Path) -> None:
    arrays = _arrays(random_weights(HDCN_CONFIG))
    del arrays["out.bias"]
    _refused(_write(tmp_path / "missing.npz", arrays), "out.bias")
    arrays = _arrays(random_weights(HDCN_CONFIG))
    del arrays["config"]
    _refused(_write(tmp_path / "noconfig.npz", arrays), "config")


def test_corrupt_and_non_npz_files_are_refused(tmp_path: Path) -> None:
    text = tmp_path / "text.npz"
    text.write_text("these are not weights\n")
    _refused(text, "not an .npz")
    npy = tmp_path / "single.npz"
    with open(npy, "wb") as f:
        np.save(f, np.zeros(3))
    _refused(npy, ".npy")
    good = tmp_path / "good.npz"
    save_weights(good, random_weights(HDCN_CONFIG))
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    _refused(truncated)
    flipped = bytearray(good.read_bytes())
    flipped[len(flipped) // 3] ^= 0xFF  # inside an array member: a CRC error on reading it
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(bytes(flipped))
    _refused(corrupt)


def test_object_arrays_are_refused(tmp_path: Path) -> None:
    arrays = _arrays(random_weights(HDCN_CONFIG))
    arrays["meta"] = np.array([{"evil": "pickle"}], dtype=object)
    _refused(_write(tmp_path / "pickled.npz", arrays), "meta", "pickle")


def test_expected_config_is_checked(tmp_path: Path) -> None:
    path = tmp_path / "hdcn.npz"
    save_weights(path, random_weights(HDCN_CONFIG))
    with pytest.raises(WeightsError, match="input_size") as info:
        load_weights(path, GCN_CONFIG)
    assert str(path) in str(info.value)


def test_importing_the_runtime_does_not_import_torch() -> None:
    code = ("import sys, numpy as np; import stages.cellnet as c; "
            "net = c.CellNet(c.CellNetWeights(c.HDCN_CONFIG, {k: np.zeros(s, np.float32) "
            "for k, s in c.expected_shapes(c.HDCN_CONFIG).items()})); net.run(np.zeros((2, 3, 37), np.float32)); "
            "bad = [m for m in sys.modules if m == 'torch' or m.startswith('torch.')]; "
            "assert not bad, bad; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
