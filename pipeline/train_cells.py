"""``pipeline train`` and ``pipeline fidelity``: teacher data in, weights and a training record out.

Torch is imported only when training or exporting (``pipeline.training``); fidelity runs on the
numpy runtime. The training record (JSON beside the weights) holds everything needed to judge and
reproduce the weights: recipe, seeds, loss curves, fidelity on fresh test sequences, sha256.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import atomic, topics
from pipeline.errors import PipelineError
from pipeline.recording import check_output

NETWORKS = ("hdcn", "gcn")
TRAIN_LENGTH = 500


@dataclasses.dataclass(frozen=True)
class TrainRecipe:
    """What ``pipeline train`` does: the authors' stage-wise recipe (authors-code.md section 2) on a fixed
    data set, with the step count raised where our wall-time budget allows fewer epochs."""

    network: str
    teacher: str = "paper"
    """Teacher preset name or TOML file (``stages.cann.teacher_params``)."""
    cells: int = 37
    """Neurons per ring (the paper: 25, 37, 49)."""
    sequences: int = 300
    """Teacher sequences made once (the authors: 500); 80 % train, 20 % validation."""
    length: int = TRAIN_LENGTH
    """Steps per training sequence."""
    epochs_input: int = 20
    """Stage 1 epochs: the input net to the teacher's stimulus."""
    epochs: int = 80
    """Stage 2 epochs: the LSTM to the teacher's activity (the authors: 200)."""
    epochs_joint: int = 40
    """Stage 3 epochs (ours): input net and LSTM together to the activity at lr / 10 (0: skip)."""
    batch_size: int = 4
    """Sequences per Adam step (the authors: 10; 4 gives 2.5x the steps in the same time)."""
    lr: float = 1e-2
    """OneCycle peak learning rate (the authors: 1e-3 over 8,000 steps; 1e-2 converges in our fewer steps)."""
    layers: int = 2
    """LSTM layers (the authors' code: 2; the paper's text: 3)."""
    seed: int = 0
    """Seeds numpy (sequences, teacher data) and torch (initial weights, shuffling)."""
    fidelity_sequences: int = 20
    """Fresh test sequences (3,750-5,000 steps) scored after training for the record."""


def record_path(weights: Path) -> Path:
    return weights.with_suffix(".train.json")


def fidelity(network: str, net: Any, seed: int, sequences: int, length: int | None,
             teacher: Any = None, keep: list | None = None) -> dict[str, Any]:
    """Fidelity figures of ``net`` against ``teacher`` (TeacherParams; None: the one in the weights)."""
    from stages.fidelity import evaluate_gcn, evaluate_hdcn, teacher_of

    tp = teacher if teacher is not None else teacher_of(net.weights)
    rng = np.random.default_rng([seed, 7919])  # never the training stream
    if network == "hdcn":
        return evaluate_hdcn(net, rng, sequences, length, teacher=tp, keep=keep)
    return evaluate_gcn(net, rng, sequences, length, teacher=tp, keep=keep)


def sequence_settings() -> dict[str, Any]:
    """The random sequence generator's settings as recorded (stages.sequences.SequenceSpec)."""
    from stages.sequences import SequenceSpec

    return dataclasses.asdict(SequenceSpec())


