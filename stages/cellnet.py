"""The learned cells' numpy runtime: HDCN and GCN (Section III-A/B) without torch.

Architecture (one :class:`CellNetConfig`): input -> FC layers with ReLU -> a stacked LSTM -> the
"TimeDistributed" head layers -> a linear output layer. The shipped stage-wise networks (the authors'
layout, ``pipeline.training.export_stagewise``) are n -> n (ReLU; the input net's second, linear layer
folded into LSTM layer 0) -> LSTM n x 2 -> [identity; eq. 7 readout], so the output is [the teacher's
activity, its decode terms] (``meta["activity_size"]`` = n): HDCN n = 37 per ring, GCN 3 x 37 = 111.
The earlier end-to-end ones are 37 -> 37, 37 -> LSTM 37 x 3 -> 12 -> 2 and 111 -> 111, 111 -> LSTM
111 x 3 -> 37 -> 6. Torch trains (``pipeline.training``); this module only infers, and never imports
torch.

Weights file (``.npz``, read with ``allow_pickle=False``): the arrays below in torch's layout
(``weight`` is (out, in); LSTM gate rows in torch's order i, f, g, o; the LSTM's two biases summed),
plus ``format``, ``config`` (canonical JSON), ``label_scale`` and ``meta`` (JSON object of strings),
all plain string or float arrays::

    fc.{j}.weight (fc_sizes[j], in)     fc.{j}.bias (fc_sizes[j],)
    lstm.{l}.weight_ih (4H, in)         lstm.{l}.weight_hh (4H, H)      lstm.{l}.bias (4H,)
    head.{j}.weight (head_sizes[j], in) head.{j}.bias (head_sizes[j],)
    out.weight (output_size, in)        out.bias (output_size,)

Speed. The arithmetic is float32, one core, with the state explicit. Both paths keep the vectors
"column major" (features x batch) in preallocated buffers, so every gate slice is contiguous, and
lay the per-layer hidden vectors out as ``[x, 1, h_0, 1, h_1, 1, ...]``: layer ``l`` reads the
contiguous slice ``[h_{l-1}, 1, h_l, 1]`` and one matmul computes ``W_ih x + W_hh h + b`` (the ones
rows fold the bias in). The gate rows are reordered to o, i, f, g with o, i, f pre-scaled by 0.5, so
one ``tanh`` serves all four gates (sigmoid(z) = 0.5 + 0.5 tanh(z / 2)); the c of each layer sits
after its g rows, so ``[i, f] * [g, c]`` is one multiply and ``c' = i g + f c`` one add. A linear
head folds into the output layer (one matmul). ``step`` skips copying the state in when it is the
state it returned last (the buffers hold it already; states are read-only).

``run`` goes further: the FC layers and layer 0's input projection are done for all steps at once,
and the layers advance as a wavefront (at iteration k, layer l does step k - l, reading the h the
previous iteration wrote), laid out gate-major across layers, so each elementwise operation is one
call on contiguous memory for all layers; small networks (HDCN) do all layers' matmuls as one.

Measured (OPENBLAS_NUM_THREADS=1, one core of the 2-core reference VM, random weights; best of 3
runs on an idle host; the host's speed varies, up to 2x slower at times): ``step`` HDCN batch 2
21-22 us, GCN batch 1 37-44 us, 59-65 us per frame together (64-73 us when alternating, as the stages
do); ``run`` HDCN batch 2 16-17 us/frame, GCN 26-27 us/frame, 22,700-23,700 frames/s for both.
float64 is 2-3x slower; onnxruntime (the exported step model, 1 thread) takes 52 and 79 us.

A ``CellNet`` keeps scratch buffers per batch size: one instance is not for concurrent use from
several threads (make one per thread; they can share the weights).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import IO, Any

import numpy as np

__all__ = [
    "ACTIVATIONS",
    "FORMAT",
    "GCN_CONFIG",
    "HDCN_CONFIG",
    "CellNet",
    "CellNetConfig",
    "CellNetState",
    "CellNetWeights",
    "WeightsError",
    "expected_shapes",
    "load_weights",
    "save_weights",
    "weights_sha256",
]

FORMAT = "cellnet/1"
ACTIVATIONS = ("linear", "relu", "tanh")
_META_KEYS = ("format", "config", "label_scale", "meta")
MERGE_WAVE_MAX_HIDDEN = 64
"""In ``run``, networks with at most this many LSTM units do the wavefront's layers in one matmul (the
zero blocks cost less than the extra calls); larger ones use one matmul per layer."""


class WeightsError(ValueError):
    """A weights file or weights object that cannot be used; the message names the file and key."""


@dataclass(frozen=True)
class CellNetConfig:
    """Layer sizes of a learned cell network (Section III-A/B)."""

    input_size: int
    """Width of the network input: 37 (one ring, eq. 1-2) for HDCN, 111 (three rings, eq. 9) for GCN."""
    fc_sizes: tuple[int, ...]
    """Widths of the fully connected ReLU layers before the LSTM (the paper: two, as wide as the input)."""
    lstm_size: int
    """Hidden units of every LSTM layer (37 for HDCN, 111 for GCN)."""
    lstm_layers: int
    """Stacked LSTM layers (the paper: 3)."""
    head_sizes: tuple[int, ...]
    """Widths of the time-distributed layers between the LSTM and the output (12 for HDCN, 37 for GCN)."""
    head_activation: str
    """Activation of the head layers: ``linear`` (Keras' TimeDistributed(Dense) default), ``relu`` or
    ``tanh``. ``linear`` trained best (see ``pipeline.training``) and folds into the output layer."""
    output_size: int
    """Outputs: a (numerator, denominator) pair of eq. 7's atan2 per ring, scaled (2 for HDCN, 6 for GCN)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "fc_sizes", tuple(int(v) for v in self.fc_sizes))
        object.__setattr__(self, "head_sizes", tuple(int(v) for v in self.head_sizes))
        sizes = (self.input_size, *self.fc_sizes, self.lstm_size, *self.head_sizes, self.output_size)
        if any(int(v) != v or v < 1 for v in sizes):
            raise ValueError(f"layer sizes must be positive integers, got {sizes}")
        if int(self.lstm_layers) != self.lstm_layers or self.lstm_layers < 1:
            raise ValueError(f"lstm_layers must be a positive integer, got {self.lstm_layers}")
        if self.head_activation not in ACTIVATIONS:
            raise ValueError(f"head_activation must be one of {', '.join(ACTIVATIONS)}, got {self.head_activation!r}")

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, lists for tuples)."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> CellNetConfig:
        raw = json.loads(text)
        if not isinstance(raw, dict):
            raise ValueError("config is not a JSON object")
        names = {f.name for f in dataclasses.fields(cls)}
        if set(raw) != names:
            missing, extra = sorted(names - set(raw)), sorted(set(raw) - names)
            raise ValueError(f"config fields differ (missing {missing}, unknown {extra})")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})


