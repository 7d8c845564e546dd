"""``pipeline train`` and ``pipeline fidelity``: teacher data in, weights and a training record out.

Torch is imported only when training or exporting (``pipeline.training``); fidelity runs on the
numpy runtime. The training record (JSON beside the weights) holds everything needed to judge and
reproduce the weights: recipe, seeds, loss curves, fidelity on fresh test sequences, sha256.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import PipelineError
from pipeline.recording import check_output

NETWORKS = ("hdcn", "gcn")
TRAIN_LENGTH = 500


@dataclasses.dataclass(frozen=True)
class TrainRecipe:
    """What ``pipeline train`` does; defaults are the paper's recipe (Section III-A)."""

    network: str
    epochs: int = 200
    """Epochs; each draws ``sequences`` fresh training sequences from the random process."""
    sequences: int = 12
    """Training sequences per epoch."""
    length: int = TRAIN_LENGTH
    """Steps per training sequence."""
    lr: float = 3e-3
    """Adam learning rate at the start."""
    seed: int = 0
    """Seeds numpy (sequences, teacher data) and torch (initial weights, shuffling)."""
    fidelity_sequences: int = 20
    """Fresh test sequences (3,750-5,000 steps) scored after training for the record."""
    pool: int = 0
    """0: every epoch draws fresh sequences from the teacher. N > 0: the teacher labels N sequences
    once and every epoch samples from that pool, each draw with a random permutation of the three
    axes (the cubic torus is symmetric under them). For the GCN, whose 37^3 teacher costs ~0.6 ms a
    step, this is what keeps training within its time budget."""


def record_path(weights: Path) -> Path:
    return weights.with_suffix(".train.json")


def _pooled(make: Callable[[np.random.Generator, int, int], tuple[np.ndarray, np.ndarray]], pool: int,
            length: int, seed: int, progress: Callable[[int], None] | None = None
            ) -> Callable[[np.random.Generator, int, int], tuple[np.ndarray, np.ndarray]]:
    """A batch maker drawing from ``pool`` teacher sequences made once, with random axis permutations."""
    rng = np.random.default_rng([seed, 15485863])
    chunks = [make(rng, min(32, pool - start), length) for start in range(0, pool, 32)]
    px = np.concatenate([c[0] for c in chunks])
    py = np.concatenate([c[1] for c in chunks])

    def draw(r: np.random.Generator, count: int, _length: int) -> tuple[np.ndarray, np.ndarray]:
        idx = r.integers(0, pool, size=count)
        x = px[idx].reshape(count, length, 3, -1)
        y = py[idx].reshape(count, length, 3, 2)
        perms = [r.permutation(3) for _ in range(count)]
        x = np.stack([x[i][:, p] for i, p in enumerate(perms)]).reshape(count, length, -1)
        y = np.stack([y[i][:, p] for i, p in enumerate(perms)]).reshape(count, length, 6)
        return x, y

    return draw


def _make_batch(network: str) -> Callable[[np.random.Generator, int, int], tuple[np.ndarray, np.ndarray]]:
    from stages import cell_data

    if network == "hdcn":
        def hdcn(rng: np.random.Generator, count: int, length: int) -> tuple[np.ndarray, np.ndarray]:
            x, y, _ = cell_data.hdcn_batch(rng, count, length)
            return x, y
        return hdcn

    def gcn(rng: np.random.Generator, count: int, length: int) -> tuple[np.ndarray, np.ndarray]:
        x, y, _ = cell_data.gcn_batch(rng, count, length)
        return x, y
    return gcn


def fidelity(network: str, net: Any, seed: int, sequences: int, length: int | None) -> dict[str, Any]:
    from stages.fidelity import evaluate_gcn, evaluate_hdcn

    rng = np.random.default_rng([seed, 7919])  # never the training stream
    if network == "hdcn":
        return evaluate_hdcn(net, rng, sequences, length).to_dict()
    return {axis: s.to_dict() for axis, s in evaluate_gcn(net, rng, sequences, length).items()}


def train_network(recipe: TrainRecipe, out: Path, *, force: bool, command: str,
                  progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Train, score, and write ``out`` (.npz) and its training record; returns the record."""
    if recipe.network not in NETWORKS:
        raise PipelineError(f"unknown network {recipe.network!r} (networks: {', '.join(NETWORKS)})")
    check_output(out, force)
    check_output(record_path(out), force)
    import time

    started = time.perf_counter()
    try:
        from pipeline import training
    except ImportError as exc:
        raise PipelineError(f"training needs the train extra: pip install -e '.[train]' ({exc})") from None
    from stages import cell_data
    from stages.cellnet import GCN_CONFIG, HDCN_CONFIG, CellNet, save_weights, weights_sha256

    config = HDCN_CONFIG if recipe.network == "hdcn" else GCN_CONFIG
    label_scale = cell_data.HDCN_LABEL_SCALE if recipe.network == "hdcn" else cell_data.GCN_LABEL_SCALE
    fresh = _make_batch(recipe.network)
    val_rng = np.random.default_rng([recipe.seed, 104729])
    val_x, val_y = fresh(val_rng, max(3, recipe.sequences // 4), recipe.length)  # the 4:1 split, never pooled
    make = fresh
    if recipe.pool:
        if recipe.network != "gcn":
            raise PipelineError("--pool is for the gcn (its axes can be permuted)")
        make = _pooled(fresh, recipe.pool, recipe.length, recipe.seed)
    result = training.train(
        config, lambda rng, count: make(rng, count, recipe.length), epochs=recipe.epochs,
        sequences_per_epoch=recipe.sequences, val_inputs=val_x, val_labels=val_y, seed=recipe.seed,
        lr=recipe.lr, label_scale=label_scale, progress=progress)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    save_weights(tmp, result.weights)
    os.replace(tmp, out)
    fid = fidelity(recipe.network, CellNet(result.weights), recipe.seed, recipe.fidelity_sequences, None)
    from importlib.metadata import version

    record = {
        "network": recipe.network,
        "weights": out.name,
        "weights_sha256": weights_sha256(out),
        "recipe": dataclasses.asdict(recipe),
        "architecture": dataclasses.asdict(config),
        "label_scale": label_scale,
        "train_loss": [float(v) for v in result.train_loss],
        "val_loss": [float(v) for v in result.val_loss],
        "wall_s": round(float(result.wall_s), 2),
        "command_wall_s": round(time.perf_counter() - started, 2),
        "settings": result.settings,
        "fidelity": fid,
        "versions": {lib: version(lib) for lib in ("torch", "numpy")},
        "command": command,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    record_path(out).write_text(json.dumps(record, indent=2) + "\n")
    return record
