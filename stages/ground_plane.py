"""Translation from the floor's motion below the horizon (``vo.trans_source = "ground"``): pure maths.

Why. NeuroSLAM's translation is a gain times how much the column profile changes between frames (spec
(a), "Translation"). How much it changes per metre depends on how near the scene is, so its units per
metre move with the place: on our synthetic routes 0.66 on a carpark deck's straights, 1.2 in its turns,
1.4-1.8 in a 3 m corridor, and 17 % apart between two decks of one carpark. The experience map cannot
undo that along a stretch driven once (``pipeline eval --oracle``: on the failing carpark and corridor
runs the level straights' lengths are what is left). The floor is the one surface whose distance is
known from the camera alone, and measuring the step from it gives the same units everywhere: eye
heights.

Geometry. A pinhole with square pixels, principal point at the image centre, focal length ``f``
pixels (the VO's ``fov_deg`` over its yaw columns: ``f = width / (2 tan(fov / 2))``), level (no pitch or
roll), ``h`` above a flat floor. The image row ``y`` pixels below the centre sees the floor at forward
distance ``Z = f h / y`` and the column ``x`` pixels right of it at lateral ``X = x Z / f``. Sampling the
image on a grid of ``(X, Z)`` in units of ``h`` (a top view of the floor) turns a forward step ``v``
into a shift of the top view by ``v / h`` along ``Z``, whatever the floor's texture or the depth of the
rest of the scene. The previous frame's top view is sampled turned by the VO's yaw for this frame, so a
turn leaves only that shift. It is found by the least mean absolute difference over whole cells, refined
to a fraction of a cell by a parabola through the three lowest; both views are high-passed first (a
Gaussian's difference), so that light falling off with distance does not pin the match at zero.

Ramps. The camera stays level on a ramp, so it sees the floor ahead tilted: at distance ``Z`` the
floor lies ``h - s Z`` below the eye (``s`` the grade, rise per metre). The flat top view then reads the
step at apparent distance ``zeta`` (eye heights) as ``v (1 + s zeta)^2``: from ``y = f (h - s Z) / Z``,
``zeta = Z / (h - s Z)``, so ``d zeta / d Z = (1 + s zeta)^2 / h``. The top view's blocks give
``sqrt(shift)`` at several ``zeta``, a line ``sqrt(v) (1 + s zeta)``; its fit gives the grade of the floor
ahead, and a fit that strays from a line by more than ``grade_residual`` (the view straddles the foot or
the top of a ramp, where no one plane holds) is not kept. Every frame's fit is kept with the distance
travelled, level or not, because the floor a fit reads lies ahead of the camera: the grade under the
camera is the median of the last ``slope_frames`` fits made at least ``grade_lag`` of the blocks' mean
distance before (a lag in distance, so it holds at any speed), and the grade in view the median of the
last ``view_frames`` fits (the camera's grade when none of the last frames fitted). In the ramp modes
(``vo.key_points``), held to the mode's sign and to ``max_grade``, and leaving out the fits of the other
sign (a climb's floor does not fall):

* the step is the nearest block's shift over ``(1 + s_c zeta)(1 + s_v zeta)``, ``s_c`` the camera's
  grade and ``s_v`` the view's. On a plane both are ``s``, as above; where the floor bends ahead, the
  camera's floor and the viewed floor differ, and the shift at ``zeta`` is ``(v + zeta w) / d``,
  ``w = s_c v`` the camera's rise and ``d`` the viewed floor's depth below the eye, about
  ``1 / (1 + s_v zeta)``.
* the rise is the step times the camera's grade (``GroundStep.rise``, eye heights): the VO's height in
  the floor's units (``vo.height_source``), where NeuroSLAM's height profile reads a texture-dependent
  gain (on our carpark routes its climbs and descents differ by up to 2 x).

Fits of the wrong sign come from a floor that tilts under the camera between frames: ``pipeline.synth``
draws the floor as the camera's support plane, so at a ramp's foot the whole floor tips up by the
change in grade ``ds`` and a block's apparent distance grows by about ``ds zeta^2``, which shrinks the
far blocks' shift and reads as a falling floor (a rising one at a ramp's top). A camera that pitches
with its vehicle sees the same kind of term from its pitch rate. With four blocks between 2.6 and 3.7
eye heights that term cannot be told from a grade, so it is left to the median.

Measured on the rendered carpark, carpark-twin and carpark-loops routes (31 cases: seeds 1-5 of each at
its own speed and at 0.26 m a frame, and carpark seed 6): climbs read 0.88-1.02 x their rise and
descents 0.94-1.37 x (a climb and its descent differ by a median 0.18 of the rise), with NeuroSLAM's
profile 0.80-1.12 x and 0.49-1.98 x (0.24); the ramps' horizontal length 1.01-1.12 x (climbs) and
1.00-1.30 x (descents), with the sixth release's single grade 1.15-1.30 x and 1.01-1.59 x.

Where the floor is not seen (a wall close ahead at a corridor's end), the top view holds the wall, whose
shift grows with its distance, and the step jumps. A level frame whose step differs from the last
believed one by more than ``jump_abs + jump_rel x`` that step is not believed (for at most
``jump_frames`` frames in a row); such a frame takes NeuroSLAM's translation converted to eye heights by
the ratio of the two over the last ``ratio_frames`` believed level frames. In a turn that converted
translation also caps the step (``turn_cap_deg``): the wall of a corridor's corner reads long on the
floor's view and an open turn reads long on NeuroSLAM's, so the smaller is kept.

No file I/O, no framework imports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "GroundPlaneKernels",
    "GroundPlaneParams",
    "GroundPlaneState",
    "GroundStep",
    "block_shifts",
    "build_ground",
    "ground_step",
    "init_ground",
    "top_view",
]


def _check_number(name: str, value: object, low: float, *, inclusive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"ground.{name} must be a real number, got {value!r}")  # noqa: TRY004
    v = float(value)
    if not math.isfinite(v) or (v < low if inclusive else v <= low):
        raise ValueError(f"ground.{name} must be {'>=' if inclusive else '>'} {low}, got {value!r}")
    return v


def _check_int(name: str, value: object, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"ground.{name} must be an int >= {low}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class GroundPlaneParams:
    """The floor's top view and the rules for believing its step (module docstring)."""

    ahead: tuple[float, float] | None = None
    """Forward distances the top view's blocks cover, ``(near, far)``, eye heights; the near end must be
    seen by the image's bottom row. None: from 1 % beyond what the bottom row sees to 1.6 eye heights
    further (at 75 degrees over 480 x 270 pixels the bottom row looks 2.33 eye heights ahead: 2.35-3.95;
    a narrower lens looks further)."""

    half_width: float = 0.8
    """Half the width of the top view, eye heights. Narrower than a 3 m corridor's half width over a
    1.6 m eye height (0.94), so its walls stay out of the view."""

    cell: float = 0.03
    """Top-view cell, eye heights (4 cm at 1.4 m). The step is found to a fraction of it."""

    max_step: float = 0.75
    """Largest step searched, eye heights per frame (1.05 m per frame at 1.4 m; a 3 % ramp's level
    camera reads its steps up to 1.5 x long)."""

    back_step: float = 0.09
    """Largest backward step searched, eye heights per frame; the result is never below 0, as
    NeuroSLAM's translation."""

    blocks: int = 4
    """Blocks of equal depth the top view is split into for the grade on a ramp (at least 2)."""

    level_blocks: int = 3
    """How many of the nearest blocks the step on level floor is measured over (the far block is the
    first a wall ahead reaches)."""

    slope_frames: int = 9
    """Fits whose median is the grade under the camera (module docstring), frames."""

    view_frames: int = 3
    """Fits, of the last ``view_frames + 2`` frames, whose median is the grade of the floor in view
    (module docstring), frames."""

    grade_lag: float = 0.5
    """How far behind the camera a fit is read as the grade under it: this share of the blocks' mean
    apparent distance ahead (1.6 eye heights at the default view). Measured over the 31 ramp cases
    above by the oracle's map (perfect closures over the VO), mean and worst x the VO: no lag 0.252 and
    0.61, 0.5 0.238 and 0.56, 1.0 0.235 and 0.58 (README, "What changed in the seventh release")."""

    grade_residual: float = 0.12
    """A fit is kept when its root mean square residual in ``sqrt(shift)`` is at most this share of its
    intercept (dimensionless): a view that straddles a ramp's foot or top fits no one line. Measured as
    ``grade_lag``: 0.06 0.235 and 0.57, 0.12 0.238 and 0.56, unlimited 0.233 and 0.56."""

    max_grade: float = 0.25
    """Largest grade believed, rise per unit of run (the nearest block's correction ``(1 + s zeta)`` must
    stay well above 0 for a descent)."""

    history_frames: int = 64
    """Frames of fits kept for ``grade_lag`` (64 cover the lag at 0.035 m a frame at a 1.4 m eye height;
    slower, or when a run starts on a ramp, the oldest fits kept stand in)."""

    highpass_sigma: float = 4.0
    """Gaussian subtracted from both top views before matching, sigma in cells."""

    jump_abs: float = 0.03
    """A level step is believed if within ``jump_abs + jump_rel x`` the last believed step of it,
    eye heights per frame."""

    jump_rel: float = 0.2
    """See ``jump_abs`` (dimensionless)."""

    jump_frames: int = 5
    """After this many level frames in a row not believed, the next step is believed whatever it is,
    frames (so a real change of speed is not refused for ever)."""

    ratio_frames: int = 100
    """Believed level frames over which NeuroSLAM's translation is converted to eye heights, frames."""

    min_contrast: float = 0.05
    """A frame's floor is believed only if its best shift scores at least this share below the median
    shift's (``block_shifts``' contrast: on every third frame of six of our routes, 2,624 frames, its
    median is 0.42-0.53 per route, its 1st percentile 0.07-0.25, and 7 frames fall below 0.05): a floor
    without texture scores every shift alike, and its step is noise. Such a frame takes NeuroSLAM's
    translation converted (as its own map units over ``scale`` before any floor was believed)."""

    turn_cap_deg: float = 0.35
    """In a level frame turning more than this, degrees (one yaw column at NeuroSLAM's 75 degrees over
    240 columns is 0.31), the step is at most NeuroSLAM's translation converted to eye heights: a wall
    close ahead in a turn (a corridor's corner) hides the floor, and the top view, reading the wall,
    runs up to twice the step (1.73 x the level units per metre in the corridor's corners), while
    NeuroSLAM's translation over-reads an open turn instead (1.7-1.8 x on the carpark's), where the floor
    reads it right (1.02 x). So the smaller is the better reading in either. ``inf`` never caps."""

    scale: float = 2.0
    """Map units per eye height: the VO's translation is ``scale`` x the step. 2 puts a 1.4-1.6 m eye
    height at 1.43-1.25 units per metre, inside the range of NeuroSLAM's units the experience map's
    defaults were measured on (0.64-1.8 on our routes). Measured on our routes: at 1.5 (0.94 units per
    metre in the corridors) corridor-ring took 75 false closures (of 1,214 over 28 routes and seeds,
    before the turn cap); at 2.5, 10 of 148 on held-out corridor-ring seed 6 (near misses 2.0-2.7 m
    along the corridor); at 2, none on seeds 1-10, and one without templates (of 4, corridor-twice seed
    5: that map +1.9 % of the path from the VO). With the
    camera's height in metres here the VO is in metres, but the map's distances (``expmap.near_xy``, its
    gates) would want rescaling."""

    def __post_init__(self) -> None:
        for name in ("half_width", "cell", "max_step", "highpass_sigma", "jump_rel", "scale", "grade_residual",
                     "max_grade"):
            object.__setattr__(self, name, _check_number(name, getattr(self, name), 0.0))
        cap = self.turn_cap_deg
        if isinstance(cap, bool) or not isinstance(cap, (int, float, np.integer, np.floating)) or not cap >= 0:
            raise ValueError(f"ground.turn_cap_deg must be a number >= 0 (inf: never), got {cap!r}")  # noqa: TRY004
        object.__setattr__(self, "turn_cap_deg", float(cap))
        for name in ("back_step", "jump_abs", "min_contrast", "grade_lag"):
            object.__setattr__(self, name, _check_number(name, getattr(self, name), 0.0, inclusive=True))
        object.__setattr__(self, "blocks", _check_int("blocks", self.blocks, 2))
        for name in ("level_blocks", "slope_frames", "view_frames", "jump_frames", "ratio_frames", "history_frames"):
            object.__setattr__(self, name, _check_int(name, getattr(self, name), 1))
        if self.level_blocks > self.blocks:
            raise ValueError(f"ground.level_blocks must be <= ground.blocks ({self.blocks}), got {self.level_blocks}")
        a = self.ahead
        if a is not None:
            if not isinstance(a, (tuple, list)) or len(a) != 2:
                raise ValueError(f"ground.ahead must be (near, far) eye heights, got {a!r}")
            near, far = _check_number("ahead", a[0], 0.0), _check_number("ahead", a[1], 0.0)
            if far <= near:
                raise ValueError(f"ground.ahead must have near < far, got {tuple(a)!r}")
            if (far - near) / self.cell < 2 * self.blocks:
                raise ValueError(f"ground.ahead {tuple(a)!r} spans fewer than 2 cells of {self.cell} per block "
                                 f"({self.blocks} blocks)")
            object.__setattr__(self, "ahead", (near, far))


