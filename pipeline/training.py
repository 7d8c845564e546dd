"""Training and export of the learned cells (HDCN, GCN): the only module of the package that imports torch.

It is imported by the ``train`` and ``export-onnx`` commands only; inference runs on the numpy
runtime (``stages.cellnet``), which reads the weights this module exports.

* :func:`build_torch_model` is the architecture of :class:`~stages.cellnet.CellNetConfig` in torch
  (``nn.LSTM`` with ``batch_first`` and ``num_layers``);
* :func:`export_weights` / :func:`torch_from_weights` map between its parameters and the runtime's
  :class:`~stages.cellnet.CellNetWeights` (torch's layout; the LSTM's ``b_ih + b_hh`` summed);
* :func:`train` is Adam on the MSE, on fresh sequences every epoch from a caller's ``make_batch``;
* :func:`export_onnx` writes a single-step ONNX model (x, h/c per layer -> y, h/c per layer).

Recipe choices, measured on the real teachers (``stages.cell_data``), the paper's 200 epochs of 12
fresh 500-step sequences, Adam at 3e-3, 1 thread; "val" is the MSE on fixed validation sequences, "err"
the mean absolute decoded-angle error on 4000-step test sequences (mean over seeds):

* ``batch_size`` (sequences per Adam step) defaults to 1, i.e. 12 steps per epoch. HDCN val / err:
  batch 1: 0.00039 / 0.57 deg (3 seeds); 2: 0.0010 / 0.87 deg (2 seeds); 4: 0.0035 / 1.8 deg (2 seeds);
  12 (one step per epoch, what Keras does with 12 sequences and its default batch of 32):
  0.019 / 2.4 deg. Batch 1 costs about 1.5x the wall time of batch 4.
* The learning rate decays on a cosine to ``lr * lr_final`` (5 %). A constant 3e-3 at batch 1 gave
  HDCN val 0.0023-0.0145 / 1.3-6.8 deg (3 seeds) against 0.00027-0.00050 / 0.52-0.64 deg.
* The head ("TimeDistributed") layers are linear (``CellNetConfig.head_activation``), Keras' default.
  HDCN, 3 seeds each: linear 0.00039 / 0.57 deg, tanh 0.00042 / 0.56 deg, ReLU 0.00072 / 0.91 deg.
  GCN (3-4 seeds, 200 epochs is short for it: runs that have not left a plateau dominate the spread):
  test err linear 2.3 / 3.3 / 4.5 / 12.9 deg, ReLU 3.6 / 3.6 / 4.8, tanh 3.5 / 4.3 / 12.7; no
  activation is consistently better. Linear ties for best and folds into the output layer at inference.
* Gradients are clipped at norm 1, a guard; without it HDCN gave 0.59 deg against 0.57 (3 seeds).
* One torch thread (:data:`DEFAULT_THREADS`): see there.

Determinism: ``torch.manual_seed(seed)``, ``torch.use_deterministic_algorithms(True)``, a fixed
thread count and a numpy Generator seeded from ``seed`` give byte-identical weights on one machine.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from stages.cellnet import (
    FORMAT,
    GCN_CONFIG,
    HDCN_CONFIG,
    CellNetConfig,
    CellNetWeights,
    WeightsError,
)

__all__ = [
    "GCN_CONFIG",
    "HDCN_CONFIG",
    "DEFAULT_THREADS",
    "CellNetModule",
    "MakeBatch",
    "TrainResult",
    "build_torch_model",
    "export_onnx",
    "export_weights",
    "onnx_names",
    "torch_from_weights",
    "train",
]

MakeBatch = Callable[[np.random.Generator, int], tuple[np.ndarray, np.ndarray]]
"""``make_batch(rng, count) -> (inputs (count, T, input_size), labels (count, T, output_size))``, float32."""

DEFAULT_THREADS = 1
"""Torch threads for training. Seconds per epoch of 12 x 500 steps on the 2-core reference VM (data
made beforehand, idle host), 1 vs 2 threads: HDCN batch 1 (the default) 0.13 vs 0.16, batch 12
0.063 vs 0.063; GCN batch 1 0.38 vs 0.44, batch 12 0.23 vs 0.19. With the other core busy, 2 threads
collapse (GCN batch 1: 2.7-8.9 s per epoch), 1 does not."""

_ACT: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "linear": lambda v: v,
    "relu": torch.relu,
    "tanh": torch.tanh,
}


class CellNetModule(nn.Module):
    """The torch twin of the numpy runtime: FC+ReLU layers, ``nn.LSTM``, head layers, output layer."""

    def __init__(self, config: CellNetConfig) -> None:
        super().__init__()
        self.config = config
        widths = [config.input_size, *config.fc_sizes]
        self.fc = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.lstm = nn.LSTM(widths[-1], config.lstm_size, num_layers=config.lstm_layers, batch_first=True)
        heads = [config.lstm_size, *config.head_sizes]
        self.head = nn.ModuleList(nn.Linear(a, b) for a, b in zip(heads[:-1], heads[1:]))
        self.out = nn.Linear(heads[-1], config.output_size)
        self._act = _ACT[config.head_activation]

    def forward(self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """x (batch, T, input) and optional (h0, c0) each (layers, batch, H) -> y (batch, T, out), (h, c)."""
        for fc in self.fc:
            x = torch.relu(fc(x))
        x, (h, c) = self.lstm(x, state)
        for layer in self.head:
            x = self._act(layer(x))
        return self.out(x), (h, c)


def build_torch_model(config: CellNetConfig) -> CellNetModule:
    """A freshly initialised torch model of ``config`` (torch's default initialisation)."""
    return CellNetModule(config)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float32, copy=True)


