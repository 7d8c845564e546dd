"""Tests of the MATLAB-compatible resize and the NeuroSLAM scanline VO (reference/neuroslam.md (a))."""

from __future__ import annotations

import csv
import itertools
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from stages.imresize import imresize, resize_matrix
from stages import scanline_vo as svo
from stages.scanline_vo import (
    ScanlineVoKernels,
    ScanlineVoResult,
    build_kernels,
    column_profile,
    compare_segments,
    init_state,
    row_profile,
    step,
    vo_mode,
)



def ScanlineVoParams(**kw: Any) -> svo.ScanlineVoParams:  # noqa: N802 (stands in for the class)
    """NeuroSLAM's VO as its Python port and MATLAB run it, its own translation (``trans_source="profile"``):
    what this file checks against them. The floor's translation, the default, is tests/test_ground_plane.py's."""
    return svo.ScanlineVoParams(**{"trans_source": "profile", **kw})


SHARED = Path(__file__).resolve().parents[2] / "shared"
IMAGE_DIR = SHARED / "data" / "kitti07_f160" / "image_0_480x270"
REFERENCE_CSV = SHARED / "reference" / "openneuroslam_kitti07" / "odometry.csv"

QUT_KEY_POINTS = (3750, 4700, 8193, 9210)

# The reference translation is the port's float32 arithmetic (it stores the resized image, the
# profiles and the scores as float32). The default precision="float32" follows it (issue bound:
# 1e-6 relative); with precision="float64" (MATLAB) its one accepted value (frame 2, held for every
# later frame) is 2.56e-6 relative from the reference, which 3e-6 bounds.
TRANS_RTOL = 1e-6
TRANS_RTOL_F64 = 3e-6


# ------------------------------------------------------------------------------------------
# (a) resize
# ------------------------------------------------------------------------------------------


def _slow_cubic(x: float) -> float:
    ax = abs(x)
    if ax <= 1.0:
        return 1.5 * ax**3 - 2.5 * ax**2 + 1.0
    if ax <= 2.0:
        return -0.5 * ax**3 + 2.5 * ax**2 - 4.0 * ax + 2.0
    return 0.0


def _slow_resize_axis(x: np.ndarray, n_out: int, axis: int) -> np.ndarray:
    """The spec's steps 1-4 literally, tap by tap, 1-based positions, along one axis."""
    x = np.moveaxis(x, axis, 0)
    n_in = x.shape[0]
    r = n_out / n_in
    width = 4.0 / r if r < 1.0 else 4.0
    n_taps = math.ceil(width) + 2
    out = np.zeros((n_out,) + x.shape[1:])
    for j in range(1, n_out + 1):
        u = j / r + 0.5 * (1.0 - 1.0 / r)
        left = math.floor(u - width / 2.0)
        taps = [left + t for t in range(n_taps)]
        if r < 1.0:
            w = [r * _slow_cubic(r * (u - q)) for q in taps]
        else:
            w = [_slow_cubic(u - q) for q in taps]
        total = sum(w)
        for q, wq in zip(taps, w):
            # Symmetric padding, edge repeated: 0 -> 1, -1 -> 2, n+1 -> n (1-based).
            m = (q - 1) % (2 * n_in)
            src = m if m < n_in else 2 * n_in - 1 - m
            out[j - 1] += (wq / total) * x[src]
    return np.moveaxis(out, 0, axis)


def _slow_imresize(img: np.ndarray, out_shape: tuple[int, int]) -> np.ndarray:
    x = img.astype(np.float64)
    scales = [out_shape[0] / img.shape[0], out_shape[1] / img.shape[1]]
    order = [0, 1] if scales[0] <= scales[1] else [1, 0]
    for axis in order:
        x = _slow_resize_axis(x, out_shape[axis], axis)
    return x


@pytest.mark.parametrize(
    "n_in,n_out", [(270, 130), (480, 240), (270, 27), (480, 48), (7, 3), (4, 8), (5, 13), (1, 3)]
)
def test_resize_matrix_rows_sum_to_one(n_in: int, n_out: int) -> None:
    m = resize_matrix(n_in, n_out)
    assert m.shape == (n_out, n_in)
    assert m.dtype == np.float64
    np.testing.assert_allclose(m.sum(axis=1), 1.0, rtol=0, atol=1e-14)


@pytest.mark.parametrize("n", [1, 2, 5, 130, 480])
def test_resize_matrix_identity(n: int) -> None:
    np.testing.assert_array_equal(resize_matrix(n, n), np.eye(n))


def test_resize_matrix_known_upsampling_weights() -> None:
    # 2x upsampling with the a = -0.5 cubic: interior taps at distances 0.25 and 0.75 give
    # (-0.0234375, 0.2265625, 0.8671875, -0.0703125), mirrored rows at the edges fold together.
    m = resize_matrix(4, 8)
    np.testing.assert_allclose(m[3], [-0.0703125, 0.8671875, 0.2265625, -0.0234375], atol=1e-15)
    np.testing.assert_allclose(m[0], [1.09375, -0.09375, 0.0, 0.0], atol=1e-15)


