"""A sweep spec (TOML): the recordings, the search space, the objective, the search; strictly checked.

Every key is known or refused, every ``stage.param`` is checked against the stage's ``Params`` (name
and type), so a typo fails before Ray starts rather than after 24 identical trials. The commented
example, ``example.toml`` beside this module, is what ``pipeline sweep --example`` prints.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from pipeline.errors import PipelineError
from pipeline.sweep.objective import Constraint, Objective

ALGORITHMS = ("grid", "random", "optuna")
KINDS = ("uniform", "loguniform", "int", "choice")
_TOP_KEYS = {"recordings", "stages", "trajectory", "output", "keep", "space", "fixed", "objective",
             "constraints", "search"}
_SEARCH_KEYS = {"algorithm", "trials", "seed", "max_concurrent"}
_OBJECTIVE_KEYS = {"metric", "reduce", "goal", "constraints"}
_DIM_KEYS = set(KINDS) | {"grid"}


class SpecError(PipelineError):
    pass


@dataclass(frozen=True)
class Dimension:
    """One swept parameter, ``stage.param``, and where its values come from."""

    name: str
    """``stage.param``, e.g. ``expmap.template_threshold``."""

    kind: str
    """``uniform`` and ``loguniform`` (floats in [low, high]), ``int`` (integers in [low, high], both
    included) or ``choice`` (one of ``values``)."""

    low: float = 0.0
    high: float = 0.0
    values: tuple[Any, ...] = ()
    grid: int = 0
    """Points a ``grid`` search takes from a range (evenly spaced, geometrically for loguniform); an
    ``int`` range without it takes every integer, a ``choice`` always takes every value."""

    @property
    def stage(self) -> str:
        return self.name.partition(".")[0]

    @property
    def param(self) -> str:
        return self.name.partition(".")[2]

    def grid_values(self) -> list[Any]:
        if self.kind == "choice":
            return list(self.values)
        if self.kind == "int" and not self.grid:
            return list(range(int(self.low), int(self.high) + 1))
        if self.grid < 1:
            raise SpecError(f"space {self.name}: a grid search needs 'grid = N' points for a {self.kind} range")
        if self.grid == 1:
            return [self.coerce(self.low)]
        if self.kind == "loguniform":
            ratio = (self.high / self.low) ** (1.0 / (self.grid - 1))
            points = [self.low * ratio**i for i in range(self.grid)]
        else:
            points = [self.low + (self.high - self.low) * i / (self.grid - 1) for i in range(self.grid)]
        points[-1] = self.high
        return sorted({self.coerce(p) for p in points})

    def coerce(self, value: Any) -> Any:
        """A sampled value as a plain Python value of this dimension (search libraries hand numpy scalars)."""
        if self.kind == "int":
            return int(round(float(value)))
        if self.kind in ("uniform", "loguniform"):
            return float(value)
        for v in self.values:  # the spec's own object, not a library's copy of it
            if v == value:
                return v
        return value


@dataclass(frozen=True)
class SweepSpec:
    path: Path
    recordings: tuple[Path, ...]
    """Recordings to tune on (absolute); each has ground truth and the recorded stages it replays."""

    space: tuple[Dimension, ...]
    objective: Objective
    constraints: tuple[Constraint, ...] = ()
    stages: tuple[str, ...] = ()
    """Stages each trial reruns; empty: the earliest swept stage and every recorded stage downstream."""

    trajectory: str = "expmap"
    """The eval trajectory whose metrics are scored (``expmap`` or ``vo``)."""

    fixed: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Overrides every trial shares, ``{stage: {param: value}}``, on top of the recorded parameters."""

    algorithm: str = "optuna"
    trials: int = 24
    seed: int = 0
    max_concurrent: int = 2
    output: Path | None = None
    keep: int = 0

    @property
    def swept_stages(self) -> list[str]:
        return sorted({d.stage for d in self.space})

    def total_trials(self) -> int:
        """Trials the search runs: every grid point, or ``trials`` samples."""
        if self.algorithm != "grid":
            return self.trials
        return math.prod(len(d.grid_values()) for d in self.space)

    def with_overrides(self, **changes: Any) -> SweepSpec:
        """The spec with the command line's overrides (None: keep the spec's)."""
        kept = {k: v for k, v in changes.items() if v is not None}
        spec = dataclasses.replace(self, **kept)
        _check_search(spec)
        return spec


def _field_types(stage: str) -> dict[str, Any]:
    from pipeline import config, registry

    return config._field_types(registry.get(stage).Params)


