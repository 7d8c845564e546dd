"""Shipped weights of the learned cells (``hdcn.npz``, ``gcn.npz``) with their training records
(``*.train.json``: recipe, seeds, loss curves, fidelity, sha256). Made by ``pipeline train``."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def shipped(name: str) -> Path:
    """Path of a shipped weights file, e.g. ``shipped("hdcn")``."""
    return Path(str(resources.files("models") / f"{name}.npz"))
