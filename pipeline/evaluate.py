"""Trajectory accuracy against ground truth: association, Umeyama alignment, error statistics.

Pure numpy: arrays in, numbers out (reading recordings is ``pipeline.trajectories``, the command is
``pipeline.commands.evaluate``). The conventions follow evo 1.38 (``evo_ape``/``evo_rpe`` with ``-a``,
``-as``, ``--t_max_diff``), so that evo run on the trajectories ``pipeline eval --export-tum`` writes
gives the same ATE and RPE.

Definitions
-----------
An estimate is a list of poses ``(t_i, p_i, R_i)`` (time, position, orientation); the ground truth
likewise ``(t_i, g_i, Q_i)``, in metres.

1. Association. Poses are paired by frame index when both come from the same recording, else by
   time: every pose of the shorter list takes the nearest-in-time pose of the longer one if they are at
   most ``max_diff`` apart (evo's rule, default 10 ms). The n pairs are renumbered ``i = 1..n`` in time
   order; at least 3 are needed.
2. Alignment. Umeyama's closed form gives the similarity ``(s, R, t)`` minimising
   ``sum_i ||g_i - (s R p_i + t)||^2`` over the pairs (Sim(3), the default because monocular VO has no
   metric scale), or the rigid motion with ``s = 1`` (SE(3)). Every trajectory gets its own alignment:
   a run's VO and its experience map are each aligned to the ground truth separately. The aligned
   estimate is ``p'_i = s R p_i + t``, ``R'_i = R R_i``.
3. Per-pose translational error ``e_i = ||p'_i - g_i||`` (metres).
   - MAE  = (1/n) sum_i e_i                (mean absolute trajectory error)
   - RMSE = sqrt((1/n) sum_i e_i^2)
   - MTE  = max_i e_i                      (maximum trajectory error)
   - path length L = sum_{i<n} ||g_{i+1} - g_i||, the ground truth's length over the associated poses;
     each of MAE, RMSE and MTE is also given as 100 * value / L (percent of the path length).
4. ATE = evo's APE, translation part, RMSE, under the same alignment. It is the same number as RMSE
   (evo's APE translation error is ``e_i``); both are reported because the paper names one and evo the
   other.
5. RPE = evo's RPE, translation part, RMSE, delta 1 frame, over the consecutive associated pairs
   ``(i, i+1)``: with ``dG_i = G_i^-1 G_{i+1}`` and ``dP_i = P'_i^-1 P'_{i+1}`` (SE(3) poses, the
   estimate aligned as in 2, so scale-corrected under Sim(3)), ``E_i = dG_i^-1 dP_i`` and
   ``r_i = ||translation(E_i)|| = ||s R_i^T (p_{i+1} - p_i) - Q_i^T (g_{i+1} - g_i)||``;
   RPE = sqrt((1/(n-1)) sum_i r_i^2). It compares motions in each pose's own body axes, so the ground
   truth's body axes must be those of the estimate (``reexpress_body`` converts a camera's optical axes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.rotations import matrix_to_quat, quat_multiply, quat_to_matrix

ALIGNMENTS = ("sim3", "se3")
MIN_PAIRS = 3

# Body axes of a camera's optical frame (KITTI cam0, TUM RGB-D: x right, y down, z forward) -> the
# estimate's body axes (NeuroSLAM's odometry frame, x forward, y left, z up). Columns: the x, y, z axes
# of the forward-left-up body written in optical coordinates (forward = +z, left = -x, up = -y).
OPTICAL_TO_FLU = np.array([[0.0, -1.0, 0.0],
                           [0.0, 0.0, -1.0],
                           [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class PoseSeries:
    """Poses in time order: ``times_ns`` (int64), ``frames`` (int64, -1 where unknown), ``xyz`` (N x 3)
    and ``quat_xyzw`` (N x 4, any norm: orientations are normalised where used, as evo does)."""

    times_ns: np.ndarray
    frames: np.ndarray
    xyz: np.ndarray
    quat_xyzw: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.times_ns)
        if not (len(self.frames) == n and self.xyz.shape == (n, 3) and self.quat_xyzw.shape == (n, 4)):
            raise ValueError(f"pose arrays disagree: {n} times, {len(self.frames)} frames, xyz "
                             f"{self.xyz.shape}, quaternions {self.quat_xyzw.shape}")

    def __len__(self) -> int:
        return len(self.times_ns)

    def take(self, index: np.ndarray) -> PoseSeries:
        return PoseSeries(self.times_ns[index], self.frames[index], self.xyz[index], self.quat_xyzw[index])


def series(times_ns: np.ndarray, frames: np.ndarray, xyz: np.ndarray, quat_xyzw: np.ndarray) -> PoseSeries:
    """A PoseSeries with the array types fixed (int64 times and frames, float64 poses)."""
    return PoseSeries(np.asarray(times_ns, dtype=np.int64), np.asarray(frames, dtype=np.int64),
                      np.asarray(xyz, dtype=np.float64).reshape(-1, 3),
                      np.asarray(quat_xyzw, dtype=np.float64).reshape(-1, 4))


# --- rotations -------------------------------------------------------------------------------------

def reexpress_body(poses: PoseSeries, body: np.ndarray) -> PoseSeries:
    """The same poses with orientations ``R_i @ body``: positions unchanged, body axes renamed. With
    ``OPTICAL_TO_FLU`` a camera's ground truth gets the odometry's body axes, which RPE compares."""
    q_body = matrix_to_quat(body)
    quat = quat_multiply(poses.quat_xyzw, np.broadcast_to(q_body, poses.quat_xyzw.shape))
    return PoseSeries(poses.times_ns, poses.frames, poses.xyz, quat)


# --- association -----------------------------------------------------------------------------------

def _check_sorted(times: np.ndarray, what: str) -> None:
    if len(times) > 1 and np.any(np.diff(times) < 0):
        raise ValueError(f"{what} timestamps do not increase")


def associate_by_time(ref_ns: np.ndarray, est_ns: np.ndarray, max_diff_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (into ref, into est) of nearest-in-time poses at most ``max_diff_ns`` apart.

    evo's ``associate_trajectories`` rule, so that evo pairs the same poses: the shorter list (the
    estimate on a tie) drives; each of its stamps takes the nearest stamp of the longer list, the
    earlier one on an exact tie; a pose of the longer list may be taken twice.
    """
    ref_ns = np.asarray(ref_ns, dtype=np.int64)
    est_ns = np.asarray(est_ns, dtype=np.int64)
    _check_sorted(ref_ns, "ground-truth")
    _check_sorted(est_ns, "estimate")
    if len(ref_ns) == 0 or len(est_ns) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    est_longer = len(est_ns) > len(ref_ns)
    short, long = (ref_ns, est_ns) if est_longer else (est_ns, ref_ns)
    up = np.minimum(np.searchsorted(long, short, side="right"), len(long) - 1)
    diff_up = long[up] - short
    has_low = up > 0
    diff_low = np.where(has_low, short - long[np.maximum(up - 1, 0)], np.iinfo(np.int64).max)
    in_range = (short >= long[0] - max_diff_ns) & (short <= long[-1] + max_diff_ns)
    take_up = (diff_up <= max_diff_ns) & (diff_up < diff_low)
    take_low = ~take_up & (diff_low <= max_diff_ns) & (diff_low <= diff_up)
    keep = in_range & (take_up | take_low)
    short_idx = np.flatnonzero(keep)
    long_idx = np.where(take_up, up, up - 1)[keep]
    return (short_idx, long_idx) if est_longer else (long_idx, short_idx)