def export_weights(model: CellNetModule, config: CellNetConfig | None = None, label_scale: float = 1.0,
                   meta: Mapping[str, str] | None = None) -> CellNetWeights:
    """The runtime's weights (float32, torch's layout, ``b_ih + b_hh``) from a torch model."""
    config = config or model.config
    arrays: dict[str, np.ndarray] = {}
    for j, fc in enumerate(model.fc):
        arrays[f"fc.{j}.weight"], arrays[f"fc.{j}.bias"] = _np(fc.weight), _np(fc.bias)
    for layer in range(config.lstm_layers):
        arrays[f"lstm.{layer}.weight_ih"] = _np(getattr(model.lstm, f"weight_ih_l{layer}"))
        arrays[f"lstm.{layer}.weight_hh"] = _np(getattr(model.lstm, f"weight_hh_l{layer}"))
        b_ih = getattr(model.lstm, f"bias_ih_l{layer}").detach().double()
        b_hh = getattr(model.lstm, f"bias_hh_l{layer}").detach().double()
        arrays[f"lstm.{layer}.bias"] = _np(b_ih + b_hh)
    for j, layer in enumerate(model.head):
        arrays[f"head.{j}.weight"], arrays[f"head.{j}.bias"] = _np(layer.weight), _np(layer.bias)
    arrays["out.weight"], arrays["out.bias"] = _np(model.out.weight), _np(model.out.bias)
    return CellNetWeights(config, arrays, label_scale, dict(meta or {}))


def torch_from_weights(weights: CellNetWeights) -> CellNetModule:
    """The inverse of :func:`export_weights` (the summed bias goes to ``b_ih``, ``b_hh`` is zero)."""
    config, w = weights.config, weights.arrays
    model = CellNetModule(config)

    def put(param: torch.Tensor, value: np.ndarray) -> None:
        param.copy_(torch.from_numpy(np.array(value, dtype=np.float32)))

    with torch.no_grad():
        for j, fc in enumerate(model.fc):
            put(fc.weight, w[f"fc.{j}.weight"])
            put(fc.bias, w[f"fc.{j}.bias"])
        for layer in range(config.lstm_layers):
            put(getattr(model.lstm, f"weight_ih_l{layer}"), w[f"lstm.{layer}.weight_ih"])
            put(getattr(model.lstm, f"weight_hh_l{layer}"), w[f"lstm.{layer}.weight_hh"])
            put(getattr(model.lstm, f"bias_ih_l{layer}"), w[f"lstm.{layer}.bias"])
            getattr(model.lstm, f"bias_hh_l{layer}").zero_()
        for j, layer in enumerate(model.head):
            put(layer.weight, w[f"head.{j}.weight"])
            put(layer.bias, w[f"head.{j}.bias"])
        put(model.out.weight, w["out.weight"])
        put(model.out.bias, w["out.bias"])
    return model