@dataclass(frozen=True, eq=False)
class GroundPlaneKernels:
    """The top view's sampling grid for one image size, and its blocks."""

    params: GroundPlaneParams
    focal: float
    """Focal length, pixels."""
    cx: float
    """Principal point's column, pixels (the image centre)."""
    cy: float
    """Principal point's row, pixels (the image centre)."""
    lateral: np.ndarray
    """(rows, cols) lateral offset of every top-view cell, eye heights."""
    forward: np.ndarray
    """(rows, cols) forward distance of every top-view cell, eye heights; rows run from near to far and
    extend ``max_step`` past the far end, so every shift searched has cells to compare."""
    edges: np.ndarray
    """(blocks + 1,) top-view rows bounding the blocks; the compared rows are ``edges[0]..edges[-1]``."""
    centres: np.ndarray
    """(blocks,) forward distance of each block's middle, eye heights."""
    low: int
    """Most negative shift searched, cells."""
    high: int
    """Largest shift searched, cells."""
    level_maps: tuple[np.ndarray, np.ndarray]
    """``cv2.remap``'s (x, y) pixel maps of the unturned grid: every frame's own view uses them, and so
    does the previous frame's when the VO reads no turn."""
    ramps: bool
    """Whether any frame may be in a ramp mode: without, no grade is fitted (only ramps read the fits)."""


