"""NeuroSLAM scanline-intensity-profile visual odometry: pure maths, exact and fast.

Specification: ``reference/neuroslam.md`` section (a) "Visual odometry" (cited below as "spec").
Per frame, NeuroSLAM resizes the crop with MATLAB ``imresize`` (bicubic, antialiased) to 130x240,
takes the column-sum profile for yaw and translation and the row-sum profile (after dropping the
columns the yaw match slid out) for height, and matches each profile against the previous frame's
with ``compare_segments``.

Speed. The resize is linear, ``Y = R_r X R_c^T``, and only two reductions of Y are ever used:

* the column profile ``1^T Y = (1^T R_r) X R_c^T``: one weight vector times the crop (a 270-vector
  times 270x480), then the banded ``R_c`` (about 10 taps per output) applied to that 480-vector;
* the row profile of Y with resized columns ``[a, b)`` kept: ``Y c = R_r (X (R_c^T 1_[a,b)))``;
  the vector ``R_c^T 1_[a,b)`` is a sum of consecutive rows of ``R_c``, precomputed for every
  offset the yaw match can return, so forming it is a table lookup.

So the full resized image is never built: about 2 x 130k multiply-adds per frame on one float64
copy of the crop, instead of two full separable resizes per frame as in the port (spec: "the port
resizes the same image twice per frame"). The resize is float64; ``precision`` says whether the
gray levels, profiles and scores follow the Python port's float32 or MATLAB's float64.

Exactness. ``compare_segments`` is evaluated for all shifts at once but returns bit for bit what
the sequential loop returns (see the comment above ``_ComparePlan``). The profiles equal those of
the full ``imresize`` to a few 1e-15; they differ from it only by summation order.

Translation. By default (``trans_source="ground"``) it is the floor's step, from ``stages.ground_plane``
(NeuroSLAM's score-times-gain stands in where the floor cannot be believed); ``"profile"`` is NeuroSLAM's
rule alone, and the only one the exactness above speaks of. The height in the ramp modes follows it
(``height_source``): with the floor's translation it is the floor's rise (the step times the grade under
the camera, ``stages.ground_plane``), in the same units; with NeuroSLAM's, NeuroSLAM's row-profile rule.

No file I/O, no framework imports.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from stages import ground_plane as gp
from stages.imresize import resize_matrix

__all__ = [
    "ScanlineVoKernels",
    "ScanlineVoParams",
    "ScanlineVoResult",
    "ScanlineVoState",
    "build_kernels",
    "column_profile",
    "compare_segments",
    "init_state",
    "row_profile",
    "step",
    "vo_mode",
]

# Spec, compare_segments: "The search starts from 1e6".
_INITIAL_MIN_SCORE = 1e6
_TIE_BREAKS = ("first", "last")
_TRANS_SOURCES = ("profile", "ground")
_HEIGHT_SOURCES = ("profile", "floor")
_PRECISIONS = {"float32": np.dtype(np.float32), "float64": np.dtype(np.float64)}


# Validation raises ValueError naming the field for wrong types too (hence the TRY004 waivers):
# parameters arrive from config files, where a wrong type is just another bad value.


def _check_range(name: str, value: object) -> tuple[int, int]:
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ValueError(f"{name} must be a (start, stop) pair, got {value!r}")
    start, stop = value
    for v in (start, stop):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{name} entries must be ints, got {value!r}")  # noqa: TRY004
    if not 0 <= start < stop:
        raise ValueError(f"{name} must satisfy 0 <= start < stop, got {value!r}")
    return int(start), int(stop)


def crop_range(name: str, value: tuple[int, int] | None, extent: int, what: str) -> tuple[int, int]:
    """The crop ``value`` (None: the whole ``extent``) checked against an image ``extent`` pixels in
    ``what`` ("height" or "width")."""
    if value is None:
        return 0, extent
    if value[1] > extent:
        raise ValueError(f"{name}={value} exceeds the image {what} {extent}")
    return value


def _check_band(name: str, band: object) -> tuple[float, float]:
    """``band`` as fractions ``(start, stop)`` of the image height, 0 <= start < stop <= 1."""
    if (not isinstance(band, (tuple, list)) or len(band) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in band)
            or not 0.0 <= band[0] < band[1] <= 1.0):
        raise ValueError(f"{name} must be fractions (start, stop) with 0 <= start < stop <= 1, got {band!r}")
    return float(band[0]), float(band[1])


def _check_size(name: str, value: object) -> tuple[int, int]:
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ValueError(f"{name} must be a (rows, cols) pair, got {value!r}")
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} entries must be ints >= 1, got {value!r}")
    return int(value[0]), int(value[1])


@dataclass(frozen=True)
class ScanlineVoParams:
    """Parameters of the scanline VO. Defaults are NeuroSLAM's QUT-carpark values (spec (a)).

    The translation sub-image ranges of the original (``ODO_IMG_TRANS_*``) are omitted: the spec
    notes they are defined but never used, translation comes from the yaw match score.
    """

    yaw_rows: tuple[int, int] | None = None
    """Rows of the input image used for the yaw/translation sub-image, 0-based half-open
    ``(start, stop)``, pixels; None: the rows ``yaw_band`` gives, for frames of any size (a fixed
    range would silently read only the top of a larger frame)."""

    yaw_band: tuple[float, float] = (0.0, 1.0)
    """The rows of the yaw/translation sub-image as fractions of the image height, ``(start, stop)``,
    used when ``yaw_rows`` is None. The default is NeuroSLAM's every row (``ODO_IMG_YAW_ROT_Y_RANGE =
    1:270`` of its 480x270 frames). A middle band leaves out the floor and ceiling, which stream past in
    forward motion and shift on a ramp: on the carpark routes the maps improve a lot (``(0.25, 0.75)``,
    carpark seed 6: 0.76 -> 0.48 x the VO; ``(0.15, 0.85)``, carpark seeds 1-5: 0.42-0.64 -> 0.28-0.41),
    but in a 3 m corridor the VO loses the floor's and ceiling's lines (``(0.25, 0.75)``: corridor-ring
    seed 1's revisit recall 0.86 -> 0.48), and ``(0.15, 0.85)`` took a false closure on carpark-loops
    seed 2 and left corridor seed 3 recalling 0.28, so neither is the default (README, "What changed")."""

    trans_band: tuple[float, float] | None = None
    """Rows of a translation sub-image of its own, as fractions of the image height ``(start, stop)``,
    over the yaw columns; None: translation is ``trans_scale`` x the yaw match's score, NeuroSLAM's
    rule (it defines ``ODO_IMG_TRANS_*`` ranges and ``PREV_TRANS_V_IMG_X_SUMS`` but never uses them).
    Set, the translation is ``trans_scale`` x the mean absolute difference of this band's column
    profiles (resized as the yaw image, mean 1) at the yaw match's offset, so the rotation the yaw rows
    measured is taken out first. The floor and ceiling stream past in forward motion, and what their
    texture adds to the score changes from one part of a site to another: on our carpark routes the
    middle band ``(0.25, 0.75)`` with ``trans_scale`` 20 keeps the units per metre steadier (map / VO over
    seeds 1-6: carpark 0.42-0.76 -> 0.28-0.55, carpark-loops 0.31-0.52 -> 0.21-0.40), while in 3 m
    corridors their lines are the steadier signal (the plain corridor 0.27-0.63 -> 0.33-0.68), so it is
    not the default (README, "What changed in the fourth release")."""

    trans_source: str = "ground"
    """Where the translation comes from: ``"ground"``, the floor's motion below the horizon, in eye
    heights x ``ground.scale`` (``stages.ground_plane``: a level pinhole of ``fov_deg`` over the yaw
    columns with its principal point at the image centre and square pixels), falling back to NeuroSLAM's
    rule where the floor is not seen; ``"profile"``, NeuroSLAM's rule alone (``trans_scale`` x the yaw
    match's score, or the ``trans_band``'s), as the paper and the Python port run it
    (``--preset neuroslam-qut`` sets it). NeuroSLAM's units per metre follow the scene's depth (on our
    carpark routes 0.66 on the straights, 1.2 in the turns, 17 % apart between two decks); the floor's do
    not (README, "What changed in the fifth release"). For a camera that is not carried level over a
    floor (hand-held, as tum_fr1_rpy), use ``"profile"``."""

    height_source: str | None = None
    """Where the height change in the ramp modes comes from: ``"floor"``, the floor's rise (the step
    times the grade under the camera, ``stages.ground_plane``; needs ``trans_source="ground"``), in the
    translation's units; ``"profile"``, NeuroSLAM's row-profile match (``height_scale`` x its score),
    whose gain follows the texture (on our carpark routes it read climbs 0.80-1.12 x and descents
    0.49-1.98 x their rise, so a map returning to a deck could find it 4 units off); None: ``"floor"``
    with the floor's translation, else ``"profile"``. The row-profile match is reported either way
    (``height_offset``, ``height_score``)."""

    ground: gp.GroundPlaneParams = gp.GroundPlaneParams()
    """The floor's top view and the rules for believing its step, used when ``trans_source`` is
    ``"ground"``."""

    yaw_cols: tuple[int, int] | None = None
    """Columns of the input image used for the yaw/translation sub-image, 0-based half-open,
    pixels; None: every column (MATLAB ``ODO_IMG_YAW_ROT_X_RANGE = 1:480`` on 480-wide frames).
    ``fov_deg`` is the field of view of these columns."""

    height_rows: tuple[int, int] | None = None
    """Rows of the input image used for the height sub-image, 0-based half-open, pixels; None:
    every row (MATLAB ``ODO_IMG_HEIGHT_V_Y_RANGE = 1:270`` on 270-row frames)."""

    height_cols: tuple[int, int] | None = None
    """Columns of the input image used for the height sub-image, 0-based half-open, pixels; None:
    every column (MATLAB ``ODO_IMG_HEIGHT_V_X_RANGE = 1:480`` on 480-wide frames)."""

    yaw_resize: tuple[int, int] = (130, 240)
    """(rows, cols) the yaw crop is resized to with MATLAB bicubic imresize, pixels
    (``ODO_IMG_YAW_ROT_RESIZE_RANGE``). The column count is the yaw profile length."""

    height_resize: tuple[int, int] = (130, 240)
    """(rows, cols) the height crop is resized to, pixels (``ODO_IMG_HEIGHT_V_RESIZE_RANGE``).
    The row count is the height profile length."""

    fov_deg: float = 75.0
    """Horizontal field of view covered by the yaw crop, degrees (``FOV_HORI_DEGREE``). One
    profile sample of offset is ``fov_deg / yaw_resize[1]`` degrees of yaw."""

    equal_angle: bool = False
    """Resample the column profile to equal steps of viewing angle before matching (a linear map folded
    into the resize kernel, so it costs nothing per frame). A pinhole's columns are not equal steps of
    angle: one column near the centre spans ``1.17 x fov_deg / width`` degrees at 75 degrees, one at the
    edge ``0.74 x``, so NeuroSLAM's ``offset * fov_deg / width`` under-reads a turn whose profile shift is
    carried by central texture (measured turn gains 0.86-0.94 on our synthetic routes; 0.90-1.00 with
    this). Assumes a pinhole whose optical axis is the centre of ``yaw_cols`` and whose field of view
    over them is ``fov_deg``. The height profile still drops the offset's count of resized pixel columns
    (spec (a), Height step 2). False: NeuroSLAM's pixel columns."""

    yaw_scale: float = 1.0
    """Dimensionless gain on the yaw estimate (``ODO_YAW_ROT_V_SCALE``)."""

    max_yaw_rot_deg: float = 4.2
    """Largest accepted per-frame yaw change, degrees (``MAX_YAW_ROT_V_THRESHOLD``); a larger
    |yaw| is replaced by the previous accepted yaw."""

    trans_scale: float = 30.0
    """Gain from the yaw-match score (mean absolute profile difference, dimensionless; the
    ``trans_band``'s when set) to the translation speed (``ODO_TRANS_V_SCALE``). The result is
    dimensionless map units per frame."""

    max_trans_v: float = 0.4
    """Largest accepted translation per frame, dimensionless map units (``MAX_TRANS_V_THRESHOLD``);
    a larger value is replaced by the previous accepted one."""

    init_trans_v: float = 0.025
    """Previous accepted translation before the first frame, dimensionless map units
    (``PREV_TRANS_V``). The first frame's match is against a zero profile and is rejected, so this
    is the first output."""

    height_scale: float = 5.0
    """Gain from the signed height-match score to the height change (``ODO_HEIGHT_V_SCALE``);
    dimensionless map units per frame."""

    max_height_v: float = 0.4
    """Largest accepted |height change| per frame, dimensionless map units
    (``MAX_HEIGHT_V_THRESHOLD``); a larger value is replaced by the previous accepted one."""

    shift_match_hori: int = 30
    """Largest column-profile shift searched by the yaw match, resized pixels, both directions
    (``ODO_SHIFT_MATCH_HORI``)."""

    shift_match_vert: int = 30
    """Largest row-profile shift searched by the height match, resized pixels, both directions
    (``ODO_SHIFT_MATCH_VERT``)."""

    key_points: tuple[int, ...] = ()
    """Ramp schedule (``KEY_POINT_SET``), 0-based image indices. Empty: always mode 0. Four
    entries ``(a, b, c, d)``: mode 1 (climb) for a <= i < b, mode 2 (descend) for c <= i < d,
    else mode 0 (the QUT schedule is ``(3750, 4700, 8193, 9210)``). Two entries ``(a, b)``: the
    MATLAB variant, mode 1 for a <= i < b and mode 0 otherwise, with the output translation forced
    to 2.0 on every frame. Must be non-decreasing."""

    tie_break: str = "first"
    """Which candidate wins equal match scores: ``"first"`` is MATLAB's strict ``<`` (the first
    scanned candidate wins), ``"last"`` is the Python port's ``<=`` (the last one wins)."""

    precision: str = "float32"
    """Arithmetic of the profiles and match scores. ``"float32"`` follows NeuroSLAM's Python port
    (it keeps the resized image, profiles and scores in single precision, and the shipped
    reference runs come from it: translation then matches them to ~1e-7 relative instead of
    ~3e-6); ``"float64"`` follows MATLAB's ``im2double``. The resize itself is always float64."""

    def __post_init__(self) -> None:
        for name in ("yaw_rows", "yaw_cols", "height_rows", "height_cols"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _check_range(name, getattr(self, name)))
        for name in ("yaw_resize", "height_resize"):
            object.__setattr__(self, name, _check_size(name, getattr(self, name)))
        object.__setattr__(self, "yaw_band", _check_band("yaw_band", self.yaw_band))
        if self.trans_band is not None:
            object.__setattr__(self, "trans_band", _check_band("trans_band", self.trans_band))

        for name in (
            "fov_deg",
            "yaw_scale",
            "max_yaw_rot_deg",
            "trans_scale",
            "max_trans_v",
            "init_trans_v",
            "height_scale",
            "max_height_v",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"{name} must be a real number, got {value!r}")  # noqa: TRY004
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.fov_deg <= 0.0:
            raise ValueError(f"fov_deg must be > 0 degrees, got {self.fov_deg}")
        if not isinstance(self.equal_angle, bool):
            raise ValueError(f"equal_angle must be true or false, got {self.equal_angle!r}")  # noqa: TRY004
        if self.equal_angle and self.fov_deg >= 180.0:
            raise ValueError(f"equal_angle needs a pinhole's fov_deg < 180 degrees, got {self.fov_deg}")
        for name in ("max_yaw_rot_deg", "max_trans_v", "max_height_v"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

        for name, limit, what in (
            (
                "shift_match_hori",
                min(self.yaw_resize[1], self.height_resize[1]),
                "the resized yaw and height widths",
            ),
            ("shift_match_vert", self.height_resize[0], "the resized height rows"),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name} must be an int, got {value!r}")  # noqa: TRY004
            # A shift equal to the profile length would leave no overlapping samples to average.
            if not 0 <= value < limit:
                raise ValueError(f"{name} must satisfy 0 <= {name} < {limit} ({what}), got {value}")
            object.__setattr__(self, name, int(value))

        kp = self.key_points
        if not isinstance(kp, (tuple, list)):
            raise ValueError(f"key_points must be a tuple of ints, got {kp!r}")  # noqa: TRY004
        if len(kp) not in (0, 2, 4):
            raise ValueError(f"key_points must have 0, 2 or 4 entries, got {len(kp)}: {tuple(kp)!r}")
        for v in kp:
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"key_points entries must be ints >= 0, got {tuple(kp)!r}")
        if any(b < a for a, b in itertools.pairwise(kp)):
            raise ValueError(f"key_points must be non-decreasing, got {tuple(kp)!r}")
        object.__setattr__(self, "key_points", tuple(int(v) for v in kp))

        if self.trans_source not in _TRANS_SOURCES:
            raise ValueError(f"trans_source must be one of {_TRANS_SOURCES}, got {self.trans_source!r}")
        if not isinstance(self.ground, gp.GroundPlaneParams):
            raise ValueError(f"ground must be a table of ground-plane parameters, got {self.ground!r}")  # noqa: TRY004
        if self.height_source is not None and self.height_source not in _HEIGHT_SOURCES:
            raise ValueError(f"height_source must be one of {_HEIGHT_SOURCES} or unset, got {self.height_source!r}")
        if self.height_source == "floor" and self.trans_source != "ground":
            raise ValueError("height_source='floor' needs the floor's translation (trans_source='ground')")
        if self.trans_source == "ground" and self.trans_band is not None:
            raise ValueError("trans_band and trans_source='ground' both choose where the translation comes from; "
                             "set one")
        if self.tie_break not in _TIE_BREAKS:
            raise ValueError(f"tie_break must be one of {_TIE_BREAKS}, got {self.tie_break!r}")
        if self.precision not in _PRECISIONS:
            raise ValueError(f"precision must be one of {tuple(_PRECISIONS)}, got {self.precision!r}")


