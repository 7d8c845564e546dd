"""Writes a synthetic sequence to a folder: PNG frames (OpenCV), times, ground truth, ``meta.json``.

Layout of ``DIR`` (the frames sit in ``DIR`` itself, so ``pipeline ingest DIR --times DIR/times.txt``
reads them; the other files are not images and are ignored by the folder reader):

    frame_000000.png ...   8-bit grayscale, 480 x 270 by default
    times.txt              seconds, one line per frame
    groundtruth_tum.txt    t x y z qx qy qz qw
    groundtruth_kitti.txt  3x4 camera-to-world per frame
    meta.json              route, seed, camera, ramps, stops, revisits, suggested VO parameters

Nothing appears under ``DIR`` until every file is written: the sequence is rendered into a hidden
sibling folder of this writer's own (``pipeline.atomic.NewFolder``: files created exclusively and
fsynced), which then takes the final name.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2

from pipeline.atomic import NewFolder
from pipeline.errors import PipelineError
from pipeline.synth import sequence as sq

PNG_COMPRESSION = 1
"""zlib level of the frames: 1 writes ~190 frames/s and the noisy frames barely compress further."""


@dataclass(frozen=True)
class WriteResult:
    path: Path
    frames: int
    width: int
    height: int
    wall_s: float
    render_s: float
    meta: dict[str, object]


def check_target(out: Path, force: bool) -> None:
    """Refuse a non-empty existing folder (or a file) unless ``force``, and a link always."""
    if out.is_symlink():
        raise PipelineError(f"{out} is a symbolic link; refusing to replace it (remove it or choose another "
                            f"output)")
    if out.is_dir():
        if any(out.iterdir()) and not force:
            raise PipelineError(f"{out} exists and is not empty; pass --force to replace it")
    elif out.exists() and not force:
        raise PipelineError(f"{out} exists and is not a folder; pass --force to replace it")


def image_name_pattern(frames: int) -> str:
    digits = max(6, len(str(frames - 1)))
    return f"frame_%0{digits}d.png"


def write_sequence(seq: sq.Sequence, out: Path, *, force: bool = False, command: str = "",
                   progress: Callable[[int], None] | None = None) -> WriteResult:
    out = Path(out)
    check_target(out, force)
    parent = out.resolve().parent
    if not parent.is_dir():
        raise PipelineError(f"{out}: the folder {parent} does not exist")
    start = time.perf_counter()
    folder = NewFolder(out)  # rendered into a hidden sibling, which takes the final name when complete
    render_s = 0.0
    try:
        pattern = image_name_pattern(seq.frames)
        renderer = seq.renderer()
        params = [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]
        for i in range(seq.frames):
            t0 = time.perf_counter()
            img = renderer.render(seq.pose(i), int(seq.noise_index[i]))
            render_s += time.perf_counter() - t0
            ok, buf = cv2.imencode(".png", img, params)
            if not ok:
                raise PipelineError(f"cannot encode frame {i} as PNG")
            folder.write(pattern % i, buf.tobytes())
            if progress is not None:
                progress(1)
        folder.write("times.txt", ("\n".join(sq.time_strings(seq)) + "\n").encode())
        folder.write("groundtruth_tum.txt", sq.tum_text(seq).encode())
        folder.write("groundtruth_kitti.txt", sq.kitti_text(seq).encode())
        record = sq.meta(seq, command, pattern)
        folder.write("meta.json", (json.dumps(record, indent=2) + "\n").encode())
    except BaseException:
        folder.discard()
        raise
    folder.commit(replace=force)
    return WriteResult(out, seq.frames, seq.camera.width, seq.camera.height, time.perf_counter() - start,
                       render_s, record)
