"""The Ray Tune driver: a local Ray by default (started and stopped here), a cluster by address.

The search: ``grid`` and ``random`` are Ray's ``BasicVariantGenerator`` (seeded), ``optuna`` is Ray's
``OptunaSearch`` with a seeded TPE sampler behind a batched ``ConcurrencyLimiter``: the sampler hears
of a batch's results only when the whole batch is done, so the suggestions never depend on which
trial happened to finish first, and the same spec and seed give the same trials on any machine.

``--resume`` needs no Ray checkpoint: the trials an earlier run finished are in ``trials.json``; the
same search, replayed with the same seed, suggests them again and they are served from that log
instead of being rerun, after which the sweep continues where it stopped. Ray and Optuna are imported
inside the functions only.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TextIO

from pipeline.errors import PipelineError
from pipeline.sweep import require_ray, results
from pipeline.sweep.measure import STATUSES, TrialPlan, measure, plain_params
from pipeline.sweep.objective import TrialError
from pipeline.sweep.spec import SweepSpec, params_key

_QUIET_ENV = {
    "TUNE_DISABLE_AUTO_CALLBACK_LOGGERS": "1",  # no per-trial CSV/JSON/TensorBoard files: trials.csv is ours
    "RAY_AIR_NEW_OUTPUT": "0",  # the classic reporter, which verbose=0 silences (the new one prints a header)
    "RAY_DEDUP_LOGS": "1",
    "RAY_USAGE_STATS_ENABLED": "0",  # Ray reports nothing anywhere
    "TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S": "1000000",
}
_WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "OPENCV_LOG_LEVEL": "OFF"}


@dataclass
class SweepResult:
    folder: Path
    rows: list[dict[str, Any]]
    stages: list[str]
    baseline: float | None
    wall_s: float
    best: dict[str, Any] | None
    complete: bool


class Progress:
    """One line, rewritten in place on stderr: trials done, running, failed and the best so far; silent
    unless ``enabled`` (a terminal). It holds no stream, so Tune can ship it with the callback."""

    def __init__(self, total: int, metric: str, enabled: bool) -> None:
        self.total, self.metric, self.enabled = total, metric, enabled

    def show(self, done: int, running: int, failed: int, best: dict[str, Any] | None) -> None:
        if not self.enabled:
            return
        best_text = f"; best {self.metric} {best['objective']:.4g} (trial {best['trial']})" if best else ""
        sys.stderr.write(f"\rsweep: {done}/{self.total} done, {running} running, {failed} failed{best_text}\033[K")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


def prepare(spec: SweepSpec, folder: Path, resume: bool) -> tuple[TrialPlan, list[str], float | None]:
    """The plan every trial shares, the rerun stages, and the objective of the recordings as recorded."""
    from pipeline.sweep.trial import GT_TOPIC, eval_metrics, has_groundtruth, plan_stages, recorded_stages

    stems = [r.stem for r in spec.recordings]
    if len(set(stems)) != len(stems):
        raise PipelineError(f"{spec.path}: recordings must have distinct file names (trial recordings are "
                            f"named after them): {', '.join(stems)}")
    if spec.stages:
        stages = list(spec.stages)
    else:
        plans = {str(r): plan_stages(r, spec.swept_stages) for r in spec.recordings}
        stages = next(iter(plans.values()))
        for rec, other in plans.items():
            if other != stages:
                raise PipelineError(f"{rec} reruns {', '.join(other)} where {spec.recordings[0]} reruns "
                                    f"{', '.join(stages)}; name the stages in the spec (stages = [...])")
    for rec in spec.recordings:
        absent = sorted(set(stages) - set(recorded_stages(rec)))
        if absent:
            raise PipelineError(f"{rec} has no recorded stage {', '.join(absent)} to replay")
    for rec in spec.recordings:
        if not has_groundtruth(rec):
            raise PipelineError(f"{rec} has no ground truth ({GT_TOPIC}) to score trials against; "
                                f"ingest it with --gt")
    # The recordings as recorded: the baseline, and an early word on a metric eval does not report
    # (every trial would fail on it).
    parents = [eval_metrics(r, spec.trajectory) for r in spec.recordings]
    baseline = None
    for name in [spec.objective.metric, *[c.metric for c in spec.constraints]]:
        absent = [str(r) for r, m in zip(spec.recordings, parents) if name not in m]
        if absent:
            raise PipelineError(f"{spec.path}: metric {name!r} is not in the eval result of {absent[0]} "
                                f"(it holds: {', '.join(sorted(parents[0]))})")
    try:
        baseline = spec.objective.value(parents)
    except TrialError:
        pass  # not finite as recorded; the trials may still be
    cache = {}
    if resume:
        cache = {params_key(r["params"]): {k: v for k, v in r.items() if k not in ("trial", "params")}
                 for r in results.load_log(folder) if r["status"] in ("ok", "infeasible", "failed")}
    plan = TrialPlan(spec_path=str(spec.path), recordings=tuple(str(r) for r in spec.recordings),
                     stages=tuple(stages), space=spec.space, objective=spec.objective,
                     constraints=spec.constraints, trajectory=spec.trajectory, fixed=spec.fixed,
                     folder=str(folder.resolve()), keep_outputs=True, cache=cache)
    return plan, stages, baseline


def check_folder(folder: Path, resume: bool) -> None:
    if resume:
        return
    if (folder / results.LOG).exists() or (folder / results.TABLE).exists():
        raise PipelineError(f"{folder} holds an earlier sweep: continue it with --resume, or choose another "
                            f"folder with -o DIR")


def _ray_init(address: str | None, max_concurrent: int) -> bool:
    """Connect to ``address`` or start a local Ray sized for this sweep; True when we started it."""
    import ray

    if ray.is_initialized():
        return False
    common: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.ERROR,
                              "configure_logging": True}
    if address:
        runtime_env = {"env_vars": _WORKER_ENV, "py_modules": _code_modules()}
        ray.init(address=address, runtime_env=runtime_env, **{k: v for k, v in common.items()
                                                               if k != "include_dashboard"})
    else:
        cpus = min(os.cpu_count() or 1, max_concurrent)
        # A local Ray as small as the sweep: no dashboard, a small object store, workers for its trials only.
        ray.init(address="local", num_cpus=cpus, object_store_memory=80 * 1024 * 1024, _node_ip_address="127.0.0.1",
                 runtime_env={"env_vars": _WORKER_ENV}, **common)
    return True


def _code_modules() -> list[str]:
    """The project's package folders, shipped to a cluster's workers by Ray (they need its dependencies)."""
    import configs
    import models
    import pipeline
    import schemas
    import stages

    return [str(Path(m.__file__).parent) for m in (pipeline, stages, schemas, configs, models)]


def _param_space(spec: SweepSpec) -> dict[str, Any]:
    from ray import tune

    space: dict[str, Any] = {}
    for d in spec.space:
        if spec.algorithm == "grid":
            space[d.name] = tune.grid_search(d.grid_values())
        elif d.kind == "uniform":
            space[d.name] = tune.uniform(d.low, d.high)
        elif d.kind == "loguniform":
            space[d.name] = tune.loguniform(d.low, d.high)
        elif d.kind == "int":
            space[d.name] = tune.randint(int(d.low), int(d.high) + 1)  # randint's upper bound is exclusive
        else:
            space[d.name] = tune.choice(list(d.values))
    return space


def _search(spec: SweepSpec) -> tuple[Any, int, int | None]:
    """(search algorithm, samples, max_concurrent_trials for Tune)."""
    from ray.tune.search import ConcurrencyLimiter
    from ray.tune.search.basic_variant import BasicVariantGenerator

    if spec.algorithm == "optuna":
        import optuna
        from ray.tune.search.optuna import OptunaSearch

        optuna.logging.set_verbosity(optuna.logging.ERROR)
        sampler = optuna.samplers.TPESampler(seed=spec.seed)
        searcher = OptunaSearch(sampler=sampler, metric="score", mode=spec.objective.mode)
        return ConcurrencyLimiter(searcher, max_concurrent=spec.max_concurrent, batch=True), spec.trials, None
    generator = BasicVariantGenerator(random_state=spec.seed)
    return generator, 1 if spec.algorithm == "grid" else spec.trials, spec.max_concurrent


def _trainable(config: dict[str, Any], plan: TrialPlan) -> None:
    """What a Ray worker runs for one trial."""
    from ray import tune

    trial_id = tune.get_context().get_trial_id()
    params = plain_params(plan, config)
    outcome = measure(plan, params, Path(plan.folder) / results.TRIALS_DIR / f".{trial_id}")
    tune.report(outcome)


def run_sweep(spec: SweepSpec, folder: Path, *, address: str | None = None, resume: bool = False,
              stream: TextIO | None = sys.stderr) -> SweepResult:
    """Run the sweep into ``folder``: trials.csv, trials.json, best.toml, plots, kept recordings."""
    require_ray()
    check_folder(folder, resume)
    folder.mkdir(parents=True, exist_ok=True)
    plan, stages, baseline = prepare(spec, folder, resume)
    address = address or os.environ.get("RAY_ADDRESS") or None
    # On a cluster a trial's recordings are on the node that ran it: keep them only when asked (the
    # results folder must then be shared storage); locally the driver keeps the best one for its plot.
    plan = replace(plan, keep_outputs=address is None or spec.keep > 0)
    for var, value in _QUIET_ENV.items():
        os.environ.setdefault(var, value)
    for name in ("ray", "ray.tune", "ray.train", "ray.data"):
        logging.getLogger(name).setLevel(logging.ERROR)
    from ray import tune

    total = spec.total_trials()
    rows: list[dict[str, Any]] = []
    progress = Progress(total, spec.objective.metric, stream is not None and stream.isatty())
    if not resume:
        shutil.rmtree(folder / results.TRIALS_DIR, ignore_errors=True)

    class Recorder(tune.Callback):
        """Driver side: number trials in creation order, write each row as it lands, prune recordings."""

        def __init__(self) -> None:
            self.numbers: dict[str, int] = {}
            self.running: set[str] = set()

        def _number(self, trials: list[Any], trial: Any) -> int:
            if trial.trial_id not in self.numbers:
                self.numbers[trial.trial_id] = trials.index(trial)
            return self.numbers[trial.trial_id]

        def on_trial_start(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
            self._number(trials, trial)
            self.running.add(trial.trial_id)
            self._show()

        def _land(self, trials: list[Any], trial: Any, outcome: dict[str, Any]) -> None:
            number = self._number(trials, trial)
            self.running.discard(trial.trial_id)
            row = {"trial": number, "params": plain_params(plan, trial.config), **outcome}
            rows.append(row)
            staged = folder / results.TRIALS_DIR / f".{trial.trial_id}"
            if staged.is_dir():
                target = results.trial_folder(folder, number)
                shutil.rmtree(target, ignore_errors=True)
                staged.rename(target)
            results.keep_best(folder, rows, spec.objective, max(spec.keep, 1))
            results.write_table(folder, spec, rows)
            self._show()

        def on_trial_complete(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
            outcome = _reported(trial.last_result)
            self._land(trials, trial, outcome or _worker_failure("the trial reported no result"))

        def on_trial_error(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
            # A worker that died (out of memory, a crash in native code): measure() catches the rest.
            self._land(trials, trial, _worker_failure(trial.get_error()))

        def _show(self) -> None:
            failed = sum(r["status"] == "failed" for r in rows)
            best = results.ranked(rows, spec.objective)[:1]
            progress.show(len(rows), len(self.running), failed, best[0] if best else None)

    started = time.perf_counter()
    interrupted = False
    we_started = _ray_init(address, spec.max_concurrent)
    storage = Path(tempfile.mkdtemp(prefix="ray-", dir=folder))
    try:
        search_alg, samples, concurrent = _search(spec)
        tuner = tune.Tuner(
            tune.with_resources(tune.with_parameters(_trainable, plan=plan), {"cpu": 1}),
            param_space=_param_space(spec),
            tune_config=tune.TuneConfig(search_alg=search_alg, num_samples=samples, max_concurrent_trials=concurrent,
                                        metric="score", mode=spec.objective.mode,
                                        reuse_actors=True),  # a worker's imports are paid once, not per trial
            run_config=tune.RunConfig(name="sweep", storage_path=str(storage.resolve()), verbose=0,
                                      callbacks=[Recorder()], log_to_file=False,
                                      failure_config=tune.FailureConfig(max_failures=0)))
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # Tune's banners; our progress line is on stderr
                grid = tuner.fit()
            # The table comes from Tune's own results: with ray:// the callback runs on the cluster's head.
            rows[:] = _grid_rows(plan, grid) or rows
        except KeyboardInterrupt:
            interrupted = True  # the rows that landed are written below; --resume continues
    finally:
        progress.close()
        shutil.rmtree(storage, ignore_errors=True)
        if we_started:
            import ray

            ray.shutdown()
    wall = time.perf_counter() - started
    complete = len(rows) >= total
    best = _finish(spec, folder, rows, stages, baseline, total)
    if interrupted:
        raise KeyboardInterrupt(f"{len(rows)} of {total} trials are in {folder}; --resume continues the sweep")
    return SweepResult(folder, sorted(rows, key=lambda r: r["trial"]), stages, baseline, wall, best, complete)


def _reported(metrics: dict[str, Any] | None) -> dict[str, Any] | None:
    """The outcome a trial reported (``measure``'s keys), or None when it reported none."""
    metrics = metrics or {}
    if metrics.get("status") not in STATUSES:
        return None
    return {k: metrics.get(k) for k in ("status", "objective", "score", "metrics", "error", "wall_s", "resumed")}


def _worker_failure(error: Any) -> dict[str, Any]:
    """The outcome of a trial whose worker died: the last line of Ray's error text."""
    text = str(error or "").strip().splitlines()
    line = next((x.strip() for x in reversed(text) if x.strip()), "the trial's worker failed")
    return {"status": "failed", "objective": None, "score": None, "metrics": {}, "error": line, "wall_s": None,
            "resumed": False}


def _grid_rows(plan: TrialPlan, grid: Any) -> list[dict[str, Any]]:
    """One row per trial that ran, numbered in creation order (the order Tune lists them in)."""
    rows = []
    for number, result in enumerate(grid):
        outcome = _reported(result.metrics)
        if outcome is None and result.error is not None:
            outcome = _worker_failure(result.error)
        if outcome is None:
            continue  # never started (the sweep was stopped)
        rows.append({"trial": number, "params": plain_params(plan, result.config), **outcome})
    return rows


def _finish(spec: SweepSpec, folder: Path, rows: list[dict[str, Any]], stages: list[str], baseline: float | None,
            total: int) -> dict[str, Any] | None:
    """best.toml, the plots and the kept recordings, once the trials are in."""
    from pipeline.sweep.trial import recorded_stages

    results.write_table(folder, spec, rows)
    results.drop_unfinished(folder)
    ranked = results.ranked(rows, spec.objective)
    best = ranked[0] if ranked else None
    if best is not None:
        import json

        recorded = [{s: json.loads(r.get("params", "{}")) for s, r in recorded_stages(rec).items()}
                    for rec in spec.recordings]
        results.write_best(folder, results.best_preset(spec, best, stages, results.common_recorded(recorded),
                                                       baseline, total))
    try:
        results.plot_objective(folder / results.OBJECTIVE_PLOT, spec, rows, baseline)
        best_rec = results.trial_folder(folder, best["trial"]) / f"{spec.recordings[0].stem}.mcap" if best else None
        if best_rec is not None and best_rec.is_file():
            results.plot_trajectory(folder / results.TRAJECTORY_PLOT, spec.recordings[0], best_rec, spec.trajectory,
                                    f"best trial {best['trial']}")
    except PipelineError:
        pass  # no matplotlib: the table and preset are the results
    results.keep_best(folder, rows, spec.objective, spec.keep)
    return best