@dataclass(frozen=True, eq=False)
class GroundPlaneState:
    """What the ground translation carries from one frame to the next."""

    prev_image: np.ndarray | None
    """The previous frame, float32; None before the first."""
    step: float | None
    """Last believed level step, eye heights per frame; None before the first."""
    misses: int
    """Level frames in a row whose step was not believed."""
    pairs: tuple[tuple[float, float], ...]
    """(step, NeuroSLAM translation) of the last ``ratio_frames`` believed level frames."""
    travelled: float
    """Steps summed since the first frame, eye heights."""
    fits: tuple[tuple[float, float], ...]
    """(``travelled`` when made, fitted grade or NaN when no fit was kept) of the last ``history_frames``
    frames with a believed floor."""


@dataclass(frozen=True)
class GroundStep:
    """One frame's step and how it was found."""

    step: float
    """Forward step, eye heights."""
    source: str
    """``"floor"`` (the top view, believed), ``"ramp"`` (the top view with the ramp's grade),
    ``"turn"`` (believed, but capped in a turn by NeuroSLAM's translation converted), ``"profile"`` (not
    believed: NeuroSLAM's translation converted), ``"first"`` (no previous frame)."""
    grade: float
    """Grade under the camera, rise per unit of run (0 on level floor)."""
    rise: float
    """Height change, eye heights: ``step x grade`` (0 on level floor)."""


