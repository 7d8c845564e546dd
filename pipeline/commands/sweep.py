"""``pipeline sweep``: tune stage parameters against ground truth on Ray Tune (the ``sweep`` extra).

The spec (``pipeline sweep --example``) names the recordings, the search space, the objective and the
search; ``pipeline.sweep`` does the work. Ray is imported only once a sweep really starts.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from pipeline.errors import PipelineError


@click.command("sweep")
@click.argument("spec_path", metavar="SPEC.toml", required=False, type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path),
              help="Results folder [default: the spec's output, else sweeps/<spec name>].")
@click.option("--trials", type=click.IntRange(min=1), help="Trials to run (random, optuna) [default: the spec's].")
@click.option("--max-concurrent", type=click.IntRange(min=1), help="Trials at once [default: the spec's].")
@click.option("--seed", type=int, help="Seed of the search [default: the spec's].")
@click.option("--address", metavar="ray://HOST:PORT", help="Run on this Ray cluster [default: RAY_ADDRESS, "
              "else a local Ray on this machine's cores, started and stopped by the command].")
@click.option("--resume", is_flag=True, help="Continue the sweep in the results folder: finished trials are "
              "read from its trials.json, the rest run.")
@click.option("--keep", type=click.IntRange(min=0), help="Keep the recordings of the N best trials.")
@click.option("--example", is_flag=True, help="Print a commented spec tuning the demo's experience map.")
def command(spec_path: Path | None, output: Path | None, trials: int | None, max_concurrent: int | None,
            seed: int | None, address: str | None, resume: bool, keep: int | None, example: bool) -> None:
    """Replay the stages a spec tunes with each trial's parameters, score them against ground truth with
    the eval metrics, and write trials.csv, best.toml (a preset for `pipeline run --preset`) and plots."""
    from pipeline.sweep import spec as sweep_spec

    if example:
        click.echo(sweep_spec.example_text(), nl=False)
        return
    if spec_path is None:
        raise PipelineError("name a sweep spec (SPEC.toml); `pipeline sweep --example > sweep.toml` writes one")
    from pipeline.sweep import require_ray

    require_ray()
    from pipeline.cli import _cv_one_thread
    from pipeline.sweep.results import describe_space
    from pipeline.sweep.tuning import run_sweep

    _cv_one_thread()
    spec = sweep_spec.load_spec(spec_path).with_overrides(trials=trials, max_concurrent=max_concurrent, seed=seed,
                                                          keep=keep)
    folder = output or spec.output or Path("sweeps") / spec_path.stem
    if trials is not None and spec.algorithm == "grid":
        click.echo(f"note: a grid search runs every grid point ({spec.total_trials()}); --trials is ignored", err=True)
    click.echo(f"sweep {spec_path}: {spec.total_trials()} {spec.algorithm} trials of {describe_space(spec)}; "
               f"{spec.objective.metric} ({spec.objective.reduce}, {spec.objective.goal}) on "
               f"{len(spec.recordings)} recording(s); {spec.max_concurrent} at once", err=True)
    result = run_sweep(spec, folder, address=address, resume=resume, stream=sys.stderr)
    failed = sum(r["status"] == "failed" for r in result.rows)
    infeasible = sum(r["status"] == "infeasible" for r in result.rows)
    resumed = sum(bool(r.get("resumed")) for r in result.rows)
    click.echo(f"{len(result.rows)} trials in {result.wall_s:.1f} s ({failed} failed, {infeasible} infeasible"
               f"{f', {resumed} from the earlier run' if resumed else ''}); reran {', '.join(result.stages)}")
    for row in result.rows:
        if row["status"] == "failed":
            click.echo(f"  trial {row['trial']} failed: {row['error']}", err=True)
    if not result.complete:
        click.echo(f"the sweep stopped early; `pipeline sweep {spec_path} -o {folder} --resume` continues it",
                   err=True)
    was = f" (as recorded {result.baseline:.4g})" if result.baseline is not None else ""
    if result.best is None:
        click.echo(f"no trial met the objective and constraints; see {folder / 'trials.csv'}")
        return
    params = ", ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}" for k, v in result.best["params"].items())
    click.echo(f"best: trial {result.best['trial']}, {spec.objective.metric} {result.best['objective']:.4g}{was}; "
               f"{params}")
    written = ", ".join(sorted(p.name + ("/" if p.is_dir() else "") for p in folder.iterdir()
                               if not p.name.startswith(".") and p.name != "trials.json"))
    click.echo(f"wrote {folder}/: {written}; reproduce the best trial with: pipeline run REC --stages "
               f"{','.join(result.stages)} --preset {folder / 'best.toml'}")
