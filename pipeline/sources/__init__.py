"""Where frames come from: image folders, video files and MCAP bags (ROS 2 or Foxglove images).

Every source yields ``SourceFrame`` records in order; ``pipeline.ingest`` validates and records them.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SourceFrame:
    """One image as it came from the source: its position there, its time if known, its bytes."""

    index: int
    name: str
    data: bytes
    format: str
    t_ns: int | None = None