def vo_mode(key_points: tuple[int, ...], image_index: int) -> int:
    """VO mode for 0-based image index ``image_index``: 0 flat, 1 climb, 2 descend (spec (a),
    "Mode schedule").

    The mode depends on the image index, not on the processed-frame count. Comparisons use the
    port's 0-based ``i < key_point``; MATLAB's 1-based ``indFrame < key_point`` differs only at
    image ``key_point - 1``, which QUT's step of 5 never visits.
    """
    if len(key_points) == 0:
        return 0
    if len(key_points) == 2:
        # MATLAB's 2-entry variant: climb inside the window, flat after it (the port would
        # descend after it; the spec asks for MATLAB's behaviour here).
        return 1 if key_points[0] <= image_index < key_points[1] else 0
    if len(key_points) == 4:
        a, b, c, d = key_points
        if a <= image_index < b:
            return 1
        if c <= image_index < d:
            return 2
        return 0
    raise ValueError(f"key_points must have 0, 2 or 4 entries, got {len(key_points)}")


# --------------------------------------------------------------------------------------------
# compare_segments, vectorised over shifts
# --------------------------------------------------------------------------------------------
#
# The sequential definition scores shift k as sum(|cur[k:] - prev[:L-k]|) / (L-k) (and the mirror
# image for -k), the sum taken left to right as a plain accumulation loop does (the Python port
# uses the builtin ``sum``, which is such a loop), and keeps the lowest score in scan order.
#
# * One buffer holds [cur, 0 x S, prev, 0 x S]; an overlapping-window view of it, shape
#   (2, S+1, L), gives V[0, k, t] = cur[t+k] and V[1, k, t] = prev[t+k], and
#   D = |V - [prev, cur][:, None, :]| holds D[0, k, t] = |cur[t+k] - prev[t]| (shift +k) and
#   D[1, k, t] = |prev[t+k] - cur[t]| = |cur[t] - prev[t+k]| (shift -k; IEEE subtraction is
#   sign-symmetric, so the swapped operands give the same bits after abs). Samples past the
#   overlap (t >= L-k) are zeroed. t is the contiguous innermost axis, so each numpy loop runs
#   over L samples, not over the 61 candidates.
# * All 2S+1 sums are first taken at once by BLAS (one matrix-vector product with ones), in an
#   order that differs from the loop's in the last bits; such a sum of L non-negative terms is
#   within 2 L eps (relative) of the sequential one.
# * Every candidate within that margin of the lowest is then summed again exactly as the loop
#   does (a cumulative sum is left-to-right accumulation by definition), and the winner and its
#   score are taken from those exact sums with the spec's tie rule. So the result is the loop's,
#   bit for bit, at the cost of one short re-summation per near-winner (usually one).
#
# The flat candidate order is [0..S, 0 again, -1..-S], i.e. the scan order with a copy of offset 0
# after the positive offsets; the copy is never a candidate.