def test_resize_matrix_downscale_taps() -> None:
    # Spec step 6: 270 -> 130 uses P = 11 taps, 480 -> 240 uses 10 (before dropping zeros).
    assert (resize_matrix(270, 130) != 0).sum(axis=1).max() <= 11
    assert (resize_matrix(480, 240) != 0).sum(axis=1).max() <= 10


@pytest.mark.parametrize(
    "shape,out_shape",
    [
        ((17, 23), (7, 11)),
        ((12, 9), (25, 4)),
        ((30, 20), (30, 9)),
        ((54, 96), (26, 48)),
        ((27, 48), (27, 48)),
    ],
)
def test_imresize_matches_literal_tap_loop(shape: tuple[int, int], out_shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(7)
    img = rng.random(shape)
    fast = imresize(img, out_shape)
    slow = _slow_imresize(img, out_shape)
    assert fast.shape == out_shape
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-13)


def test_imresize_full_frame_matches_literal_tap_loop() -> None:
    rng = np.random.default_rng(8)
    img = rng.integers(0, 256, size=(270, 480)).astype(np.float64) / 255.0
    np.testing.assert_allclose(imresize(img, (130, 240)), _slow_imresize(img, (130, 240)), rtol=0, atol=1e-13)
    np.testing.assert_allclose(imresize(img, (27, 48)), _slow_imresize(img, (27, 48)), rtol=0, atol=1e-13)


def test_imresize_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        imresize(np.zeros((3, 4, 2)), (2, 2))
    with pytest.raises(ValueError):
        resize_matrix(0, 3)


# ------------------------------------------------------------------------------------------
# (b) compare_segments
# ------------------------------------------------------------------------------------------


def _naive_compare(cur: np.ndarray, prev: np.ndarray, max_shift: int, tie_break: str) -> tuple[int, float]:
    """Spec (a) compare_segments as a sequential loop: start at 1e6 / offset 0, positive offsets
    then negative ones, each score summed left to right over the L-k overlapping samples."""
    length = len(cur)
    best, best_off = 1e6, 0

    def better(score: float) -> bool:
        return score < best if tie_break == "first" else score <= best

    for k in range(max_shift + 1):
        acc = 0.0
        for a, b in zip(cur[k:].tolist(), prev[: length - k].tolist()):
            acc += abs(a - b)
        score = acc / (length - k)
        if better(score):
            best, best_off = score, k
    for k in range(1, max_shift + 1):
        acc = 0.0
        for a, b in zip(cur[: length - k].tolist(), prev[k:].tolist()):
            acc += abs(a - b)
        score = acc / (length - k)
        if better(score):
            best, best_off = score, -k
    return best_off, best


@pytest.mark.parametrize("tie_break", ["first", "last"])
@pytest.mark.parametrize("length,max_shift", [(240, 30), (130, 30), (48, 5), (10, 9), (1, 0), (300, 100)])
def test_compare_segments_equals_sequential_loop(tie_break: str, length: int, max_shift: int) -> None:
    rng = np.random.default_rng(length * 1000 + max_shift)
    for _ in range(20):
        cur = rng.random(length) * 2.0
        prev = rng.random(length) * 2.0
        off, score = compare_segments(cur, prev, max_shift, tie_break)
        ref_off, ref_score = _naive_compare(cur, prev, max_shift, tie_break)
        assert off == ref_off
        assert score == ref_score  # bit-exact, not approximately


def _naive_compare_f32(cur: np.ndarray, prev: np.ndarray, max_shift: int, tie_break: str) -> tuple[int, float]:
    """The same loop in single precision, as the Python port runs it on its float32 profiles."""
    f = np.float32
    length = len(cur)
    best, best_off = 1e6, 0
    candidates = [(k, cur[k:], prev[: length - k]) for k in range(max_shift + 1)]
    candidates += [(-k, cur[: length - k], prev[k:]) for k in range(1, max_shift + 1)]
    for off, a, b in candidates:
        acc = f(0.0)
        for d in np.abs(a - b):
            acc = f(acc + d)
        score = float(f(acc / f(len(a))))
        if score < best or (tie_break == "last" and score <= best):
            best, best_off = score, off
    return best_off, best


@pytest.mark.parametrize("tie_break", ["first", "last"])
@pytest.mark.parametrize("length,max_shift", [(240, 30), (130, 30), (48, 5)])
def test_compare_segments_float32_equals_single_precision_loop(tie_break: str, length: int, max_shift: int) -> None:
    rng = np.random.default_rng(length + max_shift)
    for _ in range(20):
        base = 1.0 + 0.05 * rng.standard_normal(length + 2)  # profiles near 1, like normalised ones
        cur = base[2:].astype(np.float32)
        prev = base[:-2].astype(np.float32)
        assert compare_segments(cur, prev, max_shift, tie_break) == _naive_compare_f32(cur, prev, max_shift, tie_break)


