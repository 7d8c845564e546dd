"""NeuroSLAM's attractors (stages/neuroslam_cells.py): closed forms, a loop reference of the same equations,
and the OpenNeuroSLAM port's recorded kitti07 runs (reference/openneuroslam_kitti07*)."""

from __future__ import annotations

import csv
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from stages.neuroslam_cells import (CELL_RAD, N, GridCells3D, PortBug, YawHeightHdc, gaussian_1d, inject_index,
                                    peak_index, round_half_away)

# --- a straightforward loop version of sections c and d, to check the vectorised one against ----------


def _loop_scatter(a: np.ndarray, size: int, sigma: float) -> np.ndarray:
    """B[(c + o) mod 36] += A[c] K[o] for every active cell c, K the normalised product Gaussian."""
    g = gaussian_1d(size, sigma)
    kernel = g
    for _ in range(a.ndim - 1):
        kernel = np.multiply.outer(kernel, g)
    offsets = np.arange(size) - size // 2
    out = np.zeros_like(a)
    for c in zip(*np.nonzero(a)):
        out[np.ix_(*[(ci + offsets) % N for ci in c])] += a[c] * kernel
    return out


def _loop_attract(a: np.ndarray, excit: tuple[int, float], inhib: tuple[int, float]) -> np.ndarray:
    b = _loop_scatter(a, *excit)
    b = b - _loop_scatter(b, *inhib)
    b = np.where(b >= 0.0002, b - 0.0002, 0.0)
    return b / b.sum()


def _loop_two_roll(a: np.ndarray, v: float, axis: int) -> np.ndarray:
    if v == 0:
        return a
    q = abs(v) / CELL_RAD
    w = q % 1 or 1.0
    s = np.sign(v)
    return np.roll(a, int(s * math.floor(q % N)), axis) * (1 - w) + np.roll(a, int(s * math.ceil(q % N)), axis) * w


def _loop_plane(p: np.ndarray, theta: float, v: float) -> np.ndarray:
    """Section d step 5 for one z plane, as MATLAB codes it (0-based)."""
    special = {0.0: (1, 1), math.pi / 2: (1, 0), math.pi: (-1, 1), 3 * math.pi / 2: (-1, 0)}
    if theta in special:
        shift, axis = special[theta]
        return p * (1 - v) + np.roll(p, shift, axis) * v
    k = math.floor(theta * 2 / math.pi)
    d = theta - k * math.pi / 2
    q = np.zeros((N + 2, N + 2))
    q[1:-1, 1:-1] = np.rot90(p, k)
    sw = v**2 * math.cos(d) * math.sin(d)
    se = v * math.sin(d) - sw
    nw = v * math.cos(d) - sw
    ne = 1 - sw - se - nw
    q = q * ne + np.roll(q, 1, 1) * nw + np.roll(q, 1, 0) * se + np.roll(np.roll(q, 1, 0), 1, 1) * sw
    inner = q[1:-1, 1:-1].copy()
    for i in range(1, N):  # the last padded column goes into column 0, rows 1..35
        inner[i, 0] += q[i + 1, N + 1]
    for j in range(1, N):  # the last padded row goes into row 0, columns 1..35
        inner[0, j] += q[N + 1, j + 1]
    inner[0, 0] += q[N + 1, N + 1]
    return np.rot90(inner, 4 - k)


def _loop_gc_step(g: np.ndarray, v: float, theta: float, height_v: float,
                  inject: tuple[int, int, int, float] | None = None) -> np.ndarray:
    if inject is not None:
        g = g.copy()
        g[inject[:3]] += inject[3]
    g = _loop_attract(g, (7, 1.5), (5, 2.0))
    g = np.stack([_loop_plane(g[:, :, z], theta, v) for z in range(N)], axis=2)
    return _loop_two_roll(g, height_v, 2)


def _loop_decode(a: np.ndarray, packet: int) -> list[float]:
    peak = np.unravel_index(int(np.argmax(a.ravel(order="F"))), a.shape, order="F")  # MATLAB: column-major
    out = []
    for ax in range(a.ndim):
        s = c = 0.0
        for off in itertools.product(range(-packet, packet + 1), repeat=a.ndim):
            cell = tuple((p + o) % N for p, o in zip(peak, off))
            s += a[cell] * math.sin(cell[ax] * CELL_RAD)
            c += a[cell] * math.cos(cell[ax] * CELL_RAD)
        out.append(math.atan2(s, c) / CELL_RAD % N)
    return out


