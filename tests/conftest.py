"""Shared fixtures: the real datasets in ../shared (skipped with a reason where absent) and small
recordings built once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
KITTI = SHARED / "data" / "kitti07_f160"
TUM = SHARED / "data" / "tum_fr1_rpy"
REFERENCE = SHARED / "reference" / "openneuroslam_kitti07"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} is absent (the shared datasets sit beside the repo as ../shared)")
    return path


def _synthetic_kitti(root: Path) -> Path:
    """Without ../shared: kitti07_f160's layout (image_0_480x270/000000.png.., times.txt, poses.txt)
    made with ``pipeline synth`` (the first 160 frames of the carpark, 480x270, 10 Hz, KITTI ground
    truth), so the tests that need *a* camera recording still run. Tests that compare against the
    real KITTI numbers ask for ``real_kitti_dir``."""
    import shutil

    from click.testing import CliRunner

    from pipeline.cli import main

    world = root / "world"
    r = CliRunner().invoke(main, ["synth", "--route", "carpark", "--frames", "160", "-o", str(world)])
    assert r.exit_code == 0, r.output
    out = root / "kitti07_f160_synthetic"
    images = out / "image_0_480x270"
    images.mkdir(parents=True)
    for i, png in enumerate(sorted(world.glob("frame_*.png"))):
        shutil.move(str(png), images / f"{i:06d}.png")
    shutil.copy(world / "times.txt", out / "times.txt")
    shutil.copy(world / "groundtruth_kitti.txt", out / "poses.txt")
    return out


@pytest.fixture(scope="session")
def kitti_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """kitti07_f160 from ../shared, else a synthetic recording laid out like it."""
    if KITTI.exists():
        return KITTI
    return _synthetic_kitti(tmp_path_factory.mktemp("synthetic_kitti"))


@pytest.fixture(scope="session")
def real_kitti_dir() -> Path:
    """The real kitti07_f160 (tests of KITTI-specific numbers); skipped without ../shared."""
    return need(KITTI)


@pytest.fixture(scope="session")
def tum_dir() -> Path:
    return need(TUM)


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    return need(REFERENCE)


@pytest.fixture(scope="session")
def kitti_rec(kitti_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """kitti07_f160 at 480x270 with times.txt and poses.txt, as a user would ingest it."""
    from pipeline.ingest import IngestOptions, ingest

    out = tmp_path_factory.mktemp("kitti") / "kitti.mcap"
    ingest(kitti_dir / "image_0_480x270", out, IngestOptions(
        times=kitti_dir / "times.txt", gt=kitti_dir / "poses.txt", gt_format="kitti"), command="test")
    return out


@pytest.fixture(scope="session")
def kitti_run(kitti_rec: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from pipeline import config
    from pipeline.recording import Recording
    from pipeline.runner import run_stages
    from stages.vo import VoStage

    out = tmp_path_factory.mktemp("kitti_run") / "run.mcap"
    params = config.build_params(VoStage.Params, "vo", {})
    run_stages(Recording(kitti_rec), out, [(VoStage, params)], command="test")
    return out


@pytest.fixture(scope="session")
def kitti_flat_run(kitti_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``kitti_run`` flattened into one self-contained file (what rerun and Foxglove open)."""
    from pipeline.recording import Recording, flatten

    return flatten(Recording(kitti_run), tmp_path_factory.mktemp("kitti_flat") / "flat.mcap")
