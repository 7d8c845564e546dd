"""The ground translation (stages.ground_plane; vo.trans_source = "ground")."""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
import pytest

from pipeline import config
from stages import ground_plane as gp
from stages import scanline_vo as svo

W, H, FOV = 480, 270, 75.0
FOCAL = 0.5 * W / math.tan(math.radians(FOV) / 2)
CX, CY = 0.5 * (W - 1), 0.5 * (H - 1)


def _texture(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """A floor pattern, gray levels, of lateral and forward position in eye heights: sums of sines with
    incommensurate periods (0.13-0.9 eye heights), so no shift in the searched range aliases another."""
    out = 128.0 + 0.0 * x
    for k, (a, b, ph) in enumerate(((7.3, 2.1, 0.3), (11.9, -4.7, 1.1), (4.1, 9.7, 2.0), (17.3, 6.1, 0.7),
                                     (2.3, 13.1, 1.9), (8.9, 23.0, 0.2))):
        out = out + (18.0 - 2.0 * k) * np.sin(a * x + b * z + ph)
    return out


def _frame(travelled: float, grade: float = 0.0) -> np.ndarray:
    """What a level pinhole (480 x 270, 75 degrees) one eye height above the floor sees, ``travelled``
    eye heights along the texture's forward axis: each row below the centre meets a floor that lies
    ``1 - grade Z`` below the eye at forward distance Z (``grade`` > 0 climbs), so
    ``y - cy = f (1 - grade Z) / Z``. Above the floor's horizon, a flat gray."""
    y = (np.arange(H) - CY)[:, None] + 0.0 * np.arange(W)[None, :]
    x = (np.arange(W) - CX)[None, :] + 0.0 * y
    with np.errstate(divide="ignore", invalid="ignore"):
        z = FOCAL / (y + FOCAL * grade)
        lateral = x * z / FOCAL
    img = np.where((z > 0) & np.isfinite(z) & (y > 0), _texture(lateral, z + travelled), 100.0)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _run(frames: list[np.ndarray], yaws: list[float] | None = None, modes: list[int] | None = None,
         params: gp.GroundPlaneParams | None = None, profile: float = 0.5) -> list[gp.GroundStep]:
    k = gp.build_ground(params or gp.GroundPlaneParams(), (H, W), FOCAL)
    state, out = gp.init_ground(), []
    for i, img in enumerate(frames):
        state, step = gp.ground_step(k, state, img, (yaws or [0.0] * len(frames))[i],
                                     (modes or [0] * len(frames))[i], profile)
        out.append(step)
    return out


def test_a_level_step_reads_in_eye_heights_whatever_the_speed() -> None:
    for v in (0.05, 0.12, 0.3):
        steps = _run([_frame(v * i) for i in range(6)])
        assert steps[0].source == "first"
        got = np.array([s.step for s in steps[1:]])
        assert all(s.source == "floor" for s in steps[1:])
        np.testing.assert_allclose(got, v, rtol=0.02, atol=0.002)


def test_a_turn_is_taken_out_by_the_vos_yaw() -> None:
    # 0.15 eye heights per frame while turning 2 degrees per frame: the previous view, sampled turned by
    # the yaw, leaves the forward shift alone. Without the yaw the match is off.
    turn = math.radians(2.0)
    frames, yaw, pos = [], 0.0, np.zeros(2)
    for _ in range(5):
        frames.append(_frame_at(pos, yaw))
        yaw += turn
        pos = pos + 0.15 * np.array([-math.sin(yaw), math.cos(yaw)])  # forward is +z of the texture at yaw 0
    got = [s.step for s in _run(frames, [0.0] + [turn] * 4)[1:]]
    np.testing.assert_allclose(got, 0.15, rtol=0.03)
    wrong = [s.step for s in _run(frames)[1:]]
    assert max(abs(w - 0.15) for w in wrong) > 0.01


def _frame_at(pos: np.ndarray, yaw: float) -> np.ndarray:
    """``_frame`` on level floor from ``pos`` (texture coordinates, eye heights), the camera's axes
    (lateral, forward) turned ``yaw`` from the texture's: a point the camera sees at (X, Z) lies at
    ``pos + R(yaw) (X, Z)``. So the previous frame sees this frame's (X, Z) at ``R(dyaw) (X, Z + v)``
    after a step v along the new heading, the module's convention."""
    y = (np.arange(H) - CY)[:, None] + 0.0 * np.arange(W)[None, :]
    x = (np.arange(W) - CX)[None, :] + 0.0 * y
    with np.errstate(divide="ignore", invalid="ignore"):
        z = FOCAL / y
        lateral = x * z / FOCAL
    c, s = math.cos(yaw), math.sin(yaw)
    tx = pos[0] + c * lateral - s * z
    tz = pos[1] + s * lateral + c * z
    img = np.where((y > 0) & np.isfinite(z), _texture(tx, tz), 100.0)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def test_a_ramp_seen_by_a_level_camera_reads_its_grade_and_step() -> None:
    # A 13 % ramp, 0.2 eye heights per frame: the flat view reads the nearest block's shift about 1.7 x
    # long (1 + s zeta)^2; in a ramp mode the grade is fitted and taken out, and the rise is the step
    # times the grade. The run starts on the ramp, so the grade under the camera is the first fits'.
    v, s = 0.2, 0.13
    frames = [_frame(v * i, grade=s) for i in range(8)]
    flat = _run(frames)[1:]
    assert np.median([f.step for f in flat]) > 1.4 * v
    ramp = _run(frames, modes=[1] * 8)[1:]
    assert all(r.source == "ramp" for r in ramp)
    assert np.median([r.grade for r in ramp]) == pytest.approx(s, abs=0.02)
    np.testing.assert_allclose([r.step for r in ramp], v, rtol=0.08)
    np.testing.assert_allclose([r.rise for r in ramp], v * s, rtol=0.2)
    down = _run([_frame(v * i, grade=-s) for i in range(8)], modes=[2] * 8)[1:]
    assert np.median([r.grade for r in down]) == pytest.approx(-s, abs=0.02)
    np.testing.assert_allclose([r.step for r in down], v, rtol=0.08)
    np.testing.assert_allclose([r.rise for r in down], -v * s, rtol=0.2)
    # On level floor nothing rises, whatever the fits read.
    assert all(f.rise == 0.0 and f.grade == 0.0 for f in flat)


def test_a_jump_is_not_believed_until_it_lasts() -> None:
    # Steps of 0.1, then the view jumps by 0.35 a frame (as a wall ahead makes it): NeuroSLAM's
    # translation (0.5 map units here, while the believed 0.1 steps came with 0.5 too) converted by
    # their ratio stands in, for jump_frames frames; then the new speed is believed.
    pos = [0.1 * i for i in range(6)] + [0.5 + 0.35 * i for i in range(1, 9)]
    p = gp.GroundPlaneParams(jump_frames=3)
    steps = _run([_frame(t) for t in pos], params=p)
    sources = [s.source for s in steps]
    assert sources[:6] == ["first"] + ["floor"] * 5
    assert sources[6:9] == ["profile"] * 3 and sources[9] == "floor"
    np.testing.assert_allclose([s.step for s in steps[6:9]], 0.1, rtol=0.03)
    np.testing.assert_allclose([s.step for s in steps[9:]], 0.35, rtol=0.03)


def test_a_floor_without_texture_falls_back_to_neuroslams_translation() -> None:
    # A plain floor under sensor noise: every shift scores alike, so no step is believed, and NeuroSLAM's
    # translation (0.5 map units) stands in as its own units (over scale) while no floor has been.
    rng = np.random.default_rng(3)
    plain = [np.clip(120.0 + rng.normal(0.0, 1.0, (H, W)), 0, 255).astype(np.uint8) for _ in range(5)]
    steps = _run(plain)
    assert [s.source for s in steps[1:]] == ["profile"] * 4
    np.testing.assert_allclose([s.step for s in steps[1:]], 0.5 / gp.GroundPlaneParams().scale)
    # Textured frames before it set the conversion: believed 0.1 steps with 0.5 of NeuroSLAM's each.
    steps = _run([_frame(0.1 * i) for i in range(4)] + plain[:2])
    assert [s.source for s in steps[4:]] == ["profile"] * 2
    np.testing.assert_allclose([s.step for s in steps[4:]], 0.1, rtol=0.03)


def test_the_vo_outputs_the_ground_step_times_its_scale() -> None:
    frames = [_frame(0.1 * i) for i in range(5)]
    p = svo.ScanlineVoParams(trans_source="ground", ground=gp.GroundPlaneParams(scale=1.6))
    k = svo.build_kernels(p, (H, W))
    state, out = svo.init_state(k), []
    for i, img in enumerate(frames):
        state, r = svo.step(k, state, img, i)
        out.append(r)
    assert out[0].trans_v == p.init_trans_v
    np.testing.assert_allclose([r.trans_v for r in out[1:]], 0.16, rtol=0.03)
    assert all(r.trans_accepted for r in out[1:])
    # The profile's own memory is untouched: it holds NeuroSLAM's translation, not the ground's.
    assert state.prev_trans_v != out[-1].trans_v
    # Same frames, same parameters: the same bits.
    state2 = svo.init_state(k)
    again = []
    for i, img in enumerate(frames):
        state2, r = svo.step(k, state2, img, i)
        again.append(r.trans_v)
    assert again == [r.trans_v for r in out]


def test_ground_parameters_are_checked() -> None:
    with pytest.raises(ValueError, match="ground.ahead must have near < far"):
        gp.GroundPlaneParams(ahead=(3.0, 2.5))
    with pytest.raises(ValueError, match="ground.level_blocks must be <= ground.blocks"):
        gp.GroundPlaneParams(blocks=2, level_blocks=3)
    with pytest.raises(ValueError, match="ground.cell must be > 0"):
        gp.GroundPlaneParams(cell=0.0)
    with pytest.raises(ValueError, match="bottom row of a 480x270 frame .* looks 2.325 ahead"):
        gp.build_ground(gp.GroundPlaneParams(ahead=(2.0, 3.0)), (H, W), FOCAL)
    with pytest.raises(ValueError, match="trans_band and trans_source='ground'"):
        svo.ScanlineVoParams(trans_source="ground", trans_band=(0.25, 0.75))
    with pytest.raises(ValueError, match="trans_source must be one of"):
        svo.ScanlineVoParams(trans_source="floor")
    with pytest.raises(ValueError, match="height_source must be one of"):
        svo.ScanlineVoParams(height_source="ground")
    with pytest.raises(ValueError, match="height_source='floor' needs the floor's translation"):
        svo.ScanlineVoParams(trans_source="profile", height_source="floor")
    with pytest.raises(ValueError, match="ground.grade_lag must be >= 0"):
        gp.GroundPlaneParams(grade_lag=-0.1)
    with pytest.raises(ValueError, match="ground.view_frames"):
        gp.GroundPlaneParams(view_frames=0)
    with pytest.raises(ValueError, match="ground.max_grade must be > 0"):
        gp.GroundPlaneParams(max_grade=0.0)
    # From a config: --set vo.trans_source=ground --set vo.ground.scale=1.5
    p = config.build_params(svo.ScanlineVoParams, "vo", {"trans_source": "ground", "ground.scale": "1.5"})
    assert p.ground.scale == 1.5 and p.ground.blocks == 4 and gp.GroundPlaneParams().scale == 2.0
    with pytest.raises(config.ConfigError, match="stage vo.ground: ground.max_step must be > 0"):
        config.build_params(svo.ScanlineVoParams, "vo", {"ground.max_step": "0"})


@functools.lru_cache(maxsize=1)
def _carpark() -> tuple[Any, Any]:
    """The carpark route, seed 2, and its renderer (the world's textures take a few seconds to build)."""
    from pipeline.synth.sequence import make_sequence

    seq = make_sequence("carpark", seed=2)
    return seq, seq.renderer()


def _rendered_steps(frames: range, key_points: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The carpark route (seed 2) rendered over ``frames``: the ground VO's steps (eye heights), NeuroSLAM's
    translation (its map units) and the true steps in eye heights (1.4 m), per frame after the first."""
    seq, ren = _carpark()
    p = svo.ScanlineVoParams(trans_source="ground", key_points=key_points)
    k = svo.build_kernels(p, (seq.camera.height, seq.camera.width))
    state, ground, profile = svo.init_state(k), [], []
    for i in frames:
        state, r = svo.step(k, state, ren.render(seq.pose(i), int(seq.noise_index[i])), i)
        ground.append(r.trans_v / p.ground.scale)
        profile.append(state.prev_trans_v)
    r = seq.route
    truth = np.hypot(np.diff(r.x[frames.start:frames.stop]), np.diff(r.y[frames.start:frames.stop])) / 1.4
    return np.array(ground[1:]), np.array(profile[1:]), truth


def test_a_rendered_carpark_deck_reads_steady_in_eye_heights() -> None:
    # Frames 50-110 of the carpark: a straight, a turn, a straight (0.18-0.4 m per frame). The ground
    # steps follow the truth to a few per cent (median deviation 1.6 %); NeuroSLAM's, scaled to the same
    # total, 34 %.
    ground, profile, truth = _rendered_steps(range(50, 111), ())
    moving = truth > 0.02
    ratio = ground[moving] / truth[moving]
    assert abs(np.median(ratio) - 1.0) < 0.02
    assert np.mean(np.abs(ratio - 1.0) < 0.06) > 0.9
    assert abs(ground.sum() / truth.sum() - 1.0) < 0.03
    neuro = profile[moving] * truth.sum() / profile.sum() / truth[moving]
    assert np.percentile(np.abs(neuro - 1.0), 50) > 3 * np.percentile(np.abs(ratio - 1.0), 50)


def test_a_rendered_ramp_reads_nearer_its_length_with_the_grade() -> None:
    # The climb (frames 381-480 are the preset's ramp mode), the VO started on it: the flat view reads a
    # level camera's ramp about twice as long (measured 1.93 x); with the grade fitted, 1.14 x.
    frames = range(400, 461)
    with_grade, _p, truth = _rendered_steps(frames, (381, 480, 1141, 1240))
    flat, _p, _t = _rendered_steps(frames, ())
    assert flat.sum() / truth.sum() > 1.8
    assert abs(with_grade.sum() / truth.sum() - 1.0) < 0.2


def _rendered_rise(frames: range, key_points: tuple[int, ...], source: str) -> tuple[float, float]:
    """(the VO's height change summed over ``frames`` in eye heights, the truth's) on the carpark route
    (seed 2), the VO started 40 frames before so that the floor's fits behind the camera exist."""
    seq, ren = _carpark()
    p = svo.ScanlineVoParams(key_points=key_points, height_source=source)
    k = svo.build_kernels(p, (seq.camera.height, seq.camera.width))
    state, rise = svo.init_state(k), 0.0
    for i in range(frames.start - 40, frames.stop):
        state, r = svo.step(k, state, ren.render(seq.pose(i), int(seq.noise_index[i])), i)
        rise += r.height_v / p.ground.scale if i in frames else 0.0
    return rise, float(seq.route.z[frames.stop - 1] - seq.route.z[frames.start - 1]) / 1.4


def test_a_rendered_climb_and_descent_rise_as_far_in_the_floors_units() -> None:
    # The carpark's ramp windows (3 m, 2.14 eye heights each way). The floor's rise: climb 0.90 x, descent
    # 1.05 x (over 31 route, seed and speed cases 0.88-1.02 x and 0.94-1.37 x). NeuroSLAM's row profile
    # reads 0.97 x and 0.53 x here, its gain following the texture, so it comes back to the first deck
    # 0.9 eye heights (1.3 m) above it; the floor, 0.33 below.
    kp = (381, 480, 1141, 1240)
    up, up_true = _rendered_rise(range(381, 480), kp, "floor")
    down, down_true = _rendered_rise(range(1141, 1240), kp, "floor")
    assert up_true == pytest.approx(3.0 / 1.4, rel=0.01) and down_true == pytest.approx(-3.0 / 1.4, rel=0.01)
    assert 0.85 < up / up_true < 1.05 and 0.9 < down / down_true < 1.15
    assert abs(up + down) < 0.2 * up_true  # back on the first deck within 0.6 m
    p_up, _t = _rendered_rise(range(381, 480), kp, "profile")
    p_down, _t = _rendered_rise(range(1141, 1240), kp, "profile")
    assert abs(p_up + p_down) > 2 * abs(up + down)


def test_without_ramp_modes_no_grade_is_fitted_and_the_steps_are_the_same() -> None:
    # A VO without key_points never enters a ramp mode, so its kernels skip the per-frame grade fit; the
    # level steps must not change for it.
    assert svo.build_kernels(svo.ScanlineVoParams(), (H, W)).ground.ramps is False
    assert svo.build_kernels(svo.ScanlineVoParams(key_points=(1, 3, 5, 7)), (H, W)).ground.ramps is True
    frames = [_frame(0.1 * i, grade=0.05 * (i > 3)) for i in range(8)]
    out = {}
    for ramps in (True, False):
        k = gp.build_ground(gp.GroundPlaneParams(), (H, W), FOCAL, ramps=ramps)
        state, steps = gp.init_ground(), []
        for img in frames:
            state, s = gp.ground_step(k, state, img, 0.0, 0, 0.5)
            steps.append((s.step, s.source))
        out[ramps] = (steps, state.fits)
    assert out[True][0] == out[False][0]
    assert len(out[True][1]) == len(frames) - 1 and out[False][1] == ()
