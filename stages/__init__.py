"""Domain stages. ``BUILTIN`` is what ``pipeline.registry`` offers by name; each stage's maths is
free of files, click and rerun (stage modules only turn messages into arrays and back)."""

from stages.gcn import GcnStage
from stages.hdcn import HdcnStage
from stages.vo import VoStage

BUILTIN: tuple[type, ...] = (VoStage, HdcnStage, GcnStage)

__all__ = ["BUILTIN", "GcnStage", "HdcnStage", "VoStage"]
