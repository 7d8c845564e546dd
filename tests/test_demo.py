"""`pipeline demo` on a short carpark route: every output is written, the experience maps of both
systems beat raw VO with only true loop closures, and without templates (the cells alone) neither map is
worse than the VO by more than 2 % of the path, the learned one within 2 % of NeuroSLAM's, and the learned
cells' decoded states follow their odometry at least as closely as NeuroSLAM's."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from pipeline.cli import main


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "demo"
    # 320 frames: the first lap round the lift core, back through the start at the same heading
    # (frames 255-282 revisit 0-26), so the maps have a loop to close. No ../shared needed.
    result = CliRunner().invoke(main, ["demo", "-o", str(out), "--frames", "320", "--viz", "none"])
    assert result.exit_code == 0, result.output
    return out


def test_demo_writes_everything(demo_dir: Path) -> None:
    names = {p.name for p in demo_dir.iterdir()}
    assert {"world", "carpark-twin.mcap", "carpark-twin-vo.mcap", "learned.mcap", "neuroslam.mcap", "demo.rrd",
            "trajectories.png", "metrics.json", "metrics.md"} <= names
    assert (demo_dir / "trajectories.png").stat().st_size > 20_000
    rows = json.loads((demo_dir / "metrics.json").read_text())
    assert [(r["run"].split()[0], r["trajectory"]) for r in rows] == [
        ("learned", "vo"), ("learned", "expmap"), ("neuroslam", "vo"), ("neuroslam", "expmap"),
        ("learned-novt", "vo"), ("learned-novt", "expmap"), ("neuroslam-novt", "vo"), ("neuroslam-novt", "expmap")]
    assert all(r["frames"] == 320 for r in rows)
    text = (demo_dir / "metrics.md").read_text()
    assert text.count("\n") == 14 and "| closures | false | precision | revisit recall |" in text
    from pipeline.viz.readback import rrd_stores

    stores = rrd_stores(demo_dir / "demo.rrd")
    assert stores["recording"], "demo.rrd holds no recording"


def test_demo_maps_beat_vo_with_true_closures_and_the_cells_check_holds(demo_dir: Path) -> None:
    from dataclasses import replace

    from pipeline.commands.demo import NOVT_MARGIN_PCT, cells_check, path_integration

    all_rows = json.loads((demo_dir / "metrics.json").read_text())
    rows = {(r["run"].split()[0], r["trajectory"]): r for r in all_rows}
    vo = rows[("learned", "vo")]
    for system in ("learned", "neuroslam"):
        m = rows[(system, "expmap")]
        assert m["rmse_m"] < vo["rmse_m"], system
        # 320 frames revisit the start only over frames 255-282: the map closes about 15 frames in (recall
        # 0.47 with the floor's translation, above 0.5 with NeuroSLAM's); the whole demo's is 0.86 (README).
        assert m["closures"] >= 1 and m["false_closures"] == 0 and m["revisit_recall"] > 0.4, m
        novt = rows[(f"{system}-novt", "expmap")]
        assert novt["false_closures"] == 0 and novt["rmse_pct"] <= vo["rmse_pct"] + NOVT_MARGIN_PCT, novt
    assert rows[("learned-novt", "expmap")]["rmse_pct"] <= rows[("neuroslam-novt", "expmap")]["rmse_pct"] + 2.0
    # The learned cells' decoded states follow the odometry they integrate closer than NeuroSLAM's CANNs
    # (whose head-direction packet turns about 7 % less than its input: tens of degrees on this route).
    pi = {name: path_integration(demo_dir / f"{name}-novt.mcap") for name in ("learned", "neuroslam")}
    assert pi["learned"].heading_deg < 1.0 < pi["neuroslam"].heading_deg, pi
    assert pi["learned"].grid_cells < pi["neuroslam"].grid_cells, pi
    check = cells_check(all_rows, pi)
    assert check.startswith("PASS") and check in (demo_dir / "metrics.md").read_text()
    # The check can fail: a no-vt map 3 % of the path worse than the VO is refused, and so are learned
    # cells whose heading strays further from their input than NeuroSLAM's.
    worse = [dict(r, rmse_pct=r["rmse_pct"] + 3.0) if r["run"].startswith("learned-novt") and
             r["trajectory"] == "expmap" else r for r in all_rows]
    assert cells_check(worse, pi).startswith("FAIL")
    astray = dict(pi, learned=replace(pi["learned"], heading_deg=pi["neuroslam"].heading_deg + 1.5))
    assert cells_check(all_rows, astray).startswith("FAIL")


def test_demo_refuses_to_clobber_an_earlier_demo(demo_dir: Path) -> None:
    result = CliRunner().invoke(main, ["demo", "-o", str(demo_dir), "--frames", "10", "--viz", "none"])
    assert result.exit_code == 1
    assert "holds an earlier demo; pass --force" in result.output


def test_demo_without_matplotlib_names_the_extra_before_any_work(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib...` now raises ImportError
    result = CliRunner().invoke(main, ["demo", "-o", str(tmp_path / "d"), "--viz", "none"])
    assert result.exit_code == 1
    assert "pip install -e '.[plot]'" in result.output
    assert not (tmp_path / "d").exists()