HDCN_CONFIG = CellNetConfig(input_size=37, fc_sizes=(37, 37), lstm_size=37, lstm_layers=3, head_sizes=(12,),
                            head_activation="linear", output_size=2)
GCN_CONFIG = CellNetConfig(input_size=111, fc_sizes=(111, 111), lstm_size=111, lstm_layers=3, head_sizes=(37,),
                           head_activation="linear", output_size=6)


def expected_shapes(config: CellNetConfig) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every weight array of ``config`` (the file layout, torch's conventions)."""
    shapes: dict[str, tuple[int, ...]] = {}
    width = config.input_size
    for j, n in enumerate(config.fc_sizes):
        shapes[f"fc.{j}.weight"], shapes[f"fc.{j}.bias"] = (n, width), (n,)
        width = n
    hidden = config.lstm_size
    for layer in range(config.lstm_layers):
        shapes[f"lstm.{layer}.weight_ih"] = (4 * hidden, width)
        shapes[f"lstm.{layer}.weight_hh"] = (4 * hidden, hidden)
        shapes[f"lstm.{layer}.bias"] = (4 * hidden,)
        width = hidden
    for j, n in enumerate(config.head_sizes):
        shapes[f"head.{j}.weight"], shapes[f"head.{j}.bias"] = (n, width), (n,)
        width = n
    shapes["out.weight"], shapes["out.bias"] = (config.output_size, width), (config.output_size,)
    return shapes


@dataclass(frozen=True, eq=False)
class CellNetWeights:
    """Everything the runtime needs: the config, the arrays (read-only, float32 or float64) named as in
    :func:`expected_shapes`, the factor the training labels were multiplied by, and free-form strings."""

    config: CellNetConfig
    arrays: Mapping[str, np.ndarray]
    label_scale: float = 1.0
    """The training labels were the teacher's eq. 7 terms times this (it cancels in the atan2)."""
    meta: Mapping[str, str] = field(default_factory=dict)
    """Provenance strings (trainer, seed, versions...)."""

    def __post_init__(self) -> None:
        problem = check_arrays(self.config, self.arrays)
        if problem:
            raise WeightsError(problem)
        frozen = {}
        for name in expected_shapes(self.config):
            arr = np.array(self.arrays[name], copy=True)
            arr.setflags(write=False)
            frozen[name] = arr
        object.__setattr__(self, "arrays", MappingProxyType(frozen))
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in self.meta.items()):
            raise WeightsError("meta must map strings to strings")
        object.__setattr__(self, "meta", MappingProxyType(dict(self.meta)))
        object.__setattr__(self, "label_scale", float(self.label_scale))