def _circ(d: np.ndarray | float) -> np.ndarray:
    return (np.asarray(d) + N / 2) % N - N / 2


def _one_hot(*cell: int) -> np.ndarray:
    a = np.zeros((N,) * len(cell))
    a[cell] = 1.0
    return a


# --- closed forms --------------------------------------------------------------------------------------


@pytest.mark.parametrize("cell", [(0, 0), (10, 0), (35, 17), (3, 34)])
def test_one_hot_sheet_decodes_to_its_cell(cell: tuple[int, int]) -> None:
    cells, _ = YawHeightHdc().decode(_one_hot(*cell))
    np.testing.assert_allclose(_circ(cells - np.array(cell)), 0, atol=1e-12)
    # The port's F-order unravel swaps the axes: a one-hot at yaw 10 decodes to (0, 0) (neuroslam.md item 1).
    if cell == (10, 0):
        np.testing.assert_allclose(YawHeightHdc(port_bugs=PortBug.DECODE).decode(_one_hot(*cell))[0], 0, atol=1e-12)


@pytest.mark.parametrize("cell", [(17, 17, 17), (0, 35, 5), (30, 2, 33)])
def test_one_hot_cube_decodes_to_its_cell(cell: tuple[int, int, int]) -> None:
    cells, _ = GridCells3D().decode(_one_hot(*cell))
    np.testing.assert_allclose(_circ(cells - np.array(cell)), 0, atol=1e-12)


def test_peak_is_matlab_first_maximum_in_column_major_order() -> None:
    a = np.zeros((N, N))
    a[5, 1] = a[2, 3] = 1.0  # C order meets (2, 3) first; column-major meets (5, 1) first
    assert peak_index(a) == (5, 1)
    assert peak_index(a, PortBug.DECODE) == np.unravel_index(2 * N + 3, (N, N), order="F")


def test_kernels_and_rounding() -> None:
    # The 8-wide excitation covers offsets -4..+3, as in both originals.
    hdc = YawHeightHdc()
    col = hdc._ce[:, 10]
    assert set(np.flatnonzero(col)) == set(range(6, 14))
    np.testing.assert_allclose(col[6:14], gaussian_1d(8, 1.9))
    assert col[6] < col[13] and gaussian_1d(8, 1.9).sum() == pytest.approx(1.0)
    assert [round_half_away(x) for x in (0.5, 1.5, 2.5, -0.5, 2.4999)] == [1, 2, 3, -1, 2]
    assert [inject_index(c) for c in (0.4, 0.5, 2.5, 35.4, 35.7)] == [0, 1, 3, 35, 0]
    assert [inject_index(c, PortBug.INJECT) for c in (0.4, 0.5, 2.5, 35.7)] == [1, 1, 2, 35]


def test_attractor_keeps_mass_and_a_symmetric_packet_in_place() -> None:
    gc = GridCells3D()
    for cell in ((17, 17, 17), (0, 35, 1)):
        g = _one_hot(*cell)
        for _ in range(12):
            g = gc.attract(g)
            assert g.sum() == pytest.approx(1.0, abs=1e-12) and g.min() >= 0
        np.testing.assert_allclose(_circ(gc.decode(g)[0] - np.array(cell)), 0, atol=1e-12)
    # The default HDC excitation is 8 wide (offsets -4..+3): its extra tail makes a still packet creep; with
    # a symmetric 9-wide kernel the same dynamics keep it in place. Either way the sheet is shift-equivariant.
    sym, hdc = YawHeightHdc(excit_size=9), YawHeightHdc()
    a, b = _one_hot(4, 30), _one_hot(4, 30)
    for _ in range(12):
        a, b = sym.attract(a), hdc.attract(b)
        assert a.sum() == pytest.approx(1.0, abs=1e-12) and b.sum() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(_circ(sym.decode(a)[0] - [4, 30]), 0, atol=1e-12)
    creep = _circ(hdc.decode(b)[0] - [4, 30])
    assert np.all(np.abs(creep) > 1e-3)
    c = _one_hot(20, 11)
    for _ in range(12):
        c = hdc.attract(c)
    np.testing.assert_allclose(_circ(hdc.decode(c)[0] - [20, 11]), creep, atol=1e-12)


