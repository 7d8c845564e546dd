"""NeuroSLAM visual templates (local view cells): pure maths, vectorised over templates.

Specification: ``reference/neuroslam.md`` section (b) "Visual templates" (cited below as "spec"), with
the call order of section (f) and the "Port vs MATLAB" list (items 8, 11, 12).

Per frame the current image is cropped, resized to 27x48 with MATLAB's bicubic antialiased
``imresize`` (``stages.imresize``), patch-normalised over 5x5 neighbourhoods, and compared with every
stored template over 39 pixel shifts. The lowest score picks the template; above the threshold a new
template is created instead. The template's decay and ``first`` flag decide whether the cells get
energy injected at the decoded pose stored with it.

Speed. The port loops in Python over the 1296 pixels (two numpy reductions each) and over the
templates (39 slice comparisons each), so its cost is about 25 ms plus 0.28 ms per template (spec (b)
"Cost"). Here the normalisation adds one shifted view of the image per patch offset, and the matching
runs once per shift over a block of templates at a time (the templates are stacked in one preallocated
array grown by doubling), so there is no Python loop per pixel or per template. The matching first scores
every template in float32 (OpenCV's fused absolute difference over whole shifted views,
``_screen_sums``), brackets each score with a rigorous rounding bound, and re-scores in float64 only the
templates that can still be the winner (mostly one or two, gathered at every overlap at once), so the
result is bit for bit the literal float64 loop's (``best_match``). ``benchmarks/vt_speed.py`` has the
figures.

Besides the best template, a match reports the other templates that score below the threshold too
(``alternates``): NeuroSLAM keeps only the best, and nothing here depends on them, but where a view
repeats they tell the experience map which other places the view fits.

No file I/O, no framework imports.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from stages import scanline_vo as svo
from stages.imresize import resize_matrix

__all__ = [
    "DUMMY_SCORE",
    "TemplateBank",
    "VisualTemplateParams",
    "VtKernels",
    "VtResult",
    "build_kernels",
    "init_state",
    "injection_energy",
    "BankMatch",
    "best_match",
    "search_bank",
    "match_templates",
    "patch_normalise",
    "preprocess",
    "resize",
    "step",
    "describe",
    "screen_candidates",
]

# Spec (b) step 2: the all-zero dummy template 0 is never compared; its slot in the list of scores
# holds 10, so a best score of 10 or more "matches" the dummy and (being above any valid threshold)
# creates a new template.
DUMMY_SCORE = 10.0
# vt_compare_segments starts its search from this score (both versions); a template whose every
# shift scores at least this (or NaN) reports it with shift (0, 0).
_INITIAL_MIN_SCORE = 1e7
# The port adds this to the population std (spec (b), Preprocessing; Port vs MATLAB item 8).
_PORT_STD_EPS = 1e-10
# Templates compared per block: a block's difference buffer (64 x 27 x 48 doubles, 660 kB) stays in
# cache while the 39 shifts run over it.
_BLOCK = 64
# At most this many templates, the exact pass gathers every overlap at once (``_window_sums``).
_GATHERED = 8
_PATCH_STDS = ("sample", "population")
_PRECISIONS = ("float64", "float32")
_SEARCHES = ("screened", "exact")
# The screened search: descriptor bands and frequencies (see ``describe``), and the templates numbered
# just before and after the previous frame's that are always scored exactly (places come in sequences).
_BANDS = 3
_FREQS = 12
_PRIOR = (-2, 6)


def _real(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {value!r}")  # noqa: TRY004
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def _count(name: str, value: object, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an int, got {value!r}")  # noqa: TRY004
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")
    return int(value)


@dataclass(frozen=True)
class VisualTemplateParams:
    """Parameters of the visual templates. Defaults are NeuroSLAM's QUT-carpark values (spec (b)),
    with MATLAB's arithmetic; ``patch_std="population", precision="float32"`` is the Python port."""

    crop_rows: tuple[int, int] | None = None
    """Rows of the input image used for the templates, 0-based half-open ``(start, stop)``, pixels;
    None: every row (MATLAB ``VT_IMG_CROP_Y_RANGE = 1:270``, every row of NeuroSLAM's 480x270
    frames, whatever the frames' size)."""

    crop_cols: tuple[int, int] | None = None
    """Columns of the input image used for the templates, 0-based half-open, pixels; None: every
    column (MATLAB ``VT_IMG_CROP_X_RANGE = 1:480`` on 480-wide frames)."""

    resize: tuple[int, int] = (27, 48)
    """(rows, cols) the crop is resized to with MATLAB bicubic imresize, pixels
    (``VT_IMG_RESIZE_Y_RANGE``, ``VT_IMG_RESIZE_X_RANGE``). This is the template size."""

    patch_size: tuple[int, int] = (5, 5)
    """(rows, cols) of the patch-normalisation neighbourhood, resized pixels, both odd
    (``PATCH_SIZE_Y_K``, ``PATCH_SIZE_X_K``). The image is zero-padded by half a patch, so border
    patches include zeros."""

    patch_std: str = "sample"
    """Spread used by the patch normalisation: ``"sample"`` is MATLAB ``std2`` (N-1 denominator);
    ``"population"`` is the port's ``np.std`` (N denominator) plus 1e-10 (spec, Port vs MATLAB item 8:
    port scores come out about sqrt(25/24) = 2% higher)."""

    precision: str = "float64"
    """Gray levels and resized image: ``"float64"`` is MATLAB's ``im2double`` (v/255 in double);
    ``"float32"`` is the port, which keeps the image as float32(v/255) and rounds the resized
    image to float32. The resize, normalisation and scores are double precision in both."""

    shift_x: int = 5
    """Largest column shift tried by the template comparison, resized pixels (``VT_IMG_X_SHIFT``)."""

    shift_y: int = 3
    """Largest row shift tried by the template comparison, resized pixels (``VT_IMG_Y_SHIFT``)."""

    match_threshold: float = 3.4
    """A best score above this creates a new template (``VT_MATCH_THRESHOLD``). Dimensionless: the
    score is the summed absolute difference of normalised images over the overlap, divided by the
    overlap rows and multiplied by the overlap columns (spec (b), Matching). Must be in [0, 10):
    the dummy template's slot scores 10."""

    global_decay: float = 0.5
    """Subtracted from every template's decay on each matching call, floored at 0
    (``VT_GLOBAL_DECAY``); dimensionless per frame."""

    active_decay: float = 0.5
    """Decay of a new template, and added to a matched template's decay (``VT_ACTIVE_DECAY``);
    dimensionless."""

    initial_templates: int = 4
    """The first this-many calls create a template unconditionally, without matching. Both versions
    give 4: the port tests ``NUM_VT < 4`` from 0, MATLAB ``NUM_VT < 5`` from 1 (the dummy counts)."""

    inject_energy: float = 0.1
    """Peak energy a re-entered template injects into the cells (``YAW_HEIGHT_HDC_VT_INJECT_ENERGY``
    and ``GC_VT_INJECT_ENERGY``, both 0.1), in units of the cells' activity (which sums to 1)."""

    inject_decay_gain: float = 1.2
    """Gain on the template's decay in the injection energy
    ``inject_energy / inject_ceiling * (inject_ceiling - exp(inject_decay_gain * decay))``;
    dimensionless (1.2 in both versions)."""

    inject_ceiling: float = 30.0
    """The 30 of the injection energy formula above; dimensionless, > 0."""

    search: str = "screened"
    """``"exact"``: every stored template is scored over every shift (NeuroSLAM's search, cost linear in
    the number of templates). ``"screened"``: a shift-invariant descriptor of each template (``describe``)
    ranks the bank with one matrix product, and only the ``screen`` nearest, plus the templates numbered
    next to the previous frame's, are scored exactly; the winner is the exact winner whenever it is among
    them (``benchmarks/vt_speed.py`` measures how often it is not)."""

    screen: int = 32
    """Templates kept by the screened search's descriptor ranking (the exact score decides among them)."""

    fov_deg: float | None = None
    """Horizontal field of view of ``crop_cols``, degrees: it turns the best shift's columns into the yaw
    of the view relative to its template's view (``view_yaw``, ``/vt/match``'s ``view_yaw_rad``). None:
    the VO's ``vo.fov_deg`` (``resolved``: of the same run, else as the input recording's VO was run,
    else the VO's default), which is the field of view of these columns while ``vo.yaw_cols`` and
    ``crop_cols`` are the same (both every column by default); with other crops, give it."""

    alternates: int = 8
    """On a match, up to this many other templates that also score below ``match_threshold`` are
    reported (lowest score first; 0 reports none). They change nothing here: where the view repeats (a
    door every few metres) the best template may be another repetition's, and the experience map uses
    them to stay on the place it is already at. With ``search="screened"`` only screened templates
    are scored, so an alternate outside the screen is not reported."""

    def __post_init__(self) -> None:
        for name in ("crop_rows", "crop_cols"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, svo._check_range(name, getattr(self, name)))
        for name in ("resize", "patch_size"):
            object.__setattr__(self, name, svo._check_size(name, getattr(self, name)))
        if self.patch_size[0] % 2 == 0 or self.patch_size[1] % 2 == 0:
            raise ValueError(f"patch_size entries must be odd (the patch is centred), got {self.patch_size}")
        if self.patch_std not in _PATCH_STDS:
            raise ValueError(f"patch_std must be one of {_PATCH_STDS}, got {self.patch_std!r}")
        if self.precision not in _PRECISIONS:
            raise ValueError(f"precision must be one of {_PRECISIONS}, got {self.precision!r}")
        for name, limit in (("shift_y", self.resize[0]), ("shift_x", self.resize[1])):
            value = _count(name, getattr(self, name), 0)
            # A shift equal to the template size would leave no overlap to compare.
            if value >= limit:
                raise ValueError(f"{name} must be < {limit} (the resized size), got {value}")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "initial_templates", _count("initial_templates", self.initial_templates, 0))
        for name in ("match_threshold", "global_decay", "active_decay", "inject_energy", "inject_decay_gain",
                     "inject_ceiling"):
            value = _real(name, getattr(self, name))
            if value < 0.0:
                raise ValueError(f"{name} must be >= 0, got {value}")
            object.__setattr__(self, name, value)
        if not self.match_threshold < DUMMY_SCORE:
            raise ValueError(f"match_threshold must be < {DUMMY_SCORE} (the dummy template's score, which "
                             f"would otherwise be matched), got {self.match_threshold}")
        if self.inject_ceiling == 0.0:
            raise ValueError("inject_ceiling must be > 0, got 0.0")
        if self.search not in _SEARCHES:
            raise ValueError(f"search must be one of {_SEARCHES}, got {self.search!r}")
        object.__setattr__(self, "screen", _count("screen", self.screen, 1))
        object.__setattr__(self, "alternates", _count("alternates", self.alternates, 0))
        if self.fov_deg is not None:
            fov = _real("fov_deg", self.fov_deg)
            if not 0.0 < fov < 180.0:
                raise ValueError(f"fov_deg must be in (0, 180) degrees, got {fov}")
            object.__setattr__(self, "fov_deg", fov)

    def resolved(self, upstream: Mapping[str, Mapping[str, Any]]) -> VisualTemplateParams:
        """These parameters with ``fov_deg`` None replaced by the VO's field of view: ``upstream`` maps a
        stage name to its parameters as plain values (this run's, over those the input was made with);
        without a ``vo`` entry, the VO's defaults. Refuses (ValueError) when the VO's yaw crop and
        ``crop_cols`` differ, since the VO's field of view then covers other columns."""
        if self.fov_deg is not None:
            return self
        vo = upstream.get("vo", {})
        yaw_cols = vo.get("yaw_cols", svo.ScanlineVoParams.yaw_cols)
        if (None if yaw_cols is None else tuple(yaw_cols)) != self.crop_cols:
            raise ValueError(f"fov_deg: vo.yaw_cols {yaw_cols} and vt.crop_cols {self.crop_cols} differ, so "
                             f"vo.fov_deg is not the field of view of the templates' columns; set vt.fov_deg")
        return replace(self, fov_deg=float(vo.get("fov_deg", svo.ScanlineVoParams.fov_deg)))