@pytest.mark.parametrize("tie_break", ["first", "last"])
def test_compare_segments_equals_loop_on_shifted_profiles(tie_break: str) -> None:
    rng = np.random.default_rng(3)
    base = np.cumsum(rng.normal(size=400))
    for shift in (-13, -1, 0, 4, 29):
        prev = base[100:340] / base[100:340].mean()
        cur = base[100 - shift : 340 - shift] / base[100 - shift : 340 - shift].mean()
        got = compare_segments(cur, prev, 30, tie_break)
        assert got == _naive_compare(cur, prev, 30, tie_break)
        assert got[0] == shift


def test_compare_segments_constructed_ties() -> None:
    # A period-4 profile moved up by one sample: shifts 1, 5, 9 and -3, -7 all score exactly 0.
    period = np.array([0.5, 1.0, 2.0, 0.5])
    prev = np.tile(period, 10)
    cur = np.roll(prev, 1)
    assert _naive_compare(cur, prev, 10, "first") == (1, 0.0)
    assert _naive_compare(cur, prev, 10, "last") == (-7, 0.0)
    assert compare_segments(cur, prev, 10, "first") == (1, 0.0)
    assert compare_segments(cur, prev, 10, "last") == (-7, 0.0)
    # Identical periodic profiles: 0 ties with +-4 and +-8.
    assert compare_segments(prev, prev, 10, "first") == (0, 0.0)
    assert compare_segments(prev, prev, 10, "last") == (-8, 0.0)


def test_compare_segments_nan_and_huge_scores_follow_the_loop() -> None:
    rng = np.random.default_rng(4)
    cur = rng.random(50)
    prev = rng.random(50)
    cur[45] = np.nan  # poisons the shifts whose overlap includes sample 45
    for tie in ("first", "last"):
        assert compare_segments(cur, prev, 8, tie) == _naive_compare(cur, prev, 8, tie)
    # Every score above the 1e6 start: nothing wins, offset 0 and score 1e6 come back.
    assert compare_segments(np.full(20, 3e6), np.zeros(20), 3, "first") == (0, 1e6)
    all_nan = np.full(20, np.nan)
    assert compare_segments(all_nan, np.zeros(20), 3, "last") == (0, 1e6)


def test_compare_segments_validates() -> None:
    with pytest.raises(ValueError, match="tie_break"):
        compare_segments(np.zeros(5), np.zeros(5), 2, "middle")
    with pytest.raises(ValueError, match="max_shift"):
        compare_segments(np.zeros(5), np.zeros(5), 5)
    with pytest.raises(ValueError):
        compare_segments(np.zeros(5), np.zeros(6), 2)


# ------------------------------------------------------------------------------------------
# Fast profile path == full resize
# ------------------------------------------------------------------------------------------


def _full_profiles(
    img8: np.ndarray, kernels: ScanlineVoKernels, yaw_offset: int
) -> tuple[np.ndarray, np.ndarray]:
    """Profiles computed the slow way: full resized images, then sums (spec (a))."""
    params = kernels.params
    x = img8.astype(np.float64) / 255.0
    yr, yc = kernels.yaw_rows, kernels.yaw_cols
    hr, hc = kernels.height_rows, kernels.height_cols
    yaw_img = imresize(x[yr[0] : yr[1], yc[0] : yc[1]], params.yaw_resize)
    col = yaw_img.sum(axis=0)
    h_img = imresize(x[hr[0] : hr[1], hc[0] : hc[1]], params.height_resize)
    h_img = h_img[:, yaw_offset:] if yaw_offset >= 0 else h_img[:, :yaw_offset]
    row = h_img.sum(axis=1)
    return col / col.mean(), row / row.mean()


@pytest.mark.parametrize(
    "params",
    [
        ScanlineVoParams(),
        ScanlineVoParams(
            yaw_rows=(31, 90),
            yaw_cols=(16, 145),
            yaw_resize=(60, 130),
            height_rows=(11, 110),
            height_cols=(11, 150),
            height_resize=(100, 140),
            shift_match_hori=26,
            shift_match_vert=20,
        ),
    ],
)
def test_fast_profiles_equal_full_resize(params: ScanlineVoParams) -> None:
    rng = np.random.default_rng(11)
    img = rng.integers(0, 256, size=(270, 480), dtype=np.uint8)
    kernels = build_kernels(params, img.shape)
    (yr0, yr1), (yc0, yc1) = kernels.yaw_rows, kernels.yaw_cols
    (hr0, hr1), (hc0, hc1) = kernels.height_rows, kernels.height_cols
    yaw_x = img[yr0:yr1, yc0:yc1].astype(np.float64)
    h_x = img[hr0:hr1, hc0:hc1].astype(np.float64)
    s = params.shift_match_hori
    for k in (-s, -7, -1, 0, 1, 5, s):
        col_full, row_full = _full_profiles(img, kernels, k)
        col = column_profile(kernels, yaw_x) / 255.0
        row = row_profile(kernels, h_x, k) / 255.0
        np.testing.assert_allclose(col / col.mean(), col_full, rtol=0, atol=1e-12)
        np.testing.assert_allclose(row / row.mean(), row_full, rtol=0, atol=1e-12)


