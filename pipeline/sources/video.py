"""Video files through OpenCV. Frames are stored losslessly as PNG (a video has no per-frame file)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import PipelineError
from pipeline.sources import SourceFrame

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv")
_PNG_FAST = [int(cv2.IMWRITE_PNG_COMPRESSION), 1]


def encode_png(image: np.ndarray, where: str) -> bytes:
    ok, buf = cv2.imencode(".png", image, _PNG_FAST)
    if not ok:
        raise PipelineError(f"{where}: could not encode the frame as PNG")
    return buf.tobytes()


def iter_video(path: Path, notes: list[str] | None = None) -> tuple[float, Iterator[SourceFrame]]:
    """(the container's frame rate or 0, frames with the container's stamps when it has them).

    A video that ends before the frame count its container announces (a cut file) adds a warning to
    ``notes`` once the frames are read."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise PipelineError(f"{path}: OpenCV cannot open this video")
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    announced = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)

    def frames() -> Iterator[SourceFrame]:
        index = 0
        try:
            while True:
                ok, image = cap.read()
                if not ok:
                    break
                msec = float(cap.get(cv2.CAP_PROP_POS_MSEC))
                t_ns = round(msec * 1e6) if msec > 0 or index == 0 else None
                yield SourceFrame(index, f"{path.name}#{index}", encode_png(image, f"{path} frame {index}"),
                                  "png", t_ns)
                index += 1
        finally:
            cap.release()
        if index == 0:
            raise PipelineError(f"{path}: the video has no frames OpenCV can decode")
        if notes is not None and announced > index:
            notes.append(f"{path}: the container announces {announced} frames but only {index} decode "
                         f"(the file is cut short or damaged); recorded those {index}")

    return fps, frames()