# --------------------------------------------------------------------------------------------
# Kernels, state, result
# --------------------------------------------------------------------------------------------


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class VtKernels:
    """Everything precomputed from the parameters and the input image shape."""

    params: VisualTemplateParams
    """The parameters these kernels were built for."""

    image_shape: tuple[int, int]
    """(rows, cols) of the input images, pixels."""

    crop_rows: tuple[int, int]
    """``params.crop_rows`` for this image size (None resolved to every row)."""

    crop_cols: tuple[int, int]
    """``params.crop_cols`` for this image size."""

    row_resize: np.ndarray
    """MATLAB imresize matrix of the crop's rows, shape (resize[0], crop rows)."""

    col_resize: np.ndarray
    """MATLAB imresize matrix of the crop's columns, shape (resize[1], crop cols)."""

    shift_y: np.ndarray
    """Signed row shift of each of the 39 candidates, in the spec's scan order: (dy, dx) for
    dy = 0..shift_y, dx = 0..shift_x, then (-dy, -dx) for dy, dx >= 1. A positive shift compares
    ``cur[dy:, dx:]`` with ``template[:rows-dy, :cols-dx]``."""

    shift_x: np.ndarray
    """Signed column shift of each candidate, same order as ``shift_y``."""

    overlap_rows: np.ndarray
    """Rows of the overlap of each candidate (rows - |dy|), float64."""

    overlap_cols: np.ndarray
    """Columns of the overlap of each candidate (cols - |dx|), float64."""

    screen_index: np.ndarray
    """(candidates, rows * cols) for the float32 screen (``_screen_sums``): per shift, the index into the
    current image's flattened pixels of the pixel each template pixel is compared with, or rows * cols
    (a zero appended to them) where the template pixel lies outside the overlap."""

    outside_mask: np.ndarray
    """(candidates, rows * cols) float64: 1 where a template pixel lies outside the candidate's overlap."""

    overlap_cur: np.ndarray
    """Every candidate's overlap in turn, row by row: the current image's flat pixel indices (for
    ``_window_sums`` on a few templates)."""

    overlap_template: np.ndarray
    """The template's flat pixel indices paired with ``overlap_cur``."""

    overlap_starts: np.ndarray
    """(candidates + 1,) where each candidate's overlap starts in ``overlap_cur``, and the end."""


