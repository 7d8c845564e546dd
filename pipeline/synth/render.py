"""A vectorized 2.5-D raycaster: one ray per image column against every wall segment at once, then
a per-pixel choice between the wall column and the floor or ceiling plane.

Camera: a level pinhole (no pitch or roll) with a horizontal field of view ``fov_deg``; image column
``c`` looks along ``forward + (c - cx) / f * right`` and row ``r`` at height ``z - (r - cy) / f * t`` at
forward depth ``t``. So a yaw of ``d`` radians moves content sideways by about ``f * d`` pixels (what
NeuroSLAM's VO reads as ``offset * fov / width``, reference/neuroslam.md (a) "Yaw") and a rise of
``dz`` moves a wall ``t`` metres away down by ``f * dz / t`` pixels (its height estimate).

Per frame: (480 x K) arrays for the ray/segment intersections, then about thirty (270 x 480) array
operations and one gather from the mip-mapped textures. No Python loop over pixels, columns or walls.
Measured (benchmarks/synth_speed.py, one thread): 340-470 frames/s on flat floors, ~210 on ramps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.synth import textures as tx
from pipeline.synth.world import PLANE_TEXEL, WALL_TEXEL, World

_FAR = 1.0e4  # depth of a column whose ray hits no wall, metres (only the horizon is that far)
_MIN_COS = 0.25  # the wall mip level ignores incidence beyond ~75 degrees (limits the blur)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera; the principal point is the image centre."""

    width: int = 480
    """Image width, pixels (NeuroSLAM's QUT frames are 480 x 270)."""

    height: int = 270
    """Image height, pixels."""

    fov_deg: float = 75.0
    """Horizontal field of view, degrees (NeuroSLAM's ``FOV_HORI_DEGREE``)."""

    def __post_init__(self) -> None:
        if self.width < 2 or self.height < 2:
            raise ValueError(f"camera size must be at least 2 x 2, got {self.width} x {self.height}")
        if not 0.0 < self.fov_deg < 180.0:
            raise ValueError(f"fov_deg must be in (0, 180) degrees, got {self.fov_deg}")

    @property
    def focal(self) -> float:
        """Focal length, pixels: the image's half width spans half the field of view."""
        return 0.5 * self.width / math.tan(math.radians(self.fov_deg) / 2)

    @property
    def cx(self) -> float:
        return 0.5 * (self.width - 1)

    @property
    def cy(self) -> float:
        return 0.5 * (self.height - 1)


@dataclass(frozen=True)
class Pose:
    """What the renderer needs of one frame (see ``routes.RouteSamples``)."""

    x: float
    y: float
    z: float
    yaw: float
    floor_z: float
    slope: float
    view: int


