"""Routes: closed paths of straight lines and circular arcs, driven with a speed profile and sampled
once per frame.

A route is a list of pieces (``Line``, ``Arc``, ``Stop``) starting from a pose; ``Ramp`` spans of
pieces change the floor height along the way. Every route is closed in 3-D (it ends at its start pose
at its start speed), so it is periodic: frame ``N`` of a long sequence simply drives a second lap.

Speeds are per frame, not per second, because what matters is what NeuroSLAM's VO sees between two
consecutive frames (reference/neuroslam.md (a)): its yaw is capped at 4.2 deg/frame (offsets of at
most 13 profile pixels), so arcs are driven at ``max_yaw_deg`` (3.5 deg/frame at most) and straights at
``cruise`` metres per frame, with a bounded acceleration between them.

Pure numpy; the one Python loop steps frames (a few thousand at most), not pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

FPS = 10.0
"""Frame rate of every route, frames per second (times.txt steps by 0.1 s)."""

_GRID_M = 0.01  # arclength step of the speed profile, metres
_CREEP = 0.01  # smallest step while approaching a stop, metres per frame (the profile is 0 at the stop)


@dataclass(frozen=True)
class Line:
    """Straight piece."""

    length: float
    """Length, metres."""


@dataclass(frozen=True)
class Arc:
    """Circular piece of constant curvature."""

    radius: float
    """Turn radius, metres."""

    angle_deg: float
    """Signed turn, degrees; positive turns left (counter-clockwise seen from above, +z up)."""

    @property
    def length(self) -> float:
        return self.radius * math.radians(abs(self.angle_deg))


@dataclass(frozen=True)
class Stop:
    """A brief halt at the current point: decelerate to rest, wait, accelerate again."""

    frames: int
    """Frames spent at rest (at least 1)."""

    length: float = 0.0


Piece = Line | Arc | Stop


@dataclass(frozen=True)
class Ramp:
    """Pieces ``first..last`` (inclusive) climb or descend by ``rise`` metres.

    The floor height follows a trapezoidal slope profile along the span's arclength (slope eased
    in and out over ``ease`` metres at each end), so height and slope are continuous: the renderer's
    floor plane tilts smoothly instead of jumping.
    """

    first: int
    """Index of the first piece on the ramp."""

    last: int
    """Index of the last piece on the ramp (inclusive)."""

    rise: float
    """Height change over the span, metres (negative descends)."""

    ease: float = 3.0
    """Length over which the slope grows from 0 to its plateau (and back), metres."""


@dataclass(frozen=True)
class RouteSpec:
    """A closed route: start pose, pieces, ramps and how it is driven."""

    name: str
    start: tuple[float, float, float]
    """Start (x, y, yaw): metres, metres, degrees (yaw 0 = +x, counter-clockwise positive)."""

    pieces: tuple[Piece, ...]
    ramps: tuple[Ramp, ...] = ()
    start_floor_z: float = 0.0
    """Floor height at the start, metres."""

    eye_height: float = 1.4
    """Camera height above the floor, metres."""

    cruise: float = 0.4
    """Speed on straights, metres per frame."""

    max_yaw_deg: float = 3.5
    """Yaw rate on arcs, degrees per frame: arcs are driven at ``radius * max_yaw_deg`` (or ``cruise``)."""

    accel: float = 0.015
    """Largest change of speed, metres per frame per frame (1.5 m/s^2 at 10 Hz)."""

    overlap_frames: int = 0
    """Frames driven past the end of a lap by default, so a sequence ends by revisiting its start."""

    description: str = ""


@dataclass(frozen=True, eq=False)
class RouteSamples:
    """Per-frame ground truth of a route (arrays of length ``frames``)."""

    spec: RouteSpec
    s: np.ndarray
    """Arclength within the lap, metres."""

    lap: np.ndarray
    """Lap index (0 for the first lap)."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    """Camera position, metres (world x east, y north, z up)."""

    yaw: np.ndarray
    """Camera heading, radians, continuous (not wrapped), counter-clockwise from +x."""

    floor_z: np.ndarray
    """Height of the floor under the camera, metres."""

    slope: np.ndarray
    """d(floor height)/d(arclength) along the heading (dimensionless)."""

    speed: np.ndarray
    """Distance driven to the next frame, metres."""

    lap_length: float
    """Length of one lap, metres."""

    lap_frames: int
    """Frames of one full lap (the default sequence is ``lap_frames + overlap_frames``)."""

    ramp_windows: tuple[tuple[int, int, int], ...] = field(default=())
    """(first frame, stop frame, sign) of every stretch where the floor height changes; sign +1 climbs."""

    stop_windows: tuple[tuple[int, int], ...] = field(default=())
    """(first frame, stop frame) of every halt (frames at rest)."""

    @property
    def frames(self) -> int:
        return int(self.s.shape[0])

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.frames) / FPS


@dataclass(frozen=True, eq=False)
class _Layout:
    """Start state and curvature of every piece, and the lap's arclength grid."""

    s0: np.ndarray  # start arclength of each piece
    x0: np.ndarray
    y0: np.ndarray
    psi0: np.ndarray
    kappa: np.ndarray  # signed curvature (0 for lines and stops)
    length: float
    stops: tuple[tuple[float, int], ...]  # (arclength, frames)
    end: tuple[float, float, float]  # state after the last piece


