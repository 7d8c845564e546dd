"""Image decoding for the runner: compressed camera frames to 8-bit grayscale, decoded once per frame.

The runner decodes every ``/camera/image`` a stage reads (in its reader thread, ahead of the stages:
OpenCV releases the GIL while decoding) and hands the pixels to every stage of the frame in
``FrameInputs.pixels``, so vo and vt share one decode without any state hidden in a stage module.
"""

from __future__ import annotations

import cv2
import numpy as np


def decode_gray(data: bytes) -> np.ndarray | None:
    """The image as a read-only 8-bit grayscale array; None when the bytes are not an image."""
    if not data:
        return None
    gray = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
    if gray is None:
        return None
    gray.flags.writeable = False
    return gray
