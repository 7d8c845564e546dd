"""Visual templates (stages/visual_templates.py, stages/vt.py) against NeuroSLAM's definitions and the
Python port's run on KITTI 07."""

from __future__ import annotations

import csv
import functools
import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from pipeline import codec, config, provenance
from pipeline.errors import PipelineError
from pipeline.recording import Recording, RecordingWriter
from pipeline.runner import run_stages
from pipeline.stage import FrameInputs, StageError
from schemas import CompressedImage, GcState, HdcState, VtMatch
from stages import visual_templates as vtm
from stages.imresize import imresize
from stages.vt import VtStage
from conftest import KITTI
from tests.helpers import channel_payloads, textured

PORT = {"patch_std": "population", "precision": "float32"}
# Spec (b), Per-frame rule: a matched template always has decay 0.5, so it injects 0.1 (30 - e^0.6) / 30.
ENERGY = 0.1 * (30.0 - math.exp(0.6)) / 30.0


def _matches(path: Path) -> list[VtMatch]:
    rec = Recording(path)
    dec = rec.decoder("/vt/match")
    return [codec.from_proto(VtMatch, dec(m.data)) for m in rec.messages(["/vt/match"])]


def _run(rec: Path, out: Path, values: dict[str, str]) -> list[VtMatch]:
    params = config.build_params(VtStage.Params, "vt", values)
    run_stages(Recording(rec), out, [(VtStage, params)], command="test")
    return _matches(out)