def check_arrays(config: CellNetConfig, arrays: Mapping[str, Any]) -> str:
    """'' when ``arrays`` fits ``config``, else what is wrong (the first problem, naming the key)."""
    shapes = expected_shapes(config)
    missing = [k for k in shapes if k not in arrays]
    if missing:
        return f"missing key {missing[0]}" + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
    extra = sorted(set(arrays) - set(shapes))
    if extra:
        return f"unexpected key {extra[0]} for this config"
    for name, shape in shapes.items():
        arr = arrays[name]
        if not isinstance(arr, np.ndarray):
            return f"key {name} is a {type(arr).__name__}, not an array"
        if arr.dtype not in (np.float32, np.float64):
            return f"key {name} has dtype {arr.dtype}, expected float32 or float64"
        if arr.shape != shape:
            return f"key {name} has shape {arr.shape}, expected {shape} for this config"
        if not np.all(np.isfinite(arr)):
            return f"key {name} holds non-finite values"
    return ""


def save_weights(path: str | Path | IO[bytes], weights: CellNetWeights) -> None:
    """Write ``weights`` to exactly ``path`` (or an open binary file) as an uncompressed ``.npz`` with no
    pickled objects.

    The archive is reproducible: fixed member order and timestamps, so equal weights give equal
    bytes (and an equal sha256).
    """
    payload: dict[str, np.ndarray] = {
        "format": np.array(FORMAT),
        "config": np.array(weights.config.to_json()),
        "label_scale": np.array(weights.label_scale, dtype=np.float64),
        "meta": np.array(json.dumps(dict(weights.meta), sort_keys=True)),
    }
    payload.update({k: np.ascontiguousarray(v) for k, v in weights.arrays.items()})
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as archive:
        for name, arr in payload.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            with archive.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, arr, allow_pickle=False)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _string(name: str, arr: np.ndarray) -> str:
    if arr.dtype.kind != "U" or arr.shape != ():
        raise ValueError(f"key {name} is not a string (dtype {arr.dtype}, shape {arr.shape})")
    return str(arr[()])