def _layout(spec: RouteSpec) -> _Layout:
    x, y, psi = spec.start[0], spec.start[1], math.radians(spec.start[2])
    s = 0.0
    s0, x0, y0, p0, kap = [], [], [], [], []
    stops = []
    for piece in spec.pieces:
        s0.append(s)
        x0.append(x)
        y0.append(y)
        p0.append(psi)
        if isinstance(piece, Stop):
            if piece.frames < 1:
                raise ValueError(f"route {spec.name}: a Stop needs at least 1 frame")
            kap.append(0.0)
            stops.append((s, piece.frames))
            continue
        if isinstance(piece, Line):
            kap.append(0.0)
            x += piece.length * math.cos(psi)
            y += piece.length * math.sin(psi)
        else:
            k = math.copysign(1.0 / piece.radius, piece.angle_deg)
            kap.append(k)
            psi1 = psi + math.radians(piece.angle_deg)
            x += (math.sin(psi1) - math.sin(psi)) / k
            y -= (math.cos(psi1) - math.cos(psi)) / k
            psi = psi1
        s += piece.length
    return _Layout(np.array(s0), np.array(x0), np.array(y0), np.array(p0), np.array(kap), s, tuple(stops),
                   (x, y, psi))


def _geometry(lay: _Layout, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, heading) at lap arclengths ``s`` (closed forms per piece)."""
    i = np.searchsorted(lay.s0, s, side="right") - 1
    i = np.clip(i, 0, len(lay.s0) - 1)
    d = s - lay.s0[i]
    k = lay.kappa[i]
    psi0 = lay.psi0[i]
    psi = psi0 + k * d
    straight = k == 0.0
    ks = np.where(straight, 1.0, k)
    x = np.where(straight, lay.x0[i] + d * np.cos(psi0), lay.x0[i] + (np.sin(psi) - np.sin(psi0)) / ks)
    y = np.where(straight, lay.y0[i] + d * np.sin(psi0), lay.y0[i] - (np.cos(psi) - np.cos(psi0)) / ks)
    return x, y, psi


def _ramp_profile(spec: RouteSpec, lay: _Layout, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Floor height and slope at lap arclengths ``s``: trapezoidal slope over each ramp span."""
    z = np.full_like(s, spec.start_floor_z)
    g = np.zeros_like(s)
    for ramp in spec.ramps:
        a = lay.s0[ramp.first]
        b = lay.s0[ramp.last] + spec.pieces[ramp.last].length
        span = b - a
        e = min(ramp.ease, span / 2)
        plateau = ramp.rise / (span - e)  # slope such that the eased profile integrates to `rise`
        u = np.clip(s - a, 0.0, span)
        # slope(u): linear up over [0, e], flat, linear down over [span - e, span]
        ramp_up = np.minimum(u, e)
        ramp_dn = np.clip(u - (span - e), 0.0, e)
        z += plateau * (ramp_up ** 2 / (2 * e) + np.clip(u - e, 0.0, span - 2 * e)
                        + (ramp_dn - ramp_dn ** 2 / (2 * e)))
        inside = (s > a) & (s < b)
        slope = plateau * np.minimum(np.minimum(u, span - u) / e, 1.0)
        g += np.where(inside, slope, 0.0)
    return z, g