class _Store:
    """Append-only buffers shared by successive states (grown by doubling).

    Rows below a state's ``count`` are never rewritten, so an older state still sees exactly its own
    templates; a state appending while the store already holds more rows than it knows of (a branch
    from an older state) copies the store first.
    """

    __slots__ = ("cells", "desc", "filled", "l1", "outside", "outside_mask", "templates", "templates32")

    def __init__(self, capacity: int, shape: tuple[int, int], outside_mask: np.ndarray) -> None:
        self.desc = np.zeros((capacity, 2 * _BANDS * _FREQS), dtype=np.float64)  # for the screened search
        self.templates = np.zeros((capacity, *shape), dtype=np.float64)
        self.templates32 = np.zeros((capacity, *shape), dtype=np.float32)  # for best_match's screening
        self.l1 = np.zeros(capacity, dtype=np.float64)  # sum |template|, for best_match's bound
        self.outside_mask = outside_mask
        # sum |float32 template| outside each shift's overlap, for the screen (``_screen_sums``)
        self.outside = np.zeros((capacity, outside_mask.shape[0]), dtype=np.float64)
        self.cells = np.zeros((capacity, 5), dtype=np.float64)
        self.filled = 0

    def append(self, row: int, template: np.ndarray, cells: np.ndarray) -> None:
        self.templates[row] = template
        self.templates32[row] = template
        self.l1[row] = np.abs(template).sum()
        self.outside[row] = _outside_sums(self.outside_mask, self.templates32[row : row + 1])[0]
        self.desc[row] = describe(template)
        self.cells[row] = cells
        self.filled = row + 1

    def copy(self, rows: int, capacity: int) -> _Store:
        new = _Store(capacity, self.templates.shape[1:], self.outside_mask)  # type: ignore[arg-type]
        for name in ("templates", "templates32", "l1", "outside", "desc", "cells"):
            getattr(new, name)[:rows] = getattr(self, name)[:rows]
        new.filled = rows
        return new


