"""Domain stages. ``BUILTIN`` is what ``pipeline.registry`` offers by name; each stage's maths is
free of files, click and rerun (stage modules only turn messages into arrays and back)."""

from stages.expmap import ExpmapStage
from stages.gcn import GcnStage
from stages.hdcn import HdcnStage
from stages.vo import VoStage
from stages.vt import VtStage

BUILTIN: tuple[type, ...] = (VoStage, VtStage, HdcnStage, GcnStage, ExpmapStage)

__all__ = ["BUILTIN", "ExpmapStage", "GcnStage", "HdcnStage", "VoStage", "VtStage"]