# ----------------------------------------------------------------------------------------------------
# training


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` returns."""

    weights: CellNetWeights
    train_loss: list[float]
    """Mean training MSE of each epoch (over its minibatches)."""
    val_loss: list[float]
    """Validation MSE after each epoch."""
    wall_s: float
    """Wall time of the training loop (data generation included), seconds."""
    seed: int
    """The seed of torch (initial weights, shuffling) and of the numpy Generator passed to ``make_batch``."""
    threads: int
    """Torch threads used."""
    settings: dict[str, float | int | str] = field(default_factory=dict)
    """The recipe as run (epochs, sequences, batch size, learning rates, clipping)."""


def _check_data(config: CellNetConfig, x: np.ndarray, y: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=np.float32)
    y = np.asarray(y, dtype=np.float32)
    if x.ndim != 3 or x.shape[2] != config.input_size:
        raise ValueError(f"{what} inputs must be (count, T, {config.input_size}), got {x.shape}")
    if y.shape != (*x.shape[:2], config.output_size):
        raise ValueError(f"{what} labels must be {(*x.shape[:2], config.output_size)}, got {y.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError(f"{what} data holds non-finite values")
    return x, y


def _lr_at(epoch: int, epochs: int, lr: float, lr_final: float, warmup: int) -> float:
    """Linear warm-up over ``warmup`` epochs, then a cosine from ``lr`` to ``lr * lr_final``."""
    if epoch < warmup:
        return lr * (epoch + 1) / (warmup + 1)
    span = max(1, epochs - warmup - 1)
    frac = min(1.0, (epoch - warmup) / span)
    return lr * (lr_final + (1.0 - lr_final) * 0.5 * (1.0 + math.cos(math.pi * frac)))


def train(config: CellNetConfig, make_batch: MakeBatch, *, epochs: int, sequences_per_epoch: int,
          val_inputs: np.ndarray, val_labels: np.ndarray, seed: int, lr: float = 3e-3, lr_final: float = 0.05,
          warmup_epochs: int = 0, batch_size: int = 1, clip_norm: float = 1.0, label_scale: float = 1.0,
          meta: Mapping[str, str] | None = None, progress: Callable[[int], None] | None = None,
          threads: int = DEFAULT_THREADS) -> TrainResult:
    """Adam on the MSE; every epoch draws ``sequences_per_epoch`` fresh sequences from ``make_batch``.

    ``batch_size`` sequences per Adam step (the epoch's sequences in a seeded random order);
    ``lr`` decays on a cosine to ``lr * lr_final``; ``clip_norm`` clips the gradient norm (0: off).
    ``progress(1)`` is called after each epoch. Same seed, same machine and thread count: the same
    weights, byte for byte.
    """
    if epochs < 1 or sequences_per_epoch < 1 or batch_size < 1:
        raise ValueError("epochs, sequences_per_epoch and batch_size must be positive")
    val_x, val_y = _check_data(config, val_inputs, val_labels, "validation")
    prev_threads = torch.get_num_threads()
    prev_det = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(int(threads))
    torch.use_deterministic_algorithms(True)
    try:
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        model = build_torch_model(config)
        opt = torch.optim.Adam(model.parameters(), lr=lr)
        loss_fn = nn.MSELoss()
        vx, vy = torch.from_numpy(val_x), torch.from_numpy(val_y)
        gen = torch.Generator().manual_seed(seed)
        train_loss: list[float] = []
        val_loss: list[float] = []
        t0 = time.perf_counter()
        for epoch in range(epochs):
            for group in opt.param_groups:
                group["lr"] = _lr_at(epoch, epochs, lr, lr_final, warmup_epochs)
            bx, by = _check_data(config, *make_batch(rng, sequences_per_epoch), "training")
            tx, ty = torch.from_numpy(bx), torch.from_numpy(by)
            order = torch.randperm(tx.shape[0], generator=gen)
            model.train()
            total, count = 0.0, 0
            for start in range(0, tx.shape[0], batch_size):
                idx = order[start:start + batch_size]
                opt.zero_grad(set_to_none=True)
                pred, _ = model(tx[idx])
                loss = loss_fn(pred, ty[idx])
                loss.backward()
                if clip_norm > 0:
                    nn.utils.clip_grad_norm_(model.parameters(), clip_norm)
                opt.step()
                total += float(loss.detach()) * len(idx)
                count += len(idx)
            train_loss.append(total / count)
            model.eval()
            with torch.no_grad():
                pred, _ = model(vx)
                val_loss.append(float(loss_fn(pred, vy)))
            if progress is not None:
                progress(1)
        wall = time.perf_counter() - t0
    finally:
        torch.set_num_threads(prev_threads)
        torch.use_deterministic_algorithms(prev_det)
    settings: dict[str, float | int | str] = {
        "epochs": epochs, "sequences_per_epoch": sequences_per_epoch, "batch_size": batch_size, "lr": lr,
        "lr_final": lr_final, "warmup_epochs": warmup_epochs, "clip_norm": clip_norm, "optimizer": "adam",
        "loss": "mse", "threads": int(threads)}
    info = {"trainer": "pipeline.training", "seed": str(seed), "torch": torch.__version__,
            "epochs": str(epochs), "final_val_loss": f"{val_loss[-1]:.6g}"}
    info.update(dict(meta or {}))
    weights = export_weights(model, config, label_scale, info)
    return TrainResult(weights, train_loss, val_loss, wall, seed, int(threads), settings)


# ----------------------------------------------------------------------------------------------------
# ONNX


class _OnnxStep(nn.Module):
    """One time step, the state per layer as separate tensors; the LSTM cell written out (MatMul, Sigmoid,
    Tanh), so the graph has no sequence axis and any batch size works."""

    def __init__(self, model: CellNetModule) -> None:
        super().__init__()
        self.model = model
        self.layers = model.config.lstm_layers

    def forward(self, x: torch.Tensor, *state: torch.Tensor) -> tuple[torch.Tensor, ...]:
        m = self.model
        for fc in m.fc:
            x = torch.relu(fc(x))
        new: list[torch.Tensor] = []
        for layer in range(self.layers):
            h, c = state[2 * layer], state[2 * layer + 1]
            gates = (x @ getattr(m.lstm, f"weight_ih_l{layer}").T + h @ getattr(m.lstm, f"weight_hh_l{layer}").T
                     + getattr(m.lstm, f"bias_ih_l{layer}") + getattr(m.lstm, f"bias_hh_l{layer}"))
            i, f, g, o = gates.chunk(4, dim=-1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
            new += [h, c]
            x = h
        for layer in m.head:
            x = m._act(layer(x))
        return (m.out(x), *new)


def onnx_names(layers: int) -> tuple[list[str], list[str]]:
    """Input and output names of the exported step model: x, h0_0, c0_0, ... -> y, h1_0, c1_0, ..."""
    ins = ["x"] + [f"{k}0_{layer}" for layer in range(layers) for k in "hc"]
    outs = ["y"] + [f"{k}1_{layer}" for layer in range(layers) for k in "hc"]
    return ins, outs


def export_onnx(weights: CellNetWeights, path: str | Path, batch: int = 1) -> Path:
    """Write a single-step model (x (batch, input), h0_l/c0_l (batch, H) -> y, h1_l/c1_l) as one file.

    torch.onnx's default (dynamo) exporter (opset 20 with torch 2.13), the weights inside the file
    (``external_data=False``), a dynamic batch axis; ``batch`` only sizes the example inputs.
    Distinct example tensors for every state input: torch.export aliases identical objects, and the
    graph would then ignore one of them.
    """
    try:
        import onnxscript  # noqa: F401  (the dynamo exporter needs it)
    except ImportError as exc:
        raise WeightsError(f"ONNX export needs onnxscript: pip install onnx onnxscript ({exc})") from None
    path = Path(path)
    cfg = weights.config
    step = _OnnxStep(torch_from_weights(weights)).eval()
    gen = torch.Generator().manual_seed(0)
    example = [torch.randn(batch, cfg.input_size, generator=gen)]
    example += [torch.randn(batch, cfg.lstm_size, generator=gen) * 0.1 for _ in range(2 * cfg.lstm_layers)]
    ins, outs = onnx_names(cfg.lstm_layers)
    dim = torch.export.Dim("batch", min=1, max=4096)
    dynamic = ({0: dim}, tuple({0: dim} for _ in example[1:]))  # forward(x, *state)
    quiet = [logging.getLogger(name) for name in ("torch.onnx", "torch.export", "torch._dynamo")]
    levels = [log.level for log in quiet]
    try:
        for log in quiet:
            log.setLevel(logging.ERROR)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(step, tuple(example), str(path), input_names=ins, output_names=outs,
                              dynamic_shapes=dynamic, external_data=False, dynamo=True, verbose=False)
    finally:
        for log, level in zip(quiet, levels):
            log.setLevel(level)
    side = Path(str(path) + ".data")
    if side.exists():  # pragma: no cover - external_data=False writes none
        raise WeightsError(f"ONNX export wrote an external data file {side}; expected one file")
    _stamp_onnx(path, weights)
    return path


def _stamp_onnx(path: Path, weights: CellNetWeights) -> None:
    """Record the config, label scale and meta strings as ONNX metadata (``metadata_props``)."""
    import onnx

    model = onnx.load(str(path))
    props = {"cellnet.format": FORMAT, "cellnet.config": weights.config.to_json(),
             "cellnet.label_scale": repr(weights.label_scale)}
    props.update({f"cellnet.meta.{k}": v for k, v in weights.meta.items()})
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    model.doc_string = ("Single step of a learned cell network: x, h0_l, c0_l (batch, H) -> y, h1_l, c1_l. "
                        "y is the scaled (numerator, denominator) of eq. 7 per ring.")
    onnx.save(model, str(path))


# ----------------------------------------------------------------------------------------------------
# stage-wise training (the authors' recipe; authors-code.md section 2)


class StagewiseModule(nn.Module):
    """The authors' network: input net Linear -> ReLU -> Linear (no biases), then an LSTM without biases
    whose output is the teacher's activity (U, or the SX|SY|SZ marginals), scaled. The eq. 7 decode is a
    fixed linear readout of that activity (``readout``), not a trained layer."""

    def __init__(self, inputs: int, width: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.in1 = nn.Linear(inputs, width, bias=False)
        self.in2 = nn.Linear(width, width, bias=False)
        self.lstm = nn.LSTM(width, hidden, num_layers=layers, bias=False, batch_first=True)

    def stimulus(self, x: torch.Tensor) -> torch.Tensor:
        return self.in2(torch.relu(self.in1(x)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.lstm(self.stimulus(x))[0]


@dataclass(frozen=True)
class StagewiseData:
    """Fixed training data of the stage-wise recipe, float32: inputs (count, T, in), stimulus targets
    (count, T, width), activity targets (count, T, hidden)."""

    inputs: np.ndarray
    stimulus: np.ndarray
    activity: np.ndarray


def _stage(model: nn.Module, params: list, batches: Callable[[], list[tuple[torch.Tensor, torch.Tensor]]],
           loss_of: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], epochs: int, lr: float,
           val: Callable[[], float], progress: Callable[[int], None] | None) -> tuple[list[float], list[float]]:
    """Adam with OneCycleLR (the authors' schedule) on ``params`` only; returns train and val loss per epoch."""
    opt = torch.optim.Adam(params, lr=lr)
    per_epoch = len(batches())
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(1, epochs * per_epoch))
    tr: list[float] = []
    va: list[float] = []
    for _ in range(epochs):
        total, count = 0.0, 0
        for x, y in batches():
            opt.zero_grad(set_to_none=True)
            loss = loss_of(x, y)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach())
            count += 1
        tr.append(total / max(1, count))
        with torch.no_grad():
            va.append(val())
        if progress is not None:
            progress(1)
    return tr, va


def export_stagewise(model: StagewiseModule, readout: np.ndarray, label_scale: float = 1.0,
                     meta: Mapping[str, str] | None = None) -> CellNetWeights:
    """The runtime's weights of a stage-wise model: the input net's second Linear folded into LSTM layer 0
    (W_ih W2, exact up to float32 rounding), zero biases, and the output layer [identity; readout], so
    y = [activity (hidden), eq. 7 terms]. ``meta["activity_size"]`` says where the activity ends."""
    width, hidden = model.in1.out_features, model.lstm.hidden_size
    layers = model.lstm.num_layers
    arrays: dict[str, np.ndarray] = {"fc.0.weight": _np(model.in1.weight), "fc.0.bias": np.zeros(width, np.float32)}
    w2 = model.in2.weight.detach().double()
    for layer in range(layers):
        wih = getattr(model.lstm, f"weight_ih_l{layer}").detach().double()
        arrays[f"lstm.{layer}.weight_ih"] = _np(wih @ w2 if layer == 0 else wih)
        arrays[f"lstm.{layer}.weight_hh"] = _np(getattr(model.lstm, f"weight_hh_l{layer}"))
        arrays[f"lstm.{layer}.bias"] = np.zeros(4 * hidden, np.float32)
    arrays["out.weight"] = np.concatenate([np.eye(hidden), readout]).astype(np.float32)
    arrays["out.bias"] = np.zeros(hidden + readout.shape[0], np.float32)
    config = CellNetConfig(input_size=model.in1.in_features, fc_sizes=(width,), lstm_size=hidden, lstm_layers=layers,
                           head_sizes=(), head_activation="linear", output_size=hidden + readout.shape[0])
    info = dict(meta or {})
    info["activity_size"] = str(hidden)
    return CellNetWeights(config, arrays, label_scale, info)


def train_stagewise(data: StagewiseData, val: StagewiseData, readout: np.ndarray, *, layers: int,
                    epochs_input: int, epochs_lstm: int, epochs_joint: int, seed: int, lr: float = 1e-3,
                    batch_size: int = 10, label_scale: float = 1.0, meta: Mapping[str, str] | None = None,
                    progress: Callable[[int], None] | None = None, threads: int = DEFAULT_THREADS
                    ) -> TrainResult:
    """Stage-wise training, each stage with the others frozen: (1) the input net to the stimulus,
    (2) the LSTM to the activity, then (3, ours) both together to the activity at a tenth of the rate
    (``epochs_joint``; 0 skips it). MSE, Adam, OneCycleLR, ``batch_size`` sequences a step.

    The export folds the input net's second Linear into LSTM layer 0 (W_ih W2, exact), and the output
    layer is [identity; readout]: y = [activity (hidden), eq. 7 terms (readout rows)].
    """
    n_in, width, hidden = data.inputs.shape[-1], data.stimulus.shape[-1], data.activity.shape[-1]
    if readout.shape[1] != hidden:
        raise ValueError(f"readout must be (terms, {hidden}), got {readout.shape}")
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    torch.use_deterministic_algorithms(True)
    try:
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        model = StagewiseModule(n_in, width, hidden, layers)
        tx, ts, ta = (torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
                      for a in (data.inputs, data.stimulus, data.activity))
        vx, vs, va = (torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
                      for a in (val.inputs, val.stimulus, val.activity))
        mse = nn.MSELoss()

        def batches_of(target: torch.Tensor) -> Callable[[], list[tuple[torch.Tensor, torch.Tensor]]]:
            def make() -> list[tuple[torch.Tensor, torch.Tensor]]:
                order = torch.randperm(tx.shape[0], generator=gen)
                return [(tx[order[i:i + batch_size]], target[order[i:i + batch_size]])
                        for i in range(0, tx.shape[0], batch_size)]
            return make

        t0 = time.perf_counter()
        in_params = list(model.in1.parameters()) + list(model.in2.parameters())
        # Stage 1 on single samples (the input net has no memory): all steps of a sequence batch at once.
        l1 = _stage(model, in_params, batches_of(ts), lambda x, y: mse(model.stimulus(x), y), epochs_input, lr,
                    lambda: float(mse(model.stimulus(vx), vs)), progress)
        for p in in_params:
            p.requires_grad_(False)
        l2 = _stage(model, list(model.lstm.parameters()), batches_of(ta), lambda x, y: mse(model(x), y),
                    epochs_lstm, lr, lambda: float(mse(model(vx), va)), progress)
        l3: tuple[list[float], list[float]] = ([], [])
        if epochs_joint:
            for p in in_params:
                p.requires_grad_(True)
            l3 = _stage(model, list(model.parameters()), batches_of(ta), lambda x, y: mse(model(x), y),
                        epochs_joint, lr * 0.1, lambda: float(mse(model(vx), va)), progress)
        wall = time.perf_counter() - t0
    finally:
        torch.set_num_threads(prev_threads)
        torch.use_deterministic_algorithms(False)
    info = {"trainer": "pipeline.training.stagewise", "seed": str(seed), "torch": torch.__version__,
            "final_val_loss": f"{(l3[1] or l2[1] or [float('nan')])[-1]:.6g}"}
    info.update(dict(meta or {}))
    weights = export_stagewise(model, readout, label_scale, info)
    settings: dict[str, float | int | str] = {
        "recipe": "stagewise", "epochs_input": epochs_input, "epochs_lstm": epochs_lstm,
        "epochs_joint": epochs_joint, "batch_size": batch_size, "lr": lr, "schedule": "onecycle",
        "optimizer": "adam", "loss": "mse", "threads": int(threads), "lstm_layers": layers}
    return TrainResult(weights, l1[0] + l2[0] + l3[0], l1[1] + l2[1] + l3[1], wall, seed, int(threads), settings)