def _speed_limit(spec: RouteSpec, lay: _Layout) -> np.ndarray:
    """Speed profile over one lap's grid: the piece limits, then bounded acceleration both ways.

    Run over three laps and the middle one kept, so the profile is periodic (a lap ends at the
    speed it started with).
    """
    n = max(1, round(lay.length / _GRID_M))
    s = np.arange(n) * (lay.length / n)
    i = np.clip(np.searchsorted(lay.s0, s, side="right") - 1, 0, len(lay.s0) - 1)
    w = math.radians(spec.max_yaw_deg)
    k = np.abs(lay.kappa[i])
    vmax = np.where(k > 0, np.minimum(spec.cruise, w / np.where(k > 0, k, 1.0)), spec.cruise)
    for s_stop, _frames in lay.stops:
        vmax[int(round(s_stop / lay.length * n)) % n] = 0.0
    v2 = np.tile(vmax, 3) ** 2
    step = 2.0 * spec.accel * (lay.length / n)
    # Bounded acceleration: v^2 changes by at most 2 a ds per grid step, so the largest admissible
    # profile is v2[j] = min_k (vmax2[k] + step |j - k|), a running minimum each way.
    j = np.arange(3 * n) * step
    v2 = np.minimum.accumulate(v2 - j) + j
    v2 = (np.minimum.accumulate((v2 + j)[::-1]) - j[::-1])[::-1]
    return np.sqrt(v2[n:2 * n])


def _interp_periodic(grid: np.ndarray, length: float, s: float) -> float:
    n = grid.shape[0]
    u = (s % length) / length * n
    j = int(u)
    f = u - j
    return float(grid[j % n] * (1 - f) + grid[(j + 1) % n] * f)


def sample(spec: RouteSpec, frames: int | None = None) -> RouteSamples:
    """Drive ``spec`` for ``frames`` frames (default: one lap plus ``overlap_frames``)."""
    lay = _layout(spec)
    ex, ey, epsi = lay.end
    sx, sy, spsi = spec.start[0], spec.start[1], math.radians(spec.start[2])
    turns = (epsi - spsi) / (2 * math.pi)
    if math.hypot(ex - sx, ey - sy) > 1e-6 or abs(turns - round(turns)) > 1e-9:
        raise ValueError(f"route {spec.name} does not close: it ends at ({ex:.3f}, {ey:.3f}, "
                         f"{math.degrees(epsi):.1f} deg)")
    z_end, _ = _ramp_profile(spec, lay, np.array([lay.length]))
    if abs(float(z_end[0]) - spec.start_floor_z) > 1e-9:
        raise ValueError(f"route {spec.name} does not close in height: its ramps rise "
                         f"{float(z_end[0]) - spec.start_floor_z:+.3f} m")

    vgrid = _speed_limit(spec, lay)
    stops = [(s, f) for s, f in lay.stops]
    stop_s = np.array([s for s, _ in stops])

    # Step frames: midpoint speed, never below a creep so a stop (speed 0) is reached; a stop is
    # entered exactly and held for its frames. Absolute arclength runs on across laps.
    limit = frames
    out_s: list[float] = []
    halts: list[tuple[int, int]] = []
    s_abs = 0.0
    lap_frames = None
    hold = 0
    while True:
        if lap_frames is None and s_abs >= lay.length:
            lap_frames = len(out_s)
            if limit is None:
                limit = lap_frames + spec.overlap_frames
        if lap_frames is not None and len(out_s) >= limit:
            break
        out_s.append(s_abs)
        if hold:
            hold -= 1
            if not hold:
                halts[-1] = (halts[-1][0], len(out_s))
            continue
        v1 = max(_interp_periodic(vgrid, lay.length, s_abs), _CREEP)
        v = max(_interp_periodic(vgrid, lay.length, s_abs + 0.5 * v1), _CREEP)
        nxt = s_abs + v
        if stops:
            lap, within = divmod(s_abs, lay.length)
            ahead = stop_s[stop_s > within + 1e-9]
            target = (lap * lay.length + ahead[0]) if ahead.size else ((lap + 1) * lay.length + stop_s[0])
            if nxt >= target - 1e-9:
                nxt = target
                k = int(np.argmin(np.abs(stop_s - (target % lay.length))))
                hold = stops[k][1]
                halts.append((len(out_s), len(out_s)))
        s_abs = nxt
    # A sequence shorter than a lap is the lap's first frames (the lap was driven to count it).
    del out_s[limit:]
    halts = [(a, min(b, limit)) for a, b in halts if a < limit]

    s_all = np.array(out_s)
    lap_idx = np.floor(s_all / lay.length + 1e-12).astype(np.int64)
    s_lap = s_all - lap_idx * lay.length
    x, y, psi = _geometry(lay, s_lap)
    floor_z, slope = _ramp_profile(spec, lay, s_lap)
    # Heading continuous across laps: add a full turn count per lap completed.
    psi = psi + lap_idx * (epsi - spsi)
    speed = np.diff(s_all, append=s_all[-1] + _interp_periodic(vgrid, lay.length, s_all[-1]))
    return RouteSamples(
        spec=spec, s=s_lap, lap=lap_idx, x=x, y=y, z=floor_z + spec.eye_height, yaw=psi, floor_z=floor_z,
        slope=slope, speed=speed, lap_length=lay.length, lap_frames=int(lap_frames),
        ramp_windows=_windows(slope), stop_windows=tuple((a, b) for a, b in halts if b > a))


