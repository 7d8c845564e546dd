"""Parameter sweeps: replay the stages a spec tunes over recordings with ground truth, score each trial
with the eval metrics, and search the space on Ray Tune (local by default, a cluster by address).

``spec`` reads and checks a sweep spec, ``objective`` scores a trial, ``trial`` is the one adapter to
the replay and eval code, ``tuning`` drives Ray Tune and ``results`` writes the results folder. Ray and
Optuna are an optional extra: only ``tuning`` imports them, inside its functions.
"""

from __future__ import annotations

from pipeline.errors import PipelineError

INSTALL_HINT = "pipeline sweep needs Ray Tune and Optuna: pip install -e '.[sweep]'"


def require_ray() -> None:
    """Fail in one line, naming the extra, when Ray Tune or Optuna is not installed."""
    try:
        import optuna  # noqa: F401
        import ray.tune  # noqa: F401
    except ImportError as exc:
        raise PipelineError(f"{INSTALL_HINT} ({exc})") from None
