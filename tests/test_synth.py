"""`pipeline synth`: routes, renderer geometry, ground truth files, determinism, and that NeuroSLAM's VO
and a visual-template-like match work on what it renders."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from pipeline import codec, config
from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.synth import Camera, Pose, Renderer, make_sequence, routes
from pipeline.synth import sequence as sq
from pipeline.synth.world import build_world
from pipeline.synth.writer import write_sequence

# The short carpark prefix used by the VO tests: four 90-degree turns, the return to the start at the
# same heading (frames ~255-282) and the first halt (frames 303-318).
SHORT = 330


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def short_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "carpark"
    write_sequence(make_sequence("carpark", SHORT, seed=1), out, command="test")
    return out


@pytest.fixture(scope="module")
def short_images(short_dir: Path) -> np.ndarray:
    names = sorted(short_dir.glob("frame_*.png"))
    return np.array([cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in names])


# --- routes ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sq.ROUTE_NAMES)
def test_route_closes_and_stays_within_the_vo_limits(name: str) -> None:
    spec = routes.ROUTES[name]
    full = routes.sample(spec)
    assert full.frames == full.lap_frames + spec.overlap_frames
    # NeuroSLAM's VO accepts at most 4.2 deg/frame (13 profile pixels): turns stay at 3.5.
    dyaw = np.degrees(np.abs(np.diff(full.yaw)))
    assert dyaw.max() <= spec.max_yaw_deg + 1e-9
    assert dyaw.max() > 3.4  # the sharp turns are there
    assert full.speed.max() <= spec.cruise + 1e-9
    # The lap is closed in 3-D and in heading: frame lap_frames drives past the start pose.
    lap = full.lap_frames
    start = np.array([full.x[0], full.y[0], full.z[0]])
    gap = np.linalg.norm(np.array([full.x[lap], full.y[lap], full.z[lap]]) - start)
    assert gap <= full.speed[lap - 1] + 1e-9
    assert abs(_wrap(full.yaw[lap] - full.yaw[0])) < math.radians(1.0)
    # The last frame is a same-heading revisit of the beginning.
    seq = make_sequence(name)
    last = sq.revisits(seq)[-1]
    assert last["frames"][1] == full.frames and last["revisits"][0] <= 5
    # Fewer frames are the route's first frames; more drive on round the closed route.
    short = routes.sample(spec, 40)
    np.testing.assert_array_equal(short.x, full.x[:40])
    longer = routes.sample(spec, full.frames + lap)
    assert longer.frames == full.frames + lap
    np.testing.assert_allclose(longer.z[lap:lap + 50], full.z[:50], atol=1e-6)
    assert np.all(np.abs(longer.x[lap:lap + 50] - full.x[:50]) < 0.5)


def test_carpark_has_two_floors_ramps_stops_and_loops() -> None:
    seq = make_sequence("carpark")
    r = seq.route
    (a, b, up), (c, d, down) = r.ramp_windows
    assert (up, down) == (1, -1)
    eye = r.spec.eye_height
    np.testing.assert_allclose(r.z[:a], eye)
    np.testing.assert_allclose(r.z[b:c], eye + 3.0)
    np.testing.assert_allclose(r.z[d:], eye)
    assert np.all(np.diff(r.z[a - 1:b + 1]) > 0) and np.all(np.diff(r.z[c - 1:d + 1]) < 0)
    # Deck 1 is above deck 0 in plan too: the same (x, y) is visited at both heights.
    on0 = np.flatnonzero(np.isclose(r.z, eye))
    on1 = np.flatnonzero(np.isclose(r.z, eye + 3.0))
    p0 = np.stack([r.x[on0], r.y[on0]], 1)
    p1 = np.stack([r.x[on1], r.y[on1]], 1)
    assert np.min(np.linalg.norm(p0[:, None] - p1[None], axis=2)) < 0.5
    # Halts: the camera is still for the stop frames.
    assert len(r.stop_windows) == 2
    for s0, s1 in r.stop_windows:
        assert s1 - s0 >= 10 and np.ptp(r.x[s0:s1 + 1]) == 0 and np.ptp(r.y[s0:s1 + 1]) == 0
    # Turns both ways, and a same-heading revisit on each deck.
    dyaw = np.diff(r.yaw)
    assert dyaw.max() > math.radians(3.4) and dyaw.min() < -math.radians(3.4)
    decks = {int(np.isclose(r.z[v["frames"][0]], eye + 3.0)) for v in sq.revisits(seq)}
    assert decks == {0, 1}
    # Views follow the camera: the decks and the two ramp corridors.
    assert set(np.unique(seq.views)) == {0, 1, 2, 3}


def test_cruise_drives_the_same_route_at_another_speed() -> None:
    base = make_sequence("carpark")
    slow = make_sequence("carpark", cruise=0.26)
    r0, r1 = base.route, slow.route
    # The same path (same lap length and shape), each straight at the new speed, arcs still yaw-limited.
    assert r1.lap_length == pytest.approx(r0.lap_length, rel=1e-6)
    assert r1.speed.max() == pytest.approx(0.26) and r0.speed.max() == pytest.approx(0.4)
    assert np.degrees(np.abs(np.diff(r1.yaw))).max() <= r1.spec.max_yaw_deg + 1e-9
    assert 1.1 < r1.lap_frames / r0.lap_frames < 0.4 / 0.26  # the arcs were already slower than 0.26
    # The overlap past the lap keeps its distance, so the sequence still ends by revisiting the start.
    assert sq.revisits(slow)[-1]["frames"][1] == r1.frames
    # The ramps move to later frames, and meta.json says where (the preset's key points no longer hold).
    kp0, kp1 = sq.key_points(base), sq.key_points(slow)
    assert len(kp1) == len(kp0) == 4 and all(b > a for a, b in zip(kp0, kp1))
    meta = sq.meta(slow, "", "")
    assert meta["vo"]["key_points"] == kp1 and meta["cruise_m_per_frame"] == 0.26
    assert make_sequence("carpark", cruise=0.4).route.frames == r0.frames
    with pytest.raises(ValueError, match="cruise must be a positive"):
        make_sequence("carpark", cruise=0.0)


# --- renderer geometry -----------------------------------------------------------------------------

def _hall_renderer() -> Renderer:
    return Renderer(build_world("figure8", 3), Camera(), seed=3, noise_sigma=0.0)


def test_rays_hit_walls_at_the_pinhole_depths() -> None:
    """Facing the west face (x = 24, y 7..11) of the east island from (18, 9): every column whose ray
    y = 9 - 6 u lies on the face is 6 m deep, and the hit runs along the face as the ray says."""
    ren = _hall_renderer()
    cam = ren.camera
    tw, seg, along, cos_inc = ren.columns(Pose(18.0, 9.0, 1.4, 0.0, 0.0, 0.0, 0))
    u = (np.arange(cam.width) - cam.cx) / cam.focal
    y_hit = 9.0 - 6.0 * u
    on = np.abs(y_hit - 9.0) < 1.9
    assert on.sum() > 100
    np.testing.assert_allclose(tw[on], 6.0, atol=1e-9)
    assert len(set(seg[on].tolist())) == 1
    # The face runs from (24, 11) to (24, 7) in the box's counter-clockwise order: along = 11 - y.
    np.testing.assert_allclose(along[on], 11.0 - y_hit[on], atol=1e-9)
    np.testing.assert_allclose(cos_inc[on], 1.0 / np.sqrt(1.0 + u[on] ** 2), atol=1e-9)


def _shift(a: np.ndarray, b: np.ndarray, axis: int, max_shift: int) -> int:
    """Integer shift s minimising mean |a[k + s] - b[k]| along ``axis`` (a moved by +s)."""
    n = a.shape[axis]
    best, arg = np.inf, 0
    for s in range(-max_shift, max_shift + 1):
        lo, hi = max(0, s), min(n, n + s)
        aa = np.take(a, range(lo, hi), axis=axis).astype(float)
        bb = np.take(b, range(lo - s, hi - s), axis=axis).astype(float)
        cost = np.abs(aa - bb).mean()
        if cost < best:
            best, arg = cost, s
    return arg


def test_yaw_and_height_move_the_image_as_the_pinhole_says() -> None:
    ren = _hall_renderer()
    f = ren.camera.focal
    pose = Pose(18.0, 9.0, 1.4, 0.0, 0.0, 0.0, 0)
    base = ren.render(pose)
    # Turning left by d moves content right by f * tan(d) pixels at the image centre (8 px here).
    d = math.atan(8.0 / f)
    turned = ren.render(Pose(18.0, 9.0, 1.4, d, 0.0, 0.0, 0))
    centre = slice(180, 300)
    assert _shift(turned[:, centre], base[:, centre], axis=1, max_shift=15) == 8
    # Rising by dz moves a wall t metres away down by f * dz / t pixels (6 m: 0.2 m -> 10.4 px).
    risen = ren.render(Pose(18.0, 9.0, 1.6, 0.0, 0.0, 0.0, 0))
    wall_rows, wall_cols = slice(70, 190), slice(200, 280)
    moved = _shift(risen[wall_rows, wall_cols], base[wall_rows, wall_cols], axis=0, max_shift=20)
    assert abs(moved - f * 0.2 / 6.0) <= 1.0


def test_images_have_horizontal_and_vertical_detail(short_images: np.ndarray) -> None:
    img = short_images.astype(np.float64)
    cols = img.sum(axis=1)
    cols /= cols.mean(axis=1, keepdims=True)
    rows = img.sum(axis=2)
    rows /= rows.mean(axis=1, keepdims=True)
    # Mean-normalised profiles, as the VO builds them: every frame has structure in both.
    assert cols.std(axis=1).min() > 0.01
    assert rows.std(axis=1).min() > 0.02
    # Camera noise: two frames at a halt differ, but only slightly.
    s0, _ = make_sequence("carpark", SHORT).route.stop_windows[0]
    diff = img[s0 + 2] - img[s0 + 3]
    assert 0.5 < diff.std() < 3.0


# --- files -----------------------------------------------------------------------------------------

def test_ground_truth_files_agree_and_load(tmp_path: Path) -> None:
    from pipeline.sources import groundtruth as gtio
    from pipeline.sources.timestamps import read_times

    seq = make_sequence("carpark")  # the whole route, ramps included (no rendering needed)
    (tmp_path / "tum.txt").write_text(sq.tum_text(seq))
    (tmp_path / "kitti.txt").write_text(sq.kitti_text(seq))
    (tmp_path / "times.txt").write_text("\n".join(sq.time_strings(seq)) + "\n")
    times, tum = gtio.read_tum(tmp_path / "tum.txt")
    kitti = gtio.read_kitti(tmp_path / "kitti.txt")
    stamps = read_times(tmp_path / "times.txt").times_ns
    assert len(tum) == len(kitti) == len(stamps) == seq.frames
    assert list(times) == stamps and stamps[1] == 100_000_000
    r = seq.route
    np.testing.assert_allclose(tum[:, :3], np.stack([r.x, r.y, r.z], 1), atol=1e-6)
    np.testing.assert_allclose(kitti[0], [0, 0, 0, 0, 0, 0, 1], atol=1e-12)

    def rot(q: np.ndarray) -> np.ndarray:
        x, y, z, w = q
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])

    # Both files hold the optical frame; KITTI's relative to frame 0's: map it back into the world.
    r_wo0 = rot(tum[0, 3:])
    for i in range(0, seq.frames, 37):
        np.testing.assert_allclose(tum[0, :3] + r_wo0 @ kitti[i, :3], tum[i, :3], atol=1e-6)
        r_wo = rot(tum[i, 3:])
        np.testing.assert_allclose(r_wo0 @ rot(kitti[i, 3:]), r_wo, atol=1e-6)
        # Optical z (forward) points along the heading, level; optical y (down) points down.
        heading = [math.cos(r.yaw[i]), math.sin(r.yaw[i]), 0.0]
        np.testing.assert_allclose(r_wo[:, 2], heading, atol=1e-6)
        np.testing.assert_allclose(r_wo[:, 1], [0.0, 0.0, -1.0], atol=1e-6)
        # As forward-left-up body axes (what /vo/pose uses) the orientation is the heading about +z.
        r_flu = r_wo @ sq.BODY_FROM_OPTICAL.T
        np.testing.assert_allclose(r_flu[:2, :2], [[heading[0], -heading[1]], [heading[1], heading[0]]], atol=1e-6)


def test_deterministic_for_a_seed_and_different_for_another(tmp_path: Path) -> None:
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        write_sequence(make_sequence("carpark", 24, seed=seed), tmp_path / name, command="test")
    a, b, c = (_files(tmp_path / n) for n in "abc")
    assert a == b
    assert set(a) == set(c)
    pngs = [k for k in a if k.endswith(".png")]
    assert len(pngs) == 24 and all(a[k] != c[k] for k in pngs)
    # The seed draws textures and noise, never the route: the ground truth is the same.
    for k in ("times.txt", "groundtruth_tum.txt", "groundtruth_kitti.txt"):
        assert a[k] == c[k]


def test_output_folder_rules(tmp_path: Path) -> None:
    seq = make_sequence("figure8", 3)
    out = tmp_path / "out"
    out.mkdir()
    write_sequence(seq, out)  # an empty folder is fine
    with pytest.raises(PipelineError, match="exists and is not empty; pass --force"):
        write_sequence(seq, out)
    (out / "stale.txt").write_text("old")
    write_sequence(make_sequence("figure8", 2), out, force=True)
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["frame_000000.png", "frame_000001.png", "times.txt", "groundtruth_tum.txt", "groundtruth_kitti.txt",
         "meta.json"])

    def boom(_n: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_sequence(seq, out, force=True, progress=boom)
    # An interrupted render leaves the old folder as it was and no partial folder behind.
    assert len(list(out.glob("frame_*.png"))) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_kitti_ground_truth_ingests_one_pose_per_image(tmp_path: Path) -> None:
    from pipeline.ingest import IngestOptions, ingest

    folder = tmp_path / "seq"
    write_sequence(make_sequence("figure8", 5), folder)
    res = ingest(folder, tmp_path / "rec.mcap", IngestOptions(fps=routes.FPS, gt=folder / "groundtruth_kitti.txt",
                                                              gt_format="kitti"))
    assert res.frames == res.gt_frames == 5


def test_cli(tmp_path: Path) -> None:
    import json

    from pipeline.cli import main

    out = tmp_path / "seq"
    res = CliRunner().invoke(main, ["synth", "--route", "figure8", "--frames", "4", "--seed", "2", "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "wrote" in res.output and "4 frames 480x270" in res.output
    meta = json.loads((out / "meta.json").read_text())
    assert meta["command"].startswith("pipeline") and meta["seed"] == 2 and meta["frames"] == 4
    res = CliRunner().invoke(main, ["synth", "--route", "figure8", "--frames", "4", "-o", str(out)])
    assert res.exit_code == 1 and "error:" in res.output and "--force" in res.output
    res = CliRunner().invoke(main, ["synth", "--frames", "0", "-o", str(tmp_path / "x")])
    assert res.exit_code == 1 and "frames must be at least 1" in res.output
    res = CliRunner().invoke(main, ["synth", "--route", "figure8", "--cruise", "-0.1", "-o", str(tmp_path / "y")])
    assert res.exit_code == 1 and "cruise must be a positive" in res.output
    res = CliRunner().invoke(main, ["synth", "--route", "figure8", "--frames", "3", "--cruise", "0.25", "-o",
                                    str(tmp_path / "z")])
    assert res.exit_code == 0 and json.loads((tmp_path / "z" / "meta.json").read_text())["cruise_m_per_frame"] == 0.25
    from pipeline.commands import synth as synth_command

    assert synth_command._ROUTES == sq.ROUTE_NAMES  # spelled out there so --help imports nothing
    # --help names each route's default length.
    text = CliRunner().invoke(main, ["synth", "--help"]).output
    for name in sq.ROUTE_NAMES:
        assert f"{name} {make_sequence(name).frames}" in " ".join(text.split())


@pytest.mark.parametrize("name", sq.ROUTE_NAMES)
def test_presets_match_the_default_routes(name: str) -> None:
    from stages.vo import VoStage

    seq = make_sequence(name)
    preset = config.load_preset(f"synth-{name}")
    params = config.build_params(VoStage.Params, "vo", preset["vo"])
    assert params.fov_deg == seq.camera.fov_deg == sq.meta(seq, "", "")["fov_deg"]
    assert list(params.key_points) == sq.key_points(seq)
    assert set(preset["ingest"]) <= {"gt_format", "fps", "every"} and preset["ingest"]["fps"] == routes.FPS
    assert f"({seq.frames} frames" in config.preset_description(f"synth-{name}")


# --- the VO and place recognition on rendered frames -----------------------------------------------

def test_ingest_and_vo_follow_the_ground_truth(short_dir: Path, tmp_path: Path) -> None:
    """Through the real ingest and runner: the VO's yaw increments follow the ground truth's, its total
    turn is right (so the field of view is), and its translation is in range and drops at the halt."""
    from pipeline.ingest import IngestOptions, ingest
    from pipeline.runner import run_stages
    from schemas import PoseInFrame, VoOdometry
    from stages.vo import VoStage

    rec_path = tmp_path / "rec.mcap"
    res = ingest(short_dir, rec_path, IngestOptions(times=short_dir / "times.txt",
                                                     gt=short_dir / "groundtruth_tum.txt", gt_format="tum"),
                 command="test")
    assert res.frames == res.gt_frames == SHORT and (res.width, res.height) == (480, 270)
    preset = config.load_preset("synth-carpark")
    params = config.build_params(VoStage.Params, "vo", preset["vo"])
    out = tmp_path / "vo.mcap"
    run_stages(Recording(rec_path), out, [(VoStage, params)], command="test")
    rec = Recording(out)
    odo = _read(rec, "/vo/odometry", VoOdometry)
    gt = _read(rec, "/groundtruth/pose", PoseInFrame)
    assert len(odo) == len(gt) == SHORT
    # The recorded ground truth is the TUM file's: optical axes, whose forward (z) gives the heading.
    q = np.array([[p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w]
                  for p in gt])
    x, y, z, w = q.T
    fwd_x, fwd_y = 2 * (x * z + y * w), 2 * (y * z - x * w)
    gt_yaw = np.unwrap(np.arctan2(fwd_y, fwd_x))
    np.testing.assert_allclose(gt_yaw, make_sequence("carpark", SHORT).route.yaw, atol=1e-6)
    vo_dyaw = np.array([o.yaw_rot_v_rad for o in odo])[1:]
    gt_dyaw = np.diff(gt_yaw)
    assert np.corrcoef(vo_dyaw, gt_dyaw)[0, 1] > 0.9
    assert abs(vo_dyaw.sum() / gt_dyaw.sum() - 1.0) < 0.15
    trans = np.array([o.trans_v for o in odo])
    accepted = np.array([o.trans_accepted for o in odo])
    assert accepted[1:].mean() > 0.9
    s0, s1 = make_sequence("carpark", SHORT).route.stop_windows[0]
    assert trans[s0 + 2:s1].mean() < 0.25 * trans[20:250].mean()


def _read(rec: Recording, topic: str, schema: type) -> list:
    dec = rec.decoder(topic)
    return [codec.from_proto(schema, dec(m.data)) for m in rec.messages([topic])]


def _template(img: np.ndarray) -> np.ndarray:
    """A NeuroSLAM-like visual template (neuroslam.md (b)): 27 x 48, 5 x 5 patch-normalised."""
    small = cv2.resize(img.astype(np.float64), (48, 27), interpolation=cv2.INTER_AREA)
    mean = cv2.blur(small, (5, 5))
    sd = np.sqrt(np.maximum(cv2.blur(small * small, (5, 5)) - mean * mean, 1e-9))
    return (small - mean) / sd


def test_places_are_distinct_and_revisits_look_alike(short_images: np.ndarray) -> None:
    seq = make_sequence("carpark", SHORT)
    r = seq.route
    (rev,) = sq.revisits(seq)
    j0, j1 = rev["frames"]
    tmpl = np.array([_template(im) for im in short_images])
    p = np.stack([r.x, r.y], 1)
    hits = 0
    for j in range(j0, j1):
        earlier = slice(0, j - 30)
        dist = np.abs(tmpl[earlier] - tmpl[j]).mean(axis=(1, 2))
        truth = int(np.argmin(np.linalg.norm(p[earlier] - p[j], axis=1)))
        hits += abs(int(np.argmin(dist)) - truth) <= 3
    # The returning frames recognise the place they left from (the last few, entering the turn,
    # see a different view than the first pass, which went straight on).
    assert hits >= 0.75 * (j1 - j0)


def test_twin_decks_look_alike() -> None:
    """carpark-twin: the same camera pose on deck 1 (3 m up) renders the same image as on deck 0, while
    the plain carpark's decks differ."""
    from pipeline.synth.render import Pose

    def view(name: str, z: float) -> np.ndarray:
        r = Renderer(build_world(name, 1), Camera(), seed=1, noise_sigma=0.0)
        return r.render(Pose(12.0, 5.0, z + 1.4, 0.0, z, 0.0, 0 if z == 0.0 else 1))

    a0, a1 = view("carpark-twin", 0.0), view("carpark-twin", 3.0)
    c0, c1 = view("carpark", 0.0), view("carpark", 3.0)
    assert np.abs(a0.astype(int) - a1.astype(int)).mean() < 1.0
    assert np.abs(c0.astype(int) - c1.astype(int)).mean() > 3.0  # low-contrast textures (contrast 0.3)