def _windows(slope: np.ndarray) -> tuple[tuple[int, int, int], ...]:
    sign = np.sign(np.where(np.abs(slope) > 1e-9, slope, 0.0)).astype(np.int64)
    out = []
    edges = np.flatnonzero(np.diff(np.concatenate(([0], sign, [0]))))
    for a, b in zip(edges[:-1], edges[1:]):
        if sign[a] != 0:
            out.append((int(a), int(b), int(sign[a])))
    return tuple(out)


# --- the routes ---------------------------------------------------------------------------------

def _carpark() -> RouteSpec:
    r = 3.0
    left, right = Arc(r, 90.0), Arc(r, -90.0)
    pieces: list[Piece] = [
        # Floor 0, counter-clockwise round the lift core (west half), then back past the start.
        Line(7.0), left, Line(16.0), left, Line(9.0), left, Line(16.0), left, Line(2.0),
        Line(12.0), Stop(15), Line(18.0),
        # East ramp up (its slope spans both arcs and the straight between them).
        left, Line(16.0), left,
        # Floor 1: north aisle west, central aisle south (a halt), then clockwise round the whole deck
        # and the west half again, which revisits the south and west aisles at the same heading.
        Line(17.0), left, Line(8.0), Stop(12), Line(8.0), right, Line(9.0), right, Line(16.0), right,
        Line(24.0), right, Line(16.0), right, Line(24.0), right, Line(16.0),
        # West ramp down, back onto floor 0's south aisle heading east, to the start.
        left, Line(2.0), left, Line(16.0), left, Line(10.0),
    ]
    up = 12  # index of the arc that starts the east ramp
    down = len(pieces) - 4
    return RouteSpec(
        name="carpark", start=(10.0, 5.0, 0.0), pieces=tuple(pieces),
        ramps=(Ramp(up, up + 2, 3.0), Ramp(down, down + 2, -3.0)),
        cruise=0.4, overlap_frames=30,
        description="two-deck carpark: a loop on each deck, an east ramp up and a west ramp down, "
                    "halts, 90-degree turns both ways, same-heading revisits")


def _corridor() -> RouteSpec:
    r = 1.2
    turn = Arc(r, 90.0)
    long_side, short_side = 27.2, 7.2
    pieces: list[Piece] = [
        Line(long_side - 3.6), turn, Line(short_side), turn, Line(9.0), Stop(10), Line(long_side - 9.0), turn,
        Line(short_side), turn, Line(3.6),
    ]
    return RouteSpec(
        name="corridor", start=(6.0, 1.2, 0.0), pieces=tuple(pieces), eye_height=1.6, cruise=0.14,
        max_yaw_deg=3.5, accel=0.01, overlap_frames=60,
        description="a long narrow corridor ring (2.4 m wide) with a repetitive door pattern, walked "
                    "once round and on past the start")