def associate_by_frame(ref_frames: np.ndarray, est_frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (into ref, into est) of poses with the same frame index, in frame order."""
    ref_frames = np.asarray(ref_frames, dtype=np.int64)
    est_frames = np.asarray(est_frames, dtype=np.int64)
    ref_ok = np.flatnonzero(ref_frames >= 0)
    est_ok = np.flatnonzero(est_frames >= 0)
    _common, ri, ei = np.intersect1d(ref_frames[ref_ok], est_frames[est_ok], assume_unique=False,
                                     return_indices=True)
    return ref_ok[ri], est_ok[ei]


# --- alignment ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Similarity:
    """``x -> scale * rotation @ x + translation``."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    def apply_points(self, xyz: np.ndarray) -> np.ndarray:
        return self.scale * (np.asarray(xyz) @ self.rotation.T) + self.translation

    def apply_rotations(self, rotations: np.ndarray) -> np.ndarray:
        return np.einsum("ab,nbc->nac", self.rotation, rotations)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> Similarity:
    """Least-squares ``(s, R, t)`` with ``dst_i ~ s R src_i + t`` (Umeyama 1991, eq. 40-42), R a proper
    rotation (the reflection fix of eq. 43); ``s = 1`` unless ``with_scale``."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama needs two N x 3 point sets of one shape, got {src.shape} and {dst.shape}")
    n = len(src)
    mean_src = src.mean(axis=0)
    mean_dst = dst.mean(axis=0)
    a = src - mean_src
    b = dst - mean_dst
    var_src = float(np.einsum("ij,ij->", a, a)) / n
    cov = b.T @ a / n
    u, d, vt = np.linalg.svd(cov)
    # A rotation about an axis is undetermined when the points lie on a line (or one point): refuse
    # like evo does rather than return an arbitrary rotation.
    if var_src <= 0.0 or d[1] <= max(d[0], 1e-300) * 1e-12:
        raise ValueError("the estimate's positions are (nearly) collinear or all equal; the alignment "
                         "rotation is undetermined")
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        sign[2] = -1.0
    rotation = (u * sign) @ vt
    scale = float(np.dot(d, sign) / var_src) if with_scale else 1.0
    translation = mean_dst - scale * rotation @ mean_src
    return Similarity(rotation, translation, scale)


# --- errors --------------------------------------------------------------------------------------------

def translation_errors(est_xyz: np.ndarray, ref_xyz: np.ndarray) -> np.ndarray:
    """``e_i = ||p_i - g_i||`` (the APE translation part)."""
    return np.linalg.norm(np.asarray(est_xyz) - np.asarray(ref_xyz), axis=1)


def rpe_translation_errors(ref_r: np.ndarray, ref_xyz: np.ndarray, est_r: np.ndarray,
                           est_xyz: np.ndarray) -> np.ndarray:
    """``r_i = ||translation((G_i^-1 G_{i+1})^-1 (P_i^-1 P_{i+1}))||`` for consecutive poses.

    The outer rotation ``(Q_i^T Q_{i+1})^T`` does not change a norm, so
    ``r_i = ||R_i^T (p_{i+1} - p_i) - Q_i^T (g_{i+1} - g_i)||``.
    """
    d_est = np.einsum("nba,nb->na", est_r[:-1], est_xyz[1:] - est_xyz[:-1])
    d_ref = np.einsum("nba,nb->na", ref_r[:-1], ref_xyz[1:] - ref_xyz[:-1])
    return np.linalg.norm(d_est - d_ref, axis=1)


def path_length(xyz: np.ndarray) -> float:
    xyz = np.asarray(xyz)
    return float(np.sum(np.linalg.norm(xyz[1:] - xyz[:-1], axis=1))) if len(xyz) > 1 else 0.0


def rms(values: np.ndarray) -> float:
    return math.sqrt(float(np.mean(np.square(values)))) if len(values) else math.nan


@dataclass(frozen=True)
class Evaluation:
    """One estimate against the ground truth: the pairs, the alignment, the errors (module docstring)."""

    ref_index: np.ndarray
    est_index: np.ndarray
    alignment: Similarity
    ref_xyz: np.ndarray
    aligned_xyz: np.ndarray
    errors: np.ndarray
    rpe_errors: np.ndarray
    path_length: float

    @property
    def matched(self) -> int:
        return len(self.errors)

    @property
    def mae(self) -> float:
        return float(np.mean(self.errors))

    @property
    def rmse(self) -> float:
        return rms(self.errors)

    @property
    def mte(self) -> float:
        return float(np.max(self.errors))

    @property
    def ate_rmse(self) -> float:
        """evo's APE translation RMSE: by definition the RMSE above (same alignment, same errors)."""
        return self.rmse

    @property
    def rpe_rmse(self) -> float:
        return rms(self.rpe_errors)

    def percent(self, value: float) -> float:
        """``value`` as a percentage of the ground-truth path length (NaN for a path of length 0)."""
        return 100.0 * value / self.path_length if self.path_length > 0 else math.nan


def associate(ref: PoseSeries, est: PoseSeries, by: str, max_diff_ns: int) -> tuple[np.ndarray, np.ndarray]:
    if by == "frame":
        return associate_by_frame(ref.frames, est.frames)
    if by == "time":
        return associate_by_time(ref.times_ns, est.times_ns, max_diff_ns)
    raise ValueError(f"association must be 'frame' or 'time', got {by!r}")


def evaluate_pairs(ref: PoseSeries, est: PoseSeries, ref_index: np.ndarray, est_index: np.ndarray,
                   align: str) -> Evaluation:
    """Align the associated estimate poses to the ground truth and measure the errors."""
    if align not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {', '.join(ALIGNMENTS)}, got {align!r}")
    if len(ref_index) < MIN_PAIRS:
        raise ValueError(f"only {len(ref_index)} associated poses; at least {MIN_PAIRS} are needed")
    g = ref.xyz[ref_index]
    p = est.xyz[est_index]
    sim = umeyama(p, g, with_scale=align == "sim3")
    p_aligned = sim.apply_points(p)
    r_aligned = sim.apply_rotations(quat_to_matrix(est.quat_xyzw[est_index]))
    q_ref = quat_to_matrix(ref.quat_xyzw[ref_index])
    return Evaluation(ref_index=ref_index, est_index=est_index, alignment=sim, ref_xyz=g, aligned_xyz=p_aligned,
                      errors=translation_errors(p_aligned, g),
                      rpe_errors=rpe_translation_errors(q_ref, g, r_aligned, p_aligned), path_length=path_length(g))


def evaluate(ref: PoseSeries, est: PoseSeries, *, align: str = "sim3", by: str = "time",
             max_diff_ns: int = 10_000_000) -> Evaluation:
    """Associate, align and measure (the module docstring defines every number)."""
    ref_index, est_index = associate(ref, est, by, max_diff_ns)
    return evaluate_pairs(ref, est, ref_index, est_index, align)


# --- loop closure against ground truth ------------------------------------------------------------
#
# 6. Closures. A link of the experience map's final graph joining nodes created more than ``gap`` frames
#    apart is a closure (odometric links join a node to the one made just before it). It is true when the
#    ground truth at the two nodes' creation frames puts them within ``CLOSURE_DIST_M`` and
#    ``CLOSURE_YAW_DEG`` of heading (the angle between the bodies' forward axes), else false.
#    closure_precision = true / closures (NaN without closures).
# 7. Revisit recall. A revisit frame is one within ``REVISIT_DIST_M`` and ``REVISIT_YAW_DEG`` of a frame
#    at least ``REVISIT_PATH_M`` of ground-truth path earlier. At such a frame the map recalls the place
#    when its active node was created at least ``REVISIT_PATH_M`` of path earlier (on an earlier visit)
#    and the ground truth puts that node's creation within ``CLOSURE_DIST_M`` of the frame.
#    revisit_recall = recalled revisit frames / revisit frames (NaN without revisit frames).

CLOSURE_GAP_FRAMES = 30
CLOSURE_DIST_M = 2.0
CLOSURE_YAW_DEG = 30.0
REVISIT_DIST_M = 1.5
REVISIT_YAW_DEG = 20.0
REVISIT_PATH_M = 40.0


@dataclass(frozen=True)
class ClosureScore:
    """Closures of a map graph against ground truth (definitions 6-7 above)."""

    link_from: np.ndarray
    """Node index of each closure's two ends (``link_from``, ``link_to``) and whether it is true."""
    link_to: np.ndarray
    true: np.ndarray
    revisit_frames: int
    recalled_frames: int

    @property
    def closures(self) -> int:
        return len(self.true)

    @property
    def false_closures(self) -> int:
        return int(np.count_nonzero(~self.true))

    @property
    def closure_precision(self) -> float:
        return float(np.mean(self.true)) if len(self.true) else math.nan

    @property
    def revisit_recall(self) -> float:
        return self.recalled_frames / self.revisit_frames if self.revisit_frames else math.nan


def forward_axes(quat_xyzw: np.ndarray) -> np.ndarray:
    """Unit forward (body x) axis of each orientation (N x 3), for heading comparisons in any world frame."""
    f = quat_to_matrix(np.asarray(quat_xyzw, dtype=np.float64))[:, :, 0]
    return f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-300)


