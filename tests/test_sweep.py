"""`pipeline sweep`: tiny sweeps on a short synthetic route with a local Ray (issue: parameter sweeps).

The route is rendered here (no ../shared needed): 200 frames of figure8, run once through
vo,hdcn,gcn,expmap; every sweep replays expmap only. Ray starts once for the module.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.errors import PipelineError

FRAMES = 200


@pytest.fixture(scope="module")
def route(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """figure8's first 200 frames with ground truth, run through vo,hdcn,gcn,expmap (no templates)."""
    from pipeline.ingest import IngestOptions, ingest
    from pipeline.synth import make_sequence
    from pipeline.synth.writer import write_sequence

    root = tmp_path_factory.mktemp("sweep_route")
    world = root / "world"
    write_sequence(make_sequence("figure8", FRAMES, 1), world, command="test")
    rec = root / "figure8.mcap"
    ingest(world, rec, IngestOptions(times=world / "times.txt", gt=world / "groundtruth_tum.txt", gt_format="tum"),
           command="test")
    run = root / "run.mcap"
    result = CliRunner().invoke(main, ["run", str(rec), "-o", str(run), "--stages", "vo,hdcn,gcn,expmap",
                                       "--preset", "synth-figure8", "--viz", "none"])
    assert result.exit_code == 0, result.output
    return run


@pytest.fixture(scope="module")
def ray_session() -> object:
    """One local Ray for every sweep of the module (the sweeps reuse it instead of starting their own)."""
    pytest.importorskip("optuna", reason="the sweep extra is not installed (pip install -e '.[sweep]')")
    ray = pytest.importorskip("ray", reason="the sweep extra is not installed (pip install -e '.[sweep]')")
    pytest.importorskip("ray.tune", reason="the sweep extra is not installed (pip install -e '.[sweep]')")
    import logging

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.ERROR, object_store_memory=80 * 1024 * 1024)
    yield ray
    ray.shutdown()


def _spec(path: Path, recording: Path, space: str, search: str, extra: str = "") -> Path:
    path.write_text(f'recordings = ["{recording}"]\n{extra}\n[space]\n{space}\n'
                    f'[objective]\nmetric = "rmse_m"\n\n[search]\n{search}\n')
    return path


def _table(folder: Path) -> list[dict[str, str]]:
    with open(folder / "trials.csv", newline="") as f:
        return list(csv.DictReader(f))


def _eval_rmse(tmp: Path, run: Path) -> float:
    out = tmp / f"{run.stem}.json"
    result = CliRunner().invoke(main, ["eval", str(run), "--json", str(out), "--force"])
    assert result.exit_code == 0, result.output
    return next(r["rmse_m"] for r in json.loads(out.read_text()) if r["trajectory"] == "expmap")


def test_grid_sweep_table_best_preset_and_failing_trial(route: Path, ray_session: object, tmp_path: Path) -> None:
    spec = _spec(tmp_path / "grid.toml", route,
                 '"expmap.threshold" = { uniform = [1.5, 6.0], grid = 2 }\n'
                 '"expmap.correction" = { choice = [0.5, 1.5] }\n', 'algorithm = "grid"', "keep = 2")
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["sweep", str(spec), "-o", str(out)])
    assert result.exit_code == 0, result.output
    rows = _table(out)
    assert [(r["trial"], r["expmap.threshold"], r["expmap.correction"]) for r in rows] == [
        ("0", "1.5", "0.5"), ("1", "1.5", "1.5"), ("2", "6.0", "0.5"), ("3", "6.0", "1.5")]
    # correction 1.5 is refused by the stage: recorded as failed with the stage's error, the sweep went on.
    failed = [r for r in rows if r["status"] == "failed"]
    assert [r["trial"] for r in failed] == ["1", "3"]
    assert all("correction must be in (0, 1)" in r["error"] and r["objective"] == "" for r in failed)
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 2 and all(float(r["objective"]) == float(r["rmse_m"]) > 0 for r in ok)
    assert float(ok[0]["wall_s"]) > 0 and "mte_m" in rows[0]

    # Each kept trial recording is a replay of expmap alone: vo's channels (and its timing) are copied
    # byte for byte, and the trial's params are in its provenance.
    from pipeline import provenance
    from pipeline.recording import Recording
    from tests.helpers import channel_payloads

    parent = channel_payloads(route)
    for r in ok:
        kept = out / "trials" / f"{int(r['trial']):03d}" / "run.mcap"
        assert kept.is_file(), sorted(p.name for p in (out / "trials").iterdir())
        mine = channel_payloads(kept)
        assert mine["/vo/timing"] == parent["/vo/timing"] and mine["/vo/odometry"] == parent["/vo/odometry"]
        assert mine["/expmap/timing"] != parent["/expmap/timing"]
        record = provenance.stage_records(Recording(kept).metadata)["expmap"]
        assert json.loads(record["params"])["threshold"] == float(r["expmap.threshold"])
        # the table's objective is what `pipeline eval` says of that recording
        assert _eval_rmse(tmp_path, kept) == float(r["objective"])

    # best.toml is the lower-RMSE trial and reproduces it through `pipeline run --preset FILE`.
    best = min(ok, key=lambda r: float(r["objective"]))
    text = (out / "best.toml").read_text()
    assert f"threshold = {best['expmap.threshold']}" in text and "correction = 0.5" in text
    again = tmp_path / "again.mcap"
    res = CliRunner().invoke(main, ["run", str(route), "-o", str(again), "--stages", "expmap",
                                    "--preset", str(out / "best.toml"), "--viz", "none"])
    assert res.exit_code == 0, res.output
    assert _eval_rmse(tmp_path, again) == float(best["objective"])
    assert (out / "objective.png").stat().st_size > 5_000 and (out / "best_trajectory.png").stat().st_size > 5_000

    # Without --resume the folder is not overwritten.
    refused = CliRunner().invoke(main, ["sweep", str(spec), "-o", str(out)])
    assert refused.exit_code == 1 and "--resume" in refused.output


