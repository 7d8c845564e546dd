"""Provenance records written as MCAP metadata: who made a recording, from what, with which settings.

``pipeline.run`` (this command), ``pipeline.parent`` (the recording it was made from, by sha256),
``pipeline.source`` (the dataset an ingest read) and one ``pipeline.stage.<name>`` per stage.
Only ``pipeline.run`` and timing channels may differ between two identical runs.
"""

from __future__ import annotations

import datetime as _dt
import json
import platform
import subprocess
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from pipeline import config

RUN = "pipeline.run"
RUN_SUMMARY = "pipeline.run.summary"
PARENT = "pipeline.parent"
SOURCE = "pipeline.source"
STAGE_PREFIX = "pipeline.stage."
CONFIG_ATTACHMENT = "config.json"
MODEL_ATTACHMENT_PREFIX = "models/"
"""Weights a stage ran with are attached as ``models/<sha256>.npz`` (content-addressed, so a run that
inherits its parent's attachment and writes the same one again stores it once)."""


def model_attachment_name(sha256: str) -> str:
    return f"{MODEL_ATTACHMENT_PREFIX}{sha256}.npz"
_LIBRARIES = ("numpy", "opencv-python-headless", "mcap", "protobuf", "click")


def package_version() -> str:
    try:
        return version("pipeline")
    except PackageNotFoundError:
        return "0+unknown"


def git_describe() -> str:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], cwd=here,
                             capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def run_record(command: str) -> dict[str, str]:
    libs = {}
    for lib in _LIBRARIES:
        try:
            libs[lib] = version(lib)
        except PackageNotFoundError:
            libs[lib] = "absent"
    return {
        "version": package_version(),
        "git": git_describe(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "libraries": json.dumps(libs, sort_keys=True),
        "command": command,
        "started_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def stage_record(stage_cls: type, params: Any, extra: dict[str, str] | None = None) -> dict[str, str]:
    rec = {
        "name": stage_cls.name,
        "version": str(stage_cls.VERSION),
        "params": config.canonical_json(params),
        "params_sha256": config.params_hash(params),
        "inputs": ",".join(p.topic for p in stage_cls.inputs),
        "outputs": ",".join(p.topic for p in stage_cls.outputs),
    }
    rec.update(extra or {})
    return rec


def stage_records(metadata: dict[str, dict[str, str]]) -> dict[str, dict[str, str]]:
    return {k[len(STAGE_PREFIX):]: v for k, v in metadata.items() if k.startswith(STAGE_PREFIX)}