def load_weights(path: str | Path, config: CellNetConfig | None = None) -> CellNetWeights:
    """Read a weights file written by :func:`save_weights`; ``config``, if given, must match the file's.

    Every problem (missing file, not an npz, pickled objects, missing keys, wrong shapes) is a
    :class:`WeightsError` with a one-line message that names the file and the key.
    """
    path = Path(path)
    where = f"weights file {path}"
    if not path.is_file():
        raise WeightsError(f"{where}: no such file")
    try:
        with open(path, "rb") as f:
            magic = f.read(6)
    except OSError as exc:
        raise WeightsError(f"{where}: cannot be read ({_one_line(exc)})") from None
    if magic.startswith(b"\x93NUMPY"):
        raise WeightsError(f"{where}: holds a single .npy array, not an .npz archive of named weights")
    if not magic.startswith(b"PK"):
        raise WeightsError(f"{where}: not an .npz archive (it does not start with the zip signature)")
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise WeightsError(f"{where}: not a readable .npz archive ({_one_line(exc)})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise WeightsError(f"{where}: holds a single .npy array, not an .npz archive of named weights")
    with archive:
        arrays: dict[str, np.ndarray] = {}
        for name in archive.files:
            try:
                arrays[name] = archive[name]
            except (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
                if "allow_pickle" in str(exc):
                    raise WeightsError(f"{where}: key {name} is a pickled object array; weights files must "
                                       "hold plain arrays (refused, allow_pickle=False)") from None
                raise WeightsError(f"{where}: key {name} cannot be read ({_one_line(exc)})") from None
    for name in _META_KEYS:
        if name not in arrays:
            raise WeightsError(f"{where}: missing key {name} (not a cellnet weights file?)")
    try:
        fmt = _string("format", arrays.pop("format"))
        if fmt != FORMAT:
            raise ValueError(f"key format is {fmt!r}, this runtime reads {FORMAT!r}")
        try:
            file_config = CellNetConfig.from_json(_string("config", arrays.pop("config")))
        except (ValueError, TypeError) as exc:
            raise ValueError(f"key config: {_one_line(exc)}") from None
        scale_arr = arrays.pop("label_scale")
        if scale_arr.shape != () or scale_arr.dtype.kind != "f" or not np.isfinite(scale_arr):
            raise ValueError(f"key label_scale must be a finite float scalar, got dtype {scale_arr.dtype} "
                             f"shape {scale_arr.shape}")
        meta = json.loads(_string("meta", arrays.pop("meta")))
        if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
            raise ValueError("key meta must be a JSON object of strings")
    except ValueError as exc:
        raise WeightsError(f"{where}: {_one_line(exc)}") from None
    if config is not None and file_config != config:
        diff = [f.name for f in dataclasses.fields(config) if getattr(config, f.name) != getattr(file_config, f.name)]
        raise WeightsError(f"{where}: key config differs from the expected network in {', '.join(diff)} "
                           f"({', '.join(f'{n}={getattr(file_config, n)!r}' for n in diff)})")
    problem = check_arrays(file_config, arrays)
    if problem:
        raise WeightsError(f"{where}: {problem}")
    return CellNetWeights(file_config, arrays, float(scale_arr), meta)


def weights_sha256(path: str | Path) -> str:
    """Hex sha256 of a weights file's bytes (what provenance records)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# ----------------------------------------------------------------------------------------------------
# runtime


@dataclass(frozen=True, eq=False)
class CellNetState:
    """The carried LSTM state: ``h`` and ``c`` are (lstm_layers, lstm_size, batch), the runtime's column
    layout (``h[l]`` is layer l's hidden vectors, one column per sequence).

    States are values: the runtime never writes into a state it was given, and the arrays of the
    states it returns are read-only. :meth:`torch_layout` and :meth:`from_torch` convert to and from
    torch's (layers, batch, hidden).
    """

    h: np.ndarray
    c: np.ndarray

    @property
    def batch(self) -> int:
        return int(self.h.shape[2])

    def torch_layout(self) -> tuple[np.ndarray, np.ndarray]:
        """(h, c), each (layers, batch, hidden) as torch's ``nn.LSTM`` takes and returns them."""
        return np.ascontiguousarray(self.h.transpose(0, 2, 1)), np.ascontiguousarray(self.c.transpose(0, 2, 1))

    @classmethod
    def from_torch(cls, h: np.ndarray, c: np.ndarray, dtype: type = np.float32) -> CellNetState:
        """A state from torch-layout (layers, batch, hidden) arrays."""
        return cls(_frozen(np.asarray(h, dtype).transpose(0, 2, 1)), _frozen(np.asarray(c, dtype).transpose(0, 2, 1)))


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True, order="C")
    a.setflags(write=False)
    return a


def _gate_order(a: np.ndarray, hidden: int) -> np.ndarray:
    """Torch's gate blocks (i, f, g, o) along axis 0 -> the runtime's (o, i, f, g), o/i/f halved."""
    i, f, g, o = (a[k * hidden:(k + 1) * hidden] for k in range(4))
    return np.concatenate([0.5 * o, 0.5 * i, 0.5 * f, g], axis=0)


class _Prepared:
    """The weights rearranged for the runtime (see the module docstring); shared by all batch sizes."""

    def __init__(self, weights: CellNetWeights, dtype: np.dtype) -> None:
        cfg, w = weights.config, weights.arrays
        hid = cfg.lstm_size
        f64 = {k: np.asarray(v, dtype=np.float64) for k, v in w.items()}

        def fortran(a: np.ndarray) -> np.ndarray:
            return np.asfortranarray(a.astype(dtype))

        # FC layers: [W | b] against [input; 1]
        self.fc = [fortran(np.concatenate([f64[f"fc.{j}.weight"], f64[f"fc.{j}.bias"][:, None]], axis=1))
                   for j in range(len(cfg.fc_sizes))]
        # row-layout copies for run(): W^T and b
        self.fc_t = [(np.ascontiguousarray(f64[f"fc.{j}.weight"].T.astype(dtype)), f64[f"fc.{j}.bias"].astype(dtype))
                     for j in range(len(cfg.fc_sizes))]
        layers = cfg.lstm_layers
        wih = [_gate_order(f64[f"lstm.{layer}.weight_ih"], hid) for layer in range(layers)]
        whh = [_gate_order(f64[f"lstm.{layer}.weight_hh"], hid) for layer in range(layers)]
        bias = [_gate_order(f64[f"lstm.{layer}.bias"], hid) for layer in range(layers)]
        # step(): layer l against [input_l; 1; h_l; 1], columns [W_ih | b | W_hh | 0]
        zero = np.zeros((4 * hid, 1))
        self.lstm = [fortran(np.concatenate([wih[k], bias[k][:, None], whh[k], zero], axis=1)) for k in range(layers)]
        self.lstm_in0 = cfg.fc_sizes[-1] if cfg.fc_sizes else cfg.input_size
        # run(): layer 0's input projection for all steps (row layout), the biases, and the wavefront's
        # matmuls against [h_0; h_1; ...]: layer 0 [W_hh], layer l [W_ih | W_hh] on [h_{l-1}; h_l]
        self.ih0_t = np.ascontiguousarray(wih[0].T.astype(dtype))
        self.bias = [b.astype(dtype) for b in bias]
        self.merge_wave = hid <= MERGE_WAVE_MAX_HIDDEN
        blocks = [whh[0]] + [np.concatenate([wih[k], whh[k]], axis=1) for k in range(1, layers)]
        if self.merge_wave:
            # one matmul for all layers; rows gate-major (gate q of layer l at rows (q * L + l) * H), so the
            # output is already in the layout of the elementwise stage
            wave = np.zeros((4, layers, hid, layers * hid))
            for k, block in enumerate(blocks):
                first = max(0, k - 1) * hid
                wave[:, k, :, first:first + block.shape[1]] = block.reshape(4, hid, -1)
            self.wave = [fortran(wave.reshape(4 * layers * hid, layers * hid))]
        else:
            self.wave = [fortran(block) for block in blocks]
        # head: linear layers fold into one [W | b]
        dense = [(f64[f"head.{j}.weight"], f64[f"head.{j}.bias"]) for j in range(len(cfg.head_sizes))]
        dense.append((f64["out.weight"], f64["out.bias"]))
        if cfg.head_activation == "linear":
            wc, bc = dense[0]
            for wn, bn in dense[1:]:
                wc, bc = wn @ wc, wn @ bc + bn
            dense = [(wc, bc)]
        self.head_act = None if cfg.head_activation == "linear" else cfg.head_activation
        # all but the last: [W | b] against [v; 1] (column layout); the last: [W | b]^T for a row-layout output
        self.head = [fortran(np.concatenate([wl, bl[:, None]], axis=1)) for wl, bl in dense[:-1]]
        wl, bl = dense[-1]
        self.out_t = np.ascontiguousarray(np.concatenate([wl, bl[:, None]], axis=1).T.astype(dtype))
        self.head_t = [(np.ascontiguousarray(wl.T.astype(dtype)), bl.astype(dtype)) for wl, bl in dense]


def _activate(name: str | None, v: np.ndarray) -> None:
    if name == "relu":
        np.maximum(v, 0, out=v)
    elif name == "tanh":
        np.tanh(v, v)


class _StepWork:
    """Buffers and prebuilt views for ``step`` at one batch size."""

    def __init__(self, p: _Prepared, cfg: CellNetConfig, batch: int, dtype: np.dtype) -> None:
        hid, layers, b = cfg.lstm_size, cfg.lstm_layers, batch
        self.xshape = (b, cfg.input_size)
        self.last: CellNetState | None = None  # the state the buffers hold (the last one returned)
        in0, blk = p.lstm_in0, hid + 1
        # [x, 1, h_0, 1, ..., h_{L-1}, 1]
        xs = np.ones((in0 + 1 + layers * blk, b), dtype)
        hblocks = xs[in0 + 1:].reshape(layers, blk, b)
        self.h = hblocks[:, :hid]  # (L, H, b) view into xs
        # FC chain: inputs [v; 1]; dot(W, in, out), then relu(out) -> the next input
        widths = [cfg.input_size, *cfg.fc_sizes]
        fc_in = [np.ones((n + 1, b), dtype) for n in widths[:-1]]
        self.x_in = fc_in[0][:cfg.input_size].T if cfg.fc_sizes else xs[:in0].T  # (b, input) view
        self.fc_plans = []
        for j, w in enumerate(p.fc):
            out = np.empty((cfg.fc_sizes[j], b), dtype)
            nxt = fc_in[j + 1][:cfg.fc_sizes[j]] if j + 1 < len(p.fc) else xs[:in0]
            self.fc_plans.append((w, fc_in[j], out, np.zeros_like(out), nxt))
        # LSTM: z (L, 5H, b), rows [o, i, f, g, c] per layer
        z = np.zeros((layers, 5 * hid, b), dtype)
        self.c = z[:, 4 * hid:]  # (L, H, b)
        self.pr = np.empty((2 * hid, b), dtype)
        self.pr_lo, self.pr_hi = self.pr[:hid], self.pr[hid:]
        self.tc = np.empty((hid, b), dtype)
        self.half = np.full((3 * hid, b), 0.5, dtype)
        self.layer_plans = []
        for layer in range(layers):
            first = 0 if layer == 0 else in0 + 1 + (layer - 1) * blk
            zl = z[layer]
            self.layer_plans.append((
                p.lstm[layer], xs[first:in0 + 1 + (layer + 1) * blk], zl[:4 * hid], zl[:3 * hid], zl[hid:3 * hid],
                zl[3 * hid:], zl[4 * hid:], zl[:hid], hblocks[layer, :hid]))
        # head: [h_{L-1}; 1] -> hidden head layers (non-linear heads only) -> y (b, out) = [v; 1]^T @ W^T
        vin = xs[xs.shape[0] - blk:]
        self.head_plans = []
        for w in p.head:
            buf = np.ones((w.shape[0] + 1, b), dtype)
            self.head_plans.append((w, vin, buf[:-1]))
            vin = buf
        self.out_in = vin.T  # (b, n + 1) view


class _RunWork:
    """Buffers and prebuilt views for the wavefront recurrence of ``run`` at one batch size.

    All layers side by side, gate-major: ``z`` is [O, I, F, G, C], each block (L, H, b), so that every
    elementwise operation is one call on contiguous memory for all layers.
    """

    def __init__(self, p: _Prepared, cfg: CellNetConfig, batch: int, dtype: np.dtype) -> None:
        hid, layers, b = cfg.lstm_size, cfg.lstm_layers, batch
        n = layers * hid
        self.xw = xw = np.zeros((n, b), dtype)  # [h_0; h_1; ...]
        self.h = xw.reshape(layers, hid, b)
        z = np.zeros((5 * n, b), dtype)
        self.z4, self.sig, self.if_, self.gc, self.o = z[:4 * n], z[:3 * n], z[n:3 * n], z[3 * n:], z[:n]
        self.c = z[4 * n:].reshape(layers, hid, b)
        self.cflat = z[4 * n:]
        self.pr = np.empty((2 * n, b), dtype)
        self.pr_lo, self.pr_hi = self.pr[:n], self.pr[n:]
        self.tc = np.empty((n, b), dtype)
        self.half = np.full((3 * n, b), 0.5, dtype)
        self.last = xw[(layers - 1) * hid:]
        if p.merge_wave:
            self.zg = None  # the matmul writes z directly
            self.dots = [(p.wave[0], xw, self.z4)]
        else:
            # one matmul per layer into zg (layer-major); the first tanh scatters it to gate-major z
            zg = np.zeros((layers, 4, hid, b), dtype)
            self.zg = zg
            self.zg_into_z = z[:4 * n].reshape(4, layers, hid, b).transpose(1, 0, 2, 3)
            self.dots = [(p.wave[0], xw[:hid], zg[0].reshape(4 * hid, b))]
            for layer in range(1, layers):
                rows = zg[layer].reshape(4 * hid, b)
                self.dots.append((p.wave[layer], xw[(layer - 1) * hid:(layer + 1) * hid], rows))


class CellNet:
    """HDCN or GCN inference with explicit state: :meth:`step` for one frame, :meth:`run` for sequences.

    ``dtype`` is the arithmetic precision (float32 by default: faster, and what torch trains in);
    ``chunk`` bounds the steps ``run`` holds in memory at once.
    """

    def __init__(self, weights: CellNetWeights, dtype: type = np.float32, chunk: int = 4096) -> None:
        if not isinstance(weights, CellNetWeights):
            raise TypeError(f"CellNet needs CellNetWeights, got {type(weights).__name__}")
        self.weights = weights
        self.config = weights.config
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.float32, np.float64):
            raise ValueError(f"dtype must be float32 or float64, got {self.dtype}")
        self.chunk = max(1, int(chunk))
        self._p = _Prepared(weights, self.dtype)
        self._step_work: dict[int, _StepWork] = {}
        self._run_work: dict[int, _RunWork] = {}

    # -- state --

    def init_state(self, batch: int) -> CellNetState:
        """Zero h and c for ``batch`` independent sequences (HDCN: 2, yaw and height)."""
        if int(batch) != batch or batch < 1:
            raise ValueError(f"batch must be a positive integer, got {batch}")
        shape = (self.config.lstm_layers, self.config.lstm_size, int(batch))
        return CellNetState(_frozen(np.zeros(shape, self.dtype)), _frozen(np.zeros(shape, self.dtype)))

    def _check_state(self, state: object) -> int:
        """The batch size of ``state``; a clear error if it does not fit this network."""
        cfg = self.config
        if not isinstance(state, CellNetState):
            raise ValueError(f"state must be a CellNetState, got {type(state).__name__}")
        h, c = np.asarray(state.h), np.asarray(state.c)
        if h.ndim != 3 or h.shape[:2] != (cfg.lstm_layers, cfg.lstm_size) or c.shape != h.shape or h.shape[2] < 1:
            raise ValueError(f"state h and c must be (lstm_layers={cfg.lstm_layers}, lstm_size={cfg.lstm_size}, "
                             f"batch), got {h.shape} and {c.shape}")
        return int(h.shape[2])

    # -- one frame --

    def step(self, state: CellNetState, x: np.ndarray) -> tuple[CellNetState, np.ndarray]:
        """One time step: x (batch, input_size) -> (new state, y (batch, output_size)).

        The hot path of live path integration: about 30 numpy calls and no allocation but the outputs.
        """
        try:
            ws = self._step_work.get(state.h.shape[-1])
        except AttributeError:
            self._check_state(state)
            raise
        if ws is None:
            batch = self._check_state(state)
            ws = self._step_work[batch] = _StepWork(self._p, self.config, batch, self.dtype)
        if np.shape(x) != ws.xshape:
            raise ValueError(f"x must have shape {ws.xshape} (batch, input_size), got {np.shape(x)}")
        dot, tanh, mul, add, maximum, copyto = np.dot, np.tanh, np.multiply, np.add, np.maximum, np.copyto
        copyto(ws.x_in, x)
        # the buffers still hold the state this network returned last: no need to copy it in again
        # (states are read-only values, and ``last`` is cleared while the buffers are being rewritten)
        last, ws.last = ws.last, None
        if state is not last:
            if state.h.shape != ws.h.shape or state.c.shape != ws.c.shape:
                self._check_state(state)
            copyto(ws.h, state.h)
            copyto(ws.c, state.c)
        for w, vin, out, zero, nxt in ws.fc_plans:
            dot(w, vin, out)
            maximum(out, zero, out=nxt)
        half, pr, tc, lo, hi = ws.half, ws.pr, ws.tc, ws.pr_lo, ws.pr_hi
        for w, vin, z4, sig, if_, gc, c, o, h in ws.layer_plans:
            dot(w, vin, z4)
            tanh(z4, z4)
            mul(sig, half, sig)
            add(sig, half, sig)
            mul(if_, gc, pr)
            add(lo, hi, c)
            tanh(c, tc)
            mul(o, tc, h)
        if ws.head_plans:
            act = self._p.head_act
            for w, vin, out in ws.head_plans:
                dot(w, vin, out)
                _activate(act, out)
        y = dot(ws.out_in, self._p.out_t)
        h_new, c_new = ws.h.copy(), ws.c.copy()
        h_new.flags.writeable = False
        c_new.flags.writeable = False
        ws.last = new = CellNetState(h_new, c_new)
        return new, y

    # -- sequences --

    def run(self, x_seq: np.ndarray, state: CellNetState | None = None) -> tuple[np.ndarray, CellNetState]:
        """Whole sequences: x (batch, T, input_size) -> (y (batch, T, output_size), final state).

        Equal to T calls of :meth:`step` (to float rounding); ``state`` defaults to zeros.
        """
        x_seq = np.asarray(x_seq)
        cfg = self.config
        if x_seq.ndim != 3 or x_seq.shape[2] != cfg.input_size or x_seq.shape[0] < 1:
            raise ValueError(f"x_seq must have shape (batch, T, {cfg.input_size}), got {x_seq.shape}")
        batch, steps = x_seq.shape[0], x_seq.shape[1]
        if state is None:
            state = self.init_state(batch)
        if self._check_state(state) != batch:
            raise ValueError(f"state is for batch {state.batch}, x_seq has batch {batch}")
        ys = []
        for start in range(0, steps, self.chunk):
            y, state = self._run_chunk(x_seq[:, start:start + self.chunk], state)
            ys.append(y)
        if not ys:
            return np.zeros((batch, 0, cfg.output_size), self.dtype), state
        return (ys[0] if len(ys) == 1 else np.concatenate(ys, axis=1)), state

    def _run_chunk(self, x_seq: np.ndarray, state: CellNetState) -> tuple[np.ndarray, CellNetState]:
        cfg, p, dt = self.config, self._p, self.dtype
        batch, steps = x_seq.shape[0], x_seq.shape[1]
        hid, layers = cfg.lstm_size, cfg.lstm_layers
        lag = layers - 1
        # input side, all steps at once (row layout): FC layers, then layer 0's input projection
        a = np.ascontiguousarray(x_seq, dtype=dt).reshape(batch * steps, cfg.input_size)
        for wt, b in p.fc_t:
            a = a @ wt
            a += b
            np.maximum(a, 0, out=a)
        p0 = (a @ p.ih0_t).reshape(batch, steps, 4, hid).transpose(1, 2, 3, 0)  # (T, 4, H, b)
        # what each iteration adds to the matmuls' output: layer 0's projection (zero once layer 0 is
        # done, in the epilogue) and every other layer's bias, in the matmuls' output layout
        ws = self._run_work.get(batch)
        if ws is None:
            ws = self._run_work[batch] = _RunWork(p, cfg, batch, dt)
        if p.merge_wave:
            add_in = np.empty((steps + lag, 4, layers, hid, batch), dt)
            add_in[:steps, :, 0] = p0
            add_in[steps:, :, 0] = 0
            add_in[:steps, :, 0] += p.bias[0].reshape(4, hid, 1)
            for layer in range(1, layers):
                add_in[:, :, layer] = p.bias[layer].reshape(4, hid, 1)
            add_in = add_in.reshape(steps + lag, 4 * layers * hid, batch)
            target, tanh_src, tanh_dst = ws.z4, ws.z4, ws.z4
        else:
            add_in = np.empty((steps + lag, layers, 4, hid, batch), dt)
            add_in[:steps, 0] = p0
            add_in[steps:, 0] = 0
            add_in[:steps, 0] += p.bias[0].reshape(4, hid, 1)
            for layer in range(1, layers):
                add_in[:, layer] = p.bias[layer].reshape(4, hid, 1)
            target, tanh_src, tanh_dst = ws.zg, ws.zg, ws.zg_into_z
        h, c = ws.h, ws.c
        np.copyto(h, state.h)
        np.copyto(c, state.c)
        h0, c0 = h.copy(), c.copy()  # to hold back the layers that have not started
        h_fin, c_fin = np.empty_like(h0), np.empty_like(c0)
        hs = np.empty((steps, hid, batch), dt)
        dot, tanh, mul, add, copyto = np.dot, np.tanh, np.multiply, np.add, np.copyto
        dots, sig, half, if_, gc, pr, lo, hi, cflat, tc, o, xw, last = (
            ws.dots, ws.sig, ws.half, ws.if_, ws.gc, ws.pr, ws.pr_lo, ws.pr_hi, ws.cflat, ws.tc, ws.o, ws.xw, ws.last)
        out_views = list(hs)

        def iterate(k: int) -> None:
            """Iteration k with the prologue/epilogue bookkeeping (the main loop below inlines it)."""
            for plan in dots:
                dot(*plan)
            add(target, add_in[k], target)
            tanh(tanh_src, tanh_dst)
            mul(sig, half, sig)
            add(sig, half, sig)
            mul(if_, gc, pr)
            add(lo, hi, cflat)
            tanh(cflat, tc)
            mul(o, tc, xw)
            if k < lag:  # layers l > k have not started
                copyto(h[k + 1:], h0[k + 1:])
                copyto(c[k + 1:], c0[k + 1:])
            done = k - (steps - 1)  # layer l does its last step at k = steps - 1 + l
            if 0 <= done < layers:
                h_fin[done], c_fin[done] = h[done], c[done]
            if k >= lag:
                copyto(out_views[k - lag], last)

        # wavefront: at iteration k layer l does step k - l, reading the h the previous iteration wrote
        for k in range(lag):
            iterate(k)
        for pk, out in zip(add_in[lag:steps - 1], out_views):
            for plan in dots:
                dot(*plan)
            add(target, pk, target)
            tanh(tanh_src, tanh_dst)
            mul(sig, half, sig)
            add(sig, half, sig)
            mul(if_, gc, pr)
            add(lo, hi, cflat)
            tanh(cflat, tc)
            mul(o, tc, xw)
            copyto(out, last)
        for k in range(max(lag, steps - 1), steps + lag):
            iterate(k)
        # head, all steps at once
        v = hs.transpose(2, 0, 1).reshape(batch * steps, hid)
        for n, (wt, b) in enumerate(p.head_t):
            v = v @ wt
            v += b
            if n < len(p.head_t) - 1:
                _activate(p.head_act, v)
        y = v.reshape(batch, steps, cfg.output_size)
        h_fin.flags.writeable = False
        c_fin.flags.writeable = False
        return y, CellNetState(h_fin, c_fin)