def _within(xyz_a: np.ndarray, fwd_a: np.ndarray, xyz_b: np.ndarray, fwd_b: np.ndarray, dist: float,
            yaw_deg: float) -> np.ndarray:
    close = np.linalg.norm(xyz_a - xyz_b, axis=-1) <= dist
    return close & (np.sum(fwd_a * fwd_b, axis=-1) >= math.cos(math.radians(yaw_deg)))


def closure_is_true(xyz_a: np.ndarray, fwd_a: np.ndarray, xyz_b: np.ndarray, fwd_b: np.ndarray) -> np.ndarray:
    """Definition 6: whether closures whose ends have ground-truth positions ``xyz_*`` and forward axes
    ``fwd_*`` (rows) join one place: within ``CLOSURE_DIST_M`` and ``CLOSURE_YAW_DEG`` of heading."""
    return _within(xyz_a, fwd_a, xyz_b, fwd_b, CLOSURE_DIST_M, CLOSURE_YAW_DEG)


def revisit_mask(xyz: np.ndarray, fwd: np.ndarray, *, dist: float = REVISIT_DIST_M, yaw_deg: float = REVISIT_YAW_DEG,
                 path_m: float = REVISIT_PATH_M, chunk: int = 1024) -> np.ndarray:
    """Per pose (in time order), whether it is a revisit: within ``dist`` and ``yaw_deg`` of a pose at least
    ``path_m`` of path earlier. Blocks of ``chunk`` rows keep the pairwise test's memory bounded."""
    n = len(xyz)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))]) if n else np.zeros(0)
    out = np.zeros(n, dtype=bool)
    cos_min = math.cos(math.radians(yaw_deg))
    for a in range(0, n, chunk):
        rows = np.arange(a, min(a + chunk, n))
        # Only poses at least path_m earlier: j < last index with s[j] <= s[i] - path_m.
        stop = int(np.searchsorted(s, s[rows[-1]] - path_m, side="right"))
        if stop == 0:
            continue
        d = np.linalg.norm(xyz[rows, None, :] - xyz[None, :stop, :], axis=2)
        c = fwd[rows] @ fwd[:stop].T
        early = s[None, :stop] <= s[rows, None] - path_m
        out[rows] = np.any((d <= dist) & (c >= cos_min) & early, axis=1)
    return out