@dataclass(frozen=True, eq=False)
class TemplateBank:
    """The templates and NeuroSLAM's per-template bookkeeping (``VT``, ``NUM_VT``, ``PREV_VT_ID``).

    Template id k (1-based) lives at row k-1; the dummy template 0 is not stored.
    """

    store: _Store
    """Shared append-only buffers holding the normalised templates and their stored cells."""

    count: int
    """Number of templates (``NUM_VT`` of the port)."""

    decay: np.ndarray
    """Decay of each template, shape (count,), dimensionless."""

    first: np.ndarray
    """``first`` flag of each template, shape (count,): True until the template is matched on a frame
    whose previous template was a different one; only templates with it cleared inject energy."""

    prev_id: int
    """Template id returned by the previous call (``PREV_VT_ID``; 0 before the first call)."""

    calls: int
    """Number of calls so far (frames seen)."""

    @property
    def templates(self) -> np.ndarray:
        """The normalised templates, shape (count, rows, cols), read-only view."""
        view = self.store.templates[: self.count]
        view.flags.writeable = False
        return view

    @property
    def cells(self) -> np.ndarray:
        """Cell state stored with each template: (gc x, gc y, gc z, hdc yaw, hdc height), cells; shape
        (count, 5), read-only view."""
        view = self.store.cells[: self.count]
        view.flags.writeable = False
        return view


@dataclass(frozen=True)
class VtResult:
    """One call's outcome."""

    template_id: int
    """Matched or created template, 1-based."""

    created: bool
    """Whether the template was created at this call."""

    score: float
    """Best score against the templates stored before this call (NeuroSLAM's ``diff``), or
    ``DUMMY_SCORE`` when none scored lower. Computed on the unconditional first calls too, where it
    decides nothing."""

    best_id: int
    """Stored template that reached ``score`` (0: none, i.e. the dummy); equals ``template_id`` on a
    match."""

    shift_y: int
    """Signed row shift of ``best_id``'s best comparison, resized pixels (0 when ``best_id`` is 0)."""

    shift_x: int
    """Signed column shift of ``best_id``'s best comparison, resized pixels: positive means the
    current image's content sits at higher column indices than the template's."""

    num_templates: int
    """Templates stored after this call."""

    inject: bool
    """NeuroSLAM's injection rule: the template was matched (not created) and its ``first`` flag is
    cleared."""

    energy: float
    """Energy to inject at the template's stored cells: ``injection_energy(decay)`` when ``inject``
    and positive (the cells add it only when positive), else 0."""

    decay: float
    """The template's decay after this call."""

    cells: tuple[float, float, float, float, float]
    """Cells stored with the template: (gc x, gc y, gc z, hdc yaw, hdc height)."""

    alternates: tuple[int, ...] = ()
    """On a match, the other templates (1-based) scoring below the threshold, lowest score first, at
    most ``params.alternates``; empty on a creation."""

    alternate_scores: tuple[float, ...] = ()
    """Their scores."""

    view_yaw: float = 0.0
    """Yaw of the view relative to ``template_id``'s view, radians, counter-clockwise positive as the VO's
    (``view_yaw``); 0 on a creation (the view is the template's own)."""


def _shift_table(max_y: int, max_x: int) -> tuple[np.ndarray, np.ndarray]:
    """Signed (dy, dx) of every candidate in vt_compare_segments's scan order (spec (b), Matching):
    mixed-sign shifts are never tried."""
    pos = [(dy, dx) for dy in range(max_y + 1) for dx in range(max_x + 1)]
    neg = [(-dy, -dx) for dy in range(1, max_y + 1) for dx in range(1, max_x + 1)]
    table = np.array(pos + neg, dtype=np.int64).reshape(-1, 2)
    return table[:, 0], table[:, 1]


def build_kernels(params: VisualTemplateParams, image_shape: tuple[int, int]) -> VtKernels:
    """Precompute the resize matrices and the shift table for images of ``image_shape`` = (rows, cols)."""
    if len(image_shape) != 2:
        raise ValueError(f"image_shape must be (rows, cols), got {image_shape!r}")
    rows, cols = (int(v) for v in image_shape)
    r0, r1 = crop_rows = svo.crop_range("crop_rows", params.crop_rows, rows, "height")
    c0, c1 = crop_cols = svo.crop_range("crop_cols", params.crop_cols, cols, "width")
    sy, sx = _shift_table(params.shift_y, params.shift_x)
    index = _screen_index(params.resize, sy, sx)
    inside = index < index.shape[1]
    return VtKernels(
        params=params,
        image_shape=(rows, cols),
        crop_rows=crop_rows,
        crop_cols=crop_cols,
        row_resize=_frozen(resize_matrix(r1 - r0, params.resize[0])),
        col_resize=_frozen(resize_matrix(c1 - c0, params.resize[1])),
        shift_y=_frozen(sy),
        shift_x=_frozen(sx),
        overlap_rows=_frozen((params.resize[0] - np.abs(sy)).astype(np.float64)),
        overlap_cols=_frozen((params.resize[1] - np.abs(sx)).astype(np.float64)),
        screen_index=_frozen(index),
        outside_mask=_frozen((~inside).astype(np.float64)),
        overlap_cur=_frozen(index[inside]),
        overlap_template=_frozen(np.nonzero(inside)[1]),
        overlap_starts=_frozen(np.concatenate([[0], np.cumsum(inside.sum(axis=1))])),
    )


def _screen_index(shape: tuple[int, int], sy: np.ndarray, sx: np.ndarray) -> np.ndarray:
    """``VtKernels.screen_index``: template pixel (y, x) meets the current image's (y + dy, x + dx)."""
    rows, cols = shape
    y, x = np.mgrid[0:rows, 0:cols]
    index = np.full((len(sy), rows * cols), rows * cols, dtype=np.intp)
    for j, (dy, dx) in enumerate(zip(sy.tolist(), sx.tolist(), strict=True)):
        yy, xx = y + dy, x + dx
        inside = ((yy >= 0) & (yy < rows) & (xx >= 0) & (xx < cols)).ravel()
        index[j, inside] = (yy * cols + xx).ravel()[inside]
    return index


