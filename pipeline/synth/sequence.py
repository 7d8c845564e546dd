"""A synthetic sequence: a route through a world seen by a camera, its ground truth and its record.

Ground-truth conventions (also written into ``meta.json``):

- world frame: x east, y north, z up, metres; the route starts on deck 0 (floor at z = 0);
- TUM (``t x y z qx qy qz qw``): the camera position in the world and the orientation of its
  *optical* frame (x right, y down, z forward), as TUM RGB-D's ``groundtruth.txt`` gives it (and as
  ``pipeline eval`` reads TUM ground truth by default: it re-expresses optical axes as the
  forward-left-up body of ``/vo/pose``, whose yaw is then the route's heading);
- KITTI (12 numbers, row-major 3x4): camera-to-world of the optical frame relative to the first
  frame's optical frame, so the first pose is the identity, as in KITTI's ``poses.txt``.

Pure numpy; ``pipeline.synth.writer`` does the file I/O.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator

import numpy as np

from pipeline.synth import routes
from pipeline.synth.render import Camera, Pose, Renderer
from pipeline.synth.world import Layout, World, build_world, layout

SYNTH_VERSION = 1
"""Bumped whenever a change alters the bytes of a rendered sequence (geometry, textures, noise)."""

ROUTE_NAMES: tuple[str, ...] = tuple(routes.ROUTES)

NOISE_SIGMA = 1.0
"""Standard deviation of the sensor noise added to every pixel, gray levels."""

NOISE_FRAMES = 16
"""Noise patterns drawn per sequence; consecutive frames never reuse one."""

# Optical axes (x right, y down, z forward) in the body frame (x forward, y left, z up): columns.
BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_Q_BODY_FROM_OPTICAL = (-0.5, 0.5, -0.5, 0.5)  # (x, y, z, w) of BODY_FROM_OPTICAL

# A revisit: within this distance and heading of a pose driven at least this far earlier.
REVISIT_RADIUS_M = 1.0
REVISIT_HEADING_DEG = 15.0
REVISIT_MIN_GAP_M = 20.0


class Sequence:
    """Everything about one synthetic sequence except its files. The textured world is built on
    first use (ground truth and the record need only the route and the layout)."""

    def __init__(self, route: routes.RouteSamples, layout: Layout, camera: Camera, seed: int) -> None:
        self.route = route
        self.layout = layout
        self.camera = camera
        self.seed = seed
        self.views = layout.views_at(route.x, route.y, route.floor_z)
        """View (visible wall set) of each frame."""
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x4015E]))
        steps = rng.integers(1, NOISE_FRAMES, size=route.frames)
        steps[0] = 0
        self.noise_index = np.cumsum(steps) % NOISE_FRAMES
        """Noise pattern of each frame (never the previous frame's)."""

    @property
    def frames(self) -> int:
        return self.route.frames

    @functools.cached_property
    def world(self) -> World:
        return build_world(self.layout.name, self.seed)

    def pose(self, i: int) -> Pose:
        r = self.route
        return Pose(float(r.x[i]), float(r.y[i]), float(r.z[i]), float(r.yaw[i]), float(r.floor_z[i]),
                    float(r.slope[i]), int(self.views[i]))

    def renderer(self) -> Renderer:
        return Renderer(self.world, self.camera, self.seed, noise_sigma=NOISE_SIGMA, noise_frames=NOISE_FRAMES)

    def images(self, renderer: Renderer | None = None) -> Iterator[np.ndarray]:
        """Every frame in order, rendered on demand (8-bit grayscale, height x width)."""
        ren = renderer or self.renderer()
        for i in range(self.frames):
            yield ren.render(self.pose(i), int(self.noise_index[i]))


def make_sequence(route: str, frames: int | None = None, seed: int = 1, camera: Camera | None = None,
                  cruise: float | None = None) -> Sequence:
    """The sequence ``route`` (see ``ROUTE_NAMES``): ``frames`` frames (default: the route's own
    length, one lap plus its overlap; fewer is the route's first frames, more drives on round the
    closed route), textures and noise from ``seed``. The route itself never depends on the seed,
    so the ramp frames a preset names hold for every seed. ``cruise`` (metres per frame on the
    straights; default the route's own) drives the same route at another speed
    (``routes.at_cruise``): its ramp frames then differ from the preset's."""
    if route not in routes.ROUTES:
        raise ValueError(f"unknown route {route!r} (routes: {', '.join(ROUTE_NAMES)})")
    if frames is not None and frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    spec = routes.ROUTES[route] if cruise is None else routes.at_cruise(routes.ROUTES[route], cruise)
    return Sequence(routes.sample(spec, frames), layout(route), camera or Camera(), seed)


# --- ground truth -------------------------------------------------------------------------------

def time_strings(seq: Sequence) -> list[str]:
    """Frame times, seconds with 6 decimals, as exact decimal text (times.txt and the TUM file share them)."""
    return [f"{i / routes.FPS:.6f}" for i in range(seq.frames)]


def optical_quaternions(yaw: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of the optical frame's orientation in the world for headings ``yaw``: the heading
    about +z composed with the fixed body-from-optical rotation, with w >= 0 (one sign per rotation)."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    # Hamilton product (0, 0, sin h, cos h) * q_bo, expanded (q_bo is constant).
    bx, by, bz, bw = _Q_BODY_FROM_OPTICAL
    s, c = np.sin(half), np.cos(half)
    q = np.stack([c * bx - s * by, c * by + s * bx, c * bz + s * bw, c * bw - s * bz], axis=1)
    return np.where(q[:, 3:4] < 0, -q, q)


def optical_to_world(seq: Sequence) -> np.ndarray:
    """(N, 4, 4) camera-to-world transforms of the optical frame in the z-up world."""
    r = seq.route
    c, s = np.cos(r.yaw), np.sin(r.yaw)
    rz = np.zeros((r.frames, 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    t = np.tile(np.eye(4), (r.frames, 1, 1))
    t[:, :3, :3] = rz @ BODY_FROM_OPTICAL
    t[:, :3, 3] = np.stack([r.x, r.y, r.z], axis=1)
    return t


def tum_text(seq: Sequence) -> str:
    r = seq.route
    q = optical_quaternions(r.yaw)
    lines = ["# pipeline synth ground truth: t x y z qx qy qz qw (world x east, y north, z up; "
             "camera optical frame x right, y down, z forward)"]
    for i, t in enumerate(time_strings(seq)):
        lines.append(f"{t} {r.x[i]:.6f} {r.y[i]:.6f} {r.z[i]:.6f} "
                     f"{q[i, 0]:.9f} {q[i, 1]:.9f} {q[i, 2]:.9f} {q[i, 3]:.9f}")
    return "\n".join(lines) + "\n"


def kitti_text(seq: Sequence) -> str:
    t = optical_to_world(seq)
    rel = np.linalg.inv(t[0]) @ t
    rel[np.abs(rel) < 1e-12] = 0.0  # no "-0.000000000e+00"
    return "".join(" ".join(f"{v:.9e}" for v in m[:3].ravel()) + "\n" for m in rel)


# --- the record ---------------------------------------------------------------------------------

def revisits(seq: Sequence) -> list[dict[str, list[int]]]:
    """Stretches of frames that pass an earlier pose again at about the same heading.

    Frame j revisits frame i when they are within ``REVISIT_RADIUS_M`` (3-D) and
    ``REVISIT_HEADING_DEG``, and at least ``REVISIT_MIN_GAP_M`` was driven in between; consecutive
    revisiting frames form one stretch, reported with the range of earlier frames they match.
    """
    r = seq.route
    p = np.stack([r.x, r.y, r.z], axis=1)
    travelled = np.concatenate(([0.0], np.cumsum(r.speed[:-1])))
    match = np.full(r.frames, -1, dtype=np.int64)
    block = 512
    cos_tol = math.cos(math.radians(REVISIT_HEADING_DEG))
    for j0 in range(0, r.frames, block):
        j = np.arange(j0, min(j0 + block, r.frames))
        d = np.linalg.norm(p[j, None, :] - p[None, :, :], axis=2)
        ok = (d < REVISIT_RADIUS_M) & (np.cos(r.yaw[j, None] - r.yaw[None, :]) > cos_tol)
        ok &= (travelled[j, None] - travelled[None, :]) > REVISIT_MIN_GAP_M
        # The earliest pass matches (a place passed three times names its first visit).
        first = np.argmax(ok, axis=1)
        match[j] = np.where(ok[np.arange(j.size), first], first, -1)
    out: list[dict[str, list[int]]] = []
    hit = np.flatnonzero(match >= 0)
    if hit.size:
        # A stretch ends where the frames stop being consecutive or the matched frames jump.
        jump = (np.diff(hit) > 1) | (np.abs(np.diff(match[hit]) - 1) > 5)
        starts = np.concatenate(([0], np.flatnonzero(jump) + 1))
        ends = np.concatenate((np.flatnonzero(jump), [hit.size - 1]))
        for a, b in zip(starts, ends):
            m = match[hit[a]:hit[b] + 1]
            out.append({"frames": [int(hit[a]), int(hit[b]) + 1], "revisits": [int(m.min()), int(m.max()) + 1]})
    return out


def key_points(seq: Sequence) -> list[int]:
    """NeuroSLAM's ``KEY_POINT_SET`` for this sequence (``vo.key_points``): the first climb window and
    the first descent window, 0-based half-open frame ranges; [] without ramps, [a, b, b, b] when
    there is a climb and no descent (the VO needs four entries for a climb-only schedule, or uses
    its MATLAB two-entry variant, which also forces the translation)."""
    climb = [(a, b) for a, b, sgn in seq.route.ramp_windows if sgn > 0]
    down = [(a, b) for a, b, sgn in seq.route.ramp_windows if sgn < 0]
    if not climb and not down:
        return []
    if climb and down and climb[0][0] <= down[0][0]:
        return [climb[0][0], climb[0][1], down[0][0], down[0][1]]
    if climb:
        a, b = climb[0]
        return [a, b, b, b]
    a, b = down[0]
    return [a, a, a, b]


def _place_runs(seq: Sequence) -> list[dict[str, object]]:
    """Where each stretch of frames is: a deck, or a ramp up or down."""
    r = seq.route
    floors = np.asarray(seq.layout.floors)
    deck = np.argmin(np.abs(r.floor_z[:, None] - floors[None, :]), axis=1)
    label = [f"deck{d}" for d in deck]
    for a, b, sgn in r.ramp_windows:
        for i in range(a, b):
            label[i] = "ramp_up" if sgn > 0 else "ramp_down"
    out: list[dict[str, object]] = []
    start = 0
    for i in range(1, r.frames + 1):
        if i == r.frames or label[i] != label[start]:
            out.append({"frames": [start, i], "where": label[start]})
            start = i
    return out


def meta(seq: Sequence, command: str, image_names: str) -> dict[str, object]:
    """The ``meta.json`` record (deterministic: no clock times or host names)."""
    from pipeline.provenance import package_version

    r = seq.route
    cam = seq.camera
    kp = key_points(seq)
    step = r.speed[:-1] if r.frames > 1 else np.zeros(0)
    return {
        "format": "pipeline-synth",
        "synth_version": SYNTH_VERSION,
        "package_version": package_version(),
        "command": command,
        "route": r.spec.name,
        "description": r.spec.description,
        "seed": seq.seed,
        "frames": r.frames,
        "route_frames": r.lap_frames + r.spec.overlap_frames,
        "lap_frames": r.lap_frames,
        "lap_length_m": round(r.lap_length, 3),
        "length_m": round(float(step.sum()), 3),
        "fps": routes.FPS,
        "width": cam.width,
        "height": cam.height,
        "fov_deg": cam.fov_deg,
        "focal_px": round(cam.focal, 6),
        "principal_point_px": [cam.cx, cam.cy],
        "image_format": "png, 8-bit grayscale",
        "noise_sigma": NOISE_SIGMA,
        "eye_height_m": r.spec.eye_height,
        "ceiling_m": seq.layout.ceiling,
        "floors_z_m": list(seq.layout.floors),
        "height_range_m": [round(float(r.z.min()), 6), round(float(r.z.max()), 6)],
        "cruise_m_per_frame": r.spec.cruise,
        "speed_m_per_frame": {"max": round(float(step.max()), 6) if step.size else 0.0,
                              "mean": round(float(step.mean()), 6) if step.size else 0.0},
        "max_yaw_deg_per_frame": round(float(np.degrees(np.abs(np.diff(r.yaw))).max()), 6) if r.frames > 1
        else 0.0,
        "ramps": [{"frames": [a, b], "direction": "up" if sgn > 0 else "down",
                   "height_m": [round(float(r.z[a]), 6), round(float(r.z[b - 1]), 6)]}
                  for a, b, sgn in r.ramp_windows],
        "stops": [{"frames": [a, b]} for a, b in r.stop_windows],
        "places": _place_runs(seq),
        "revisits": revisits(seq),
        "vo": {"fov_deg": cam.fov_deg, "key_points": kp},
        "files": {"images": image_names, "times": "times.txt", "groundtruth_tum": "groundtruth_tum.txt",
                  "groundtruth_kitti": "groundtruth_kitti.txt"},
        "conventions": {
            "world": "x east, y north, z up, metres; heading counter-clockwise from +x",
            "groundtruth_tum": "t x y z qx qy qz qw: camera position and optical frame (x right, y down, "
                               "z forward) orientation in the world, as TUM RGB-D",
            "groundtruth_kitti": "3x4 row-major camera-to-world of the optical frame (x right, y down, "
                                 "z forward) relative to frame 0's optical frame",
            "times": "seconds, one line per frame",
        },
    }
