"""Camera images, mirroring Foxglove's ``foxglove.CompressedImage``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar


@dataclass(frozen=True)
class CompressedImage:
    """One camera frame: the original encoded bytes (``format`` is ``png``, ``jpeg``, ...)."""

    PROTO_NAME: ClassVar[str] = "foxglove.CompressedImage"
    timestamp: int = 0
    frame_id: str = ""
    data: bytes = b""
    format: str = ""