def test_optuna_sweep_is_reproducible_and_resumes(route: Path, ray_session: object, tmp_path: Path) -> None:
    from pipeline.sweep.spec import load_spec
    from pipeline.sweep.tuning import run_sweep

    spec = load_spec(_spec(tmp_path / "tpe.toml", route, '"expmap.threshold" = { loguniform = [1.0, 8.0] }\n'
                           '"expmap.mu_hdc" = { uniform = [0.5, 2.0] }\n',
                           'algorithm = "optuna"\ntrials = 3\nseed = 7\nmax_concurrent = 2'))
    first = run_sweep(spec, tmp_path / "a", stream=None)
    assert len(first.rows) == 3 and first.complete
    assert len({r["params"]["expmap.threshold"] for r in first.rows}) == 3

    # An interrupted sweep: the folder holds the first two trials only. --resume replays the search
    # with the same seed; a trial is served from the log only if the search suggests exactly the
    # logged parameters again (reproducible suggestions), and the third, run anew, gives the same
    # parameters and result as in the uninterrupted sweep (reproducible results).
    log = json.loads((tmp_path / "a" / "trials.json").read_text())
    partial = tmp_path / "d"
    partial.mkdir()
    (partial / "trials.json").write_text(json.dumps(log[:2]))
    resumed = run_sweep(spec, partial, resume=True, stream=None)
    assert [bool(r["resumed"]) for r in resumed.rows] == [True, True, False]
    assert [(r["params"], r["objective"]) for r in resumed.rows] == [(r["params"], r["objective"]) for r in first.rows]


def test_missing_metric_fails_the_trial_naming_what_eval_holds(route: Path, tmp_path: Path) -> None:
    """No Ray needed: one trial run directly, as a worker would."""
    from pipeline.sweep.measure import TrialPlan, measure
    from pipeline.sweep.objective import Constraint, Objective
    from pipeline.sweep.spec import parse_dimension

    dim = parse_dimension("expmap.threshold", {"uniform": [1.0, 5.0]})
    plan = TrialPlan(spec_path="s.toml", recordings=(str(route),), stages=("expmap",), space=(dim,),
                     objective=Objective("rmse_m"), constraints=(Constraint.parse("closure_precisoin >= 0.99"),),
                     trajectory="expmap", fixed={}, folder=str(tmp_path), keep_outputs=False)
    out = measure(plan, {"expmap.threshold": 3.0}, tmp_path / "t0")
    assert out["status"] == "failed"
    assert "'closure_precisoin' is not in the eval result" in out["error"] and "rmse_m" in out["error"]
    assert not (tmp_path / "t0").exists()
    strict = dataclasses.replace(plan, constraints=(Constraint.parse("rmse_m <= 0"),))
    ok = measure(strict, {"expmap.threshold": 3.0}, tmp_path / "t1")
    assert ok["status"] == "infeasible" and ok["objective"] > 0 and "breaks rmse_m <= 0" in ok["error"]


@pytest.mark.parametrize(("space", "message"), [
    ('"expmap.treshold" = { uniform = [1, 2] }', "stage expmap has no parameter 'treshold'"),
    ('"expmap.loops" = { uniform = [1, 5] }', "use int = [low, high]"),
    ('"expmap.threshold" = { uniform = [3, 2] }', "needs low < high"),
    ('"expmap.threshold" = { loguniform = [0, 2] }', "loguniform needs low > 0"),
    ('"expmap.threshold" = { uniform = [1, 2], choice = [1] }', "give exactly one of"),
])
def test_spec_errors_are_one_line(route: Path, tmp_path: Path, space: str, message: str) -> None:
    spec = _spec(tmp_path / "bad.toml", route, space, 'algorithm = "random"')
    result = CliRunner().invoke(main, ["sweep", str(spec)])
    if "Ray Tune" in result.output:
        pytest.skip("the sweep extra is not installed (the spec is read after the extra is checked)")
    assert result.exit_code == 1 and message in result.output and len(result.output.strip().splitlines()) == 1