@pytest.fixture(scope="module")
def port_run(kitti_rec: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("vt_port") / "run.mcap"
    params = config.build_params(VtStage.Params, "vt", PORT)
    run_stages(Recording(kitti_rec), out, [(VtStage, params)], command="test")
    return out


# ---- the reference: the port's run on kitti07_f160 --------------------------------------------------


def test_port_settings_reproduce_the_port_templates(port_run: Path, reference_dir: Path) -> None:
    ref = list(csv.DictReader((reference_dir / "odometry.csv").open()))
    got = _matches(port_run)
    assert [m.frame for m in got] == [int(r["image_index"]) for r in ref]
    assert [m.template_id for m in got] == [int(r["vt_id"]) for r in ref]
    assert [m.num_templates for m in got] == [int(r["num_vt"]) for r in ref]
    # New versus match: a frame created its template exactly when the port's count went up.
    counts = [0] + [int(r["num_vt"]) for r in ref]
    assert [m.created for m in got] == [b > a for a, b in zip(counts, counts[1:], strict=False)]
    assert got[-1].num_templates == 129
    # Re-entries happen (frames 5-8 alternate between templates 3 and 4) and inject the closed-form energy.
    injected = [m for m in got if m.inject]
    assert injected and all(m.energy == pytest.approx(ENERGY, rel=1e-15) and m.decay == 0.5 for m in injected)


def test_port_settings_match_or_create_by_the_threshold(port_run: Path) -> None:
    """On any frames (the real kitti07 or the synthetic stand-in): a template is made exactly when the
    best score exceeds 3.4, a match is the best template, and only a re-entry injects energy."""
    got = _matches(port_run)
    assert all(m.energy == 0.0 for m in got if not m.inject)
    for m in got[4:]:
        assert m.created == (m.score > 3.4)
        if not m.created:
            assert m.best_template_id == m.template_id
        # The alternates are other earlier templates that fit too, no better than the match.
        assert m.template_id not in m.alternate_ids and len(set(m.alternate_ids)) == len(m.alternate_ids)
        assert all(m.score <= a < 3.4 for a in m.alternate_scores)
        assert list(m.alternate_scores) == sorted(m.alternate_scores)
        assert all(0 < a <= m.num_templates for a in m.alternate_ids)
        assert not (m.created and m.alternate_ids)


def test_matlab_defaults_differ_from_the_port_only_through_the_std(port_run: Path, kitti_rec: Path,
                                                                    kitti_dir: Path, tmp_path: Path) -> None:
    port = _matches(port_run)
    matlab = _run(kitti_rec, tmp_path / "matlab.mcap", {})
    differ = [m.frame for m, p in zip(matlab, port, strict=True)
              if (m.template_id, m.num_templates) != (p.template_id, p.num_templates)]
    assert differ
    first = differ[0]
    # While both hold the same templates (frames 1 to the first difference), every value of the
    # sample-std image is the population one times sqrt(24/25), so scores differ by exactly that factor
    # (up to the port's 1e-10 and its float32 image) ...
    for m, p in zip(matlab[1 : first + 1], port[1 : first + 1], strict=True):
        assert p.score / m.score == pytest.approx(math.sqrt(25 / 24), rel=2e-6)
        assert (m.shift_x_px, m.shift_y_px, m.best_template_id) == (p.shift_x_px, p.shift_y_px,
                                                                    p.best_template_id)
    # ... and they part where that factor carries a score over the threshold: the port's std makes a
    # new template, the sample std a match.
    assert matlab[first].score <= 3.4 < port[first].score and port[first].created and not matlab[first].created
    if kitti_dir == KITTI:
        # Frame 13 scores 3.392 with the sample std (a match) and 3.462 with the port's (a new template);
        # MATLAB creates that template one frame later and the id sequences re-join at frame 20.
        assert differ == [13, 19]
        assert matlab[14].created and not port[14].created
        assert matlab[-1].num_templates == port[-1].num_templates == 129


def test_runs_are_byte_identical(port_run: Path, kitti_rec: Path, tmp_path: Path) -> None:
    params = config.build_params(VtStage.Params, "vt", PORT)
    again = tmp_path / "again.mcap"
    run_stages(Recording(kitti_rec), again, [(VtStage, params)], command="test")
    assert channel_payloads(again)["/vt/match"] == channel_payloads(port_run)["/vt/match"]


# ---- preprocessing and matching against their literal definitions ----------------------------------


def _literal_normalise(small: np.ndarray, ddof: int) -> np.ndarray:
    """Spec (b) steps 1-3, one patch at a time."""
    ext = np.zeros((small.shape[0] + 4, small.shape[1] + 4))
    ext[2:-2, 2:-2] = small
    out = np.empty_like(small)
    for v in range(small.shape[0]):
        for u in range(small.shape[1]):
            patch = ext[v : v + 5, u : u + 5]
            std = np.std(patch, ddof=ddof) + (1e-10 if ddof == 0 else 0.0)
            out[v, u] = (small[v, u] - np.mean(patch)) / std / 255.0
    return out


def _literal_compare(cur: np.ndarray, tmpl: np.ndarray) -> tuple[int, int, float]:
    """vt_compare_segments as coded (spec (b), Matching), scan order and strict <."""
    rows, cols = cur.shape
    best, oy, ox = 1e7, 0, 0
    shifts = [(y, x) for y in range(4) for x in range(6)] + [(-y, -x) for y in range(1, 4) for x in range(1, 6)]
    for y, x in shifts:
        a, b = abs(y), abs(x)
        if y >= 0:
            d = np.abs(cur[a:, b:] - tmpl[: rows - a, : cols - b])
        else:
            d = np.abs(cur[: rows - a, : cols - b] - tmpl[a:, b:])
        score = np.sum(d) / (rows - a) * (cols - b)
        if score < best:
            best, oy, ox = score, y, x
    return oy, ox, best


def _frames(kitti_dir: Path, names: list[str]) -> list[np.ndarray]:
    return [cv2.imread(str(kitti_dir / "image_0_480x270" / n), cv2.IMREAD_GRAYSCALE) for n in names]


def test_preprocess_is_matlab_imresize(kitti_dir: Path) -> None:
    (img,) = _frames(kitti_dir, ["000040.png"])
    k64 = vtm.build_kernels(vtm.VisualTemplateParams(), img.shape)
    np.testing.assert_array_equal(vtm.preprocess(k64, img), imresize(img / 255.0, (27, 48)))
    k32 = vtm.build_kernels(vtm.VisualTemplateParams(**PORT), img.shape)
    port = imresize(np.float32(img / 255.0), (27, 48)).astype(np.float32)
    np.testing.assert_array_equal(vtm.preprocess(k32, img), port)
    cropped = vtm.build_kernels(vtm.VisualTemplateParams(crop_rows=(10, 200), crop_cols=(30, 400)), img.shape)
    np.testing.assert_array_equal(vtm.preprocess(cropped, img), imresize(img[10:200, 30:400] / 255.0, (27, 48)))
    # The default crop is the whole frame at any size, not NeuroSLAM's 270x480 corner of a larger one.
    big = cv2.resize(img, (640, 360), interpolation=cv2.INTER_LINEAR)
    whole = vtm.build_kernels(vtm.VisualTemplateParams(), big.shape)
    assert (whole.crop_rows, whole.crop_cols) == ((0, 360), (0, 640))
    np.testing.assert_array_equal(vtm.preprocess(whole, big), imresize(big / 255.0, (27, 48)))


@pytest.mark.parametrize(("patch_std", "ddof"), [("sample", 1), ("population", 0)])
def test_patch_normalisation_matches_the_per_patch_loop(kitti_dir: Path, patch_std: str, ddof: int) -> None:
    (img,) = _frames(kitti_dir, ["000100.png"])
    p = vtm.VisualTemplateParams(patch_std=patch_std)
    small = vtm.preprocess(vtm.build_kernels(p, img.shape), img)
    got = vtm.patch_normalise(p, small)
    want = _literal_normalise(small, ddof)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-18)
    assert 5e-3 < np.abs(got).max() < 2e-2  # spec: "the normalised values are small (about 1e-2)"


