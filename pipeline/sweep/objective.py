"""What a sweep optimises: one eval metric reduced over the recordings, and constraints it must meet.

Metric names are whatever the eval result of the chosen trajectory holds (``rmse_m``, ``rmse_pct``,
``mae_m``, ``mte_m``, ``ate_rmse_m``, ``closure_precision`` once eval reports it, ...): nothing here
lists them, so a metric eval gains is usable at once; a name a trial's result lacks fails that trial.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from pipeline.errors import PipelineError

REDUCTIONS = ("mean", "max")
GOALS = ("minimize", "maximize")
_OPERATORS = (">=", "<=", ">", "<")
_CONSTRAINT = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(>=|<=|>|<)\s*([-+0-9.eE]+|[-+]?inf)\s*$")

WORST = 1e30
"""The score the search sees for a trial that failed or broke a constraint (worse than any real value):
TPE ranks trials, so a very bad finite number sends it away from that region without distorting it."""


class TrialError(PipelineError):
    """A trial that cannot be scored (bad parameters, a metric its result lacks, a stage failure)."""


def _check_metrics(metrics: list[dict[str, float]], name: str, what: str) -> list[float]:
    values = []
    for m in metrics:
        if name not in m:
            raise TrialError(f"{what} {name!r} is not in the eval result (it holds: {', '.join(sorted(m))})")
        value = m[name]
        if value is None or not math.isfinite(value):
            raise TrialError(f"{what} {name!r} is not a finite number ({value})")
        values.append(float(value))
    return values


@dataclass(frozen=True)
class Objective:
    metric: str
    """An eval metric of the chosen trajectory (``rmse_m``: Sim(3)-aligned RMSE in metres, ...)."""

    reduce: str = "mean"
    """How the metric of several recordings becomes one number: ``mean`` or ``max`` (the worst for a
    metric to minimise)."""

    goal: str = "minimize"
    """``minimize`` or ``maximize``."""

    def __post_init__(self) -> None:
        if self.reduce not in REDUCTIONS:
            raise PipelineError(f"objective reduce must be one of {', '.join(REDUCTIONS)}, got {self.reduce!r}")
        if self.goal not in GOALS:
            raise PipelineError(f"objective goal must be one of {', '.join(GOALS)}, got {self.goal!r}")

    @property
    def mode(self) -> str:
        """Ray Tune's name for the goal."""
        return "min" if self.goal == "minimize" else "max"

    def value(self, metrics: list[dict[str, float]]) -> float:
        """The objective over the recordings' metrics (one dict per recording)."""
        values = _check_metrics(metrics, self.metric, "objective")
        return max(values) if self.reduce == "max" else sum(values) / len(values)

    def better(self, a: float, b: float) -> bool:
        return a < b if self.goal == "minimize" else a > b

    def worst(self) -> float:
        return WORST if self.goal == "minimize" else -WORST


@dataclass(frozen=True)
class Constraint:
    metric: str
    """The eval metric the constraint is on."""

    op: str
    """``>=``, ``<=``, ``>`` or ``<``."""

    bound: float
    """The bound, in the metric's units."""

    @classmethod
    def parse(cls, text: str) -> Constraint:
        """``"closure_precision >= 0.99"``."""
        m = _CONSTRAINT.match(text) if isinstance(text, str) else None
        if m is None:
            raise PipelineError(f"constraint {text!r}: expected 'METRIC OP NUMBER' with OP one of "
                                f"{' '.join(_OPERATORS)}, e.g. 'closure_precision >= 0.99'")
        return cls(m.group(1), m.group(2), float(m.group(3)))

    def __str__(self) -> str:
        return f"{self.metric} {self.op} {self.bound:g}"

    def holds(self, metrics: list[dict[str, float]]) -> bool:
        """True when it holds on every recording (a constraint is not averaged away)."""
        values = _check_metrics(metrics, self.metric, "constraint metric")
        ops = {">=": float.__ge__, "<=": float.__le__, ">": float.__gt__, "<": float.__lt__}
        return all(ops[self.op](v, self.bound) for v in values)


def reduced_metrics(metrics: list[dict[str, float]]) -> dict[str, float]:
    """Every metric all recordings have, averaged over them (the table's metric columns)."""
    if not metrics:
        return {}
    names = set(metrics[0]).intersection(*metrics[1:])
    out = {}
    for name in sorted(names):
        values = [m[name] for m in metrics]
        if all(v is not None and math.isfinite(v) for v in values):
            out[name] = sum(values) / len(values)
    return out