def score_closures(node_frame: np.ndarray, link_from: np.ndarray, link_to: np.ndarray, frames: np.ndarray,
                   node_at_frame: np.ndarray, gt_frames: np.ndarray, gt_xyz: np.ndarray, gt_quat: np.ndarray, *,
                   gap: int = CLOSURE_GAP_FRAMES) -> ClosureScore:
    """Definitions 6-7: ``node_frame`` (creation frame per node) and the links of the final graph;
    ``frames``/``node_at_frame`` the map's active node per frame (its trajectory); the ground truth by
    frame index. Nodes or frames without ground truth are left out (a closure needs both ends)."""
    node_frame = np.asarray(node_frame, dtype=np.int64)
    lf, lt = np.asarray(link_from, dtype=np.int64), np.asarray(link_to, dtype=np.int64)
    gt_frames = np.asarray(gt_frames, dtype=np.int64)
    order = np.argsort(gt_frames, kind="stable")
    gf, gx, fwd = gt_frames[order], np.asarray(gt_xyz)[order], forward_axes(np.asarray(gt_quat)[order])

    def lookup(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.minimum(np.searchsorted(gf, f), max(len(gf) - 1, 0))
        return i, (gf[i] == f) if len(gf) else np.zeros(len(f), dtype=bool)

    fa, fb = node_frame[lf], node_frame[lt]
    long = np.abs(fa - fb) > gap
    ia, oka = lookup(fa)
    ib, okb = lookup(fb)
    keep = long & oka & okb
    true = closure_is_true(gx[ia[keep]], fwd[ia[keep]], gx[ib[keep]], fwd[ib[keep]])

    # Revisit recall over the map's frames that have ground truth, in frame order.
    frames = np.asarray(frames, dtype=np.int64)
    node_at_frame = np.asarray(node_at_frame, dtype=np.int64)
    fi, okf = lookup(frames)
    fi, nodes = fi[okf], node_at_frame[okf]
    revisit = revisit_mask(gx[fi], fwd[fi])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gx, axis=0), axis=1))]) if len(gx) else gx
    ni, okn = lookup(node_frame[nodes])
    earlier = okn & (s[fi] - s[ni] >= REVISIT_PATH_M)
    near = np.linalg.norm(gx[ni] - gx[fi], axis=1) <= CLOSURE_DIST_M
    recalled = revisit & earlier & near
    return ClosureScore(lf[keep], lt[keep], true, int(np.count_nonzero(revisit)), int(np.count_nonzero(recalled)))