def test_flat_patches_normalise_to_zero() -> None:
    p = vtm.VisualTemplateParams()
    got = vtm.patch_normalise(p, np.full((27, 48), 0.5))
    # Interior patches are flat (MATLAB would divide 0 by 0); border patches see the zero padding.
    assert np.all(got[2:-2, 2:-2] == 0.0) and np.all(got[0] > 0.0) and np.isfinite(got).all()


def test_matching_equals_the_literal_comparison_bit_for_bit(kitti_dir: Path) -> None:
    imgs = _frames(kitti_dir, ["000000.png", "000003.png", "000060.png", "000061.png", "000159.png"])
    p = vtm.VisualTemplateParams()
    k = vtm.build_kernels(p, imgs[0].shape)
    norm = [vtm.patch_normalise(p, vtm.preprocess(k, im)) for im in imgs]
    cur, templates = norm[3], np.stack(norm * 30)  # 150 templates: more than one block of 64
    scores, index = vtm.match_templates(k, cur, templates)
    for t in range(templates.shape[0]):
        oy, ox, best = _literal_compare(cur, templates[t])
        assert scores[t] == best
        assert (k.shift_y[index[t]], k.shift_x[index[t]]) == (oy, ox)
    assert scores[3] == 0.0 and index[3] == 0
    # The screened search the step uses returns the same winner: the first of the 30 exact copies.
    assert vtm.best_match(k, cur, templates, *_screen_inputs(templates)) == (3, 0.0, 0)
    for probe in norm:
        scores, index = vtm.match_templates(k, probe, templates[5:])
        t = int(np.argmin(scores))
        assert vtm.best_match(k, probe, templates[5:], *_screen_inputs(templates[5:])) == (t, scores[t], index[t])
        # Every other template below a score is found too, with its exact score, lowest first.
        for below in (float(np.median(scores)), float(scores.max()) + 1.0, float(scores.min())):
            m = vtm.search_bank(k, probe, templates[5:], *_screen_inputs(templates[5:]), below=below)
            want = np.flatnonzero(scores < below)
            want = want[want != t]
            want = want[np.argsort(scores[want], kind="stable")]
            assert (m.row, m.score) == (t, scores[t])
            np.testing.assert_array_equal(m.below_rows, want)
            np.testing.assert_array_equal(m.below_scores, scores[want])