@pytest.mark.parametrize("v_cells", [1.0, 2.0, -3.0])
def test_whole_cell_yaw_rotation_moves_decoded_yaw_by_v_per_frame(v_cells: float) -> None:
    """A whole-cell rotation is an exact roll, which commutes with the (shift-equivariant) attractor, so the
    decoded yaw leads the unrotated run by exactly v per frame; height is untouched."""
    hdc = YawHeightHdc()
    a, still = hdc.init_state(), hdc.init_state()
    for t in range(1, 41):
        a, still = hdc.step(a, v_cells * CELL_RAD, 0.0), hdc.step(still, 0.0, 0.0)
        (yaw, height), _ = hdc.decode(a)
        (yaw0, height0), _ = hdc.decode(still)
        assert _circ(yaw - yaw0 - v_cells * t) == pytest.approx(0, abs=1e-9)
        assert height == pytest.approx(height0, abs=1e-12)


@pytest.mark.parametrize("axis", [0, 1])
def test_fractional_rotation_speed(axis: int) -> None:
    """Fractional rotations interpolate two rolls: the packet moves at about v per frame (the attractor's
    pinning to cell centres and the asymmetric kernel's creep cost a few percent)."""
    hdc = YawHeightHdc()
    a = hdc.init_state()
    track = []
    v = 0.3
    for _ in range(60):
        a = hdc.step(a, v * CELL_RAD if axis == 0 else 0.0, v * CELL_RAD if axis == 1 else 0.0)
        track.append(hdc.decode(a)[0][axis])
    steps = _circ(np.diff(track))[20:]
    assert steps.mean() == pytest.approx(v, abs=0.03) and np.all(np.abs(steps - v) < 0.05)


@pytest.mark.parametrize("theta", [0.0, 0.3, math.pi / 2, 1.2, 2.0, math.pi, 3.5, 3 * math.pi / 2, 5.0, -0.4])
def test_grid_cells_move_v_sin_theta_v_cos_theta(theta: float) -> None:
    """Section d: heading theta moves the packet by (v sin theta, v cos theta) cells per frame, x the first axis
    (theta = 0 is +y, pi/2 is +x)."""
    gc = GridCells3D()
    g, v = gc.init_state(), 0.4
    track = []
    for _ in range(40):
        g = gc.step(g, v, theta, 0.0)
        track.append(gc.decode(g)[0])
        assert g.sum() == pytest.approx(1.0, abs=1e-9)
    steps = _circ(np.diff(np.array(track), axis=0))[10:]
    mean = steps.mean(axis=0)
    expect = np.array([v * math.sin(theta), v * math.cos(theta), 0.0])
    np.testing.assert_allclose(mean, expect, atol=0.012)
    assert np.abs(steps - expect).max() < 0.025
    heading = math.atan2(mean[0], mean[1])
    assert abs(math.remainder(heading - theta, 2 * math.pi)) < 0.03


@pytest.mark.parametrize("v_cells", [1.0, -1.0, 0.45, 2.7])
def test_vertical_path_integration(v_cells: float) -> None:
    gc = GridCells3D()
    g, still = gc.init_state(), gc.init_state()
    for t in range(1, 21):
        g, still = gc.step(g, 0.0, 0.0, v_cells * CELL_RAD), gc.step(still, 0.0, 0.0, 0.0)
        dz = _circ(gc.decode(g)[0][2] - gc.decode(still)[0][2])
        if float(v_cells).is_integer():
            assert dz == pytest.approx(_circ(v_cells * t), abs=1e-9)
        else:
            assert abs(dz - _circ(v_cells * t)) < 0.05 * t