class Renderer:
    """Renders frames of one world; holds the per-camera constants and the noise bank."""

    def __init__(self, world: World, camera: Camera, seed: int, noise_sigma: float = 1.0,
                 noise_frames: int = 16, attenuation_m: float = 14.0) -> None:
        self.world = world
        self.camera = camera
        f = camera.focal
        self._f = f
        self._u = (np.arange(camera.width) - camera.cx) / f  # (W,) ray slope per column
        self._dlen = np.sqrt(1.0 + self._u ** 2)
        self._yr = ((np.arange(camera.height) - camera.cy) / f).astype(np.float32)[:, None]  # (H, 1)
        self._atten_m = float(attenuation_m)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
        # Sensor noise: a bank of frames drawn once; each frame adds one (chosen by the caller).
        self.noise = (noise_sigma * rng.standard_normal((noise_frames, camera.height, camera.width))
                      ).astype(np.float32) + np.float32(0.5)  # + 0.5: round to nearest when truncating
        ny, nx = world.plane_shape
        lv = np.arange(tx.MIP_LEVELS)
        self._plane_nx = (nx >> lv).astype(np.int32)
        self._plane_hi_x = ((nx >> lv) - 1).astype(np.float32)
        self._plane_hi_y = ((ny >> lv) - 1).astype(np.float32)
        self._plane_scale = (1.0 / (PLANE_TEXEL * (1 << lv))).astype(np.float32)
        p = PLANE_TEXEL
        self._plane_thr = np.array([p * 2, p * 4, p * 8], dtype=np.float32)

    def columns(self, pose: Pose) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per column: forward depth of the nearest wall (``_FAR`` when none), its segment (-1 when
        none), the distance along that segment (metres) and the cosine of the incidence angle.
        One (W x K) intersection for all rays and walls."""
        w = self.world
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        dx = c + self._u * s  # forward (c, s) + u * right (s, -c)
        dy = s - self._u * c
        segs = w.view_segments[pose.view]
        ax = w.seg_a[segs, 0] - pose.x
        ay = w.seg_a[segs, 1] - pose.y
        ex = w.seg_e[segs, 0]
        ey = w.seg_e[segs, 1]
        # Ray p + t d meets a + s e where t = (w x e) / (d x e) and s = (w x d) / (d x e), w = a - p.
        denom = dx[:, None] * ey - dy[:, None] * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / denom
            t = (ax * ey - ay * ex) * inv
            sp = (ax * dy[:, None] - ay * dx[:, None]) * inv
        hit = (t > 1e-6) & (sp >= 0.0) & (sp <= 1.0)
        t = np.where(hit, t, np.inf)
        k = np.argmin(t, axis=1)
        cols = np.arange(t.shape[0])
        tw = t[cols, k]
        seg = segs[k]
        along = sp[cols, k] * w.seg_len[seg]
        cos_inc = np.abs(denom[cols, k]) / (self._dlen * w.seg_len[seg])
        none = ~np.isfinite(tw)
        if none.any():
            tw = np.where(none, _FAR, tw)
            seg = np.where(none, -1, seg)
            along = np.where(none, 0.0, along)
            cos_inc = np.where(none, 1.0, cos_inc)
        return tw, seg, along, cos_inc

    def render(self, pose: Pose, noise_index: int = 0) -> np.ndarray:
        """One 8-bit grayscale frame, (height, width).

        Every pixel gets one index into the world's flat texture array (the wall texel if the wall
        of its column is nearer than the floor or ceiling along its ray, else the plane texel), so a
        frame is one gather. On a flat floor the plane depth depends on the row only, and the plane
        terms stay (H, 1) columns until they meet the (W,) ray directions.
        """
        w = self.world
        levels = tx.MIP_LEVELS
        tw, seg, along, cos_inc = self.columns(pose)
        segc = np.maximum(seg, 0)

        # Walls: atlas column per image column; mip level from the footprint of one pixel.
        foot = tw * self._dlen / self._f / np.maximum(cos_inc, _MIN_COS) * (1.0 / WALL_TEXEL)  # texels/pixel
        wl = np.zeros(foot.shape, dtype=np.int64)
        for level in range(1, levels):
            wl += foot >= (1 << level)  # (comparisons, not log2: exact on every machine)
        iu = w.seg_col[segc] + np.minimum((along * (1.0 / WALL_TEXEL)).astype(np.int64), w.seg_cols[segc] - 1)
        col_base = (w.wall_off[wl] + (iu >> wl)).astype(np.int32)
        col_stride = w.wall_stride[wl].astype(np.int32)
        scale = 1.0 / (WALL_TEXEL * (1 << wl))  # level-l rows per metre
        row_at_eye = ((pose.z - w.z_lo) * scale).astype(np.float32)
        rows_per_row = (tw * scale).astype(np.float32)  # atlas rows per unit of (r - cy) / f
        fz = self._yr * rows_per_row
        np.subtract(row_at_eye, fz, out=fz)
        # (np.clip with array bounds is several times slower than the two in-place ufuncs)
        np.minimum(fz, ((w.wall_rows >> wl) - 1).astype(np.float32), out=fz)
        np.maximum(fz, np.float32(0.0), out=fz)
        idx = fz.astype(np.int32)
        idx *= col_stride
        idx += col_base

        # Floor and ceiling: the camera's support plane (tilted on ramps) and a plane `ceiling` above it.
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        dx = (c + self._u * s).astype(np.float32)
        dy = (s - self._u * c).astype(np.float32)
        if pose.slope:
            # rise of the floor per metre of forward depth along each column's ray
            den = self._yr + np.float32(pose.slope) * (dx * np.float32(c) + dy * np.float32(s))
        else:
            den = self._yr
        ceil = den < 0  # looks up at the ceiling
        h = np.float32(pose.z - pose.floor_z)
        hc = np.float32(pose.floor_z + w.ceiling - pose.z)
        above = np.where(ceil, hc, h)
        with np.errstate(divide="ignore"):
            tp = above / np.abs(den)
        np.minimum(tp, np.float32(_FAR), out=tp)
        tw32 = tw.astype(np.float32)
        is_wall = tw32 <= tp
        # Mip level from the radial footprint of a pixel on the plane, t^2 / (f * height above it).
        q = tp * tp / (np.float32(self._f) * above)
        pl = (q >= self._plane_thr[0]).astype(np.int32)
        pl += q >= self._plane_thr[1]
        pl += q >= self._plane_thr[2]
        ps = self._plane_scale[pl]  # level-l texels per metre
        ox, oy = w.plane_origin
        tps = tp * ps
        fx = tps * dx
        fx += np.float32(pose.x - ox) * ps
        fy = tps * dy
        fy += np.float32(pose.y - oy) * ps
        np.minimum(fx, self._plane_hi_x[pl], out=fx)
        np.maximum(fx, np.float32(0.0), out=fx)
        np.minimum(fy, self._plane_hi_y[pl], out=fy)
        np.maximum(fy, np.float32(0.0), out=fy)
        pidx = fy.astype(np.int32)
        pidx *= self._plane_nx[pl]
        pidx += fx.astype(np.int32)
        pidx += w.plane_off[w.view_deck[pose.view]].reshape(-1).astype(np.int32)[pl + levels * ceil]

        np.copyto(idx, pidx, where=~is_wall)
        value = w.tex.take(idx)
        # Mild distance falloff (the lights are overhead): far walls read darker, as in a carpark.
        # The depth of a pixel is the nearer of its wall and its plane, which is what it shows.
        depth = np.minimum(tp, tw32)
        depth *= np.float32(1.0 / self._atten_m)
        depth += np.float32(1.0)
        np.divide(np.float32(0.45), depth, out=depth)
        depth += np.float32(0.55)
        value *= depth
        value += self.noise[noise_index % self.noise.shape[0]]
        np.clip(value, 0.0, 255.0, out=value)
        return value.astype(np.uint8)