def train_network(recipe: TrainRecipe, out: Path, *, force: bool, command: str,
                  progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Make the teacher data, train stage-wise, score, and write ``out`` (.npz) and its training record."""
    import time

    if recipe.network not in NETWORKS:
        raise PipelineError(f"unknown network {recipe.network!r} (networks: {', '.join(NETWORKS)})")
    from stages import cell_data
    from stages.cann import teacher_params
    from stages.sequences import SequenceSpec, random_batch, random_batch_3d

    try:
        tp = teacher_params(recipe.teacher, recipe.cells)
    except ValueError as exc:
        raise PipelineError(str(exc)) from None
    check_output(out, force)
    check_output(record_path(out), force)
    started = time.perf_counter()
    cpu0 = time.process_time()
    try:
        from pipeline import training
    except ImportError as exc:
        raise PipelineError(f"training needs the train extra: pip install -e '.[train]' ({exc})") from None
    from stages.cellnet import CellNet, weights_sha256

    rng = np.random.default_rng([recipe.seed, 104729])
    spec = SequenceSpec()
    if recipe.network == "hdcn":
        pos, _ = random_batch(rng, recipe.sequences, recipe.length, spec)
        arrays = cell_data.stagewise_hdcn(tp, pos)
        readout, scale = cell_data.readout(tp, 1), cell_data.HDCN_ACTIVITY_SCALE
    else:
        pos, _ = random_batch_3d(rng, recipe.sequences, recipe.length, spec)
        arrays = cell_data.stagewise_gcn(tp, pos)
        readout, scale = cell_data.readout(tp, 3), cell_data.gcn_activity_scale(tp.num)
    data_s = time.perf_counter() - started
    k = max(1, int(round(0.8 * recipe.sequences)))
    train_set = training.StagewiseData(*(a[:k] for a in arrays))
    val_set = training.StagewiseData(*(a[k:] if k < len(a) else a[-1:] for a in arrays))
    meta = {"network": recipe.network, "teacher": json.dumps(tp.to_dict(), sort_keys=True),
            "sequences": json.dumps(sequence_settings(), sort_keys=True), "activity_scale": repr(scale)}
    result = training.train_stagewise(
        train_set, val_set, readout, layers=recipe.layers, epochs_input=recipe.epochs_input,
        epochs_lstm=recipe.epochs, epochs_joint=recipe.epochs_joint, seed=recipe.seed, lr=recipe.lr,
        batch_size=recipe.batch_size, label_scale=scale, meta=meta, progress=progress)
    write_weights(out, result.weights, force=force)
    fid = fidelity(recipe.network, CellNet(result.weights), recipe.seed, recipe.fidelity_sequences, None, tp)
    from importlib.metadata import version

    record = {
        "network": recipe.network,
        "weights": out.name,
        "weights_sha256": weights_sha256(out),
        "recipe": dataclasses.asdict(recipe),
        "teacher": tp.to_dict(),
        "sequence_generator": sequence_settings(),
        "architecture": dataclasses.asdict(result.weights.config),
        "activity_scale": scale,
        "label_scale": scale,
        "train_loss": [float(v) for v in result.train_loss],
        "val_loss": [float(v) for v in result.val_loss],
        "data_s": round(float(data_s), 2),
        "wall_s": round(float(result.wall_s), 2),
        "command_wall_s": round(time.perf_counter() - started, 2),
        "command_cpu_s": round(time.process_time() - cpu0, 2),  # this process; a shared host inflates the wall
        "settings": result.settings,
        "fidelity": fid,
        "versions": {lib: version(lib) for lib in ("torch", "numpy")},
        "command": command,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    atomic.write_text(record_path(out), json.dumps(record, indent=2) + "\n", force=force)
    return record


def write_weights(out: Path, weights: Any, *, force: bool) -> Path:
    """The weights file, all at once (a temporary file of this writer, fsync, rename) or not at all."""
    from stages.cellnet import save_weights

    with atomic.atomic_output(out, force=force, binary=True) as f:
        save_weights(f, weights)
    return out


def run_lags(runs: Any) -> dict[str, dict[str, Any]]:
    """Per run file: the lag of its /hdcn/state decoded yaw behind the integrated input (stages.fidelity)."""
    from pipeline import codec
    from pipeline.recording import Recording
    from schemas import HdcState
    from stages.fidelity import run_lag

    out: dict[str, dict[str, Any]] = {}
    for path in runs:
        rec = Recording(Path(path))
        dec = rec.decoder(topics.HDCN_STATE)  # a clear error names the file when the channel is missing
        states = [codec.from_proto(HdcState, dec(m.data)) for m in rec.messages([topics.HDCN_STATE])]
        if not states:
            raise PipelineError(f"{path}: /hdcn/state has no messages")
        r: dict[str, Any] = run_lag(states)
        r["backend"] = states[0].backend
        out[str(path)] = r
    return out