def build_ground(params: GroundPlaneParams, image_shape: tuple[int, int], focal: float, ramps: bool = True
                 ) -> GroundPlaneKernels:
    """The top view's grid for images of ``image_shape`` = (rows, cols) whose focal length is ``focal``
    pixels (principal point at the centre); ``ramps`` False when no frame will be in a ramp mode (no
    ``vo.key_points``), which spares every frame its grade fit. Raises ValueError when the image's bottom
    row does not reach the near end (the view would sample outside the frame)."""
    rows, cols = (int(v) for v in image_shape)
    if not (math.isfinite(focal) and focal > 0.0):
        raise ValueError(f"the ground translation needs a focal length > 0 pixels, got {focal}")
    if rows < 3:
        raise ValueError(f"the ground translation needs frames of at least 3 rows, got {rows}")
    cx, cy = 0.5 * (cols - 1), 0.5 * (rows - 1)
    p = params
    nearest = focal / (rows - 1 - cy)
    near, far = p.ahead if p.ahead is not None else (1.01 * nearest, 1.01 * nearest + 1.6)
    if near < nearest:
        raise ValueError(f"ground.ahead starts {near} eye heights ahead, but the bottom row of a {cols}x{rows} "
                         f"frame with a focal length of {focal:.1f} pixels looks {nearest:.3f} ahead")
    low, high = round(p.back_step / p.cell), max(1, round(p.max_step / p.cell))
    n = round((far - near) / p.cell)
    forward = near + p.cell * np.arange(n + high, dtype=np.float64)
    lateral = p.cell * np.arange(-round(p.half_width / p.cell), round(p.half_width / p.cell) + 1, dtype=np.float64)
    lat, fwd = np.meshgrid(lateral, forward)
    edges = np.linspace(low, n, p.blocks + 1).round().astype(np.intp)
    centres = near + p.cell * 0.5 * (edges[:-1] + edges[1:] - 1)
    return GroundPlaneKernels(params=p, focal=focal, cx=cx, cy=cy, lateral=lat, forward=fwd, edges=edges,
                              centres=centres, low=int(low), high=int(high),
                              level_maps=_pixel_maps(focal, cx, cy, lat, fwd), ramps=bool(ramps))


