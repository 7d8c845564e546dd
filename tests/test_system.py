"""The whole system on kitti07_f160: the learned cells replicate the CANN teacher inside the full
dead-reckoning pipeline (vo -> [vt ->] hdcn -> gcn -> expmap), judged against ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline import config, registry
from pipeline.evaluate import PoseSeries, evaluate
from pipeline.recording import Recording
from pipeline.runner import run_stages
from pipeline.trajectories import recording_groundtruth, run_trajectories


def _run(rec: Path, out: Path, backend: str, with_vt: bool) -> Path:
    names = ["vo", "vt", "hdcn", "gcn", "expmap"] if with_vt else ["vo", "hdcn", "gcn", "expmap"]
    staged = []
    for name in names:
        cls = registry.get(name)
        values = {"backend": backend} if name in ("hdcn", "gcn") else {}
        staged.append((cls, config.build_params(cls.Params, name, values)))
    run_stages(Recording(rec), out, staged, command="test")
    return out


@pytest.fixture(scope="module", params=[False, True], ids=["no-vt", "vt"])
def system_runs(request: pytest.FixtureRequest, kitti_rec: Path, tmp_path_factory: pytest.TempPathFactory
                ) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("system")
    return {b: _run(kitti_rec, folder / f"{b}.mcap", b, request.param) for b in ("ann", "cann", "neuroslam")}


def _expmap(path: Path) -> PoseSeries:
    trajectories = run_trajectories(Recording(path))
    assert "expmap" in trajectories, f"{path} has no experience-map trajectory"
    return trajectories["expmap"][0]


def test_learned_cells_track_the_teacher_in_the_full_system(system_runs: dict[str, Path]) -> None:
    gt = recording_groundtruth(Recording(system_runs["ann"])).poses
    ann, cann = _expmap(system_runs["ann"]), _expmap(system_runs["cann"])
    assert np.array_equal(ann.frames, cann.frames) and len(ann.frames) == 160
    # In the map's own units: every frame within 1% of the travelled path.
    vo_path = float(np.sum(np.linalg.norm(np.diff(cann.xyz, axis=0), axis=1)))
    gap = np.linalg.norm(ann.xyz - cann.xyz, axis=1)
    assert gap.max() <= 0.01 * vo_path, f"max gap {gap.max():.4f} vs path {vo_path:.2f}"
    # Against ground truth (Sim(3)-aligned, metres): per frame and in the eval numbers.
    e_ann = evaluate(gt, ann, by="frame")
    e_cann = evaluate(gt, cann, by="frame")
    one_pct = 0.01 * e_cann.path_length
    assert np.linalg.norm(e_ann.aligned_xyz - e_cann.aligned_xyz, axis=1).max() <= one_pct
    for name in ("mae", "rmse", "mte", "ate_rmse", "rpe_rmse"):
        assert abs(getattr(e_ann, name) - getattr(e_cann, name)) <= one_pct, name


def test_learned_system_matches_neuroslam_accuracy(system_runs: dict[str, Path]) -> None:
    """The paper's claim on its own terms: the learned system is as accurate as NeuroSLAM's CANNs."""
    gt = recording_groundtruth(Recording(system_runs["ann"])).poses
    e_ann = evaluate(gt, _expmap(system_runs["ann"]), by="frame")
    e_ns = evaluate(gt, _expmap(system_runs["neuroslam"]), by="frame")
    assert abs(e_ann.rmse - e_ns.rmse) <= 0.01 * e_ns.path_length
    # And the map is no worse than the raw VO it is built from (kitti07_f160 has no loop to close): with
    # templates a view may re-enter a node a few frames back, which moves it by millimetres (5 mm in
    # 3.17 m with the floor's translation), so within 0.1 % of the path.
    e_vo = evaluate(gt, run_trajectories(Recording(system_runs["ann"]))["vo"][0], by="frame")
    assert e_ann.rmse <= e_vo.rmse + 1e-3 * e_vo.path_length