def test_step_profiles_equal_full_resize() -> None:
    rng = np.random.default_rng(12)
    params = ScanlineVoParams(precision="float64")
    kernels = build_kernels(params, (270, 480))
    state = init_state(kernels)
    for i in range(3):
        img = rng.integers(0, 256, size=(270, 480), dtype=np.uint8)
        state, res = step(kernels, state, img, i)
        col_full, row_full = _full_profiles(img, kernels, res.yaw_offset)
        np.testing.assert_allclose(state.prev_col_profile, col_full, rtol=0, atol=1e-12)
        np.testing.assert_allclose(state.prev_row_profile, row_full, rtol=0, atol=1e-12)
        # A float image already in [0, 1] gives the same profiles up to rounding.
        state_f, res_f = step(kernels, init_state(kernels), img.astype(np.float64) / 255.0, i)
        state_u, res_u = step(kernels, init_state(kernels), img, i)
        np.testing.assert_allclose(state_f.prev_col_profile, state_u.prev_col_profile, rtol=0, atol=1e-12)
        np.testing.assert_allclose(state_f.prev_row_profile, state_u.prev_row_profile, rtol=0, atol=1e-12)
        assert res_f.yaw_offset == res_u.yaw_offset


# ------------------------------------------------------------------------------------------
# (c) faithful VO on KITTI 07, against the NeuroSLAM port's odometry.csv
# ------------------------------------------------------------------------------------------


def _load_reference() -> list[dict[str, str]]:
    if not IMAGE_DIR.is_dir() or not REFERENCE_CSV.is_file():
        pytest.skip(f"shared data not found beside the repo: need {IMAGE_DIR} and {REFERENCE_CSV}")
    with REFERENCE_CSV.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _kitti_images() -> list[np.ndarray]:
    cv2 = pytest.importorskip("cv2")
    paths = sorted(IMAGE_DIR.glob("*.png"))
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths]
    assert all(img is not None for img in images)
    return images


@pytest.mark.parametrize("precision,trans_rtol", [("float32", TRANS_RTOL), ("float64", TRANS_RTOL_F64)])
def test_faithful_vo_on_kitti07(precision: str, trans_rtol: float) -> None:
    ref = _load_reference()
    images = _kitti_images()
    assert len(images) == len(ref) == 160

    params = ScanlineVoParams(precision=precision)
    assert precision == "float64" or params == ScanlineVoParams()  # the default is the port's
    kernels = build_kernels(params, images[0].shape)
    state = init_state(kernels)
    results: list[ScanlineVoResult] = []
    for i, img in enumerate(images):
        assert int(ref[i]["image_index"]) == i
        state, res = step(kernels, state, img, i)
        results.append(res)

    ref_yaw = np.array([float(r["yaw_rot_v_rad"]) for r in ref])
    ref_trans = np.array([float(r["trans_v"]) for r in ref])
    ref_height = np.array([float(r["height_v"]) for r in ref])
    yaw = np.array([r.yaw_rot_v_rad for r in results])
    trans = np.array([r.trans_v for r in results])
    height = np.array([r.height_v for r in results])

    assert all(int(r["vo_mode"]) == 0 for r in ref)
    assert all(r.mode == 0 for r in results)

    yaw_equal = np.abs(yaw - ref_yaw) <= 1e-9
    assert yaw_equal.mean() >= 0.98, f"yaw differs on frames {np.flatnonzero(~yaw_equal).tolist()}"

    trans_rel = np.abs(trans - ref_trans) / np.abs(ref_trans)
    assert (trans_rel <= trans_rtol).mean() >= 0.98, f"max relative translation error {trans_rel.max():.3g}"
    # Accepted/held pattern: the same frames change value as in the reference.
    assert np.array_equal(np.diff(trans) != 0, np.diff(ref_trans) != 0)

    assert np.all(height == 0.0) and np.all(ref_height == 0.0)

    cum_err_deg = np.degrees(np.abs(np.cumsum(yaw) - np.cumsum(ref_yaw)))
    assert cum_err_deg.max() <= 1.0, f"integrated yaw off by {cum_err_deg.max():.3f} deg"

    # First frame: matched against zero profiles, score ~1 so transV ~30 is rejected (spec).
    assert not results[0].trans_accepted and results[0].trans_v == 0.025


def test_reference_translation_is_float32_rounding() -> None:
    """The port keeps the resized image, profiles and scores in float32. Doing the same maths in
    float32 reproduces the reference's accepted translation (frame 2), which the float64 result
    misses by 2.6e-6 relative; the default precision="float32" step does the same."""
    ref = _load_reference()
    images = _kitti_images()[1:3]

    def f32_profile(img8: np.ndarray) -> np.ndarray:
        small = imresize((img8 / 255.0).astype(np.float32), (130, 240)).astype(np.float32)
        sums = small.astype(np.float64).sum(axis=0).astype(np.float32)
        return sums / np.float32(sums.mean(dtype=np.float32))

    prev, cur = (f32_profile(im) for im in images)
    diff = np.abs(cur[1:] - prev[:-1])  # the winning shift, +1, as in the reference
    score32 = np.float32(0.0)
    for v in diff:
        score32 = np.float32(score32 + v)
    trans32 = float(np.float32(score32 / np.float32(239)) * np.float32(30))
    ref_trans = float(ref[2]["trans_v"])
    assert abs(trans32 - ref_trans) / ref_trans < 2e-7

    kernels = build_kernels(ScanlineVoParams(), (270, 480))
    state = init_state(kernels)
    for i, img in enumerate(_kitti_images()[:3]):
        state, res = step(kernels, state, img, i)
    assert res.trans_accepted and res.yaw_offset == 1
    assert abs(res.trans_v - ref_trans) / ref_trans < 2e-7