def _figure8() -> RouteSpec:
    d, r = 8.0, 5.0
    alpha = math.degrees(math.asin(r / d))
    half = d * math.cos(math.radians(alpha))
    turn = 180.0 + 2 * alpha
    lap: list[Piece] = [Line(half), Arc(r, -turn), Line(2 * half), Arc(r, turn), Line(half)]
    pieces = [*lap[:2], Line(half), Stop(10), Line(half), *lap[3:], *lap]
    return RouteSpec(
        name="figure8", start=(18.0, 9.0, alpha), pieces=tuple(pieces), cruise=0.35, overlap_frames=20,
        description="a figure-eight round two islands of one hall, driven twice (right and left "
                    "turns of 257 degrees, a crossing, a halt)")


def _carpark_twin() -> RouteSpec:
    r = 3.0
    left = Arc(r, 90.0)
    deck0_loop: list[Piece] = [Line(7.0), left, Line(16.0), left, Line(9.0), left, Line(16.0), left, Line(2.0)]
    # From (8, 27) heading west on deck 1: the same counter-clockwise loop round the lift core as deck 0's.
    deck1_loop: list[Piece] = [left, Line(16.0), left, Line(9.0), left, Line(16.0), left, Line(9.0)]
    pieces: list[Piece] = [
        *deck0_loop, Line(12.0), Stop(15), Line(18.0),
        left, Line(16.0), left,  # east ramp up
        Line(32.0), *deck1_loop, *deck1_loop, Line(8.0),
        left, Line(16.0), left,  # west ramp down
        Line(10.0),
    ]
    up = len(deck0_loop) + 3
    down = len(pieces) - 4
    return RouteSpec(
        name="carpark-twin", start=(10.0, 5.0, 0.0), pieces=tuple(pieces),
        ramps=(Ramp(up, up + 2, 3.0), Ramp(down, down + 2, -3.0)),
        cruise=0.4, overlap_frames=200,
        description="the carpark with two identical decks: a loop round the lift core on deck 0, the same "
                    "loop twice on deck 1 straight above it (every view repeats a deck-0 view), down, and "
                    "deck 0's loop again")


def _carpark_loops() -> RouteSpec:
    return replace(
        _carpark_twin(), name="carpark-loops",
        description="carpark-twin's route (deck 0's loop, deck 1's twice, deck 0's again) through the carpark "
                    "whose decks differ: the loops revisit, the decks do not alias")


def _corridor_twice() -> RouteSpec:
    base = _corridor()
    return RouteSpec(
        name="corridor-twice", start=base.start, pieces=base.pieces + base.pieces, eye_height=base.eye_height,
        cruise=base.cruise, max_yaw_deg=base.max_yaw_deg, accel=base.accel, overlap_frames=base.overlap_frames,
        description="the corridor ring (a door every 4 m: repeated segments) walked twice round and on")


def _corridor_ring() -> RouteSpec:
    r = 1.5
    turn = Arc(r, 90.0)
    long_side, short_side = 74.0, 26.0
    lead = 6.0 - 2 * r  # the start is 6 m along the south side, 3 m past the end of the corner
    lap: list[Piece] = [Line(long_side - lead), turn, Line(short_side), turn, Line(long_side), turn, Line(short_side),
                        turn, Line(lead)]
    return RouteSpec(
        name="corridor-ring", start=(6.0, r, 0.0), pieces=tuple(lap + lap), eye_height=1.6, cruise=0.18,
        max_yaw_deg=3.5, accel=0.01, overlap_frames=60,
        description="a building-sized corridor ring (3 m wide, 209 m round, a door every 4 m) walked twice "
                    "round and on")


ROUTES: dict[str, RouteSpec] = {spec.name: spec for spec in (_carpark(), _corridor(), _figure8(), _carpark_twin(),
                                                              _corridor_twice(), _corridor_ring(), _carpark_loops())}


def at_cruise(spec: RouteSpec, cruise: float) -> RouteSpec:
    """``spec`` driven at ``cruise`` metres per frame on its straights (arcs keep their yaw-rate limit), with
    its overlap past the lap scaled so the default sequence still ends the same distance past the start.
    The ramps' frames move with the speed: read ``vo.key_points`` from the sequence's ``meta.json``."""
    if not (cruise > 0.0 and math.isfinite(cruise)):
        raise ValueError(f"cruise must be a positive number of metres per frame, got {cruise}")
    if cruise == spec.cruise:
        return spec
    return replace(spec, cruise=cruise, overlap_frames=int(round(spec.overlap_frames * spec.cruise / cruise)))