@pytest.mark.parametrize("theta", [0.0, 0.3, 2.0])
def test_wrap_around_the_torus_is_continuous(theta: float) -> None:
    """A packet crossing y = 35 -> 0 (and a sheet crossing yaw 35 -> 0) behaves exactly like one 20 cells
    away from the edge: the dynamics are circular, so decoded positions differ by 20 at every frame."""
    gc = GridCells3D()
    near, far = _one_hot(17, 33, 17), _one_hot(17, 13, 17)
    for _ in range(25):
        near, far = gc.step(near, 0.4, theta, 0.0), gc.step(far, 0.4, theta, 0.0)
        np.testing.assert_allclose(_circ(gc.decode(near)[0] - gc.decode(far)[0] - [0, 20, 0]), 0, atol=1e-9)
    hdc = YawHeightHdc()
    a, b = _one_hot(33, 0), _one_hot(13, 0)
    for _ in range(25):
        a, b = hdc.step(a, 0.4 * CELL_RAD, -0.3 * CELL_RAD), hdc.step(b, 0.4 * CELL_RAD, -0.3 * CELL_RAD)
        np.testing.assert_allclose(_circ(hdc.decode(a)[0] - hdc.decode(b)[0] - [20, 0]), 0, atol=1e-9)


# --- the vectorised code against the loop version ----------------------------------------------------


