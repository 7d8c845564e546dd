"""Small builders for test inputs (images, folders) written with OpenCV."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def textured(seed: int, shape: tuple[int, int] = (270, 480)) -> np.ndarray:
    """A grayscale image with horizontal and vertical structure the scanline VO can track."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(shape[0] // 6 + 1, shape[1] // 6 + 1), dtype=np.uint8)
    return cv2.resize(base, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def write_folder(folder: Path, names: list[str], shape: tuple[int, int] = (270, 480)) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, name in enumerate(names):
        path = folder / name
        assert cv2.imwrite(str(path), textured(i, shape))
        paths.append(path)
    return paths


def channel_payloads(path: Path) -> dict[str, list[tuple[int, int, bytes]]]:
    """(frame, log_time, bytes) of every message by topic, as every command reads it: through the
    recording's chain (a layered run's own channels plus those it inherits)."""
    from pipeline.recording import Recording

    out: dict[str, list[tuple[int, int, bytes]]] = {}
    for m in Recording(path).messages():
        out.setdefault(m.topic, []).append((m.frame, m.log_time, m.data))
    return out


def file_payloads(path: Path) -> dict[str, list[tuple[int, int, bytes]]]:
    """(frame, log_time, bytes) of every message by topic, read straight from the one MCAP file with
    mcap's own reader (no chain)."""
    from mcap.reader import make_reader

    out: dict[str, list[tuple[int, int, bytes]]] = {}
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages(log_time_order=True):
            out.setdefault(ch.topic, []).append((m.sequence, m.log_time, m.data))
    return out