def test_a_metric_eval_does_not_report_is_refused_before_ray_starts(route: Path, tmp_path: Path) -> None:
    pytest.importorskip("ray.tune", reason="the sweep extra is not installed (pip install -e '.[sweep]')")
    spec = _spec(tmp_path / "m.toml", route, '"expmap.threshold" = { uniform = [1, 2] }', 'algorithm = "random"',
                 'constraints = ["closure_precisoin >= 0.99"]')
    result = CliRunner().invoke(main, ["sweep", str(spec), "-o", str(tmp_path / "out")])
    assert result.exit_code == 1
    assert "metric 'closure_precisoin' is not in the eval result" in result.output and "rmse_m" in result.output


def test_grid_of_a_range_needs_points(route: Path, tmp_path: Path) -> None:
    from pipeline.sweep.spec import SpecError, load_spec

    with pytest.raises(SpecError, match="grid = N"):
        load_spec(_spec(tmp_path / "g.toml", route, '"expmap.threshold" = { uniform = [1, 2] }', 'algorithm = "grid"'))
    spec = load_spec(_spec(tmp_path / "g2.toml", route, '"expmap.threshold" = { loguniform = [1, 100], grid = 3 }\n'
                           '"expmap.loops" = { int = [2, 4] }', 'algorithm = "grid"'))
    assert [d.grid_values() for d in spec.space] == [[1.0, 10.0, 100.0], [2, 3, 4]]
    assert spec.total_trials() == 9


def test_without_the_extra_one_line_says_how_to_install(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)
    monkeypatch.setitem(sys.modules, "ray.tune", None)
    from pipeline.sweep import require_ray

    with pytest.raises(PipelineError, match=r"pip install -e '\.\[sweep\]'"):
        require_ray()
    spec = tmp_path / "s.toml"
    spec.write_text("")
    result = CliRunner().invoke(main, ["sweep", str(spec)])
    assert result.exit_code == 1
    assert len(result.output.strip().splitlines()) == 1 and "pip install -e '.[sweep]'" in result.output
    example = CliRunner().invoke(main, ["sweep", "--example"])  # needs no Ray
    assert example.exit_code == 0 and "recordings/demo/learned.mcap" in example.output


def test_example_spec_parses(tmp_path: Path) -> None:
    from pipeline.sweep.spec import example_text, parse_spec

    demo = tmp_path / "recordings" / "demo"
    demo.mkdir(parents=True)
    (demo / "learned.mcap").write_bytes(b"")
    spec = parse_spec(example_text(), Path("sweep.toml"), base=tmp_path)
    assert spec.recordings == ((demo / "learned.mcap").resolve(),)
    assert [d.name for d in spec.space] == ["expmap.corr_rate", "expmap.seq_matches", "expmap.kernel"]
    assert (spec.algorithm, spec.trials, spec.objective.metric) == ("optuna", 24, "rmse_m")
    assert [str(c.metric) for c in spec.constraints] == ["closure_precision"]
    # Every swept parameter is one the stage has (the example cannot go stale silently).
    import dataclasses

    from pipeline import registry

    for d in spec.space:
        stage, param = d.name.split(".", 1)
        assert param in {f.name for f in dataclasses.fields(registry.get(stage).Params)}, d.name


def test_objective_reduces_over_recordings_and_constraints_hold_on_each() -> None:
    from pipeline.sweep.objective import Constraint, Objective, TrialError, reduced_metrics

    runs = [{"rmse_m": 1.0, "closure_precision": 1.0}, {"rmse_m": 3.0, "closure_precision": 0.98}]
    assert Objective("rmse_m").value(runs) == 2.0
    assert Objective("rmse_m", reduce="max").value(runs) == 3.0
    assert Objective("closure_precision", goal="maximize").better(0.99, 0.98)
    assert Constraint.parse("closure_precision >= 0.98").holds(runs)
    assert not Constraint.parse("closure_precision >= 0.99").holds(runs)  # the mean 0.99 would pass
    assert reduced_metrics(runs) == {"rmse_m": 2.0, "closure_precision": 0.99}
    with pytest.raises(TrialError, match="not a finite number"):
        Objective("rmse_m").value([{"rmse_m": float("nan")}])
    with pytest.raises(PipelineError, match="expected 'METRIC OP NUMBER'"):
        Constraint.parse("closure_precision => 0.99")