def init_state(kernels: VtKernels, capacity: int = 64) -> TemplateBank:
    """No templates yet, ``PREV_VT_ID = 0``; room for ``capacity`` templates before the first growth."""
    capacity = _count("capacity", capacity, 1)
    empty = np.zeros(0, dtype=np.float64)
    empty.setflags(write=False)
    no_flags = np.zeros(0, dtype=bool)
    no_flags.setflags(write=False)
    return TemplateBank(_Store(capacity, kernels.params.resize, kernels.outside_mask), 0, empty, no_flags, 0, 0)


# --------------------------------------------------------------------------------------------
# Preprocessing
# --------------------------------------------------------------------------------------------


def resize(kernels: VtKernels, crop: np.ndarray) -> np.ndarray:
    """MATLAB ``imresize(crop, resize)`` of a float64 crop, bit for bit as ``stages.imresize.imresize``
    computes it (same products in the same order, with the matrices prebuilt; NeuroSLAM's
    270x480 -> 27x48 has equal scales, so rows go first)."""
    p = kernels.params
    if p.resize[0] / crop.shape[0] <= p.resize[1] / crop.shape[1]:
        return (kernels.row_resize @ crop) @ kernels.col_resize.T
    return kernels.row_resize @ (crop @ kernels.col_resize.T)


def preprocess(kernels: VtKernels, image: np.ndarray) -> np.ndarray:
    """Crop and resize a grayscale image to the template size (spec (b), Preprocessing), float64.

    ``image`` is uint8 or floating point in [0, 1]. uint8 levels become floats in [0, 1] the way the
    VO's ``precision`` does: the port's float32(v/255) (``scanline_vo._pixels``) or MATLAB's v/255.
    With ``precision="float32"`` the resized image is rounded to float32, as the port's imresize
    returns it.
    """
    p = kernels.params
    if not isinstance(image, np.ndarray):
        image = np.asarray(image)
    if image.ndim != 2 or image.shape != kernels.image_shape:
        raise ValueError(f"image must be 2-D of shape {kernels.image_shape}, got {image.shape}")
    crop = image[kernels.crop_rows[0] : kernels.crop_rows[1], kernels.crop_cols[0] : kernels.crop_cols[1]]
    if crop.dtype == np.uint8:
        # _pixels gives the port's float32(v/255) levels exactly, and the unscaled levels for float64
        # (the VO's mean normalisation cancels 1/255); MATLAB's im2double is v/255.
        x = svo._pixels(crop, p.precision)
        if p.precision == "float64":
            x = x / 255.0
    elif crop.dtype.kind == "f":
        x = crop.astype(np.float32 if p.precision == "float32" else np.float64).astype(np.float64)
    else:
        raise TypeError(f"image must be uint8 or floating point, got {image.dtype}")
    small = resize(kernels, x)
    if p.precision == "float32":
        small = small.astype(np.float32).astype(np.float64)
    return small


def _patch_sums(padded: np.ndarray, shape: tuple[int, ...], patch: tuple[int, int],
                mean: np.ndarray | None = None) -> np.ndarray:
    """Every pixel's patch sum of ``padded`` (or, given ``mean``, of its squared deviations from it): a
    row's offsets added left to right, then the rows top to bottom, the order in which ``sum(axis=(2, 3))``
    of the strided window view adds them (bit for bit, at a third less cost: 25 shifted views, no 4-D
    temporaries)."""
    rows, cols = shape
    total = None
    for dy in range(patch[0]):
        line = None
        for dx in range(patch[1]):
            view = padded[dy : dy + rows, dx : dx + cols]
            if mean is not None:
                view = np.square(view - mean)
            line = view.copy() if line is None else np.add(line, view, out=line)
        total = line if total is None else np.add(total, line, out=total)
    assert total is not None
    return total


