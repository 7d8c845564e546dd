"""Per-frame cost of a stage: the only channels allowed to differ between identical runs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar


@dataclass(frozen=True)
class StageTiming:
    PROTO_NAME: ClassVar[str] = "pipeline.StageTiming"
    frame: int = 0
    timestamp: int = 0
    stage: str = ""
    step_ms: float = 0.0
