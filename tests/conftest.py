"""Shared fixtures: the real datasets in ../shared (skipped with a reason where absent) and small
recordings built once per session."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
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


@dataclass(frozen=True)
class TumData:
    """A TUM RGB-D folder (gray/<timestamp>.png, images.txt, groundtruth.txt, groundtruth_at_images.txt)
    and the counts the tests expect of it."""

    dir: Path
    frames: int
    """Images in gray/ (each one inside the ground truth's time range)."""
    gt_poses: int
    """Rows of groundtruth.txt."""
    width: int
    height: int
    min_pan_deg: float
    """The camera's heading spans at least this much over the images."""


TUM_FR1_RPY = TumData(TUM, frames=723, gt_poses=2742, width=320, height=240, min_pan_deg=100.0)

# The synthetic TUM folder: carpark frames 330-509 (a 180 deg turn, then the ramp up: 3 m of climb).
_SYNTH_TUM_FIRST, _SYNTH_TUM_END, _SYNTH_TUM_EVERY = 330, 510, 3
_SYNTH_TUM_T0 = 1_700_000_000.0  # epoch seconds, as large as TUM's (float64 keeps 0.1 us there)
_SYNTH_TUM_LAG_S = 0.04  # image stamps fall between ground-truth rows (10 Hz), 40 % of the way along


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    (ax, ay, az, aw), (bx, by, bz, bw) = a, b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def _slerp_reference(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """q0 (q0^-1 q1)^u, through the relative rotation's axis and angle (independent of the ingest's
    sin-weighted form)."""
    if q0 @ q1 < 0:
        q1 = -q1
    rel = _qmul(q0 * np.array([-1, -1, -1, 1]), q1)
    s = np.linalg.norm(rel[:3])
    if s == 0:
        return q0
    half = np.arctan2(s, rel[3]) * u
    return _qmul(q0, np.r_[rel[:3] / s * np.sin(half), np.cos(half)])


def _synthetic_tum(root: Path) -> TumData:
    """Without ../shared: a folder in TUM RGB-D's formats made from the ``pipeline synth`` carpark route:
    the route's poses as 10 Hz motion capture (groundtruth.txt, TUM's 4 decimals), every third frame
    as an image named by its timestamp (6 decimals, 40 ms after a ground-truth row, so every image
    needs interpolating), images.txt listing them, and groundtruth_at_images.txt computed here
    (linear position, slerp orientation of the rows as written, 6 digits). The image content does not
    matter to the tests that use it (names, lists, interpolation); the headings and heights do."""
    import cv2

    from pipeline.synth import sequence as sq

    seq = sq.make_sequence("carpark", _SYNTH_TUM_END)  # what `pipeline synth --route carpark` renders
    route = np.loadtxt(sq.tum_text(seq).splitlines())[_SYNTH_TUM_FIRST:_SYNTH_TUM_END]
    stamps = [f"{_SYNTH_TUM_T0 + k / 10:.4f}" for k in range(len(route))]
    rows = [" ".join([t] + [f"{v:.4f}" for v in p[1:]]) for t, p in zip(stamps, route, strict=True)]
    out = root / "tum_synthetic"
    (out / "gray").mkdir(parents=True)
    (out / "groundtruth.txt").write_text("# ground truth trajectory (pipeline synth carpark)\n"
                                         "# timestamp tx ty tz qx qy qz qw\n" + "\n".join(rows) + "\n")
    gt = np.loadtxt(out / "groundtruth.txt")
    renderer = seq.renderer()
    listed, at_images = [], []
    for k in range(1, len(route) - 1, _SYNTH_TUM_EVERY):
        t = f"{_SYNTH_TUM_T0 + k / 10 + _SYNTH_TUM_LAG_S:.6f}"
        i = _SYNTH_TUM_FIRST + k
        cv2.imwrite(str(out / "gray" / f"{t}.png"), renderer.render(seq.pose(i), int(seq.noise_index[i])))
        listed.append(f"{t} gray/{t}.png")
        u = (float(t) - gt[k, 0]) / (gt[k + 1, 0] - gt[k, 0])
        q0, q1 = (gt[j, 4:8] / np.linalg.norm(gt[j, 4:8]) for j in (k, k + 1))
        xyz = gt[k, 1:4] + u * (gt[k + 1, 1:4] - gt[k, 1:4])
        vals = " ".join(f"{v:.6f}" for v in np.r_[xyz, _slerp_reference(q0, q1, u)])
        at_images.append(f"{t} {vals} {gt[k + 1, 0] - gt[k, 0]:.3f}")
    (out / "images.txt").write_text("# synthetic grayscale images\n# timestamp filename\n"
                                    + "\n".join(listed) + "\n")
    (out / "groundtruth_at_images.txt").write_text(
        "# ground truth interpolated at each image timestamp (linear position, slerp orientation)\n"
        "# timestamp tx ty tz qx qy qz qw gt_bracket_gap_s\n" + "\n".join(at_images) + "\n")
    return TumData(out, frames=len(listed), gt_poses=len(rows), width=480, height=270, min_pan_deg=170.0)


@pytest.fixture(scope="session")
def tum(tmp_path_factory: pytest.TempPathFactory) -> TumData:
    """TUM fr1/rpy from ../shared, else a synthetic folder in the same formats."""
    if TUM.exists():
        return TUM_FR1_RPY
    return _synthetic_tum(tmp_path_factory.mktemp("synthetic_tum"))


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
    # NeuroSLAM's own translation: the runs these fixtures serve are compared with its Python port's.
    params = config.build_params(VoStage.Params, "vo", {"trans_source": "profile"})
    run_stages(Recording(kitti_rec), out, [(VoStage, params)], command="test")
    return out


@pytest.fixture(scope="session")
def kitti_flat_run(kitti_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``kitti_run`` flattened into one self-contained file (what rerun and Foxglove open)."""
    from pipeline.recording import Recording, flatten

    return flatten(Recording(kitti_run), tmp_path_factory.mktemp("kitti_flat") / "flat.mcap")