def _screen_inputs(templates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return templates.astype(np.float32), np.abs(templates).sum(axis=(1, 2))


def test_screening_resolves_differences_below_float32_resolution() -> None:
    rng = np.random.default_rng(3)
    cur = rng.normal(0.0, 0.01, (27, 48))
    # 200 templates whose scores differ by ~1e-12, far below what the float32 pass can resolve: every
    # one is a candidate and the exact pass must pick the true lowest, first index on ties.
    templates = np.repeat(cur[None], 200, axis=0) + 0.02
    bumps = rng.integers(0, 50, 200)
    templates[np.arange(200), 5, 7] += 1e-12 * bumps
    k = vtm.build_kernels(vtm.VisualTemplateParams(), (270, 480))
    scores, index = vtm.match_templates(k, cur, templates)
    want = int(np.argmin(scores))
    assert bumps[want] == bumps.min() and want == int(np.flatnonzero(bumps == bumps.min())[0])
    assert vtm.best_match(k, cur, templates, *_screen_inputs(templates)) == (want, scores[want], index[want])


@pytest.mark.parametrize("n", [1, 2, 8, 9, 70])
def test_exact_sums_are_the_literal_slices_bit_for_bit(n: int) -> None:
    # Up to 8 templates the exact pass gathers every overlap at once; more go shift by shift in blocks
    # of 64: both must be np.sum of the port's slice, bit for bit.
    rng = np.random.default_rng(n)
    cur, templates = rng.normal(0.0, 0.01, (27, 48)), rng.normal(0.0, 0.01, (n, 27, 48))
    k = vtm.build_kernels(vtm.VisualTemplateParams(), (270, 480))
    sums = vtm._window_sums(k, cur, templates)
    for t in range(n):
        for j, (dy, dx) in enumerate(zip(k.shift_y.tolist(), k.shift_x.tolist(), strict=True)):
            h, w = 27 - abs(dy), 48 - abs(dx)
            c, tm = (cur[dy:, dx:], templates[t, :h, :w]) if dy >= 0 else (cur[:h, :w], templates[t, -dy:, -dx:])
            assert sums[t, j] == np.sum(np.abs(c - tm))


def test_float32_screen_stays_within_its_rounding_bound() -> None:
    # The screen's sums (whole shifted views, less each template's |t| outside the overlap) must stay
    # within the bound search_bank brackets them by, or it could drop the true winner. Levels spanning
    # four decades, and a template that nearly equals the view (its sums near 0, cancellation at worst).
    rng = np.random.default_rng(11)
    cur = rng.normal(0.0, 0.01, (27, 48)) * 10.0 ** rng.uniform(-2, 2, (27, 48))
    templates = np.concatenate([cur[None] + 1e-9, rng.normal(0.0, 0.01, (40, 27, 48))])
    k = vtm.build_kernels(vtm.VisualTemplateParams(), (270, 480))
    t32 = templates.astype(np.float32)
    approx = vtm._screen_sums(k, cur, t32, vtm._outside_sums(k.outside_mask, t32))
    exact = vtm._window_sums(k, cur, templates)
    l1 = np.abs(templates).sum(axis=(1, 2))
    margin = 1.01 * (27 * 48 + 2) * 2.0**-24 * (np.abs(cur).sum() + l1)
    assert np.all(np.abs(approx - exact) <= margin[:, None])
    assert np.abs(approx - exact).max() > 0.0  # it is single precision: the bound is what makes it exact


def test_the_bank_keeps_each_templates_outside_sums_through_growth() -> None:
    k, s = _bank(capacity=1)
    for i in range(5):  # capacity 1 -> 8: the store is copied three times
        s, _ = vtm.step(k, s, textured(30 + i))
    t32 = s.store.templates32[: s.count]
    np.testing.assert_array_equal(s.store.outside[: s.count], vtm._outside_sums(k.outside_mask, t32))
    assert np.all(s.store.outside[: s.count, 0] == 0.0) and np.all(s.store.outside[: s.count, 1:] > 0.0)


@pytest.mark.parametrize(("dy", "dx"), [(0, 0), (2, 3), (3, 5), (-1, -4), (-3, -5)])
def test_matching_finds_a_known_shift(dy: int, dx: int) -> None:
    rng = np.random.default_rng(7)
    base = rng.normal(0.0, 0.01, (27 + 6, 48 + 10))
    tmpl = base[3 : 3 + 27, 5 : 5 + 48]
    cur = base[3 - dy : 30 - dy, 5 - dx : 53 - dx]  # cur[i + dy, j + dx] = tmpl[i, j]
    k = vtm.build_kernels(vtm.VisualTemplateParams(), (270, 480))
    scores, index = vtm.match_templates(k, cur, tmpl[None])
    assert scores[0] == 0.0 and (k.shift_y[index[0]], k.shift_x[index[0]]) == (dy, dx)


def test_score_keeps_the_precedence_quirk() -> None:
    # A constant difference c over the overlap scores c * (48 - dx)^2 (spec (b): not a mean).
    k = vtm.build_kernels(vtm.VisualTemplateParams(shift_x=0, shift_y=0), (270, 480))
    scores, _ = vtm.match_templates(k, np.full((27, 48), 0.25), np.zeros((1, 27, 48)))
    assert scores[0] == 0.25 * 48 * 48


# ---- the per-frame rule -----------------------------------------------------------------------------


def _bank(params: vtm.VisualTemplateParams | None = None, capacity: int = 64
          ) -> tuple[vtm.VtKernels, vtm.TemplateBank]:
    k = vtm.build_kernels(params or vtm.VisualTemplateParams(), (270, 480))
    return k, vtm.init_state(k, capacity)


def test_first_templates_decay_re_entry_and_injection() -> None:
    a, b = textured(1), textured(2)
    k, s = _bank()
    results = []
    for i, img in enumerate([a, a, a, a, a, a, b, b, a]):
        s, r = vtm.step(k, s, img, (i, 0, 0, 0, 0))
        results.append(r)
    # Four identical frames still create four templates (port NUM_VT < 4 from 0; MATLAB < 5 from 1).
    assert [r.template_id for r in results[:4]] == [1, 2, 3, 4] and all(r.created for r in results[:4])
    assert not any(r.inject for r in results[:4])
    # Frame 4 ties at score 0 with all four: the first wins. Its previous template was 4, so its
    # `first` flag clears and it injects at once; frame 5 re-matches it and injects again.
    r4, r5 = results[4], results[5]
    assert (r4.template_id, r4.created, r4.score, r4.inject, r4.decay) == (1, False, 0.0, True, 0.5)
    assert r4.energy == pytest.approx(ENERGY, rel=1e-15) and r4.cells == (0.0, 0.0, 0.0, 0.0, 0.0)
    assert (r5.template_id, r5.inject) == (1, True)
    # The other three copies fit as well: they are the alternates (none on a creation).
    assert (r4.alternates, r4.alternate_scores) == ((2, 3, 4), (0.0, 0.0, 0.0))
    assert all(r.alternates == () for r in results if r.created)
    # A new scene creates template 5 (storing frame 6's cells); matching it on the next frame does not
    # inject, because the previous template was itself.
    r6, r7 = results[6], results[7]
    assert r6.created and r6.template_id == 5 and r6.score > 3.4 and r6.cells[0] == 6.0 and not r6.inject
    assert (r7.template_id, r7.created, r7.inject, r7.energy) == (5, False, False, 0.0)
    assert r7.cells[0] == 6.0
    assert results[8].template_id == 1 and results[8].inject
    np.testing.assert_array_equal(s.decay, [0.5, 0.0, 0.0, 0.0, 0.0])
    assert s.count == 5 and s.prev_id == 1 and list(s.first) == [False, True, True, True, True]


def test_initial_decay_follows_matlab() -> None:
    # MATLAB decays only VT(NUM_VT), the newest template, on each unconditional creation, floored at 0.
    k, s = _bank(vtm.VisualTemplateParams(global_decay=0.2, active_decay=0.5))
    for i in range(4):
        s, _ = vtm.step(k, s, textured(i))
    np.testing.assert_allclose(s.decay, [0.3, 0.3, 0.3, 0.5])


def test_bank_grows_and_old_states_keep_their_templates() -> None:
    k, s = _bank(capacity=1)
    states = [s]
    for i in range(6):
        s, _ = vtm.step(k, s, textured(10 + i))
        states.append(s)
    assert s.count == 6 and s.store.templates.shape[0] >= 6
    before = states[3].templates.copy()
    # Branch from an older state: it appends without touching what the newer state stores.
    newest = s.templates.copy()
    branch, r = vtm.step(k, states[3], textured(99))
    np.testing.assert_array_equal(states[3].templates, before)
    np.testing.assert_array_equal(s.templates, newest)
    assert branch.count in (3, 4) and r.num_templates == branch.count


@pytest.mark.parametrize(("name", "value", "match"), [
    ("match_threshold", -1.0, "match_threshold must be >= 0"),
    ("match_threshold", 10.0, "match_threshold must be < 10"),
    ("global_decay", -0.5, "global_decay"),
    ("patch_std", "mad", "patch_std"),
    ("precision", "half", "precision"),
    ("shift_x", 48, "shift_x"),
    ("patch_size", (4, 5), "patch_size"),
    ("crop_rows", (10, 5), "crop_rows"),
])
def test_bad_parameters_are_named(name: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        vtm.VisualTemplateParams(**{name: value})


def test_config_errors_name_the_stage_and_field() -> None:
    with pytest.raises(config.ConfigError, match="stage vt: match_threshold must be >= 0"):
        config.build_params(VtStage.Params, "vt", {"match_threshold": "-3.4"})
    p = config.build_params(VtStage.Params, "vt", {"crop_cols": "0,400", "patch_std": "population"})
    assert p.crop_cols == (0, 400) and p.patch_std == "population"


# ---- the stage adapter ------------------------------------------------------------------------------


def _png(img: np.ndarray) -> CompressedImage:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return CompressedImage(data=buf.tobytes(), format="png")


def test_stage_stores_the_previous_frames_cells() -> None:
    stage = VtStage()
    ctx = stage.setup(VtStage.Params())
    state = stage.init(ctx)
    hdc = HdcState(yaw_cells=12.5, height_cells=3.0)
    gc = GcState(x_cells=1.0, y_cells=2.0, z_cells=35.5)
    state, out = stage.step(ctx, state, FrameInputs(0, 5, {"/camera/image": _png(textured(3))}, "vt"))
    first: VtMatch = out["/vt/match"]
    assert (first.template_id, first.created, first.gc_x_cells, first.hdc_yaw_cells) == (1, True, 0.0, 0.0)
    assert first.score == vtm.DUMMY_SCORE and first.best_template_id == 0 and first.timestamp == 5
    msgs = {"/camera/image": _png(textured(4)), "/hdcn/state": hdc, "/gcn/state": gc}
    state, out = stage.step(ctx, state, FrameInputs(1, 6, msgs, "vt"))
    m: VtMatch = out["/vt/match"]
    assert (m.template_id, m.gc_x_cells, m.gc_y_cells, m.gc_z_cells, m.hdc_yaw_cells, m.hdc_height_cells) == (
        2, 1.0, 2.0, 35.5, 12.5, 3.0)
    with pytest.raises(StageError, match="image at frame 2 is 240x135"):
        stage.step(ctx, state, FrameInputs(2, 7, {"/camera/image": _png(textured(5, (135, 240)))}, "vt"))


def test_undecodable_image_names_the_frame(tmp_path: Path) -> None:
    rec = tmp_path / "bad.mcap"
    with RecordingWriter(rec) as w:
        w.add_channel("/camera/image", CompressedImage)
        w.write("/camera/image", _png(textured(0)), 0, 1000)
        w.write("/camera/image", CompressedImage(timestamp=2000, data=b"not a png", format="png"), 1, 2000)
    params = config.build_params(VtStage.Params, "vt", {})
    with pytest.raises(StageError, match="stage vt: the png image at frame 1 cannot be decoded"):
        run_stages(Recording(rec), tmp_path / "out.mcap", [(VtStage, params)], command="test")


def test_crop_larger_than_the_image_is_a_stage_error() -> None:
    stage = VtStage()
    ctx = stage.setup(VtStage.Params(crop_rows=(0, 300)))
    with pytest.raises(StageError, match="stage vt at frame 0: crop_rows=.*exceeds the image height 270"):
        stage.step(ctx, stage.init(ctx), FrameInputs(0, 0, {"/camera/image": _png(textured(1))}, "vt"))


# ---- the view's yaw ---------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def _carpark() -> tuple[Any, Any]:
    """The carpark route, seed 2, and its renderer (the world's textures take a second or two to build)."""
    from pipeline.synth.sequence import make_sequence

    seq = make_sequence("carpark", seed=2)
    return seq, seq.renderer()


@pytest.mark.parametrize("turn_deg", [-1.0, 2.0, 3.5, 5.0, 7.0, 9.0])
def test_view_yaw_reads_a_rendered_turn_as_the_vo_does(turn_deg: float) -> None:
    """A carpark view (seed 2, frame 60) rendered again turned on the spot: the template made from the first
    matches the second with ``view_yaw`` the turn to within one column (1.8 degrees at 75 degrees over 48
    columns), of the same sign as the VO's yaw over the same two frames (counter-clockwise positive).
    Clockwise, NeuroSLAM's shift table pairs a negative column shift only with a negative row shift, so a
    view turned right by more than about 2 degrees is not matched at all (measured: a new template)."""
    from dataclasses import replace as moved

    from stages import scanline_vo as svo

    seq, ren = _carpark()
    pose = seq.pose(60)
    a = ren.render(pose, 0)
    b = ren.render(moved(pose, yaw=pose.yaw + math.radians(turn_deg)), 0)
    params = vtm.VisualTemplateParams(initial_templates=1).resolved({"vo": {"fov_deg": seq.camera.fov_deg}})
    kernels = vtm.build_kernels(params, a.shape)
    bank, first = vtm.step(kernels, vtm.init_state(kernels), a, (0.0,) * 5)
    _bank, second = vtm.step(kernels, bank, b, (0.0,) * 5)
    assert first.created and not second.created and second.template_id == first.template_id
    one_column = math.degrees(vtm.view_yaw(params, 1.0))
    assert one_column == pytest.approx(1.83, abs=0.01)
    assert abs(math.degrees(second.view_yaw) - turn_deg) <= one_column
    k = svo.build_kernels(svo.ScanlineVoParams(trans_source="profile"), a.shape)
    state, _r = svo.step(k, svo.init_state(k), a, 0)
    _state, r = svo.step(k, state, b, 1)
    assert math.copysign(1.0, r.yaw_rot_v_rad) == math.copysign(1.0, turn_deg)
    assert second.view_yaw == 0.0 or math.copysign(1.0, second.view_yaw) == math.copysign(1.0, turn_deg)


def test_fov_deg_is_the_vos_unless_the_crops_differ() -> None:
    p = vtm.VisualTemplateParams()
    assert p.fov_deg is None and p.resolved({}).fov_deg == 75.0
    assert p.resolved({"vo": {"fov_deg": 81.8, "yaw_cols": None}}).fov_deg == 81.8
    assert vtm.VisualTemplateParams(fov_deg=60.0).resolved({"vo": {"fov_deg": 81.8}}).fov_deg == 60.0
    with pytest.raises(ValueError, match="vo.yaw_cols .* and vt.crop_cols .* differ.*set vt.fov_deg"):
        vtm.VisualTemplateParams(crop_cols=(0, 400)).resolved({"vo": {"fov_deg": 81.8}})
    with pytest.raises(ValueError, match="fov_deg must be in"):
        vtm.VisualTemplateParams(fov_deg=180.0)


def test_a_run_records_the_fov_its_vo_was_run_with(kitti_rec: Path, tmp_path: Path) -> None:
    """``vt`` run over a VO recording takes ``fov_deg`` from the VO the recording was made with (kitti's
    81.8 here), records the number, and refuses a template crop the VO's field of view does not cover."""
    from stages.vo import VoStage

    vo_params = config.build_params(VoStage.Params, "vo", {"fov_deg": "81.8", "trans_source": "profile"})
    vo_rec = tmp_path / "vo.mcap"
    run_stages(Recording(kitti_rec), vo_rec, [(VoStage, vo_params)], command="test")
    out = tmp_path / "vt.mcap"
    run_stages(Recording(vo_rec), out, [(VtStage, VtStage.Params())], command="test")
    recorded = json.loads(provenance.stage_records(Recording(out).metadata)["vt"]["params"])
    assert recorded["fov_deg"] == 81.8
    matches = [m for m in _matches(out) if not m.created]
    kitti = vtm.VisualTemplateParams(fov_deg=81.8)
    assert matches and all(m.view_yaw_rad == vtm.view_yaw(kitti, m.shift_x_px) for m in matches)
    assert any(m.shift_x_px != 0 for m in matches)
    with pytest.raises(PipelineError, match="stage vt: fov_deg: vo.yaw_cols None and vt.crop_cols"):
        run_stages(Recording(vo_rec), tmp_path / "bad.mcap", [(VtStage, VtStage.Params(crop_cols=(0, 400)))],
                   command="test")
