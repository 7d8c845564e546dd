"""`pipeline demo` on a short carpark route: every output is written, and the experience maps of both
systems beat raw VO, the learned one no worse than NeuroSLAM's (issue: the newcomer's path)."""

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
    assert {"world", "carpark.mcap", "carpark-vo.mcap", "learned.mcap", "neuroslam.mcap", "demo.rrd",
            "trajectories.png", "metrics.json", "metrics.md"} <= names
    assert (demo_dir / "trajectories.png").stat().st_size > 20_000
    rows = json.loads((demo_dir / "metrics.json").read_text())
    assert [(r["run"].split()[0], r["trajectory"]) for r in rows] == [
        ("learned", "vo"), ("learned", "expmap"), ("neuroslam", "vo"), ("neuroslam", "expmap")]
    assert all(r["frames"] == 320 for r in rows)
    assert (demo_dir / "metrics.md").read_text().count("\n") == 6
    from pipeline.viz.readback import rrd_stores

    stores = rrd_stores(demo_dir / "demo.rrd")
    assert stores["recording"], "demo.rrd holds no recording"


def test_demo_maps_beat_vo_and_learned_matches_neuroslam(demo_dir: Path) -> None:
    rows = {(r["run"].split()[0], r["trajectory"]): r for r in json.loads((demo_dir / "metrics.json").read_text())}
    vo = rows[("learned", "vo")]["rmse_m"]
    learned, neuroslam = rows[("learned", "expmap")], rows[("neuroslam", "expmap")]
    assert learned["rmse_m"] < vo and neuroslam["rmse_m"] < vo
    assert learned["rmse_pct"] <= neuroslam["rmse_pct"] + 1e-9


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