def patch_normalise(params: VisualTemplateParams, small: np.ndarray) -> np.ndarray:
    """``(pixel - mean(patch)) / std(patch) / 255`` over zero-padded patches (spec (b), steps 1-3).

    All patches at once: each of the patch's offsets is one shifted view of the padded image, and the
    mean and spread are taken two-pass (mean first, then squared deviations), as ``np.std`` and MATLAB
    ``std2`` do. Box sums of x and x^2 would be cheaper but cancel badly on flat patches.
    ``"sample"`` divides by the N-1 std (MATLAB) and maps a zero-spread patch to 0, where MATLAB
    would produce NaN; ``"population"`` divides by the N std plus 1e-10 (the port).
    """
    ky, kx = params.patch_size
    py, px = ky // 2, kx // 2
    padded = np.zeros((small.shape[0] + 2 * py, small.shape[1] + 2 * px), dtype=np.float64)
    padded[py : py + small.shape[0], px : px + small.shape[1]] = small
    n = ky * kx
    mean = _patch_sums(padded, small.shape, (ky, kx)) / n
    ss = _patch_sums(padded, small.shape, (ky, kx), mean)
    centred = small - mean
    if params.patch_std == "population":
        return centred / (np.sqrt(ss / n) + _PORT_STD_EPS) / 255.0
    std = np.sqrt(ss / (n - 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        out = centred / std / 255.0
    out[std == 0.0] = 0.0
    return out


# --------------------------------------------------------------------------------------------
# Matching
# --------------------------------------------------------------------------------------------


def _window_sums(kernels: VtKernels, current: np.ndarray, templates: np.ndarray) -> np.ndarray:
    """``sum|cur - template|`` over each candidate's overlap, shape (n, 39), float64.

    The per-template sums run over contiguous memory, in the overlap's row-major order, so each is the
    same pairwise sum ``np.sum`` takes of the port's slice. A few templates (the screen's survivors,
    mostly one or two) are gathered at every overlap at once, one difference and one sum per candidate;
    more go shift by shift over blocks of templates, which stay in cache.
    """
    n = templates.shape[0]
    rows, cols = kernels.params.resize
    dtype = templates.dtype
    sums = np.empty((n, kernels.shift_y.shape[0]), dtype=dtype)
    if n <= _GATHERED:
        diff = np.subtract(current.ravel().take(kernels.overlap_cur),
                           templates.reshape(n, rows * cols).take(kernels.overlap_template, axis=1))
        np.abs(diff, out=diff)
        e = kernels.overlap_starts.tolist()
        for j in range(len(e) - 1):
            np.add.reduce(diff[:, e[j] : e[j + 1]], axis=1, out=sums[:, j])
        return sums
    block_size = _BLOCK
    buf = np.empty(min(n, block_size) * rows * cols, dtype=dtype)
    for start in range(0, n, block_size):
        block = templates[start : start + block_size]
        b = block.shape[0]
        for j, (dy, dx) in enumerate(zip(kernels.shift_y.tolist(), kernels.shift_x.tolist(), strict=True)):
            h, w = rows - abs(dy), cols - abs(dx)
            if dy >= 0:
                cur, tmpl = current[dy:, dx:], block[:, :h, :w]
            else:
                cur, tmpl = current[:h, :w], block[:, -dy:, -dx:]
            diff = buf[: b * h * w].reshape(b, h, w)
            np.subtract(cur, tmpl, out=diff)
            np.abs(diff, out=diff)
            sums[start : start + b, j] = np.add.reduce(diff.reshape(b, h * w), axis=1)
    return sums


def match_templates(kernels: VtKernels, current: np.ndarray, templates: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Best score and shift index of ``current`` against each template (``vt_compare_segments``).

    Score of shift (dy, dx), as coded in both versions: ``sum|diff| / (rows-|dy|) * (cols-|dx|)``.
    The precedence makes it mean-abs-diff x (cols-|dx|)^2 rather than a mean; it is kept because the
    threshold 3.4 was tuned on it (spec (b): "Both versions have this quirk. It slightly favours large
    dx"). Each template's best is the first lowest score in scan order (strict ``<`` from 1e7); NaN
    never wins. Returns ``(scores, index)``, shapes (n,), ``index`` into ``kernels.shift_y/shift_x``
    (-1 when no shift scored below 1e7). Float64, bit for bit the literal per-template loop.
    """
    n = templates.shape[0]
    scores = _window_sums(kernels, current, np.asarray(templates, dtype=np.float64))
    scores /= kernels.overlap_rows
    scores *= kernels.overlap_cols
    scores[np.isnan(scores)] = np.inf
    index = np.argmin(scores, axis=1) if scores.shape[1] else np.zeros(n, dtype=np.intp)
    best = scores[np.arange(n), index]
    none = ~(best < _INITIAL_MIN_SCORE)
    best[none] = _INITIAL_MIN_SCORE
    index[none] = -1
    return best, index


def _outside_sums(outside_mask: np.ndarray, templates32: np.ndarray) -> np.ndarray:
    """(n, candidates) float64: each float32 template's ``sum |t|`` outside each candidate's overlap."""
    flat = templates32.reshape(templates32.shape[0], -1)
    return np.abs(flat).astype(np.float64) @ outside_mask.T


def _screen_sums(kernels: VtKernels, current: np.ndarray, templates32: np.ndarray, outside: np.ndarray
                 ) -> np.ndarray:
    """(n, candidates) float64: ``_window_sums`` of the float32 images, to within the rounding bound below.

    Each shift's view of the current image is gathered whole, zero outside the overlap, so one fused
    absolute difference (OpenCV's, over every template at once) and one row sum per shift cover all
    pixels; the zeros add each template's ``|t|`` outside the overlap, which ``outside`` (float64, from
    ``_outside_sums``) takes back. About half the cost of the sliced difference on 40 templates, and
    within the same bound: the extra terms are exact, and the bound holds for any summation order.
    """
    n = templates32.shape[0]
    views = np.append(current.astype(np.float32).ravel(), np.float32(0.0))[kernels.screen_index]
    sums = np.empty((kernels.screen_index.shape[0], n), dtype=np.float32)
    tiled = np.empty((min(n, 2 * _BLOCK), views.shape[1]), dtype=np.float32)
    for start in range(0, n, 2 * _BLOCK):  # blocks of templates whose views stay in cache
        flat = np.ascontiguousarray(templates32[start : start + 2 * _BLOCK].reshape(-1, views.shape[1]))
        tile = tiled[: flat.shape[0]]
        for j, view in enumerate(views):
            tile[:] = view
            sums[j, start : start + flat.shape[0]] = cv2.reduce(cv2.absdiff(tile, flat), 1, cv2.REDUCE_SUM)[:, 0]
    return sums.T.astype(np.float64) - outside


# Screening in single precision. For one overlap of m terms, with a, b the float64 images and u = 2^-24:
# rounding a and b to float32 and subtracting moves each |a - b| by at most (2u + u^2)(|a| + |b|), and
# summing m terms in any order moves the sum by at most (m-1)u / (1 - (m-1)u) times the sum of the terms.
# So |S32 - S64| <= 1.01 (m + 2) u (L1(a) + L1(b)) for m <= 1e4; the 1% covers the denominator, the
# float64 sum's own error (below 1e-12 of the bound) and evaluating the bracket in double. L1 over the
# whole images bounds L1 over any overlap. ``_screen_sums`` sums whole views (m = rows x cols terms, the
# ones outside the overlap |0 - t| = |t| exactly) and subtracts those in float64, within the same bound.
_U32 = 2.0**-24
_SCREEN_MIN = 24  # fewer templates: the exact pass alone is cheaper than screening


def best_match(kernels: VtKernels, current: np.ndarray, templates: np.ndarray, templates32: np.ndarray,
               l1: np.ndarray) -> tuple[int, float, int]:
    """The template with the lowest score, its score and shift index: exactly what ``match_templates``
    followed by a first-index argmin returns, at about half the cost for large banks (``search_bank``
    without the templates below a score). Returns ``(row, score, shift index)``.
    """
    m = search_bank(kernels, current, templates, templates32, l1)
    return m.row, m.score, m.shift_index


@dataclass(frozen=True)
class BankMatch:
    """``search_bank``'s answer: the winner and the other templates below the asked score."""

    row: int
    """Row of the lowest-scoring template (the first such row on a tie)."""

    score: float
    """Its score."""

    shift_index: int
    """Its best shift, an index into ``kernels.shift_y/shift_x`` (-1: no shift scored)."""

    below_rows: np.ndarray
    """The other rows scoring below ``below``, lowest score first (ties to the lower row)."""

    below_scores: np.ndarray
    """Their scores."""


def search_bank(kernels: VtKernels, current: np.ndarray, templates: np.ndarray, templates32: np.ndarray,
                l1: np.ndarray, below: float = -math.inf, outside: np.ndarray | None = None) -> BankMatch:
    """The lowest-scoring template, and every other template scoring below ``below``, with the scores
    ``match_templates`` gives (bit for bit).

    A float32 pass brackets every template's best score within a rigorous rounding bound (comment
    above); only templates whose lower bound does not exceed the lowest upper bound (or ``below``) can
    be the winner, tie with it or score below ``below``, and only those are scored again in float64.
    ``templates32`` and ``l1`` are the float32 copies and the L1 norms of ``templates``; ``outside`` their
    ``_outside_sums`` (computed here when None; the bank keeps them).
    """
    n = templates.shape[0]
    rows, cols = kernels.params.resize
    if n < _SCREEN_MIN:
        candidates = np.arange(n)
    else:
        if outside is None:
            outside = _outside_sums(kernels.outside_mask, templates32)
        approx = _screen_sums(kernels, current, templates32, outside)
        terms = rows * cols
        margin = 1.01 * (terms + 2) * _U32 * (float(np.abs(current).sum()) + l1) + 1e-300
        low = np.maximum(approx - margin[:, None], 0.0)
        low /= kernels.overlap_rows
        low *= kernels.overlap_cols
        high = approx + margin[:, None]
        high /= kernels.overlap_rows
        high *= kernels.overlap_cols
        lower = low.min(axis=1)
        upper = high.min(axis=1)
        if not (np.isfinite(lower).all() and np.isfinite(upper).all()):
            candidates = np.arange(n)
        else:
            candidates = np.flatnonzero(lower <= max(float(upper.min()), below))
    scores, index = match_templates(kernels, current, templates[candidates])
    i = int(np.argmin(scores))  # candidates ascend, so the first index still wins ties
    others = np.flatnonzero(scores < below)
    others = others[others != i]
    others = others[np.argsort(scores[others], kind="stable")]
    return BankMatch(int(candidates[i]), float(scores[i]), int(index[i]), candidates[others], scores[others])


def describe(image: np.ndarray) -> np.ndarray:
    """A shift-tolerant descriptor of a normalised template for the screened search: the image in
    ``_BANDS`` horizontal bands, each band's mean column profile of the signed and of the absolute values,
    and of each profile the magnitudes of its first ``_FREQS`` Fourier coefficients (a column shift, the
    template comparison's main freedom, changes a Fourier magnitude only through the profile's ends)."""
    rows = image.shape[0] // _BANDS
    bands = image[: rows * _BANDS].reshape(_BANDS, rows, image.shape[1])
    prof = np.concatenate([bands.mean(axis=1), np.abs(bands).mean(axis=1)])
    return np.abs(np.fft.rfft(prof, axis=1))[:, :_FREQS].ravel()


def screen_candidates(desc: np.ndarray, query: np.ndarray, keep: int, prev_id: int) -> np.ndarray:
    """Rows of the ``keep`` descriptors nearest ``query`` (squared Euclidean, ties to the lower row),
    together with the rows of the templates numbered ``_PRIOR`` around ``prev_id``; ascending, unique."""
    n = desc.shape[0]
    d = np.einsum("ij,ij->i", desc, desc) - 2.0 * (desc @ query)
    top = np.argsort(d, kind="stable")[:keep]  # stable: exact ties go to the lower row
    if prev_id > 0:
        near = np.arange(prev_id - 1 + _PRIOR[0], prev_id + _PRIOR[1])
        top = np.concatenate([top, near[(near >= 0) & (near < n)]])
    return np.unique(top)


def injection_energy(params: VisualTemplateParams, decay: float) -> float:
    """NeuroSLAM's injected energy ``E * 1/30 * (30 - exp(1.2 decay))`` (spec (c) step 1, (d) step 1),
    evaluated in the coded order. With the default decays a matched template always has decay 0.5,
    so this is always 0.1 * (30 - e^0.6) / 30 = 0.0939 (spec (b))."""
    c = params.inject_ceiling
    return params.inject_energy * 1.0 / c * (c - math.exp(params.inject_decay_gain * decay))


def _appended(bank: TemplateBank, template: np.ndarray, cells: np.ndarray) -> _Store:
    """The store with the bank's next row written, copied first when shared or full."""
    store = bank.store
    n = bank.count
    capacity = store.templates.shape[0]
    if store.filled != n or n == capacity:
        store = store.copy(n, 2 * capacity if n == capacity else capacity)
    store.append(n, template, cells)
    return store


def step(kernels: VtKernels, state: TemplateBank, image: np.ndarray,
         cells: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
         ) -> tuple[TemplateBank, VtResult]:
    """One call of ``visual_template`` (spec (b), Per-frame rule), including the main loop's
    ``PREV_VT_ID = vt_id`` (spec (f) step 10).

    ``cells`` is the decoded pose to store with a new template: (gc x, gc y, gc z, hdc yaw, hdc
    height) in cells, from the *previous* frame's iterations (spec (f) step 5).
    """
    p = kernels.params
    current = patch_normalise(p, preprocess(kernels, image))
    stored = np.asarray(cells, dtype=np.float64)
    if stored.shape != (5,):
        raise ValueError(f"cells must be 5 numbers (gc x, y, z, hdc yaw, height), got shape {stored.shape}")

    n = state.count
    below = p.match_threshold if p.alternates else -math.inf
    alt_rows, alt_scores = np.zeros(0, np.int64), np.zeros(0)
    if n:
        if p.search == "screened" and n > p.screen + _PRIOR[1] - _PRIOR[0]:
            rows = screen_candidates(state.store.desc[:n], describe(current), p.screen, state.prev_id)
            m = search_bank(kernels, current, state.templates[rows], state.store.templates32[rows],
                            state.store.l1[rows], below, state.store.outside[rows])
        else:  # the whole bank, as views (no copy)
            rows = np.arange(n)
            m = search_bank(kernels, current, state.templates, state.store.templates32[:n], state.store.l1[:n],
                            below, state.store.outside[:n])
        k, best_score, j = int(rows[m.row]), m.score, m.shift_index
        alt_rows, alt_scores = rows[m.below_rows[: p.alternates]], m.below_scores[: p.alternates]
    else:
        k, best_score, j = -1, math.inf, -1
    # The dummy's 10 sits first in the list of scores, so it wins ties (spec (b) step 2).
    if best_score < DUMMY_SCORE:
        diff, best_id = best_score, k + 1
        shift_y, shift_x = (int(kernels.shift_y[j]), int(kernels.shift_x[j])) if j >= 0 else (0, 0)
    else:
        diff, best_id, shift_y, shift_x = DUMMY_SCORE, 0, 0, 0

    decay = state.decay.copy()
    first = state.first.copy()
    if state.calls < p.initial_templates:
        # Unconditional creation: only the newest template (or the dummy) decays, as in MATLAB
        # (VT(NUM_VT).decay). The port zeroes any non-zero result instead of a negative one (Port vs
        # MATLAB item 11); with equal global and active decays both leave 0.
        if n:
            decay[n - 1] = max(decay[n - 1] - p.global_decay, 0.0)
        create = True
    else:
        np.maximum(decay - p.global_decay, 0.0, out=decay)
        create = diff > p.match_threshold

    if create:
        store = _appended(state, current, stored)
        decay = np.append(decay, p.active_decay)
        first = np.append(first, True)
        vt_id, count = n + 1, n + 1
    else:
        store, vt_id, count = state.store, best_id, n
        decay[vt_id - 1] += p.active_decay
        if state.prev_id != vt_id:
            first[vt_id - 1] = False
    decay.setflags(write=False)
    first.setflags(write=False)

    inject = (not create) and not bool(first[vt_id - 1])
    energy = injection_energy(p, float(decay[vt_id - 1])) if inject else 0.0
    new = TemplateBank(store, count, decay, first, vt_id, state.calls + 1)
    result = VtResult(
        template_id=vt_id,
        created=bool(create),
        score=float(diff),
        best_id=best_id,
        shift_y=shift_y,
        shift_x=shift_x,
        num_templates=count,
        inject=inject,
        energy=energy if energy > 0.0 else 0.0,
        decay=float(decay[vt_id - 1]),
        cells=tuple(float(v) for v in store.cells[vt_id - 1]),  # type: ignore[arg-type]
        alternates=() if create else tuple(int(r) + 1 for r in alt_rows),
        alternate_scores=() if create else tuple(float(v) for v in alt_scores),
        view_yaw=0.0 if create else view_yaw(p, shift_x),
    )
    return new, result


def view_yaw(params: VisualTemplateParams, shift_x: float) -> float:
    """Yaw of a view relative to the template it matched at column shift ``shift_x`` (resized pixels),
    radians, counter-clockwise positive. A camera turned left sees the scene move right, to higher columns
    (``VtResult.shift_x``); through the pinhole whose ``fov_deg`` spans the crop's ``resize[1]`` columns,
    a shift of s columns at the centre is ``atan(s / f)``, f the focal length in those columns. This is
    the relative angle OpenRatSLAM's experience map gives a link to a re-entered experience. Without a
    resolved ``fov_deg`` (outside a run), the VO's default."""
    # The dataclass's field default, not an instance: building the VO's parameters costs ~30 us a match.
    fov = params.fov_deg if params.fov_deg is not None else svo.ScanlineVoParams.fov_deg
    focal = 0.5 * params.resize[1] / math.tan(math.radians(0.5 * fov))
    return math.atan(float(shift_x) / focal)