# ------------------------------------------------------------------------------------------
# (d) modes
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "index,mode",
    [
        (0, 0),
        (3749, 0),
        (3750, 1),
        (4699, 1),
        (4700, 0),
        (8192, 0),
        (8193, 2),
        (9209, 2),
        (9210, 0),
        (20000, 0),
    ],
)
def test_vo_mode_qut_schedule(index: int, mode: int) -> None:
    assert vo_mode(QUT_KEY_POINTS, index) == mode


def test_vo_mode_empty_and_two_entry_schedules() -> None:
    assert vo_mode((), 5000) == 0
    # MATLAB's 2-entry variant: climb inside the window, flat (not descend) after it.
    assert [vo_mode((10, 20), i) for i in (9, 10, 19, 20, 1000)] == [0, 1, 1, 0, 0]


def _vertical_pair(shift_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Two frames of one smooth scene, the second with the content moved down by shift_rows."""
    rng = np.random.default_rng(21)
    rows = 270 + abs(shift_rows)
    r = np.arange(rows)[:, None]
    c = np.arange(480)[None, :]
    scene = 120 + 45 * np.sin(2 * np.pi * r / 47.0) + 25 * np.sin(2 * np.pi * r / 13.0 + 1.0)
    scene = scene + 15 * np.sin(2 * np.pi * c / 61.0) + rng.normal(0, 2, size=(rows, 480))
    scene = np.clip(np.rint(scene), 0, 255).astype(np.uint8)
    s = abs(shift_rows)
    top, bottom = scene[s:], scene[: rows - s]  # bottom[r] = top[r - s]: content moved down
    return (top, bottom) if shift_rows >= 0 else (bottom, top)


def _run_pair(params: ScanlineVoParams, pair: tuple[np.ndarray, np.ndarray], index: int) -> ScanlineVoResult:
    kernels = build_kernels(params, (270, 480))
    state = init_state(kernels)
    state, _ = step(kernels, state, pair[0], index)
    _, res = step(kernels, state, pair[1], index + 1)
    return res


def test_mode1_climb_gives_positive_height_and_mode0_gives_zero() -> None:
    pair = _vertical_pair(27)  # 27 input rows = 13 resized rows at 130/270
    climb = _run_pair(ScanlineVoParams(key_points=QUT_KEY_POINTS), pair, 4000)
    assert climb.mode == 1
    assert climb.height_offset > 0 and climb.height_score > 0
    assert climb.height_accepted
    assert climb.height_v == pytest.approx(5.0 * climb.height_score)
    assert 0.0 < climb.height_v <= 0.4
    assert climb.yaw_offset == 0

    flat = _run_pair(ScanlineVoParams(), pair, 4000)
    assert flat.mode == 0
    assert flat.height_offset == climb.height_offset
    assert flat.height_v == 0.0

    # Mode 2 only takes downward shifts: this upward-moving pair gives 0 ...
    descend_wrong_way = _run_pair(ScanlineVoParams(key_points=QUT_KEY_POINTS), pair, 8500)
    assert descend_wrong_way.mode == 2 and descend_wrong_way.height_v == 0.0
    # ... and the opposite shift gives a negative height change with a negative signed score.
    descend = _run_pair(ScanlineVoParams(key_points=QUT_KEY_POINTS), _vertical_pair(-27), 8500)
    assert descend.height_offset < 0 and descend.height_score < 0
    assert -0.4 <= descend.height_v < 0.0


def test_two_entry_schedule_forces_translation_output() -> None:
    pair = _vertical_pair(27)
    res = _run_pair(ScanlineVoParams(key_points=(10, 20)), pair, 3)
    assert res.mode == 0 and res.trans_v == 2.0


# ------------------------------------------------------------------------------------------
# Parameters and kernels
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"key_points": (1, 2, 3)}, "key_points"),
        ({"key_points": (5, 4)}, "key_points"),
        ({"tie_break": "middle"}, "tie_break"),
        ({"fov_deg": 0.0}, "fov_deg"),
        ({"max_trans_v": float("nan")}, "max_trans_v"),
        ({"shift_match_hori": 240}, "shift_match_hori"),
        ({"shift_match_vert": -1}, "shift_match_vert"),
        ({"yaw_rows": (10, 5)}, "yaw_rows"),
        ({"height_resize": (0, 240)}, "height_resize"),
    ],
)
def test_params_validation_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        ScanlineVoParams(**kwargs)


def test_build_kernels_rejects_crops_outside_the_image() -> None:
    nslam = ScanlineVoParams(yaw_rows=(0, 270), yaw_cols=(0, 480), height_rows=(0, 270), height_cols=(0, 480))
    with pytest.raises(ValueError, match="yaw_rows"):
        build_kernels(nslam, (200, 480))
    with pytest.raises(ValueError, match="yaw_cols"):
        build_kernels(nslam, (270, 400))


def test_default_crops_are_the_whole_frame_at_any_size() -> None:
    # NeuroSLAM's 1:270 x 1:480 crops are its whole 480x270 frame: the defaults mean the whole frame, so
    # NeuroSLAM's frames see the same pixels and a larger frame is not silently cut to its top-left corner.
    rng = np.random.default_rng(5)
    frames = [rng.integers(0, 256, size=(270, 480), dtype=np.uint8) for _ in range(3)]
    nslam = ScanlineVoParams(yaw_rows=(0, 270), yaw_cols=(0, 480), height_rows=(0, 270), height_cols=(0, 480))
    big = [cv2.resize(f, (640, 360), interpolation=cv2.INTER_LINEAR) for f in frames]
    whole = ScanlineVoParams(yaw_rows=(0, 360), yaw_cols=(0, 640), height_rows=(0, 360), height_cols=(0, 640))
    for explicit, images in ((nslam, frames), (whole, big)):
        got = [build_kernels(ScanlineVoParams(), images[0].shape), build_kernels(explicit, images[0].shape)]
        states = [init_state(k) for k in got]
        for i, img in enumerate(images):
            results = []
            for j, k in enumerate(got):
                states[j], r = step(k, states[j], img, i)
                results.append(r)
            assert results[0] == results[1]
            np.testing.assert_array_equal(states[0].prev_col_profile, states[1].prev_col_profile)
    assert build_kernels(ScanlineVoParams(), (360, 640)).yaw_cols == (0, 640)


def test_yaw_band_is_a_share_of_the_frame_height() -> None:
    # The middle half of a 270-row frame is rows 68-202, whatever the frame size; explicit rows win.
    rng = np.random.default_rng(9)
    frames = [rng.integers(0, 256, size=(270, 480), dtype=np.uint8) for _ in range(3)]
    band = build_kernels(ScanlineVoParams(yaw_band=(0.25, 0.75)), (270, 480))
    rows = build_kernels(ScanlineVoParams(yaw_rows=(68, 202)), (270, 480))
    assert band.yaw_rows == (68, 202) and band.height_rows == (0, 270) and not band.same_crop
    states = [init_state(band), init_state(rows)]
    for i, img in enumerate(frames):
        states[0], a = step(band, states[0], img, i)
        states[1], b = step(rows, states[1], img, i)
        assert a == b
    assert build_kernels(ScanlineVoParams(yaw_band=(0.25, 0.75)), (360, 640)).yaw_rows == (90, 270)
    assert build_kernels(ScanlineVoParams(yaw_band=(0.25, 0.75), yaw_rows=(0, 100)), (360, 640)).yaw_rows == (0, 100)
    for bad in ((0.5, 0.5), (-0.1, 0.5), (0.2, 1.1), (0.3,)):
        with pytest.raises(ValueError, match="yaw_band"):
            ScanlineVoParams(yaw_band=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="yaw_band"):
        build_kernels(ScanlineVoParams(yaw_band=(0.5, 0.6)), (4, 8))
    # Explicit rows make the band irrelevant, even where it would leave no row.
    assert build_kernels(ScanlineVoParams(yaw_band=(0.5, 0.6), yaw_rows=(0, 4)), (4, 8)).yaw_rows == (0, 4)


def test_step_rejects_wrong_images() -> None:
    kernels = build_kernels(ScanlineVoParams(), (270, 480))
    state = init_state(kernels)
    with pytest.raises(ValueError):
        step(kernels, state, np.zeros((270, 479), np.uint8), 0)
    with pytest.raises(TypeError):
        step(kernels, state, np.zeros((270, 480), np.int32), 0)


# ------------------------------------------------------------------------------------------
# equal_angle: the column profile at equal steps of viewing angle
# ------------------------------------------------------------------------------------------


def _panorama_frame(yaw_deg: float, lit: tuple[float, float], fov_deg: float = 75.0) -> np.ndarray:
    """A level pinhole's view, turned ``yaw_deg``, of a scene at infinity (pure rotation: no parallax)
    whose texture is a pattern of bars between azimuths ``lit`` (degrees), dark elsewhere."""
    width = 480
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    azimuth = yaw_deg + np.degrees(np.arctan((np.arange(width) + 0.5 - width / 2) / f))
    bars = 0.5 + 0.5 * np.sin(np.radians(azimuth) * 40.0) * np.sin(np.radians(azimuth) * 17.0)
    column = np.where((azimuth >= lit[0]) & (azimuth <= lit[1]), 40.0 + 200.0 * bars, 20.0)
    return np.repeat(column[None, :], 270, axis=0).round().astype(np.uint8)


@pytest.mark.parametrize("lit,pixel_reads", [((-12.0, 12.0), "short"), ((30.0, 70.0), "long")])
def test_equal_angle_reads_a_pure_turn_wherever_the_texture_is(lit: tuple[float, float], pixel_reads: str) -> None:
    # 2.5 degrees a frame is 8 equal-angle samples (75 / 240 degrees each). In pixel columns it is 6.8
    # samples at the centre (read as 7: 2.19 degrees) and 9 at 30 degrees off the axis (2.81 degrees).
    turn = 2.5
    frames = [_panorama_frame(i * turn, lit) for i in range(5)]
    totals = {}
    for equal_angle in (False, True):
        kernels = build_kernels(ScanlineVoParams(equal_angle=equal_angle), frames[0].shape)
        state = init_state(kernels)
        total = 0.0
        for i, img in enumerate(frames):
            state, res = step(kernels, state, img, i)
            if i:
                total += math.degrees(res.yaw_rot_v_rad)
        totals[equal_angle] = total
    truth = 4 * turn
    assert abs(abs(totals[True]) - truth) <= 0.32, totals
    if pixel_reads == "short":
        assert abs(totals[False]) < truth - 1.0, totals
    else:
        assert abs(totals[False]) > truth + 0.6, totals


def test_equal_angle_profile_is_the_pixel_profile_resampled() -> None:
    # Folded into the resize kernel, the resampling must equal interpolating the pixel profile at the
    # columns where equal steps of angle meet the image.
    rng = np.random.default_rng(21)
    img = rng.integers(0, 256, size=(270, 480), dtype=np.uint8).astype(np.float64)
    for fov in (60.0, 75.0, 120.0):
        px = column_profile(build_kernels(ScanlineVoParams(fov_deg=fov), img.shape), img)
        ea = column_profile(build_kernels(ScanlineVoParams(fov_deg=fov, equal_angle=True), img.shape), img)
        half = math.radians(fov) / 2
        angles = ((np.arange(240) + 0.5) / 240 - 0.5) * 2 * half
        at = (np.tan(angles) / math.tan(half) + 1.0) * 120.0 - 0.5
        np.testing.assert_allclose(ea, np.interp(at, np.arange(240), px), rtol=1e-12)
    with pytest.raises(ValueError, match="equal_angle"):
        ScanlineVoParams(equal_angle=True, fov_deg=180.0)
    with pytest.raises(ValueError, match="equal_angle"):
        ScanlineVoParams(equal_angle=1)  # type: ignore[arg-type]


def _camera_yaw_steps(poses: np.ndarray) -> np.ndarray:
    """Per-frame rotation about the camera's own vertical (y) axis, radians, from KITTI 3x4 poses."""
    steps = []
    for a, b in itertools.pairwise(poses):
        rel = a[:, :3].T @ b[:, :3]
        angle = math.acos(max(-1.0, min(1.0, (np.trace(rel) - 1.0) / 2.0)))
        scale = 0.5 if angle < 1e-9 else angle / (2.0 * math.sin(angle))
        steps.append(scale * (rel[0, 2] - rel[2, 0]))
    return np.array(steps)


def test_equal_angle_reads_kitti07_turns_at_their_true_size() -> None:
    # KITTI's camera is a pinhole of 81.8 degrees (configs/kitti.toml). Measured: pixel columns read its
    # turns at 0.92 of their size with a per-frame yaw RMSE of 0.51 degrees; equal-angle at 1.02 and 0.37.
    _load_reference()
    poses_file = IMAGE_DIR.parent / "poses.txt"
    if not poses_file.is_file():
        pytest.skip(f"shared data not found beside the repo: need {poses_file}")
    images = _kitti_images()
    truth = _camera_yaw_steps(np.loadtxt(poses_file).reshape(-1, 3, 4)[: len(images)])
    turning = np.abs(truth) > math.radians(0.5)
    gains, errors = {}, {}
    for equal_angle in (False, True):
        kernels = build_kernels(ScanlineVoParams(fov_deg=81.8, equal_angle=equal_angle), images[0].shape)
        state = init_state(kernels)
        yaw = []
        for i, img in enumerate(images):
            state, res = step(kernels, state, img, i)
            yaw.append(res.yaw_rot_v_rad)
        measured = np.array(yaw[1:]) * np.sign(np.dot(yaw[1:], truth))  # the VO's sign convention is its own
        gains[equal_angle] = np.sum(measured[turning] * np.sign(truth[turning])) / np.sum(np.abs(truth[turning]))
        errors[equal_angle] = math.degrees(float(np.sqrt(np.mean((measured - truth) ** 2))))
    assert turning.sum() > 50
    assert abs(gains[True] - 1.0) < 0.04 and gains[False] < 0.95, gains
    assert errors[True] < 0.85 * errors[False], errors


def _slow_band_score(img: np.ndarray, prev: np.ndarray, rows: tuple[int, int], offset: int) -> float:
    """The translation band's score from its definition: each frame's band rows resized with MATLAB's
    imresize to the yaw image's size, summed over rows, divided by its mean, then the mean absolute
    difference at ``offset`` (cur[k:] against prev[:L-k]), in float64."""
    def profile(x: np.ndarray) -> np.ndarray:
        col = _slow_imresize(x[rows[0]:rows[1]].astype(np.float64), (130, 240)).sum(axis=0)
        return col / col.mean()
    cur, old = profile(img), profile(prev)
    k = abs(offset)
    d = cur[k:] - old[: 240 - k] if offset >= 0 else cur[: 240 - k] - old[k:]
    return float(np.abs(d).mean())


def test_translation_from_a_band_of_its_own_ignores_texture_streaming_outside_it() -> None:
    # A scene whose middle rows turn by 3 columns of the resized image between two frames while the rows
    # above and below (a floor and ceiling streaming past) are redrawn: NeuroSLAM's translation, from the
    # whole yaw image, reads the redrawn rows as motion; the band's reads only the middle rows' change
    # after the rotation the yaw rows measured is taken out.
    rng = np.random.default_rng(4)
    # Pillars and walls: every row of a column alike, so a turn shifts the column profile exactly.
    wide = np.repeat(cv2.GaussianBlur(rng.uniform(0, 255, size=(1, 600)), (0, 0), 4.0), 270, axis=0)
    first = wide[:, 60:540].copy()
    second = wide[:, 54:534].copy()  # 6 input columns = 3 resized columns of turn
    for img in (first, second):
        img[:68] = cv2.GaussianBlur(rng.uniform(0, 255, size=(68, 480)), (0, 0), 2.0)
        img[202:] = cv2.GaussianBlur(rng.uniform(0, 255, size=(68, 480)), (0, 0), 2.0)
    frames = [np.clip(f, 0, 255).astype(np.uint8) for f in (first, second)]
    p64 = dict(precision="float64", max_trans_v=1e9)
    whole = build_kernels(ScanlineVoParams(**p64), (270, 480))
    band = build_kernels(ScanlineVoParams(trans_band=(0.25, 0.75), **p64), (270, 480))
    assert band.trans_rows == (68, 202) and whole.trans_rows is None
    out = {}
    for name, k in (("whole", whole), ("band", band)):
        state = init_state(k)
        for i, img in enumerate(frames):
            state, r = step(k, state, img, i)
        out[name] = r
    # The rotation comes from the whole image's rows in both, so yaw and height are the same.
    assert out["band"].yaw_offset == out["whole"].yaw_offset
    assert (out["band"].yaw_rot_v_rad, out["band"].height_v) == (out["whole"].yaw_rot_v_rad, out["whole"].height_v)
    expected = _slow_band_score(frames[1], frames[0], (68, 202), out["band"].yaw_offset)
    assert out["band"].trans_v == pytest.approx(30.0 * expected, rel=1e-9)
    # The yaw match's score carries the redrawn floor and ceiling: several times the band's.
    assert out["whole"].trans_v == pytest.approx(30.0 * out["whole"].yaw_score, rel=1e-12)
    assert out["band"].yaw_offset == 3
    assert out["whole"].trans_v > 5.0 * out["band"].trans_v
    # A band reaching outside the yaw rows reads its own pixels.
    apart = build_kernels(ScanlineVoParams(yaw_band=(0.5, 1.0), trans_band=(0.25, 0.75), **p64), (270, 480))
    state = init_state(apart)
    for i, img in enumerate(frames):
        state, r = step(apart, state, img, i)
    expected = _slow_band_score(frames[1], frames[0], (68, 202), r.yaw_offset)
    assert r.trans_v == pytest.approx(30.0 * expected, rel=1e-9)
    # The band's first frame is matched against a zero profile and rejected, as the yaw image's is.
    k = build_kernels(ScanlineVoParams(trans_band=(0.25, 0.75)), (270, 480))
    _, first_result = step(k, init_state(k), frames[0], 0)
    assert not first_result.trans_accepted and first_result.trans_v == pytest.approx(0.025)


def test_trans_band_is_checked_and_scales_with_the_frame() -> None:
    assert build_kernels(ScanlineVoParams(trans_band=(0.25, 0.75)), (360, 640)).trans_rows == (90, 270)
    for bad in ((0.5, 0.5), (-0.1, 0.5), (0.2, 1.1), (0.3,), "middle"):
        with pytest.raises(ValueError, match="trans_band"):
            ScanlineVoParams(trans_band=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="trans_band"):
        build_kernels(ScanlineVoParams(trans_band=(0.5, 0.6)), (4, 8))
    # A blank band (zero mean) gives no finite score: rejected, the previous translation held.
    k = build_kernels(ScanlineVoParams(trans_band=(0.0, 0.5)), (270, 480))
    img = np.zeros((270, 480), np.uint8)
    img[135:] = 200
    state = init_state(k)
    for i in range(3):
        state, r = step(k, state, img, i)
    assert not r.trans_accepted and r.trans_v == pytest.approx(0.025)