@dataclass(frozen=True, eq=False)
class _ComparePlan:
    length: int
    max_shift: int
    offsets: np.ndarray  # offset of each flat candidate: 0..S, 0 (copy), -1..-S
    counts: np.ndarray  # overlapping samples per flat candidate, in the profiles' dtype
    outside: np.ndarray  # (2, S+1, L) bool: sample t lies past the overlap of shift k
    zeros: np.ndarray  # S zeros, the padding after each profile, in the profiles' dtype
    ones: np.ndarray  # L ones, to sum the rows of D with one BLAS call
    margin: float  # relative gap below which two sums may be ordered differently by rounding


def _loop_scores(cur: np.ndarray, prev: np.ndarray, max_shift: int) -> np.ndarray:
    """The literal definition, one candidate at a time, summing left to right in the profiles'
    dtype; same flat layout as the plan (offset 0 repeated after the positive offsets)."""
    length = cur.shape[0]
    dtype = cur.dtype.type
    scores = []
    for k in range(max_shift + 1):
        acc = dtype(0.0)
        for v in np.abs(cur[k:] - prev[: length - k]):
            acc = dtype(acc + v)
        scores.append(dtype(acc / dtype(length - k)))
    scores.append(scores[0])
    for k in range(1, max_shift + 1):
        acc = dtype(0.0)
        for v in np.abs(cur[: length - k] - prev[k:]):
            acc = dtype(acc + v)
        scores.append(dtype(acc / dtype(length - k)))
    return np.array(scores, dtype=cur.dtype)