def _pixel_maps(focal: float, cx: float, cy: float, lateral: np.ndarray, forward: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """The pixel each top-view cell samples (``x = cx + f X / Z``, ``y = cy + f / Z``), float32 for remap."""
    return ((cx + focal * lateral / forward).astype(np.float32), (cy + focal / forward).astype(np.float32))


def init_ground() -> GroundPlaneState:
    """The state before the first frame."""
    return GroundPlaneState(prev_image=None, step=None, misses=0, pairs=(), travelled=0.0, fits=())


def top_view(kernels: GroundPlaneKernels, image: np.ndarray, yaw_rad: float = 0.0) -> np.ndarray:
    """The floor's top view of ``image`` (float32), the grid turned by ``yaw_rad`` (the previous frame's
    view seen from this frame's heading), high-passed."""
    if yaw_rad == 0.0:
        map_x, map_y = kernels.level_maps
    else:
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        map_x, map_y = _pixel_maps(kernels.focal, kernels.cx, kernels.cy, c * kernels.lateral - s * kernels.forward,
                                   s * kernels.lateral + c * kernels.forward)
    view = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return view - cv2.GaussianBlur(view, (0, 0), kernels.params.highpass_sigma)


def _minimum(scores: np.ndarray, low: int) -> float:
    """The shift of the lowest score, cells, refined by a parabola through it and its neighbours."""
    j = int(np.argmin(scores))
    shift = float(j - low)
    if 0 < j < len(scores) - 1:
        curve = scores[j - 1] - 2.0 * scores[j] + scores[j + 1]
        if curve > 0:
            shift += 0.5 * float(scores[j - 1] - scores[j + 1]) / float(curve)
    return shift


def block_shifts(kernels: GroundPlaneKernels, cur: np.ndarray, prev: np.ndarray) -> tuple[float, np.ndarray, float]:
    """(the level step over the ``level_blocks`` nearest blocks, each block's step, eye heights; the level
    match's contrast): the shift of ``prev``'s top view that best matches ``cur``'s (``cur(Z) = prev(Z +
    v)``). The contrast is ``1 - lowest / median`` of the level match's scores over the shifts: near 0
    when the floor has no texture to match (every shift scores alike)."""
    lo, hi, e = kernels.low, kernels.high, kernels.edges
    a, b = int(e[0]), int(e[-1])
    here = cur[a:b]
    # Mean absolute difference of each compared row against the previous view's row `shift` further on:
    # every shift's rows at once through a strided view of the previous view (no copy), each row's mean
    # the same pairwise sum over its cells as one slice per shift gives; then summed per block.
    rows = prev[a - lo : b + hi]
    stride_row, stride_col = rows.strides
    shifted = np.lib.stride_tricks.as_strided(rows, (lo + hi + 1, b - a, rows.shape[1]),
                                              (stride_row, stride_row, stride_col), writeable=False)
    diff = np.abs(shifted - here).mean(axis=2)
    sums = np.add.reduceat(diff, e[:-1] - a, axis=1)  # (shifts, blocks)
    per = np.array([_minimum(sums[:, b], lo) for b in range(sums.shape[1])]) * kernels.params.cell
    scores = sums[:, : kernels.params.level_blocks].sum(axis=1)
    median = float(np.median(scores))
    contrast = 1.0 - float(scores.min()) / median if median > 0 else 0.0
    return _minimum(scores, lo) * kernels.params.cell, per, contrast


def _grade(per: np.ndarray, centres: np.ndarray, max_residual: float) -> float:
    """The grade of the line ``sqrt(shift) = c0 (1 + s zeta)`` through every block's shift, or NaN when a
    block has no forward shift or the line's residual exceeds ``max_residual`` of ``c0``."""
    if not bool(np.all(per > 0.0)):
        return math.nan
    y = np.sqrt(per)
    x = centres - centres.mean()
    c1 = float(x @ (y - y.mean())) / float(x @ x)
    c0 = float(y.mean()) - c1 * float(centres.mean())
    if c0 <= 0.0:
        return math.nan
    residual = math.sqrt(float(np.mean((y - c0 - c1 * centres) ** 2)))
    return c1 / c0 if residual <= max_residual * c0 else math.nan


def _median(values: list[float]) -> float:
    """The median (0 of nothing), as ``np.median`` gives it, without its cost on a handful of numbers."""
    if not values:
        return 0.0
    s, m = sorted(values), len(values) // 2
    return float(s[m]) if len(values) % 2 else (s[m - 1] + s[m]) / 2.0


def _held(grade: float, mode: int, largest: float) -> float:
    """``grade`` held to the ramp mode's sign (1 climbs, 2 descends) and to ``largest``."""
    return min(max(grade, 0.0), largest) if mode == 1 else max(min(grade, 0.0), -largest)


def _grades(kernels: GroundPlaneKernels, fits: tuple[tuple[float, float], ...], travelled: float, mode: int
            ) -> tuple[float, float]:
    """(the grade under the camera, the grade in view) for ramp mode ``mode`` (module docstring)."""
    p = kernels.params
    lag = p.grade_lag * float(kernels.centres.mean())
    sign = 1.0 if mode == 1 else -1.0
    # A climb's floor does not fall (nor a descent's rise): such a fit reads the floor tilting under a
    # level camera at the ramp's foot or top, not a grade, and is left out rather than read as level.
    fits = tuple((d, g if g * sign >= 0.0 else math.nan) for d, g in fits)
    kept = [(d, g) for d, g in fits if not math.isnan(g)]
    behind = [g for d, g in kept if d <= travelled - lag]
    if not behind:  # a run that starts on a ramp, or a crawl: the oldest fits are the nearest at hand
        behind = [g for _d, g in kept[: p.slope_frames]]
    camera = _median(behind[-p.slope_frames:])
    recent = [g for _d, g in fits[-(p.view_frames + 2):] if not math.isnan(g)][-p.view_frames:]
    view = _median(recent) if recent else camera  # no line in view of late: the floor is one plane
    return _held(camera, mode, p.max_grade), _held(view, mode, p.max_grade)


def ground_step(kernels: GroundPlaneKernels, state: GroundPlaneState, image: np.ndarray, yaw_rad: float,
                mode: int, profile_trans: float) -> tuple[GroundPlaneState, GroundStep]:
    """One frame: ``image`` (2-D, any numeric dtype), the VO's yaw change this frame, its ramp mode
    (0 level, 1 climb, 2 descend) and NeuroSLAM's translation this frame (map units, for the frames whose
    floor is not believed)."""
    p = kernels.params
    pixels = np.asarray(image, dtype=np.float32)
    if state.prev_image is None:
        return (GroundPlaneState(pixels, state.step, state.misses, state.pairs, state.travelled, state.fits),
                GroundStep(step=0.0, source="first", grade=0.0, rise=0.0))
    cur, prev = top_view(kernels, pixels), top_view(kernels, state.prev_image, yaw_rad)
    level, per, contrast = block_shifts(kernels, cur, prev)
    total = sum(t for _s, t in state.pairs)
    # NeuroSLAM's translation in eye heights (its own map units over scale before any floor was believed).
    converted = float(profile_trans) * (sum(s for s, _t in state.pairs) / total if total > 0 else 1.0 / p.scale)
    believed_floor = contrast >= p.min_contrast
    if kernels.ramps:
        fit = _grade(per, kernels.centres, p.grade_residual) if believed_floor else math.nan
        fits = (state.fits + ((state.travelled, fit),))[-p.history_frames:]
    else:
        fits = state.fits

    def out(new_step: float, misses: int, pairs: tuple[tuple[float, float], ...], step: float, source: str,
            grade: float = 0.0) -> tuple[GroundPlaneState, GroundStep]:
        return (GroundPlaneState(pixels, new_step, misses, pairs, state.travelled + step, fits),
                GroundStep(step=step, source=source, grade=grade, rise=step * grade))

    if mode != 0:
        camera, view = _grades(kernels, fits, state.travelled, mode)
        if not believed_floor:
            return out(state.step, state.misses, state.pairs, converted, "profile", camera)
        z0 = float(kernels.centres[0])
        step = max(0.0, float(per[0]) / ((1.0 + camera * z0) * (1.0 + view * z0)))
        return out(state.step, state.misses, state.pairs, step, "ramp", camera)
    if not believed_floor:
        return out(state.step, state.misses, state.pairs, converted, "profile")

    level = max(0.0, level)
    last = state.step
    believed = last is None or abs(level - last) <= p.jump_abs + p.jump_rel * last or state.misses >= p.jump_frames
    if believed:
        pairs = (state.pairs + ((level, float(profile_trans)),))[-p.ratio_frames:]
        if total > 0 and abs(math.degrees(yaw_rad)) > p.turn_cap_deg and converted < level:
            return out(level, 0, pairs, converted, "turn")
        return out(level, 0, pairs, level, "floor")
    return out(state.step, state.misses + 1, state.pairs, converted, "profile")