def _numbers(where: str, value: Any, count: int) -> list[float]:
    if (not isinstance(value, list) or len(value) != count
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise SpecError(f"{where}: expected [low, high] numbers, got {value!r}")
    return [float(v) for v in value]


def parse_dimension(name: str, table: Any) -> Dimension:
    stage, dot, param = name.partition(".")
    if not dot or not param:
        raise SpecError(f"space {name!r}: name a parameter as stage.param, e.g. expmap.template_threshold")
    types = _field_types(stage)
    if param not in types:
        raise SpecError(f"space {name}: stage {stage} has no parameter {param!r} (parameters: "
                        f"{', '.join(sorted(types))})")
    if not isinstance(table, dict):
        raise SpecError(f"space {name}: expected a table such as {{ uniform = [0.1, 0.9] }}, got {table!r}")
    unknown = sorted(set(table) - _DIM_KEYS)
    kinds = [k for k in KINDS if k in table]
    if unknown or len(kinds) != 1:
        raise SpecError(f"space {name}: give exactly one of {', '.join(KINDS)} (and optionally grid = N)"
                        + (f"; unknown keys {', '.join(unknown)}" if unknown else ""))
    kind = kinds[0]
    grid = table.get("grid", 0)
    if not isinstance(grid, int) or isinstance(grid, bool) or grid < 0:
        raise SpecError(f"space {name}: grid must be a whole number of points, got {grid!r}")
    hint = types[param]
    if kind == "choice":
        values = table["choice"]
        if not isinstance(values, list) or not values:
            raise SpecError(f"space {name}: choice needs a non-empty list of values")
        return Dimension(name, kind, values=tuple(values), grid=grid)
    low, high = _numbers(f"space {name}: {kind}", table[kind], 2)
    if not low < high:
        raise SpecError(f"space {name}: {kind} needs low < high, got [{low:g}, {high:g}]")
    if kind == "loguniform" and low <= 0:
        raise SpecError(f"space {name}: loguniform needs low > 0, got {low:g}")
    if kind == "int":
        if hint is not int:
            raise SpecError(f"space {name}: int range on a parameter of type {_type_name(hint)}; use uniform")
        if low != int(low) or high != int(high):
            raise SpecError(f"space {name}: int needs whole bounds, got [{low:g}, {high:g}]")
    elif hint is not float:
        raise SpecError(f"space {name}: {kind} range on a parameter of type {_type_name(hint)}"
                        + ("; use int = [low, high]" if hint is int else "; use choice = [...]"))
    return Dimension(name, kind, low=low, high=high, grid=grid)


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", str(hint))


def _flatten_space(space: Any) -> dict[str, Any]:
    """``{"expmap.x": {...}}`` and ``{"expmap": {"x": {...}}}`` (a ``[space.expmap]`` table) alike."""
    if not isinstance(space, dict) or not space:
        raise SpecError("[space] must name at least one parameter, e.g. \"expmap.template_threshold\" = "
                        "{ loguniform = [5.0, 80.0] }")
    flat: dict[str, Any] = {}
    for key, value in space.items():
        if "." in key:
            flat[key] = value
        elif isinstance(value, dict) and value and not (set(value) & _DIM_KEYS):
            for param, dim in value.items():
                flat[f"{key}.{param}"] = dim
        else:
            flat[key] = value
    return flat


def _fixed(table: Any) -> dict[str, dict[str, Any]]:
    if table is None:
        return {}
    if not isinstance(table, dict):
        raise SpecError("[fixed] must be a table of stage.param = value")
    out: dict[str, dict[str, Any]] = {}
    for key, value in table.items():
        if "." in key:
            stage, _dot, param = key.partition(".")
            out.setdefault(stage, {})[param] = value
        elif isinstance(value, dict):
            out.setdefault(key, {}).update(value)
        else:
            raise SpecError(f"[fixed] {key!r}: name a parameter as stage.param")
    for stage, params in out.items():
        types = _field_types(stage)
        bad = sorted(set(params) - set(types))
        if bad:
            raise SpecError(f"[fixed] stage {stage} has no parameter {', '.join(bad)} "
                            f"(parameters: {', '.join(sorted(types))})")
    return out


def _check_search(spec: SweepSpec) -> None:
    if spec.algorithm not in ALGORITHMS:
        raise SpecError(f"search algorithm must be one of {', '.join(ALGORITHMS)}, got {spec.algorithm!r}")
    for name in ("trials", "max_concurrent"):
        value = getattr(spec, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise SpecError(f"search {name} must be a whole number >= 1, got {value!r}")
    if not isinstance(spec.seed, int) or isinstance(spec.seed, bool):
        raise SpecError(f"search seed must be a whole number, got {spec.seed!r}")
    if not isinstance(spec.keep, int) or isinstance(spec.keep, bool) or spec.keep < 0:
        raise SpecError(f"keep must be a whole number >= 0, got {spec.keep!r}")
    if spec.algorithm == "grid":
        for d in spec.space:
            d.grid_values()


def _resolve(base: Path, value: str) -> Path:
    path = Path(value).expanduser()
    return (path if path.is_absolute() else base / path).resolve()


def parse_spec(text: str, path: Path, base: Path | None = None) -> SweepSpec:
    """A checked spec from TOML text; relative paths are taken from ``base`` (the current folder)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: {exc}") from None
    where = str(path)
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise SpecError(f"{where}: unknown keys {', '.join(unknown)} (known: {', '.join(sorted(_TOP_KEYS))})")
    base = base or Path.cwd()
    recs = data.get("recordings")
    if isinstance(recs, str):
        recs = [recs]
    if not isinstance(recs, list) or not recs or not all(isinstance(r, str) for r in recs):
        raise SpecError(f"{where}: recordings must list at least one recording (.mcap with ground truth)")
    recordings = tuple(_resolve(base, r) for r in recs)
    for r in recordings:
        if not r.is_file():
            raise SpecError(f"{where}: recording {r} does not exist"
                            + (" (make it with `pipeline demo`)" if "demo" in r.parts else ""))
    space = tuple(parse_dimension(name, dim) for name, dim in _flatten_space(data.get("space")).items())
    obj = data.get("objective")
    if not isinstance(obj, dict) or "metric" not in obj:
        raise SpecError(f"{where}: [objective] needs metric = \"rmse_m\" (any `pipeline eval` metric)")
    bad = sorted(set(obj) - _OBJECTIVE_KEYS)
    if bad:
        raise SpecError(f"{where}: [objective] has unknown keys {', '.join(bad)} "
                        f"(known: {', '.join(sorted(_OBJECTIVE_KEYS))})")
    objective = Objective(str(obj["metric"]), str(obj.get("reduce", "mean")), str(obj.get("goal", "minimize")))
    if "constraints" in data and "constraints" in obj:
        raise SpecError(f"{where}: constraints are given twice (top level and in [objective])")
    cons = data.get("constraints", obj.get("constraints", []))
    if isinstance(cons, str):
        cons = [cons]
    if not isinstance(cons, list):
        raise SpecError(f"{where}: constraints must be a list such as [\"closure_precision >= 0.99\"]")
    search = data.get("search", {})
    if not isinstance(search, dict):
        raise SpecError(f"{where}: [search] must be a table")
    bad = sorted(set(search) - _SEARCH_KEYS)
    if bad:
        raise SpecError(f"{where}: [search] has unknown keys {', '.join(bad)} "
                        f"(known: {', '.join(sorted(_SEARCH_KEYS))})")
    stages = data.get("stages", [])
    if isinstance(stages, str):
        stages = [s.strip() for s in stages.split(",") if s.strip()]
    if not isinstance(stages, list) or not all(isinstance(s, str) for s in stages):
        raise SpecError(f"{where}: stages must be a list of stage names (or leave it out)")
    missing = sorted({d.stage for d in space} - set(stages)) if stages else []
    if missing:
        raise SpecError(f"{where}: stages {', '.join(stages)} leave out the swept stage(s) {', '.join(missing)}")
    trajectory = data.get("trajectory", "expmap")
    if trajectory not in ("expmap", "vo"):
        raise SpecError(f"{where}: trajectory must be expmap or vo, got {trajectory!r}")
    output = data.get("output")
    spec = SweepSpec(
        path=path, recordings=recordings, space=space, objective=objective,
        constraints=tuple(Constraint.parse(c) for c in cons), stages=tuple(stages), trajectory=trajectory,
        fixed=_fixed(data.get("fixed")), algorithm=search.get("algorithm", "optuna"),
        trials=search.get("trials", 24), seed=search.get("seed", 0), max_concurrent=search.get("max_concurrent", 2),
        output=_resolve(base, output) if isinstance(output, str) else None, keep=data.get("keep", 0))
    _check_search(spec)
    overlap = sorted(d.name for d in space if d.param in spec.fixed.get(d.stage, {}))
    if overlap:
        raise SpecError(f"{where}: {', '.join(overlap)} is both swept and fixed")
    return spec


def load_spec(path: Path) -> SweepSpec:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise SpecError(f"sweep spec {path}: {exc.strerror or exc}") from None
    return parse_spec(text, Path(path))


def example_text() -> str:
    """The commented example spec (``pipeline sweep --example``)."""
    return (resources.files("pipeline.sweep") / "example.toml").read_text()


def params_key(params: dict[str, Any]) -> str:
    """One spelling per trial's parameters (sorted, shortest float repr): the resume cache's key."""
    return json.dumps(params, sort_keys=True, separators=(",", ":"), allow_nan=False)