# 8. Oracle bound. What perfect place recognition would give over the same odometry: the VO's pose at
#    every frame, chained by their relative poses (the map's link convention), plus a closure from every
#    frame to the nearest frame more than ``gap`` frames earlier that the ground truth puts within
#    ``ORACLE_DIST_M`` and ``ORACLE_YAW_DEG``, measuring the ground truth's relative pose (in VO units:
#    metres over the VO's Sim(3) alignment scale), solved with the run's own pose graph and noise model.
#    Its RMSE (aligned as the table) is what perfect place recognition gives over this odometry under
#    that model. It is a reference, not a bound: the VO's distortion of a stretch driven once stays in
#    it, and a revisit keeps its own odometry, where a map that re-enters the first visit's nodes drops it.
#    Two variants tell what of the VO limits it: the same solve with each link's length (``d_xy``) taken
#    from the ground truth (in VO units), the VO's turns kept, and with each link's turn (``facing``)
#    from the ground truth, the VO's lengths kept. Three more take the ground truth's length on one class
#    of link only (``link_classes``): links that climb or descend (a ramp, grade above ``CLIMB_GRADE``),
#    links that turn (more than ``TURN_DEG_PER_M`` per metre, or ``TURN_MIN_DEG`` on the spot), and the
#    level straight rest, so they say where along the route the VO's lengths cost the map.