@functools.lru_cache(maxsize=64)
def _compare_plan(length: int, max_shift: int, dtype: str = "float64") -> _ComparePlan:
    s = max_shift
    dt = np.dtype(dtype)
    ks = np.arange(s + 1)
    offsets = np.concatenate([ks, [0], -ks[1:]])
    counts = np.tile((length - ks).astype(dt), 2)
    outside = np.broadcast_to(np.arange(length)[None, None, :] >= (length - ks)[None, :, None],
                              (2, s + 1, length)).copy()
    zeros = np.zeros(s, dtype=dt)
    ones = np.ones(length, dtype=dt)
    for arr in (offsets, counts, outside, zeros, ones):
        arr.setflags(write=False)
    margin = 4.0 * length * float(np.finfo(dt).eps)
    return _ComparePlan(length, s, offsets, counts, outside, zeros, ones, margin)


def _differences(plan: _ComparePlan, cur: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """D of the comment above, shape (2, S+1, L), zero past each overlap."""
    s, length = plan.max_shift, plan.length
    span = length + s
    buf = np.concatenate((cur, plan.zeros, prev, plan.zeros))
    dt = plan.zeros.dtype
    item = dt.itemsize
    # Views built with the ndarray constructor (sliding_window_view's Python overhead alone would
    # exceed the arithmetic).
    windows = np.ndarray((2, s + 1, length), dt, buffer=buf, strides=(span * item, item, item))
    # base[0] = prev, base[1] = cur: the same buffer read with a negative half-stride.
    base = np.ndarray((2, 1, length), dt, buffer=buf, offset=span * item, strides=(-span * item, 0, item))
    diff = np.subtract(windows, base)
    np.abs(diff, out=diff)
    np.copyto(diff, 0.0, where=plan.outside)
    return diff


def _select(plan: _ComparePlan, cur: np.ndarray, prev: np.ndarray, tie_break: str) -> tuple[int, float]:
    """(offset, score) exactly as the sequential scan returns them (see the comment above)."""
    s, length = plan.max_shift, plan.length
    diff = _differences(plan, cur, prev)
    rows = diff.reshape(2 * (s + 1), length)
    approx = np.dot(rows, plan.ones)
    approx /= plan.counts
    approx[s + 1] = np.inf  # the copy of offset 0
    approx[np.isnan(approx)] = np.inf  # a NaN never wins a `<` or `<=` comparison
    low = float(approx.min())
    if not math.isfinite(low):
        return 0, _INITIAL_MIN_SCORE
    best_i, best_score = -1, math.inf
    dtype = plan.zeros.dtype.type
    for i in np.flatnonzero(approx <= low * (1.0 + plan.margin)).tolist():
        k = i % (s + 1)
        score = float(dtype(np.add.accumulate(rows[i, : length - k])[-1] / plan.counts[i]))
        if score < best_score or (tie_break == "last" and score == best_score):
            best_i, best_score = i, score
    accepted = best_score < _INITIAL_MIN_SCORE or (tie_break == "last" and best_score == _INITIAL_MIN_SCORE)
    if not accepted:
        return 0, _INITIAL_MIN_SCORE
    return int(plan.offsets[best_i]), best_score


def _score_at(cur: np.ndarray, prev: np.ndarray, offset: int) -> float:
    """``compare_segments``'s score of one offset: the mean absolute difference over the overlap,
    summed left to right in the profiles' dtype."""
    length = cur.shape[0]
    k = abs(offset)
    d = np.abs(cur[k:] - prev[: length - k]) if offset >= 0 else np.abs(cur[: length - k] - prev[k:])
    dtype = cur.dtype.type
    return float(dtype(np.add.accumulate(d)[-1] / dtype(length - k)))


def compare_segments(
    cur: np.ndarray, prev: np.ndarray, max_shift: int, tie_break: str = "first"
) -> tuple[int, float]:
    """Best shift between two profiles (spec (a), ``compare_segments``).

    Candidates are scanned in the spec's order: offsets 0..max_shift with score
    ``mean(|cur[k:] - prev[:L-k]|)``, then -1..-max_shift with ``mean(|cur[:L-k] - prev[k:]|)``.
    Starting from a best score of 1e6 and offset 0, ``tie_break="first"`` keeps the first
    candidate reaching the minimum (MATLAB ``<``), ``"last"`` the last (port ``<=``). NaN scores
    never win, as in the sequential loop. Each score sums left to right in the profiles' dtype
    (float32 or float64) and divides by L-k. Returns ``(offset, score)``, bit-identical to that
    loop, computed without a Python loop over offsets.
    """
    if tie_break not in _TIE_BREAKS:
        raise ValueError(f"tie_break must be one of {_TIE_BREAKS}, got {tie_break!r}")
    cur = np.asarray(cur)
    dtype = "float32" if cur.dtype == np.float32 else "float64"
    cur = cur.astype(dtype, copy=False)
    prev = np.asarray(prev).astype(dtype, copy=False)
    if cur.ndim != 1 or cur.shape != prev.shape:
        raise ValueError(f"cur and prev must be 1-D of equal length, got {cur.shape} and {prev.shape}")
    max_shift = int(max_shift)
    if not 0 <= max_shift < cur.shape[0]:
        raise ValueError(f"max_shift must satisfy 0 <= max_shift < {cur.shape[0]}, got {max_shift}")
    return _select(_compare_plan(cur.shape[0], max_shift, dtype), cur, prev, tie_break)


# --------------------------------------------------------------------------------------------
# Kernels, state, result
# --------------------------------------------------------------------------------------------


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _band(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Banded form of a resize matrix: per output row, the input indices and weights of its
    contiguous support (padded with zero weights to a common width).

    A resize matrix has ~10 non-zeros per row out of hundreds, so applying it as a gather plus a
    row-wise dot product is ~20x less work than a dense matrix-vector product.
    """
    nz = matrix != 0.0
    first = np.where(nz.any(axis=1), nz.argmax(axis=1), 0)
    last = matrix.shape[1] - np.where(nz.any(axis=1), nz[:, ::-1].argmax(axis=1), matrix.shape[1])
    width = int(max(1, (last - first).max()))
    start = np.clip(first, 0, matrix.shape[1] - width)
    index = start[:, None] + np.arange(width)[None, :]
    weights = np.take_along_axis(matrix, index, axis=1)
    return _frozen(index.astype(np.intp)), _frozen(weights)


@dataclass(frozen=True, eq=False)
class ScanlineVoKernels:
    """Everything precomputed from the parameters and the input image shape.

    Only the two profiles are ever computed from these; the resized image is never formed.
    """

    params: ScanlineVoParams
    """The parameters these kernels were built for."""

    image_shape: tuple[int, int]
    """(rows, cols) of the input images, pixels."""

    yaw_row_weights: np.ndarray
    """``1^T R_r`` for the yaw crop, shape (yaw crop rows,): summing the resized image over its
    rows equals this weighted sum of the crop's rows."""

    yaw_col_index: np.ndarray
    """Banded ``R_c`` of the yaw crop: input-column indices, shape (yaw_resize[1], taps)."""

    yaw_col_weights: np.ndarray
    """Banded ``R_c`` of the yaw crop: tap weights matching ``yaw_col_index``."""

    height_row_index: np.ndarray
    """Banded ``R_r`` of the height crop: input-row indices, shape (height_resize[0], taps)."""

    height_row_weights: np.ndarray
    """Banded ``R_r`` of the height crop: tap weights matching ``height_row_index``."""

    height_col_sums: np.ndarray
    """Shape (2*shift_match_hori + 1, height crop cols). Row ``k + shift_match_hori`` sums the rows
    of the height crop's ``R_c`` that survive a raw yaw offset ``k``: resized columns ``k..end``
    for k >= 0, ``0..end-|k|`` for k < 0 (spec (a), Height step 2), so the row profile of the
    trimmed resized image is ``R_r (X @ height_col_sums[k + S])``."""

    yaw_rows: tuple[int, int]
    """``params.yaw_rows`` for this image size (None resolved to the rows of ``params.yaw_band``)."""

    yaw_cols: tuple[int, int]
    """``params.yaw_cols`` for this image size."""

    height_rows: tuple[int, int]
    """``params.height_rows`` for this image size (None resolved to every row)."""

    height_cols: tuple[int, int]
    """``params.height_cols`` for this image size."""

    same_crop: bool
    """True when the yaw and height crops are the same region, so the float conversion is shared."""

    trans_rows: tuple[int, int] | None
    """The rows of ``params.trans_band`` for this image size; None: translation from the yaw match."""

    trans_row_weights: np.ndarray | None
    """``1^T R_r`` for the translation crop (``trans_rows`` x the yaw columns), as ``yaw_row_weights``."""

    ground: gp.GroundPlaneKernels | None
    """The floor's top-view grid when ``trans_source`` is ``"ground"``, else None."""

    yaw_plan: _ComparePlan
    """Precomputed compare_segments layout for the column profile."""

    height_plan: _ComparePlan
    """Precomputed compare_segments layout for the row profile."""


@dataclass(frozen=True, eq=False)
class ScanlineVoState:
    """What the VO carries from one frame to the next (NeuroSLAM's ``PREV_*`` globals)."""

    prev_col_profile: np.ndarray
    """Previous mean-normalised column profile, shape (yaw_resize[1],); zeros before frame 0."""

    prev_row_profile: np.ndarray
    """Previous mean-normalised row profile, shape (height_resize[0],); zeros before frame 0."""

    prev_trans_profile: np.ndarray | None
    """Previous mean-normalised column profile of the translation band, shape (yaw_resize[1],); zeros
    before frame 0; None without ``trans_band``."""

    prev_yaw_deg: float
    """Last accepted yaw change, degrees per frame."""

    prev_trans_v: float
    """Last accepted translation, dimensionless map units per frame."""

    prev_height_v: float
    """Last accepted height change, dimensionless map units per frame."""

    ground: gp.GroundPlaneState | None = None
    """The ground translation's memory when ``trans_source`` is ``"ground"``, else None."""


@dataclass(frozen=True)
class ScanlineVoResult:
    """One frame's VO output and match diagnostics."""

    trans_v: float
    """Translation this frame, dimensionless map units (``trans_scale`` x the yaw match's score, or the
    ``trans_band``'s; or held; or ``ground.scale`` x the floor's step in eye heights)."""

    yaw_rot_v_rad: float
    """Yaw change this frame, radians (positive offset = content moved to higher columns)."""

    height_v: float
    """Height change this frame, dimensionless map units (0 in mode 0)."""

    mode: int
    """VO mode used: 0 flat, 1 climb, 2 descend."""

    yaw_offset: int
    """Raw best column-profile shift, resized pixels, before thresholding."""

    yaw_score: float
    """Mean absolute column-profile difference at ``yaw_offset`` (dimensionless)."""

    height_offset: int
    """Raw best row-profile shift, resized pixels."""

    height_score: float
    """Mean absolute row-profile difference at ``height_offset``, negated when the offset is
    negative, so it carries the sign of the shift."""

    trans_accepted: bool
    """Whether the raw translation passed ``max_trans_v`` (False: the previous value was held); with
    ``trans_source="ground"``, whether the floor's step was believed (False: NeuroSLAM's converted)."""

    yaw_accepted: bool
    """Whether the raw yaw passed ``max_yaw_rot_deg``."""

    height_accepted: bool
    """Whether the mode's height value passed ``max_height_v``."""


def _equal_angle_matrix(n: int, fov_deg: float) -> np.ndarray:
    """(n, n) linear interpolation from ``n`` pixel-column samples of a centred pinhole with field of
    view ``fov_deg`` to ``n`` samples at equal steps of viewing angle (``equal_angle``)."""
    if n == 1:
        return np.ones((1, 1))
    half = math.radians(fov_deg) / 2.0
    angles = ((np.arange(n) + 0.5) / n - 0.5) * 2.0 * half
    # Where each angle's ray meets the resized columns, in sample units (sample j's centre is j).
    x = np.clip((np.tan(angles) / (2.0 * math.tan(half)) + 0.5) * n - 0.5, 0.0, n - 1.0)
    left = np.minimum(np.floor(x).astype(np.intp), n - 2)
    frac = x - left
    out = np.zeros((n, n), dtype=np.float64)
    rows = np.arange(n)
    out[rows, left] = 1.0 - frac
    out[rows, left + 1] += frac
    return out


def _band_rows(name: str, band: tuple[float, float], rows: int) -> tuple[int, int]:
    """The rows ``band`` (fractions of the height) covers in a ``rows``-row image."""
    out = (round(band[0] * rows), round(band[1] * rows))
    if out[1] <= out[0]:
        raise ValueError(f"{name}={band} leaves no row of a {rows}-row image")
    return out


def build_kernels(params: ScanlineVoParams, image_shape: tuple[int, int]) -> ScanlineVoKernels:
    """Precompute the profile kernels for images of ``image_shape`` = (rows, cols)."""
    if len(image_shape) != 2:
        raise ValueError(f"image_shape must be (rows, cols), got {image_shape!r}")
    rows, cols = (int(v) for v in image_shape)
    yaw_rows = params.yaw_rows if params.yaw_rows is not None else _band_rows("yaw_band", params.yaw_band, rows)
    yr0, yr1 = yaw_rows = crop_range("yaw_rows", yaw_rows, rows, "height")
    yc0, yc1 = yaw_cols = crop_range("yaw_cols", params.yaw_cols, cols, "width")
    hr0, hr1 = height_rows = crop_range("height_rows", params.height_rows, rows, "height")
    hc0, hc1 = height_cols = crop_range("height_cols", params.height_cols, cols, "width")
    yaw_r = resize_matrix(yr1 - yr0, params.yaw_resize[0])
    yaw_c = resize_matrix(yc1 - yc0, params.yaw_resize[1])
    h_r = resize_matrix(hr1 - hr0, params.height_resize[0])
    h_c = resize_matrix(hc1 - hc0, params.height_resize[1])

    s = params.shift_match_hori
    m = params.height_resize[1]
    col_sums = np.empty((2 * s + 1, hc1 - hc0), dtype=np.float64)
    for k in range(-s, s + 1):
        # Direct sums rather than differences of one cumulative sum, which would cancel.
        kept = h_c[k:] if k >= 0 else h_c[: m + k]
        col_sums[k + s] = kept.sum(axis=0)

    if params.equal_angle:
        yaw_c = _equal_angle_matrix(params.yaw_resize[1], params.fov_deg) @ yaw_c
    yaw_idx, yaw_w = _band(yaw_c)
    trans_rows = trans_w = None
    if params.trans_band is not None:
        trans_rows = _band_rows("trans_band", params.trans_band, rows)
        trans_w = _frozen(resize_matrix(trans_rows[1] - trans_rows[0], params.yaw_resize[0]).sum(axis=0))
    h_idx, h_w = _band(h_r)
    ground = None
    if params.trans_source == "ground":
        # The yaw columns span fov_deg (its definition), so they set the focal length.
        ground = gp.build_ground(params.ground, (rows, cols),
                                 0.5 * (yc1 - yc0) / math.tan(math.radians(params.fov_deg) / 2.0),
                                 ramps=bool(params.key_points))
    return ScanlineVoKernels(
        params=params,
        image_shape=(rows, cols),
        yaw_row_weights=_frozen(yaw_r.sum(axis=0)),
        yaw_col_index=yaw_idx,
        yaw_col_weights=yaw_w,
        height_row_index=h_idx,
        height_row_weights=h_w,
        height_col_sums=_frozen(col_sums),
        yaw_rows=yaw_rows,
        yaw_cols=yaw_cols,
        height_rows=height_rows,
        height_cols=height_cols,
        same_crop=(yaw_rows, yaw_cols) == (height_rows, height_cols),
        trans_rows=trans_rows,
        trans_row_weights=trans_w,
        ground=ground,
        yaw_plan=_compare_plan(params.yaw_resize[1], params.shift_match_hori, params.precision),
        height_plan=_compare_plan(params.height_resize[0], params.shift_match_vert, params.precision),
    )


def init_state(kernels: ScanlineVoKernels) -> ScanlineVoState:
    """State before the first frame: zero profiles (spec: "Previous profiles start as zeros"),
    yaw 0, translation ``init_trans_v``, height 0."""
    p = kernels.params
    dtype = _PRECISIONS[p.precision]
    return ScanlineVoState(
        prev_col_profile=np.zeros(p.yaw_resize[1], dtype=dtype),
        prev_row_profile=np.zeros(p.height_resize[0], dtype=dtype),
        prev_trans_profile=None if kernels.trans_rows is None else np.zeros(p.yaw_resize[1], dtype=dtype),
        prev_yaw_deg=0.0,
        prev_trans_v=p.init_trans_v,
        prev_height_v=0.0,
        ground=gp.init_ground() if kernels.ground is not None else None,
    )


def _column_sums(kernels: ScanlineVoKernels, row_weights: np.ndarray, crop: np.ndarray) -> np.ndarray:
    v = row_weights @ crop
    return np.vecdot(kernels.yaw_col_weights, v.take(kernels.yaw_col_index))


def column_profile(kernels: ScanlineVoKernels, crop: np.ndarray) -> np.ndarray:
    """Raw (unnormalised) column sums of the resized yaw image, from the float64 yaw crop."""
    return _column_sums(kernels, kernels.yaw_row_weights, crop)


def trans_profile(kernels: ScanlineVoKernels, crop: np.ndarray) -> np.ndarray:
    """Raw column sums of the resized translation image (``trans_band``), from its float64 crop."""
    assert kernels.trans_row_weights is not None
    return _column_sums(kernels, kernels.trans_row_weights, crop)


def row_profile(kernels: ScanlineVoKernels, crop: np.ndarray, yaw_offset: int) -> np.ndarray:
    """Raw row sums of the resized height image after dropping the columns that raw yaw offset
    ``yaw_offset`` slid out (spec (a), Height steps 1-3), from the float64 height crop."""
    y = crop @ kernels.height_col_sums[yaw_offset + kernels.params.shift_match_hori]
    return np.vecdot(kernels.height_row_weights, y.take(kernels.height_row_index))


# The port converts gray levels with float32(v / 255) before resizing. That rounding is not a common
# factor (each level rounds differently), and the match score is a small difference of profiles near
# 1, so it moves translation by ~5e-6 relative; this table reproduces it exactly (in double, so the
# resize stays exact). cv2.LUT applies it ~4x faster than numpy fancy indexing.
_PORT_LEVELS = (np.arange(256) / 255.0).astype(np.float32).astype(np.float64)


def _pixels(crop: np.ndarray, precision: str) -> np.ndarray:
    """The crop as float64: the port's float32 gray levels, or MATLAB's exact ones (unscaled; the
    mean normalisation removes the 1/255)."""
    if precision == "float32" and crop.dtype == np.uint8:
        return cv2.LUT(crop, _PORT_LEVELS)
    return crop.astype(np.float64)


def _normalise(profile: np.ndarray, precision: str) -> np.ndarray:
    """Divide by the mean (spec: "so its mean is 1"), in the chosen precision.

    The /255 of the [0, 1] conversion is a common factor of every pixel, so this normalisation
    cancels it exactly in real arithmetic; it is not applied at all, which changes the profile by
    at most an ulp or so (tested to 1e-12). In float32 the port's order is kept: the double
    precision sums rounded to single, then divided by their single-precision mean.
    """
    if precision == "float32":
        p32 = profile.astype(np.float32)
        return p32 / np.float32(p32.mean(dtype=np.float32))
    profile /= np.add.reduce(profile) / profile.shape[0]
    return profile


def _scaled(gain: float, score: float, precision: str) -> float:
    """``gain * score`` as the port computes it (single precision when its scores are)."""
    if precision == "float32":
        return float(np.float32(gain) * np.float32(score))
    return gain * score


def step(
    kernels: ScanlineVoKernels, state: ScanlineVoState, image: np.ndarray, image_index: int
) -> tuple[ScanlineVoState, ScanlineVoResult]:
    """Process one frame.

    ``image`` is a 2-D grayscale array of ``kernels.image_shape``: uint8, or floating point in
    [0, 1] (the spec's ``im2double``). Both give the same profiles up to rounding, because the
    mean normalisation removes the 1/255 scale. ``image_index`` is the 0-based index in the sorted
    image sequence and selects the mode (spec: "not the processed-frame count").
    """
    p = kernels.params
    if not isinstance(image, np.ndarray):
        image = np.asarray(image)
    if image.ndim != 2 or image.shape != kernels.image_shape:
        raise ValueError(f"image must be 2-D of shape {kernels.image_shape}, got {image.shape}")
    if image.dtype != np.uint8 and image.dtype.kind != "f":
        raise TypeError(f"image must be uint8 or floating point, got {image.dtype}")
    mode = vo_mode(p.key_points, image_index)

    # ---- yaw and translation: column profile of the resized yaw image ----
    # One float64 copy of the crop feeds both matrix-vector products (BLAS needs float64 input,
    # and letting numpy upcast the uint8 array inside each product would convert it twice).
    (yr0, yr1), (yc0, yc1) = kernels.yaw_rows, kernels.yaw_cols
    yaw_x = _pixels(image[yr0:yr1, yc0:yc1], p.precision)
    col = column_profile(kernels, yaw_x)
    col = _normalise(col, p.precision)
    yaw_offset, yaw_score = _select(kernels.yaw_plan, col, state.prev_col_profile, p.tie_break)

    # Spec, Yaw: scale * offset * FOV / width, evaluated in that order; held when too large.
    yaw_deg = p.yaw_scale * yaw_offset * p.fov_deg / p.yaw_resize[1]
    yaw_accepted = not abs(yaw_deg) > p.max_yaw_rot_deg
    if not yaw_accepted:
        yaw_deg = state.prev_yaw_deg

    # Spec, Translation: 30 x the yaw match score; the first frame (zero previous profile) gives
    # about 30 and is rejected in favour of init_trans_v. With a band of its own, that band's score at
    # the yaw's offset (the same first-frame rule holds: its previous profile is zero too).
    trans_prof = None
    trans_score = yaw_score
    if kernels.trans_rows is not None:
        assert state.prev_trans_profile is not None
        tr0, tr1 = kernels.trans_rows
        # The band's pixels are the yaw crop's rows when it lies within them (the whole frame by default).
        trans_x = (yaw_x[tr0 - yr0 : tr1 - yr0] if yr0 <= tr0 and tr1 <= yr1
                   else _pixels(image[tr0:tr1, yc0:yc1], p.precision))
        with np.errstate(invalid="ignore", divide="ignore"):  # a blank band: handled just below
            trans_prof = _normalise(trans_profile(kernels, trans_x), p.precision)
            trans_score = _score_at(trans_prof, state.prev_trans_profile, yaw_offset)
        if not math.isfinite(trans_score):  # a blank band: rejected, as a NaN never wins the yaw match
            trans_score = _INITIAL_MIN_SCORE
    trans_v = _scaled(p.trans_scale, trans_score, p.precision)
    trans_accepted = not trans_v > p.max_trans_v
    if not trans_accepted:
        trans_v = state.prev_trans_v
    # The profile's value keeps its own hold rule (the state's memory); the ground's replaces the output.
    out_trans, ground, floor_height = trans_v, None, None
    if kernels.ground is not None:
        assert state.ground is not None
        ground, g = gp.ground_step(kernels.ground, state.ground, image, math.radians(yaw_deg), mode, trans_v)
        out_trans = p.init_trans_v if g.source == "first" else p.ground.scale * g.step
        trans_accepted = g.source in ("floor", "ramp", "turn")
        if p.height_source != "profile":
            floor_height = p.ground.scale * g.rise

    # ---- height: row profile after dropping the columns the raw yaw offset slid out ----
    if kernels.same_crop:
        height_x = yaw_x
    else:
        rows, cols = kernels.height_rows, kernels.height_cols
        height_x = _pixels(image[rows[0] : rows[1], cols[0] : cols[1]], p.precision)
    row = row_profile(kernels, height_x, yaw_offset)
    row = _normalise(row, p.precision)
    height_offset, height_score = _select(kernels.height_plan, row, state.prev_row_profile, p.tie_break)
    if height_offset < 0:
        height_score = -height_score

    if floor_height is not None:
        height_v = floor_height  # 0 on level floor and on the first frame (stages.ground_plane)
    elif mode == 0:
        # Spec, mode 0: the code computes 5*hScore for hOff > 3 and overwrites it with 0.
        height_v = 0.0
    elif mode == 1:
        if height_offset > 0:
            height_v = _scaled(p.height_scale, height_score, p.precision)
        elif state.prev_height_v > 0:
            height_v = state.prev_height_v
        else:
            height_v = 0.0
    else:
        if height_offset < 0:
            height_v = _scaled(p.height_scale, height_score, p.precision)
        elif state.prev_height_v < 0:
            height_v = state.prev_height_v
        else:
            height_v = 0.0
    height_accepted = not abs(height_v) > p.max_height_v
    if not height_accepted:
        height_v = state.prev_height_v

    new_state = ScanlineVoState(
        prev_col_profile=col,
        prev_row_profile=row,
        prev_trans_profile=trans_prof,
        prev_yaw_deg=yaw_deg,
        prev_trans_v=trans_v,
        prev_height_v=height_v,
        ground=ground,
    )
    # MATLAB's 2-entry KEY_POINT_SET variant overwrites the translation *output* with 2 after the
    # VO call (spec (a), "2-entry variant"); the VO's own previous-translation memory is untouched.
    if len(p.key_points) == 2:
        out_trans = 2.0
    result = ScanlineVoResult(
        trans_v=out_trans,
        yaw_rot_v_rad=yaw_deg * math.pi / 180.0,
        height_v=height_v,
        mode=mode,
        yaw_offset=yaw_offset,
        yaw_score=yaw_score,
        height_offset=height_offset,
        height_score=height_score,
        trans_accepted=trans_accepted,
        yaw_accepted=yaw_accepted,
        height_accepted=height_accepted,
    )
    return new_state, result
