"""Parameters: frozen ``Params`` dataclasses, presets, ``--set`` overrides, canonical JSON and hash.

Keys are strict everywhere (an unknown stage or parameter is an error that lists the known ones) and
values are checked against the field's type, so a typo never silently runs the defaults.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import typing
from importlib import resources
from pathlib import Path
from typing import Any

from pipeline.errors import PipelineError


class ConfigError(PipelineError):
    pass


def params_dict(params: Any) -> dict[str, Any]:
    return {f.name: _plain(getattr(params, f.name)) for f in dataclasses.fields(params) if f.init}


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return params_dict(value)  # a nested block (e.g. a backend's own parameters)
    if isinstance(value, int) and not isinstance(value, bool) and type(value) is not int:
        return int(value)  # IntFlag and the like: their plain value
    return value


def canonical_json(params: Any) -> str:
    """One spelling per parameter set: sorted keys, no spaces, floats as shortest round-trip repr."""
    return json.dumps(params_dict(params), sort_keys=True, separators=(",", ":"), allow_nan=False)


def params_hash(params: Any) -> str:
    return hashlib.sha256(canonical_json(params).encode()).hexdigest()


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}


def _coerce(where: str, hint: Any, value: Any) -> Any:
    """Turn a TOML/JSON value or a ``--set`` string into the field's type, or say why not."""
    origin = typing.get_origin(hint)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null", "")):
            return None
        return _coerce(where, args[0], value)
    if origin in (tuple, list):
        (elem, *_rest) = [a for a in typing.get_args(hint) if a is not Ellipsis] or [Any]
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                try:
                    value = json.loads(text)
                except json.JSONDecodeError:
                    raise ConfigError(f"{where}: {value!r} is not a list") from None
            else:
                value = [v for v in (p.strip() for p in text.split(",")) if v]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(_coerce(where, elem, v) for v in value)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table of parameters, got {value!r}")
        return build_params(hint, where, value)
    if isinstance(hint, type) and issubclass(hint, int) and hint not in (int, bool):
        return hint(_coerce(where, int, value))  # IntFlag fields
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "yes", "on", "1", "false", "no", "off", "0"):
            return value.lower() in ("true", "yes", "on", "1")
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if hint is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, str):
            try:
                return int(value.strip())
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if hint is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value.strip())
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if hint is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    return value


def build_params(cls: type, stage: str, values: dict[str, Any]) -> Any:
    """A ``Params`` instance from defaults plus ``values``; unknown keys and bad values are errors."""
    types = _field_types(cls)
    values = _nest(cls, values)
    unknown = sorted(set(values) - set(types))
    if unknown:
        raise ConfigError(f"stage {stage} has no parameter {', '.join(unknown)} "
                          f"(parameters: {', '.join(sorted(types))})")
    kwargs = {k: _coerce(f"{stage}.{k}", types[k], v) for k, v in values.items()}
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"stage {stage}: {exc}") from None


def _nest(cls: type, values: dict[str, Any]) -> dict[str, Any]:
    """``{"neuroslam.excit_size": "7"}`` -> ``{"neuroslam": {"excit_size": "7"}}`` for a nested block
    (``--set hdcn.neuroslam.excit_size=7``), merged with any table given for the same block."""
    if not any("." in k for k in values):
        return values
    out: dict[str, Any] = {}
    for key, value in values.items():
        head, dot, rest = key.partition(".")
        if not dot:
            out[key] = value
            continue
        block = out.setdefault(head, {})
        if not isinstance(block, dict):
            block = out[head] = params_dict(block) if dataclasses.is_dataclass(block) else {}
        block[rest] = value
    return out


def params_from_json(cls: type, stage: str, text: str, overrides: dict[str, Any] | None = None) -> Any:
    try:
        values = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"stage {stage}: recorded parameters are not valid JSON ({exc})") from None
    types = _field_types(cls)
    # Parameters a newer stage version added take their defaults; removed ones are refused.
    stale = sorted(set(values) - set(types))
    if stale:
        raise ConfigError(f"stage {stage}: recorded parameters {', '.join(stale)} are unknown to this "
                          f"version of the stage")
    values.update(overrides or {})
    return build_params(cls, stage, values)


def parse_sets(sets: tuple[str, ...] | list[str], stages: list[str]) -> dict[str, dict[str, str]]:
    """``["vo.fov_deg=81"]`` -> ``{"vo": {"fov_deg": "81"}}``, refusing unknown stages."""
    out: dict[str, dict[str, str]] = {}
    for item in sets:
        key, eq, value = item.partition("=")
        stage, dot, name = key.strip().partition(".")
        if not eq or not dot or not name:
            raise ConfigError(f"--set {item!r}: expected STAGE.PARAM=VALUE, e.g. vo.fov_deg=81")
        if stage not in stages:
            raise ConfigError(f"--set {item!r}: no stage {stage!r} in this run "
                              f"(stages: {', '.join(stages) or 'none'})")
        out.setdefault(stage, {})[name] = value
    return out


# --- presets ------------------------------------------------------------------------------------


def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("configs").iterdir() if p.name.endswith(".toml"))


def load_preset(name: str) -> dict[str, Any]:
    """A preset by name (``configs/NAME.toml``) or path; tables are stage names (and ``ingest``)."""
    path = Path(name)
    if name.endswith(".toml"):
        if not path.is_file():
            raise ConfigError(f"preset file {name} does not exist (or give a preset name: "
                              f"{', '.join(preset_names())})")
        text = path.read_text()
    else:
        candidate = resources.files("configs") / f"{name}.toml"
        if not candidate.is_file():
            raise ConfigError(f"unknown preset {name!r} (presets: {', '.join(preset_names())}; `pipeline presets` "
                              f"describes them; or give the path of a .toml file)")
        text = candidate.read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"preset {name}: {exc}") from None
    data.pop("description", None)
    return data


def preset_description(name: str) -> str:
    text = (resources.files("configs") / f"{name}.toml").read_text()
    return str(tomllib.loads(text).get("description", ""))