def test_sheet_matches_loop_reference() -> None:
    hdc = YawHeightHdc()
    a = _one_hot(34, 1)
    ref = a.copy()
    moves = [(0.07, 0.0), (-0.5, 0.2), (0.0, -0.9), (2 * CELL_RAD, 0.0), (1.3, 5 * CELL_RAD + 0.01)]
    for i, (yaw_v, height_v) in enumerate(moves):
        inject = (35.6, 0.5, 0.09) if i == 2 else None
        a = hdc.step(a, yaw_v, height_v, inject)
        if inject:
            ref = ref.copy()
            ref[0, 1] += 0.09  # 35.6 cells: the nearest cell on the ring is 0 (inject_index wraps)
        ref = _loop_attract(ref, (8, 1.9), (5, 3.1))
        ref = _loop_two_roll(_loop_two_roll(ref, yaw_v, 0), height_v, 1)
        np.testing.assert_allclose(a, ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(hdc.decode(a)[0], _loop_decode(ref, 5), rtol=0, atol=1e-12)


def test_cube_matches_loop_reference() -> None:
    """Every in-plane branch (the four exact headings, all four quadrants of the rotate trick), a packet at
    the x/y corner where MATLAB drops two overflow cells, vertical moves of under and over one cell, and an
    injection."""
    gc = GridCells3D()
    g = _one_hot(0, 35, 34)
    ref = g.copy()
    masses = []
    steps = [(0.4, 0.0, 0.0), (0.4, 2.0, 0.07), (0.3, math.pi / 2, 0.0), (0.25, 3.9, -0.2), (0.4, 5.5, 0.0),
             (0.35, math.pi, 0.0), (0.4, 0.7, 2 * CELL_RAD + 0.05), (0.2, 3 * math.pi / 2, -CELL_RAD)]
    for i, (v, theta, height_v) in enumerate(steps):
        inject = (0.49, 34.5, 0.2, 0.0939) if i == 4 else None
        g = gc.step(g, v, theta, height_v, inject)
        ref = _loop_gc_step(ref, v, theta, height_v, (0, 35, 0, 0.0939) if inject else None)
        masses.append(ref.sum())
        np.testing.assert_allclose(g, ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(gc.decode(g)[0], _loop_decode(ref, 4), rtol=0, atol=1e-12)
    # The packet sat on the corner, so the dropped overflow mattered: general-angle steps lost mass there.
    assert min(masses) < 1.0 - 1e-4


def test_port_shift_reproduces_the_ports_drift_direction() -> None:
    """neuroslam.md item 3: with the port's -1 column the packet moves (v sin theta, -v cos theta)."""
    gc = GridCells3D(port_bugs=PortBug.SHIFT)
    g, theta = gc.init_state(), 0.3
    track = []
    for _ in range(30):
        g = gc.step(g, 0.4, theta, 0.0)
        track.append(gc.decode(g)[0])
    mean = _circ(np.diff(np.array(track), axis=0))[10:].mean(axis=0)
    np.testing.assert_allclose(mean[:2], [0.4 * math.sin(theta), -0.4 * math.cos(theta)], atol=0.02)


# --- the port's recorded kitti07 runs ----------------------------------------------------------------

COLUMNS = ("hdc_yaw_cells", "hdc_height_cells", "gc_x", "gc_y", "gc_z")
ENERGY = 0.1 * (30 - math.exp(1.2 * 0.5)) / 30  # neuroslam.md section b: a matched template's decay is 0.5


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _drive(rows: list[dict[str, str]], bugs: PortBug, inject: bool = False) -> tuple[np.ndarray, list[np.ndarray]]:
    """Run both attractors as the port's main loop does (section f) on the recorded VO; the decoded
    (yaw, height, x, y, z) per frame and the HDC sheets. With ``inject``, templates are replayed from the
    run's vt_id column (section b: a template stores the previous frame's decoded state and injects once
    it has been re-entered)."""
    hdc, gc = YawHeightHdc(port_bugs=bugs), GridCells3D(port_bugs=bugs)
    a, g = hdc.init_state(), gc.init_state()
    stored: dict[int, tuple[float, ...]] = {}
    first: dict[int, int] = {}
    prev_id, prev = -1, (17.0, 17.0, 17.0, 0.0, 0.0)
    out, sheets = [], []
    for r in rows:
        vt = int(r["vt_id"])
        if vt not in stored:
            stored[vt], first[vt] = prev, 1
        elif vt != prev_id:
            first[vt] = 0
        s = stored[vt]
        on = inject and first[vt] != 1
        a = hdc.step(a, float(r["yaw_rot_v_rad"]), float(r["height_v"]), (s[3], s[4], ENERGY) if on else None)
        (yaw, height), _ = hdc.decode(a)
        g = gc.step(g, float(r["trans_v"]), gc.heading_from_yaw_cells(yaw), float(r["height_v"]),
                    (s[0], s[1], s[2], ENERGY) if on else None)
        x, y, z = gc.decode(g)[0]
        prev, prev_id = (x, y, z, yaw, height), vt
        out.append(prev[3:] + prev[:3])
        sheets.append(a)
    return np.array(out), sheets


def _errors(out: np.ndarray, rows: list[dict[str, str]]) -> np.ndarray:
    ref = np.array([[float(r[c]) for c in COLUMNS] for r in rows])
    return np.abs(_circ(out - ref))


@pytest.fixture(scope="module")
def no_injection(reference_dir: Path) -> list[dict[str, str]]:
    path = reference_dir.parent / "openneuroslam_kitti07_no_injection" / "odometry.csv"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    return _rows(path)


def test_port_bugs_reproduce_the_port_on_all_frames(no_injection: list[dict[str, str]]) -> None:
    """With the port's four behaviours switched on, all five decoded outputs equal the port's recorded run
    (160 frames of kitti07, its own VO as input) to rounding: the rest of the maths is the port's."""
    out, _ = _drive(no_injection, PortBug.ALL)
    assert len(out) == 160
    err = _errors(out, no_injection)
    assert err.max() < 1e-9, err.max(axis=0)


def test_each_difference_from_the_port_is_a_known_bug(no_injection: list[dict[str, str]]) -> None:
    """Which correction explains what: the sheet differs only by the decode (item 1; the sheet's dynamics do
    not read the decode without injection); the grid cells need the decode, heading-unit and shift-sign
    behaviours (items 1-3) all three to match, and the injection clip (item 10) plays no part here."""
    hdc_only = _errors(_drive(no_injection, PortBug.DECODE)[0], no_injection)
    assert hdc_only[:, :2].max() < 1e-9
    assert _errors(_drive(no_injection, PortBug.ALL & ~PortBug.INJECT)[0], no_injection).max() < 1e-9
    for bug in (PortBug.DECODE, PortBug.HEADING, PortBug.SHIFT):
        err = _errors(_drive(no_injection, PortBug.ALL & ~bug)[0], no_injection)
        assert err[:, 2:].max() > 0.01, bug  # each one alone already changes the grid cells
    # With all of them off (MATLAB-faithful) the grid cells are far from the port's: > 5 cells in x or y.
    assert _errors(_drive(no_injection, PortBug.NONE)[0], no_injection)[:, 2:4].max() > 5


def test_matlab_decoded_yaw_differs_exactly_where_the_ports_decode_is_wrong(
        no_injection: list[dict[str, str]]) -> None:
    """MATLAB-faithful: the sheets are the port's (same dynamics), so the decoded yaw can differ only by the
    decode. It equals the port's yaw on exactly the frames where the port's swapped window (centred on
    (height peak, yaw peak)) and MATLAB's window hold the same activity, i.e. while the packet is within
    about 5 cells of yaw 0 (height stays ~0 on this flat drive), and differs on every other frame."""
    matlab, sheets = _drive(no_injection, PortBug.NONE)
    err = _errors(matlab, no_injection)
    same_window = []
    for a in sheets:
        masks = []
        for peak in (peak_index(a), peak_index(a, PortBug.DECODE)):
            m = np.zeros((N, N), bool)
            m[np.ix_((peak[0] + np.arange(-5, 6)) % N, (peak[1] + np.arange(-5, 6)) % N)] = True
            masks.append(m)
        same_window.append(a[masks[0] ^ masks[1]].sum() == 0)
    same_window = np.array(same_window)
    equal = err[:, 0] < 1e-9
    assert np.array_equal(equal, same_window)
    assert equal.sum() >= 30 and (~equal).sum() >= 100  # both kinds of frame occur: the drive turns ~75 deg
    assert err[~equal, 0].max() > 5  # where it is wrong, the port's decode is badly wrong (yaw stuck at 0)
    peaks = np.array([peak_index(a)[0] for a in sheets])
    assert np.all(np.minimum(peaks[equal], N - peaks[equal]) <= 2)


def _kitti_like_drive(frames: int = 160, v: float = 0.39, turn_deg: float = 75.0) -> list[dict[str, str]]:
    """A closed-form VO drive at the port's speed on kitti07 (0.39 cells/frame, its mean; the VO caps it
    at 0.397), turning ``turn_deg`` at a constant rate, flat, with one template (no injection)."""
    yaw = math.radians(turn_deg) / frames
    return [{"trans_v": str(v), "yaw_rot_v_rad": str(yaw), "height_v": "0.0", "vt_id": "0"}] * frames


def test_matlab_grid_cells_follow_the_decoded_heading() -> None:
    """MATLAB-faithful grid cells follow NeuroSLAM's dead reckoning with the decoded heading,
    (sum v sin theta, sum v cos theta) with theta = yaw_cells * 2 pi / 36, at the speed of a car's VO
    (the packet lags v by ~1-2 % there: pinning; at 0.3 cells/frame the lag exceeds the 3 % bound).
    Checked on a closed-form drive at kitti07's speed, and on kitti07's recorded VO when it is present."""
    recorded = Path(__file__).resolve().parents[2] / "shared/reference/openneuroslam_kitti07_no_injection/odometry.csv"
    drives = [_kitti_like_drive(), _kitti_like_drive(turn_deg=0.0), _kitti_like_drive(turn_deg=180.0)]
    if recorded.is_file():
        drives.append(_rows(recorded))
    for rows in drives:
        matlab, _ = _drive(rows, PortBug.NONE)
        theta = matlab[:, 0] * CELL_RAD
        v = np.array([float(r["trans_v"]) for r in rows])
        dead = 17 + np.cumsum(np.stack([v * np.sin(theta), v * np.cos(theta)], axis=1), axis=0)
        drift = np.abs(_circ(matlab[:, 2:4] - dead))
        travelled = np.cumsum(v)
        assert np.all(drift.max(axis=1) <= 0.03 * travelled + 0.05)  # the packet lags v by ~1-2 % (pinning)
        np.testing.assert_allclose(matlab[:, 4], 17, atol=1e-9)  # flat drive: z stays


def test_port_bugs_reproduce_the_port_with_template_injection(reference_dir: Path) -> None:
    """The run with injection: templates replayed from its vt_id column inject at their stored cells."""
    rows = _rows(reference_dir / "odometry.csv")
    out, _ = _drive(rows, PortBug.ALL, inject=True)
    assert _errors(out, rows).max() < 1e-9
    no_inject, _ = _drive(rows, PortBug.ALL, inject=False)
    assert _errors(no_inject, rows).max() > 1e-6  # the injections did change the run


def test_dead_activity_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="no activity is left above the global inhibition"):
        YawHeightHdc(global_inhib=0.5).step(YawHeightHdc().init_state(), 0.0, 0.0)
    with pytest.raises(ValueError, match="no activity is left"):
        GridCells3D(global_inhib=0.5).step(GridCells3D().init_state(), 0.1, 0.2, 0.0)