ORACLE_DIST_M = 1.0
ORACLE_YAW_DEG = 20.0
CLIMB_GRADE = 0.02
TURN_DEG_PER_M = 5.0
TURN_MIN_DEG = 0.05
LINK_CLASSES = ("climbing", "turning", "level_straight")


def link_classes(xyz: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Definition 8's class of each link between consecutive ground-truth poses, (n - 1,) indices into
    ``LINK_CLASSES``: climbing where ``|dz| > CLIMB_GRADE`` x the horizontal step, else turning where the
    heading changes by more than ``TURN_DEG_PER_M`` degrees per metre of step and ``TURN_MIN_DEG``, else
    level straight. Per metre, not per frame, so the classes do not depend on the frame rate."""
    d = np.diff(np.asarray(xyz, dtype=np.float64), axis=0)
    step = np.hypot(d[:, 0], d[:, 1])
    turn = np.degrees(np.abs(np.angle(np.exp(1j * np.diff(np.asarray(yaw, dtype=np.float64))))))
    climbing = np.abs(d[:, 2]) > CLIMB_GRADE * step
    turning = (turn > TURN_DEG_PER_M * step) & (turn > TURN_MIN_DEG)
    return np.where(climbing, 0, np.where(turning, 1, 2)).astype(np.int64)


def yaw_of(quat_xyzw: np.ndarray) -> np.ndarray:
    """Heading of each body's forward axis about +z, radians."""
    f = forward_axes(quat_xyzw)
    return np.arctan2(f[:, 1], f[:, 0])


def relative_links(xyz_a: np.ndarray, yaw_a: np.ndarray, xyz_b: np.ndarray, yaw_b: np.ndarray) -> np.ndarray:
    """(4, n) link geometry ``(d_xy, d_z, heading, facing)`` of each pose b in its pose a's frame (the experience
    map's convention, ``stages.expmap_graph.link_geometry``)."""
    d = np.asarray(xyz_b, dtype=np.float64) - np.asarray(xyz_a, dtype=np.float64)
    yaw_a = np.asarray(yaw_a, dtype=np.float64)
    c, s = np.cos(yaw_a), np.sin(yaw_a)
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    facing = np.pi - (np.pi - (np.asarray(yaw_b, dtype=np.float64) - yaw_a)) % (2.0 * np.pi)
    return np.stack([np.hypot(lx, ly), d[:, 2], np.arctan2(ly, lx), facing])


def chain_links(xyz: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(4, n - 1) link geometry from each pose to the next (``relative_links``)."""
    return relative_links(xyz[:-1], yaw[:-1], xyz[1:], yaw[1:])


def integrate_links(xyz0: np.ndarray, yaw0: float, links: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses ``(xyz (n, 3), yaw (n,))`` from a start pose and a chain of (4, n - 1) links, the inverse of
    ``chain_links``: each pose is the one before moved by ``d_xy`` along its yaw plus the link's heading,
    ``d_z`` up, and turned by the link's facing."""
    links = np.asarray(links, dtype=np.float64)
    yaw = float(yaw0) + np.concatenate([[0.0], np.cumsum(links[3])])
    along = yaw[:-1] + links[2]
    steps = np.stack([links[0] * np.cos(along), links[0] * np.sin(along), links[1]], axis=1)
    xyz = np.asarray(xyz0, dtype=np.float64)[None, :] + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    return xyz, yaw


def oracle_closures(frames: np.ndarray, gt_xyz: np.ndarray, gt_fwd: np.ndarray, *, gap: int = CLOSURE_GAP_FRAMES,
                    dist: float = ORACLE_DIST_M, yaw_deg: float = ORACLE_YAW_DEG, chunk: int = 256
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Definition 8's closures over poses in frame order (``frames`` ascending): (later, earlier) index
    pairs, one per pose that has a pose more than ``gap`` frames before it within ``dist`` metres and
    ``yaw_deg`` (the nearest such). Blocks of ``chunk`` rows against the poses before them keep the
    pairwise test's memory bounded (20,000 poses: tens of MB)."""
    frames = np.asarray(frames, dtype=np.int64)
    gt_xyz, gt_fwd = np.asarray(gt_xyz, dtype=np.float64), np.asarray(gt_fwd, dtype=np.float64)
    cos_min = math.cos(math.radians(yaw_deg))
    sq = np.einsum("ij,ij->i", gt_xyz, gt_xyz)
    later, earlier = [np.zeros(0, dtype=np.int64)], [np.zeros(0, dtype=np.int64)]
    for a in range(0, len(frames), chunk):
        rows = np.arange(a, min(a + chunk, len(frames)))
        stop = int(np.searchsorted(frames, frames[rows[-1]] - gap, side="left"))  # only poses before these
        if stop == 0:
            continue
        d2 = sq[rows, None] + sq[None, :stop] - 2.0 * (gt_xyz[rows] @ gt_xyz[:stop].T)
        ok = (d2 <= dist * dist) & (gt_fwd[rows] @ gt_fwd[:stop].T >= cos_min)
        ok &= frames[None, :stop] < frames[rows, None] - gap
        d2[~ok] = np.inf
        best = np.argmin(d2, axis=1)
        hit = np.isfinite(d2[np.arange(len(rows)), best])
        later.append(rows[hit])
        earlier.append(best[hit].astype(np.int64))
    return np.concatenate(later), np.concatenate(earlier)


def aligned_rmse(est_xyz: np.ndarray, ref_xyz: np.ndarray, align: str = "sim3") -> float:
    """RMSE of ``est_xyz`` against ``ref_xyz`` (paired rows) after its own Umeyama alignment."""
    s = umeyama(np.asarray(est_xyz, dtype=np.float64), np.asarray(ref_xyz, dtype=np.float64), align == "sim3")
    return rms(translation_errors(s.apply_points(np.asarray(est_xyz, dtype=np.float64)), ref_xyz))
