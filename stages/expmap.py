"""The ``expmap`` stage: the relaxed experience map (paper Section III-C, eq. 13-17; neuroslam.md section e).

Per frame: dead-reckon the VO motion since the active node; score the decoded cells against the nodes
(eq. 14); activate a known node or create a new one linked from the active node (eq. 15-16); relax the
map (eq. 17, ``stages.expmap_graph.relax``). The maths is in ``stages.expmap_graph``; this adapter turns
messages into arrays and back.

Matching, two modes:

* without ``/vt/match`` (the paper: a new node must differ from *all* existing nodes): every node is a
  candidate; if the lowest score is below ``threshold`` that node is activated, else a new node is created.
* with ``/vt/match``: NeuroSLAM's template gating (section e, steps 3-4), with ``template_threshold``. A new
  node when the template has no node yet or the score to the active node exceeds the threshold; on
  re-entering a known template (not the previous frame's), only that template's nodes are candidates: one
  below the threshold is activated, none gives a new node, more than one is a "hash collision" and nothing
  happens.

Verification (``verify=true``, the default; README, "expmap"). A candidate within ``near_xy`` of the map's
pose (``near_xy_cells`` without ``/vt/match``) is re-entered at once (of several, the nearest the template
fitted about as well as it fits this view, ``near_fit``); where the template has none, so is
an earlier visit's near node of one of ``/vt/match``'s alternate templates (``near_alternates``). Without
``/vt/match`` only the visit in progress's own nodes are (unless ``cells_far``: cell states alone close no
loop, near or far). A far one (only with ``/vt/match``, unless ``cells_far``) must be a node
whose view the template fitted about as well as it fits the view now (``fit_ratio``: ``vt`` reuses a
template wherever a view repeats, and a much better fit singles out the template's own place), on the
same deck (``height_gate`` plus ``height_rate`` per unit climbed since it was made), old enough (``min_loop``) and
within the odometric gate (the drift allowed since the last accepted closure or re-entry of an earlier
visit's node, ``reentry_anchors``, or since the candidate was made if that is shorter). Each visit the view
fits is a hypothesis; a closure is taken once one plausible hypothesis has been confirmed ``seq_matches``
times either in a row as the only place the view fits (a view fitting far worse than the hypothesis's best,
``weak_view_ratio``, does not break the row), or while no other hypothesis (rivals included: places just
outside the gate, ``rival_factor``, and repetitions of the stretch just behind) is being confirmed.

Activating an existing node other than the active one is a loop closure: a link from the active node to it
(when that link does not exist yet) carries the motion dead-reckoned since the active node, the dead
reckoning restarts from the node, and the node's pose becomes the map's pose. With ``view_yaw`` (verified
matching) the view's yaw relative to the node's, from ``/vt/match``'s ``view_yaw_rad``, turns both: the
link says the node faces that much less than the map's pose, and the dead reckoning restarts that much
turned. Deliberate differences from the NeuroSLAM port (reference/neuroslam.md, "Port vs MATLAB"): the
matched node is the node itself, not the node numbered like its template (bug 4); relaxation covers every
node, the newest included (bug 5); link headings are ``+atan2`` (bug 6, no y-mirror: the map lives in the
VO odometry's frame, x forward, y left, z up); re-matching the active node keeps its dead reckoning
(NeuroSLAM would zero it and jump back); and the score is eq. 14 (per-group norms, no reflected yaw term).

Outputs: ``/expmap/pose`` every frame (the active node's pose after this frame's relaxation, frame
``map``); ``/expmap/graph`` every ``graph_every`` frames and once more, ``final=True``, after the last
frame; ``/expmap/trajectory`` once after the last frame, the DR trajectory: with the pose graph and
``frame_solve`` (the defaults), a solve with every frame a pose (``stages.frame_graph``: each frame's VO
step, and each re-entry of an earlier stretch's node as a closure); otherwise per frame the final pose of
the node active at that frame composed with the motion dead-reckoned since its activation (eq. 17 applied).

State. The map's arrays are preallocated and grown by doubling; ``step`` updates them in place and returns
the same state object (copying the map every frame would cost O(map) per frame). ``ExpmapState.copy()``
gives an independent snapshot (for single-step tests or checkpoints).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np

from pipeline.stage import FrameInputs, Port, StageError
from pipeline.topics import (EXPMAP_GRAPH, EXPMAP_POSE, EXPMAP_TRAJECTORY, GCN_STATE, HDCN_STATE, VO_ODOMETRY,
                             VT_MATCH)
from schemas import ExpmapGraph, GcState, HdcState, Pose, PoseInFrame, Quaternion, Trajectory, Vector3, VoOdometry
from schemas import VtMatch
from stages import expmap_graph as eg
from stages import frame_graph as fg
from stages import pose_graph as pg

POSE_TOPIC = EXPMAP_POSE
GRAPH_TOPIC = EXPMAP_GRAPH
TRAJECTORY_TOPIC = EXPMAP_TRAJECTORY
MAP_FRAME_ID = "map"
SOLVERS = ("graph", "relax")


def _finite(value: float) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


@dataclass(frozen=True)
class ExpmapParams:
    threshold: float = 3.0
    """Without /vt/match: score (eq. 14, cells) below which a node counts as the same place; when every node
    scores at or above it, a new node is created. 3 cells is about 7 frames of travel at the VO's ~0.4 cells
    per frame, or 30 degrees of turning; it must stay well below the score at which the grid torus (36 cells)
    aliases distinct places (about 6.8 on kitti07_f160)."""

    template_threshold: float = 30.0
    """With /vt/match: NeuroSLAM's DELTA_EXP_GC_HDC_THRESHOLD (cells). Templates decide places there; the
    score only vetoes: above it to the active node a new node is created, and a re-entered template's nodes
    are candidates below it. Loose on purpose (a template's cue moves the cells, which must not split it)."""

    mu_gc: float = 1.0
    """Weight of the grid-cell distance in eq. 14 (per cell of the GC torus)."""

    mu_hdc: float = 1.0
    """Weight of the head-direction distance in eq. 14 (per cell of the yaw and height rings; 10 degrees)."""

    correction: float = 0.5
    """Correction rate alpha of eq. 17 (NeuroSLAM's EXP_CORRECTION): each relaxation sweep moves a node by
    alpha times the mean error of its links; must be in (0, 1) for the sweep to converge."""

    loops: int = 5
    """Relaxation sweeps per frame (NeuroSLAM's EXP_LOOPS)."""

    graph_every: int = 20
    """Write an ``/expmap/graph`` snapshot at frames whose index is a multiple of this; 0: only the final one."""

    final_solve: bool = True
    """After the last frame, relax the map to convergence (the fixed point of eq. 17, by conjugate
    gradients) before writing the final graph and trajectory; false: keep the per-frame sweeps' state."""

    capacity: int = 1024
    """Nodes, links and frames the state's arrays hold before their first doubling (a hint, not a limit)."""

    cells_per_ring: float = 36.0
    """Cells in one turn of every GC and HDC ring, for the circular deltas of eq. 14 (NeuroSLAM: 36)."""

    solver: str = "graph"
    """How links correct the map: ``"graph"``, a pose-graph solve (``stages.pose_graph``: nonlinear least
    squares over x, y, z, yaw with a robust kernel on closures) when a verified closure is accepted and
    to convergence at the end; ``"relax"``, NeuroSLAM's eq. 17 sweeps every frame (``loops``,
    ``correction``) and the eq. 17 fixed point at the end (``final_solve``)."""

    verify: bool = True
    """Verify place matches before they close a loop (module docstring, "Verification"); false: the
    paper's matching rules (eq. 14 alone, or NeuroSLAM's template gating)."""

    near_xy: float = 0.5
    """With /vt/match: a matched node within this of the map's current pose (VO units) is the same place
    without further checks (re-entering a place the map already agrees on); farther ones need verification.
    Also the largest spacing of nodes created while the template stays on one node. 0.5: the scanline VO's
    units per metre range over 0.7-2.7 between routes and between straights and turns, and at 1 unit a
    3 m wide corridor ring with a door every 4 m re-entered nodes one door off (93 of 149 closures false;
    README, "Loop closure on several routes")."""

    near_alternates: bool = True
    """With /vt/match and ``verify``: the nodes of the alternate templates (``alternate_ids``: other
    templates the view also fits) count as near candidates too, never as far ones. Where a view repeats,
    the best template is often another repetition's while the place the map is at fits nearly as well;
    with this the map stays on the earlier visit's nodes there instead of leaving them (corridor ring,
    README)."""

    alternate_ratio: float = 0.3
    """``near_alternates`` uses an alternate template only if its score is within this share of the best
    template's (``score <= best * (1 + alternate_ratio)``, dimensionless: a ratio, so it holds whatever the
    images' contrast). On corridor-ring seed 6 alternates of any score, re-entered where the map stood
    after it had slipped 1-2 m along a straight whose views repeat every 4 m, made 3 false closures
    (2.0-2.4 m). The alternates re-entered 1-2 m from the true place scored 1.28 times the best at the
    median, those within 1 m 1.18. With the poorest left out the map holds the first lap's nodes more
    often: 0.2-0.4 all took no false closure there (recall 0.42 -> 0.51-0.55), 1.0 in score units (a
    ratio of about 1.35) two again. 0.3: revisit recall 0.54-0.64 against 0.42-0.64 over seeds 1-8, none
    false (README, "Loop closure on several routes")."""

    fit_ratio: float = 0.3
    """With /vt/match: a template's node may close a loop from afar only if the template fitted that node's
    view, when the node was made, about as well as it fits the view now (the node's score at most this
    share above today's, dimensionless; 0: every node of the template may). ``vt`` reuses a template
    wherever a view fits it, so along a corridor with a door every 4 m one template holds nodes one door
    apart; on the plain corridor's revisit the template's own place scores 1.4-1.8 and the doors it was
    reused at 2.4-3.0, and without this every door was a rival, the place ambiguous and the loop never
    closed. Near nodes are re-entered whatever their fit: the same place's scores on two visits are now
    and then 1.5 times apart, and filtering those too moved the map one door off (corridor-twice seed 8,
    9 false closures at 0.35). Over the corridor routes, seeds 1-8, 0.2-0.45 close every one and none
    falsely; at 0.5 corridor seed 3 does not close (README, "Loop closure on several routes")."""

    weak_view_ratio: float = 0.3
    """A far match whose view fits its template more than this share worse (score ratio minus 1,
    dimensionless) than the best view that confirmed a hypothesis is weak evidence about that hypothesis:
    failing to confirm it does not end its run of frames as the only place the view fits (``seq_matches``).
    On the plain corridor's revisit the views of the templates' own place fit at 1.3-1.6, and between
    them views of the doors (2.0-2.8) match the doors' templates, whose nodes one door on were rivals; each
    such frame restarted the true hypothesis's run, and the closure waited 27 frames. 0: every far match
    counts."""

    reentry_anchors: bool = True
    """Re-entering a near node of an earlier visit (made at least ``min_loop`` ago) restarts the odometric
    plausibility's distance and turn (``corr_xy``, ``corr_yaw_deg``), as an accepted closure does: the map
    stands on that node, so the drift a later closure may correct is the odometry's from there. False: only
    accepted far closures restart them."""

    near_fit: bool = True
    """Of the near nodes of the best template, re-enter the nearest one whose view the template fitted about
    as well as it fits this one (``fit_ratio``), if there is any; the nearest of all otherwise. A template
    reused a few frames on, where the view fitted it poorly, holds a second node there, and the map's
    drift can put that one nearer: carpark-loops seed 2 with ``vo.trans_band`` re-entered one fitted at
    3.28 while the view fitted the template at 0.33, 2.4 m from the place. Over seeds 1-10 revisit recall
    rises on most routes (plain corridor seed 4 0.56 -> 0.73) and no map gets worse by more than 0.01 x.
    False: the nearest of all."""

    cells_far: bool = False
    """Without /vt/match: let the cell states (eq. 14) close loops, an earlier visit's node near the map's
    pose re-entered at once and a far one once verified. Off by default: the cells integrate the same
    odometry as the map, so a far match is the torus aliasing or the cells' own drift and a near one the
    odometry's own return, never evidence the map lacks, and the map is the VO's chain of nodes whatever
    the cells. Far matches verified like template matches were still false (corridor-ring seed 1: the 4
    accepted joined places 20-30 m apart; the README battery's no-``vt`` maps up to 1.78 % of the path worse
    than the VO). Near ones moved the map by up to ``near_xy_cells`` each for nothing (the ninth release
    stopped them: the battery's no-``vt`` maps had been within -0.66..+1.91 % of the path of the VO, the worst
    re-entering a node 2.9 m from its place, and the demo's took 2 closures, both false). On for cells that
    carry a cue from outside the odometry (the tests' ideal cells decode the true pose)."""

    near_xy_cells: float = 1.0
    """``near_xy`` without /vt/match (VO units; the visit in progress's nodes only, unless ``cells_far``),
    also the node spacing there: cell states match a stretch of nodes, not one view, and the verification
    of the farther ones would act on evidence the odometry already holds (at 0.5, the no-``vt`` maps of the
    corridor ring and of the short corridor end 3 % of their path worse than VO)."""

    near_yaw_deg: float = 20.0
    """Largest yaw difference (degrees) for a matched node to count as near (``near_xy``, ``near_xy_cells``)."""

    height_gate: float = 1.0
    """A matched node more than this above or below the map's current pose (VO units) is another deck:
    never a closure (a multi-storey carpark's decks look alike). A far match may differ in height by up to
    ``height_gate + height_rate * climb`` (below)."""

    height_rate: float = 0.25
    """Height drift allowed per VO unit climbed or descended (summed |height_v|) between the matched node's
    creation and now: the VO's height comes from its ramp schedule and each ramp's error adds up (the
    carpark's return to its start is 1.3-1.9 units low after a ramp up and one down, about 7 units of
    climb). Below 0.5, a match implying that the whole climb in between was wrong, as a match onto the deck
    left behind does, is still refused."""

    seq_matches: int = 3
    """Verification by sequence (SeqSLAM's idea): this many matches of one hypothesis, each onto a
    different earlier node (a new template with vt), whose implied map corrections agree, before a
    closure is accepted (``ExpmapStage._verify``: in a row as the only place the view fits, or
    while no other place is still being confirmed)."""

    seq_xy: float = 1.0
    """Largest difference (VO units) between successive implied corrections of one sequence."""

    seq_yaw_deg: float = 10.0
    """Largest yaw difference (degrees) between successive implied corrections of one sequence."""

    min_loop: float = 10.0
    """A far match must be onto a node created at least this much travel ago (VO units): the nodes just
    behind the current pose are the same stretch of road, not a loop."""

    unique_gap: float = 3.0
    """Uniqueness: the matched nodes of one frame are grouped into visits (runs of nodes whose creation
    odometers lie less than this apart, VO units), each a hypothesis about where the map is; while more
    than one visit fits (a corridor of repeated segments, a template seen in several places) the place is
    ambiguous and no closure is taken, like NeuroSLAM's hash collision."""

    rival_factor: float = 2.0
    """A far match that the odometric gate refuses but would pass with gates this many times wider is a
    rival place: the gate alone separates it from the accepted one, so while it is being confirmed no
    closure is accepted (a ratio test, like Lowe's on descriptor distances)."""

    seq_gap: int = 15
    """Largest number of frames between two successive matches of one hypothesis; one not confirmed for
    longer is dropped (a repetition that stopped being seen no longer makes the place ambiguous)."""

    corr_xy: float = 1.0
    """Odometric plausibility: a closure that turns the map by ``dyaw`` may move its current pose by at
    most ``corr_xy + (corr_rate + |dyaw| / 2) * d`` (VO units), d the distance travelled since the last
    accepted closure: a heading error growing steadily to dyaw over d displaces the end by about
    d dyaw / 2, on top of the drift in length."""

    corr_rate: float = 0.25
    """Share of the distance travelled since the last accepted closure that the odometry may have
    drifted in length (the scanline VO's units per metre vary by a factor of two between the carpark's
    straights and its turns, and its return to the start after 60 m is 15 % off; 0.25, not 0.2: with a
    camera field of view set 15 % too narrow, figure8's lobes drift apart by more than 0.2 allowed and
    it closed nothing). Wide on purpose: the rival test (``rival_factor``) and the hypothesis tracking,
    not this gate, keep a repeated place from closing."""

    corr_yaw_deg: float = 10.0
    """A closure may turn the map's current pose by at most ``corr_yaw_deg + corr_turn_rate * turned``
    degrees, ``turned`` the VO's summed absolute yaw change since the last accepted closure."""

    corr_turn_rate: float = 0.35
    """Yaw error allowed per degree turned. The scanline VO's turns are about 7 % short on the synthetic
    routes (24 degrees after a full loop) with the camera's field of view set right, and its yaw gain
    is that field of view: set 15 % off (README, "Loop closure on several routes"), the turns are 20 %
    off, and at the earlier 0.15 the carpark routes, corridor-twice and figure8 closed nothing. The
    rival test and the hypothesis tracking, not this gate, keep precision."""

    odo_xy: float = 0.05
    """Pose graph: odometric translation noise, VO units per sqrt(VO unit) travelled."""

    odo_yaw: float = 0.02
    """Pose graph: odometric yaw noise, radians per sqrt(VO unit) travelled."""

    odo_turn: float = 0.1
    """Pose graph: odometric yaw noise from turning, radians per sqrt(radian) turned."""

    odo_turn_xy: float = 1.0
    """Pose graph: odometric translation noise from turning, VO units per sqrt(radian) turned (1.25 units
    for a right angle). The scanline VO reads the image's change as distance, and turning changes the image
    more than driving straight: fitted per frame against ground truth, every turned radian adds 0.9-1.8
    units on the carpark and corridor routes (0.1-0.3 on figure8's), so a loop's excess length is mostly
    in its turns, and the solve should shorten them rather than the straights. 1.0 against 0: carpark-twin
    0.24-0.33 x the VO against 0.28-0.44 over seeds 1-6, carpark-loops 0.30-0.52 against 0.38-0.54,
    figure8 0.24-0.36 against 0.23-0.35 (it turns without that excess); on seeds 7 and 8, kept aside,
    every map improved (README, "Loop closure on several routes")."""

    odo_climb_yaw: float = 0.5
    """Pose graph: odometric yaw noise from climbing, radians per sqrt(VO unit) of height change. On ramps
    the scanline VO's yaw drifts (the carpark's two 16 m ramp straights: 35-42 degrees against 0.7 true,
    0.37 degrees per frame against 0.02 on the decks), so the solve turns the map there rather than on the
    decks: the carpark's map goes from 0.73 to 0.63 x its VO (seed 1). Saturates above 0.5."""

    closure_xy: float = 0.3
    """Pose graph: extra translation noise of a place-match link, VO units."""

    closure_yaw: float = 0.05
    """Pose graph: extra yaw noise of a place-match link, radians."""

    kernel: float = 5.0
    """Pose graph: robust kernel width on place-match links, sigmas (<= 0: plain least squares)."""

    redescend: bool = True
    """Pose graph: after converging under the Cauchy kernel, continue under Geman-McClure of the same width
    (``stages.pose_graph``: a rejected closure then stops pulling the map at all); false: Cauchy alone."""

    online_iterations: int = 5
    """Pose graph: largest number of Levenberg-Marquardt iterations per kernel after each accepted closure,
    during the run."""

    final_iterations: int = 30
    """Pose graph: largest number of Levenberg-Marquardt iterations per kernel of the final solve (it stops
    on convergence)."""

    frame_solve: bool = True
    """Pose graph, with ``final_solve``: solve the final trajectory with every frame a pose
    (``stages.frame_graph``): each frame joined to the one before by its own VO step, and each frame at
    which the map re-entered a node made at least ``min_loop`` of travel before held to that node's frame
    (a closure's noise and kernel). A revisit then keeps its own odometry between re-entries instead of
    taking the earlier visit's geometry outright. It replaces the node graph's final solve: the final
    graph's nodes sit at their frames' poses, its ``link_weight`` the kernel's there.
    False: each frame at its active node's solved pose plus the motion dead-reckoned since (the paper's
    trajectory; always so with ``solver=relax``)."""

    view_yaw: bool = True
    """With /vt/match and ``verify``: re-entering a node of the view's own template, take the view's yaw
    relative to the node's view from the templates' column shift (``view_yaw_rad`` now minus its value when
    the node was made; OpenRatSLAM's relative angle). False: the node faces as the map's pose does
    (NeuroSLAM), and a place re-entered mid-turn, a few frames off the node's heading, closes 5-10 degrees
    off (carpark-loops seed 1 at 0.26 m/frame, README)."""

    def __post_init__(self) -> None:
        for name in ("threshold", "template_threshold", "mu_gc", "mu_hdc", "correction", "cells_per_ring"):
            value = getattr(self, name)
            if not _finite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.threshold <= 0:
            raise ValueError(f"threshold must be > 0 cells, got {self.threshold}")
        if self.template_threshold <= 0:
            raise ValueError(f"template_threshold must be > 0 cells, got {self.template_threshold}")
        if self.mu_gc < 0 or self.mu_hdc < 0:
            raise ValueError(f"mu_gc and mu_hdc must be >= 0, got mu_gc={self.mu_gc}, mu_hdc={self.mu_hdc}")
        if self.mu_gc == 0 and self.mu_hdc == 0:
            raise ValueError("mu_gc and mu_hdc are both 0: the score (eq. 14) would match every node")
        if not 0 < self.correction < 1:
            raise ValueError(f"correction must be in (0, 1) for relaxation to converge, got {self.correction}")
        if self.loops < 1:
            raise ValueError(f"loops must be >= 1, got {self.loops}")
        if self.graph_every < 0:
            raise ValueError(f"graph_every must be >= 0 (0: only the final graph), got {self.graph_every}")
        if self.capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {self.capacity}")
        if self.cells_per_ring <= 0:
            raise ValueError(f"cells_per_ring must be > 0, got {self.cells_per_ring}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        for name in ("near_xy", "near_xy_cells", "near_yaw_deg", "alternate_ratio", "fit_ratio", "weak_view_ratio",
                     "height_gate", "height_rate", "seq_xy", "seq_yaw_deg", "min_loop", "unique_gap", "rival_factor",
                     "corr_xy", "corr_rate", "corr_yaw_deg", "corr_turn_rate", "odo_xy", "odo_yaw", "odo_turn",
                     "odo_turn_xy", "odo_climb_yaw", "closure_xy", "closure_yaw", "kernel"):
            value = getattr(self, name)
            if not _finite(value) or (value < 0 and name != "kernel"):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.odo_xy <= 0 or self.odo_yaw <= 0:
            raise ValueError(f"odo_xy and odo_yaw must be > 0, got {self.odo_xy}, {self.odo_yaw}")
        for name in ("seq_matches", "seq_gap", "online_iterations", "final_iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    def noise(self) -> pg.LinkNoise:
        """The pose graph's link noise model from these parameters."""
        return pg.LinkNoise(xy_per_sqrt_unit=self.odo_xy, xy_per_sqrt_rad=self.odo_turn_xy, z_per_sqrt_unit=self.odo_xy,
                            yaw_per_sqrt_unit=self.odo_yaw, yaw_per_sqrt_rad=self.odo_turn,
                            yaw_per_sqrt_climb=self.odo_climb_yaw, closure_xy=self.closure_xy,
                            closure_yaw=self.closure_yaw, kernel=self.kernel, redescend=self.redescend)


@dataclass(frozen=True)
class Sequence:
    """Successive far matches under verification: the last matched node, its frame, the implied
    correction (x, y, z, yaw: node pose minus the map's current pose), how many agreed so far, and where
    the map was (x, y) when it was implied."""

    node: int
    frame: int
    delta: tuple[float, float, float, float]
    count: int
    old: bool = True
    """False for a rival (a visit the odometric gate refuses, or one made less than ``min_loop`` ago, the
    same stretch of road): it never closes a loop, but while it is being confirmed the place is ambiguous."""
    run: int = 0
    """Successive far-match frames, up to this one, in which this was the only place the view fits."""
    at: tuple[float, float] = (0.0, 0.0)
    """The map's pose (x, y) when ``delta`` was implied: a correction that turns the map by ``delta``'s yaw
    moves each later pose by a rotated share of the way since (``predicted``)."""
    fit: float = math.inf
    """The best (lowest) template score of the views that implied or confirmed it (inf without templates):
    a view fitting far worse is weak evidence about it (``weak_view_ratio``)."""

    def predicted(self, now: np.ndarray) -> np.ndarray:
        """The (x, y) correction this hypothesis implies at the map's current pose ``now`` (x, y, ...): the
        same rigid correction, its rotation about the pose where it was seen, applied to the way since."""
        c, s = math.cos(self.delta[3]), math.sin(self.delta[3])
        dx, dy = float(now[0]) - self.at[0], float(now[1]) - self.at[1]
        return np.array([self.delta[0] + (c - 1.0) * dx - s * dy, self.delta[1] + s * dx + (c - 1.0) * dy])


@dataclass
class ExpmapState:
    """The map, the active node, the offset dead-reckoned since its activation, and per-frame records.

    ``local`` is (x, y, z, yaw) in the active node's frame. Entries ``[:num_frames]`` of ``rec_*`` (columns of
    ``rec_local`` and ``rec_step``, which are (4, capacity) and (3, capacity)) hold, per frame, the frame index,
    its time (ns), the active node, ``local`` after matching and the frame's VO step: the trajectory's inputs.
    """

    graph: eg.ExpMapArrays
    local: np.ndarray = field(default_factory=lambda: np.zeros(4))
    current: int = 0
    prev_template: int = 0
    loop_closures: int = 0
    hash_collisions: int = 0
    rec_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rec_time: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rec_node: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rec_local: np.ndarray = field(default_factory=lambda: np.zeros((4, 0)))
    num_frames: int = 0
    travelled: float = 0.0
    """VO units travelled since the last accepted far closure (the odometric plausibility's d)."""
    turned: float = 0.0
    """Degrees turned (summed absolute VO yaw change) since the last accepted far closure."""
    odometer: float = 0.0
    """VO units travelled since the first frame."""
    node_odometer: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """``odometer`` when each node was created (entries ``[:graph.num_nodes]``)."""
    hyps: tuple[Sequence, ...] = ()
    """The hypotheses (sequences of agreeing far matches) being verified."""
    accepted: int = 0
    rejected: int = 0
    weights: np.ndarray | None = None
    """Each link's robust-kernel weight from the last pose-graph solve (None before any)."""
    climb: float = 0.0
    """VO units climbed or descended (summed |height_v|) since the first frame."""
    node_climb: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """``climb`` when each node was created (entries ``[:graph.num_nodes]``)."""
    turn: float = 0.0
    """Degrees turned (summed absolute VO yaw change) since the first frame."""
    node_turn: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """``turn`` when each node was created (entries ``[:graph.num_nodes]``)."""
    node_fit: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """How well the view fitted the node's template when the node was created: /vt/match's score then, 0
    for the node made with its template, and without templates (entries ``[:graph.num_nodes]``)."""
    node_view_yaw: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """The view's yaw relative to the node's template's view when the node was created (/vt/match's
    ``view_yaw_rad``; 0 as ``node_fit``), radians (entries ``[:graph.num_nodes]``)."""
    rec_step: np.ndarray = field(default_factory=lambda: np.zeros((3, 0), np.float32))
    """Per frame record, its VO step: trans_v, yaw_rot_v_rad, height_v (3, capacity; ``stages.frame_graph``).
    Kept in float32, 12 bytes a frame: the rounding, 1e-7 of a step, is far below any VO's noise, and a
    long run's memory grows by half as much."""
    node_record: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """The frame record at which each node was created (node 0: 0, before that record's motion; entries
    ``[:graph.num_nodes]``)."""

    def copy(self) -> ExpmapState:
        return ExpmapState(self.graph.copy(), self.local.copy(), self.current, self.prev_template,
                           self.loop_closures, self.hash_collisions, self.rec_frame.copy(), self.rec_time.copy(),
                           self.rec_node.copy(), self.rec_local.copy(), self.num_frames, self.travelled,
                           self.turned, self.odometer, self.node_odometer.copy(), self.hyps,
                           self.accepted, self.rejected, None if self.weights is None else self.weights.copy(),
                           self.climb, self.node_climb.copy(), self.turn, self.node_turn.copy(),
                           self.node_fit.copy(), self.node_view_yaw.copy(), self.rec_step.copy(),
                           self.node_record.copy())

    def record(self, frame: int, t_ns: int, step: tuple[float, float, float]) -> None:
        """Append this frame's record: its index, time (ns), active node, ``local`` and VO ``step``
        (trans_v, yaw_rot_v_rad, height_v)."""
        if self.num_frames == len(self.rec_frame) or self.num_frames == self.rec_step.shape[1]:
            size = max(2 * len(self.rec_frame), 1)
            self.rec_frame, self.rec_time = eg.grown(self.rec_frame, size), eg.grown(self.rec_time, size)
            self.rec_node, self.rec_local = eg.grown(self.rec_node, size), eg.grown(self.rec_local, size)
            self.rec_step = eg.grown(self.rec_step, size)
        i = self.num_frames
        self.rec_frame[i], self.rec_time[i], self.rec_node[i] = frame, t_ns, self.current
        self.rec_local[:, i] = self.local
        self.rec_step[:, i] = step
        self.num_frames += 1


def _floats(a: np.ndarray) -> tuple[float, ...]:
    return tuple(a.tolist())


class ExpmapStage:
    name: ClassVar[str] = "expmap"
    # 2: alternates, cells_far, rigid agreement; 3: odo_turn_xy, alternate_ratio; 4: fit_ratio; 5:
    # reentry_anchors, weak_view_ratio; 6: near_fit; 7: view_yaw; 8: without vt, no re-entry of an earlier
    # visit unless cells_far (a replay of an older map notes the change); 9: frame_solve
    VERSION: ClassVar[int] = 9
    Params: ClassVar[type] = ExpmapParams
    inputs: ClassVar[tuple[Port, ...]] = (Port(VO_ODOMETRY, VoOdometry),
                                          Port(HDCN_STATE, HdcState),
                                          Port(GCN_STATE, GcState),
                                          Port(VT_MATCH, VtMatch, optional=True))
    outputs: ClassVar[tuple[Port, ...]] = (Port(POSE_TOPIC, PoseInFrame), Port(GRAPH_TOPIC, ExpmapGraph),
                                           Port(TRAJECTORY_TOPIC, Trajectory))

    def setup(self, params: ExpmapParams) -> ExpmapParams:
        return params

    def init(self, ctx: ExpmapParams) -> ExpmapState:
        c = ctx.capacity
        return ExpmapState(eg.new_map(c), rec_frame=np.zeros(c, np.int64), rec_time=np.zeros(c, np.int64),
                           rec_node=np.zeros(c, np.int64), rec_local=np.zeros((4, c)),
                           rec_step=np.zeros((3, c), np.float32))

    # --- per frame ------------------------------------------------------------------------------

    def step(self, ctx: ExpmapParams, state: ExpmapState, inputs: FrameInputs
             ) -> tuple[ExpmapState, dict[str, object]]:
        odo: VoOdometry = inputs[VO_ODOMETRY]
        hd: HdcState = inputs[HDCN_STATE]
        gc: GcState = inputs[GCN_STATE]
        vt: VtMatch | None = inputs.get(VT_MATCH)
        cells = self._cells(inputs.frame, odo, hd, gc, ctx.cells_per_ring)
        g = state.graph
        eg.dead_reckon(state.local, odo.trans_v, odo.yaw_rot_v_rad, odo.height_v)
        if g.num_nodes == 0:
            # The first node is the zero pose (the paper's initial state) before the first frame's motion,
            # holding the first decoded cells (the earliest we have); that motion is its first offset.
            state.current = eg.add_node(g, np.zeros(4), cells, inputs.frame, 0)
            self._stamp(state)
        step = math.hypot(odo.trans_v, odo.height_v)
        state.travelled += step
        state.odometer += step
        turn = abs(math.degrees(odo.yaw_rot_v_rad))
        state.turned += turn
        state.turn += turn
        state.climb += abs(odo.height_v)
        if ctx.verify:
            self._match_verified(ctx, state, cells, inputs.frame, vt)
        elif vt is None:
            self._match_all(ctx, state, cells, inputs.frame)
        else:
            self._match_template(ctx, state, cells, inputs.frame, vt)
        if ctx.solver == "relax":
            eg.relax(g, ctx.correction, ctx.loops)
        state.record(inputs.frame, inputs.timestamp, (odo.trans_v, odo.yaw_rot_v_rad, odo.height_v))
        p = g.pose[:, state.current]
        out: dict[str, object] = {POSE_TOPIC: PoseInFrame(
            inputs.timestamp, MAP_FRAME_ID,
            Pose(Vector3(float(p[0]), float(p[1]), float(p[2])), Quaternion.from_yaw(float(p[3]))))}
        if ctx.graph_every and inputs.frame % ctx.graph_every == 0:
            out[GRAPH_TOPIC] = self._graph(state, inputs.frame, inputs.timestamp, final=False)
        return state, out

    def finish(self, ctx: ExpmapParams, state: ExpmapState) -> dict[str, object]:
        """After the last frame: the final graph and the relaxed DR trajectory."""
        n = state.num_frames
        if n == 0:
            return {}
        frame, t_ns = int(state.rec_frame[n - 1]), int(state.rec_time[n - 1])
        nodes = state.rec_node[:n]
        poses = None
        if ctx.final_solve and ctx.solver == "relax":
            eg.solve(state.graph)
        elif ctx.final_solve and ctx.frame_solve:
            # The frame solve holds every constraint of the node graph's final solve (module docstring of
            # stages.frame_graph) and lands where that solve's trajectory would start it, so it replaces it;
            # without a re-entry of an earlier stretch it has nothing to hold and the node graph is solved.
            poses = self._solve_frames(ctx, state)
            if poses is None:
                self._solve(ctx, state, ctx.final_iterations)
        elif ctx.final_solve:
            self._solve(ctx, state, ctx.final_iterations)
        if poses is None:
            poses = eg.compose(state.graph.pose[:, nodes], state.rec_local[:, :n])
        traj = Trajectory(frame=frame, timestamp=t_ns, frames=tuple(state.rec_frame[:n].tolist()),
                          timestamps=tuple(state.rec_time[:n].tolist()), x=_floats(poses[0]),
                          y=_floats(poses[1]), z=_floats(poses[2]), yaw=_floats(poses[3]),
                          node_id=tuple(nodes.tolist()))
        return {GRAPH_TOPIC: self._graph(state, frame, t_ns, final=True), TRAJECTORY_TOPIC: traj}

    @staticmethod
    def _solve_frames(ctx: ExpmapParams, state: ExpmapState) -> np.ndarray | None:
        """The final trajectory (4, frames) with every frame a pose (``frame_solve``), from the map's
        trajectory now; the map's nodes move to their frames' poses and its links take their kernel
        weights there. None when the map re-entered no earlier stretch."""
        g = state.graph
        n, nn, k = state.num_frames, g.num_nodes, g.num_links
        start = eg.compose(g.pose[:, state.rec_node[:n]], state.rec_local[:, :n])
        noise = ctx.noise()
        sol = fg.solve_frames(state.rec_step[:, :n], state.rec_node[:n], state.rec_local[:, :n],
                              state.node_record[:nn], state.node_odometer[:nn],
                              np.concatenate([g.pose[:, :1], start], axis=1), noise, ctx.final_iterations,
                              ctx.min_loop)
        if sol is None:
            return None
        g.pose[:, :nn] = sol.node_pose
        state.weights = pg.link_weights(g.pose[:, :nn], g.link_from[:k], g.link_to[:k], g.geom[:, :k],
                                        g.link_closure[:k], noise)
        return sol.pose

    # --- helpers --------------------------------------------------------------------------------

    @staticmethod
    def _cells(frame: int, odo: VoOdometry, hd: HdcState, gc: GcState, ring: float) -> np.ndarray:
        """(gc x, y, z, hdc yaw, height) in cells, wrapped onto the rings; a non-finite input is an error."""
        for topic, msg, names in ((VO_ODOMETRY, odo, ("trans_v", "yaw_rot_v_rad", "height_v")),
                                  (HDCN_STATE, hd, ("yaw_cells", "height_cells")),
                                  (GCN_STATE, gc, ("x_cells", "y_cells", "z_cells"))):
            for name in names:
                if not _finite(getattr(msg, name)):
                    raise StageError(f"stage expmap: {topic} at frame {frame} has {name}={getattr(msg, name)!r}")
        return np.array([gc.x_cells, gc.y_cells, gc.z_cells, hd.yaw_cells, hd.height_cells]) % ring

    @staticmethod
    def _create(state: ExpmapState, cells: np.ndarray, frame: int, template: int, fit: float = 0.0,
                view_yaw: float = 0.0) -> None:
        """A new node placed by eq. 16 from the active node and linked from it (eq. 15); ``fit`` and
        ``view_yaw`` are the template's score on this view and the view's yaw relative to the template's
        (``ExpmapState.node_fit``, ``node_view_yaw``)."""
        g = state.graph
        geom = eg.link_geometry(state.local)
        new = eg.add_node(g, eg.place(g.pose[:, state.current], geom), cells, frame, template)
        eg.add_link(g, state.current, new, geom)
        state.current = new
        state.local[:] = 0.0
        ExpmapStage._stamp(state, fit, view_yaw)

    @staticmethod
    def _stamp(state: ExpmapState, fit: float = 0.0, view_yaw: float = 0.0) -> None:
        """Record the odometers (distance, climb, turn), the template's fit and the view's yaw relative to the
        template at the newest node's creation."""
        i = state.graph.num_nodes - 1
        for name, value in (("node_odometer", state.odometer), ("node_climb", state.climb),
                            ("node_turn", state.turn), ("node_fit", fit), ("node_view_yaw", view_yaw),
                            ("node_record", state.num_frames)):
            arr = getattr(state, name)
            if i >= len(arr):
                arr = eg.grown(arr, max(2 * len(arr), i + 1))
                setattr(state, name, arr)
            arr[i] = value

    @staticmethod
    def _activate(state: ExpmapState, target: int, turned: float = 0.0) -> None:
        """Loop closure onto an existing node (no-op for the active node itself); ``turned`` is the view's yaw
        relative to the node's (radians): the node faces that much less than the map's pose now."""
        if target == state.current:
            return
        g = state.graph
        if not eg.has_link(g, state.current, target):
            local = state.local.copy()
            local[eg.YAW] = eg.wrap_angle(float(local[eg.YAW]) - turned)
            eg.add_link(g, state.current, target, eg.link_geometry(local), closure=True)
        state.current = target
        state.local[:] = 0.0
        state.local[eg.YAW] = turned
        state.loop_closures += 1

    @staticmethod
    def _view_turn(ctx: ExpmapParams, state: ExpmapState, node: int, vt: VtMatch | None) -> float:
        """The view's yaw relative to ``node``'s view (radians; ``view_yaw``): both views against the node's
        template, which must be the one this view matched (an alternate's shift is not reported)."""
        if not ctx.view_yaw or vt is None or int(state.graph.template[node]) != vt.template_id:
            return 0.0
        return float(eg.wrap_angle(vt.view_yaw_rad - float(state.node_view_yaw[node])))

    # --- verified matching (module docstring, "Verification") ---------------------------------------

    @staticmethod
    def _solve(ctx: ExpmapParams, state: ExpmapState, iterations: int) -> None:
        """The pose-graph solve over the whole map, in place (``stages.pose_graph``)."""
        g = state.graph
        n, k = g.num_nodes, g.num_links
        if k < n:  # a tree: every link holds as placed (eq. 16)
            return
        pose, weights, _it = pg.optimise(g.pose[:, :n], g.link_from[:k], g.link_to[:k], g.geom[:, :k],
                                         g.link_closure[:k], ctx.noise(), iterations=iterations)
        g.pose[:, :n] = pose
        state.weights = weights

    def _candidates(self, ctx: ExpmapParams, state: ExpmapState, cells: np.ndarray,
                    vt: VtMatch | None, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nodes the place recognition proposes, their eq. 14 scores, which of them are its own choice rather
        than an alternate's, and which fit as well as this view (``fit_ratio``; only the own choices that fit
        may close a loop from afar): the current template's nodes (with ``near_alternates``, also the nodes
        of the alternate templates within ``alternate_ratio`` of its score), or (without templates) the
        nodes whose cells score below ``threshold``, all its own and fitting (``cells_far`` decides whether
        they may close from afar)."""
        g = state.graph
        if vt is None:
            s = eg.scores(g.cells[:, : g.num_nodes], cells, ctx.mu_gc, ctx.mu_hdc, ctx.cells_per_ring)
            cand = np.flatnonzero(s < ctx.threshold)
            return cand, s[cand], np.ones(len(cand), bool), np.ones(len(cand), bool)
        if vt.template_id < 1:
            raise StageError(f"stage expmap: /vt/match at frame {frame} has template_id {vt.template_id}; "
                             f"templates count from 1")
        template = g.template[: g.num_nodes]
        if ctx.near_alternates and vt.alternate_ids:
            if len(vt.alternate_scores) != len(vt.alternate_ids):
                raise StageError(f"stage expmap: /vt/match at frame {frame} has {len(vt.alternate_ids)} "
                                 f"alternate_ids but {len(vt.alternate_scores)} alternate_scores")
            # A ratio test (Lowe's, on template distances): only the alternates the view fits nearly as
            # well as its best template; a poorer one is as likely another door's view as this place's.
            limit = vt.score * (1.0 + ctx.alternate_ratio)
            alternates = [a for a, sc in zip(vt.alternate_ids, vt.alternate_scores) if sc <= limit]
        else:
            alternates = []
        cand = np.flatnonzero(np.isin(template, (vt.template_id, *alternates)))
        fitting = np.ones(len(cand), bool)
        if ctx.fit_ratio > 0:
            # The template's score on this view against its score on each node's view: a node whose view
            # fitted only as a poorer repetition of the template's place is not where a view that fits it
            # far better is (the template's own place, or one that fits as well). Only for closing from
            # afar: the same place scores 1.5 times apart on two visits now and then, and a near node the
            # map already agrees on is re-entered whatever its score (corridor-twice seed 8).
            fitting = state.node_fit[cand] <= vt.score * (1.0 + ctx.fit_ratio)
        return cand, np.zeros(len(cand)), template[cand] == vt.template_id, fitting

    def _match_verified(self, ctx: ExpmapParams, state: ExpmapState, cells: np.ndarray, frame: int,
                        vt: VtMatch | None) -> None:
        g = state.graph
        template = 0 if vt is None else vt.template_id
        # Whether a match may close a loop at all: the cells integrate the map's own odometry, so without
        # templates their match of an earlier visit's node, near or far, is that odometry coming back to
        # it, no evidence the map lacks (cells_far: cells with a cue from outside the odometry).
        may_close = vt is not None or ctx.cells_far
        cand, score, primary, fitting = self._candidates(ctx, state, cells, vt, frame)
        now = eg.compose(g.pose[:, state.current: state.current + 1], state.local[:, None])[:, 0]
        delta = g.pose[:, cand] - now[:, None]
        delta[3] = eg.wrap_angle(delta[3])
        dxy = np.hypot(delta[0], delta[1])
        dyaw = np.degrees(np.abs(delta[3]))
        level = np.abs(delta[2]) <= ctx.height_gate
        near_xy = ctx.near_xy if vt is not None else ctx.near_xy_cells
        near = level & (dxy <= near_xy) & (dyaw <= ctx.near_yaw_deg)
        age = state.odometer - state.node_odometer[cand]
        # The best template's nodes come first; an alternate's only where none is near, and only an
        # earlier visit's: this visit's own nodes of it are the view repeating just behind, and re-entering
        # them would hide the far matches of the best template.
        near &= primary | (age >= ctx.min_loop)
        if not may_close:
            near &= age < ctx.min_loop  # only the visit in progress's own nodes
        if (near & primary).any():
            near &= primary
        if near.any():
            # The same place in the map as it stands: re-enter the nearest such node, of those the template
            # fitted as it fits this view if any (near_fit: a poorer fit is the template reused nearby).
            pool = near & primary & fitting if ctx.near_fit else near
            if not pool.any():
                pool = near
            pick = int(np.flatnonzero(pool)[np.argmin(dxy[pool])])
            self._activate(state, int(cand[pick]), self._view_turn(ctx, state, int(cand[pick]), vt))
            if ctx.reentry_anchors and age[pick] >= ctx.min_loop:
                state.travelled = state.turned = 0.0
            state.prev_template = template
            return
        closing = primary & fitting  # the alternates' nodes, and the poorer fits, only re-enter near
        if not closing.all():
            cand, score, delta, dxy, dyaw, level, near, age = (
                a[..., closing] for a in (cand, score, delta, dxy, dyaw, level, near, age))
        fresh = vt is None or template != state.prev_template
        old = ~near & (age >= ctx.min_loop)
        climbed = state.climb - state.node_climb[cand]
        far = old & (np.abs(delta[2]) <= ctx.height_gate + ctx.height_rate * climbed)
        if far.any() and fresh and may_close:
            # The drift to correct is the odometry's since the last accepted closure, and never more than
            # its along the path from the candidate's creation to here (the map holds the rest).
            travelled = np.minimum(state.travelled, age)
            turned = np.minimum(state.turned, state.turn - state.node_turn[cand])
            allowed_yaw = ctx.corr_yaw_deg + ctx.corr_turn_rate * turned
            allowed_xy = ctx.corr_xy + (ctx.corr_rate + 0.5 * np.abs(delta[3])) * travelled
            plausible = far & (dxy <= allowed_xy) & (dyaw <= allowed_yaw)
            # Places the view fits that the gate refuses only narrowly, and views repeating just behind,
            # are rivals: they can never close, but while they are confirmed no closure is accepted.
            wide_xy = ctx.corr_xy + (ctx.corr_rate + 0.5 * np.abs(delta[3])) * state.travelled
            wide_yaw = ctx.corr_yaw_deg + ctx.corr_turn_rate * state.turned
            wide = far & (dxy <= ctx.rival_factor * wide_xy) & (dyaw <= ctx.rival_factor * wide_yaw)
            if self._verify(ctx, state, cand, score, delta, plausible, wide,
                            self._echoes(ctx, state, cand, age, level), frame, now,
                            vt):
                state.prev_template = template
                return
        elif fresh and old.any():
            state.rejected += 1  # only other decks matched (height gate), or cell states alone (cells_far)
        state.prev_template = template
        # No node of this place is near: a new node (while the place stays the same, the next frames find
        # it near and stay on it, so nodes are at most near_xy, or near_xy_cells, apart).
        matched = vt is not None and not vt.created
        self._create(state, cells, frame, template, vt.score if matched else 0.0,
                     vt.view_yaw_rad if matched else 0.0)

    @staticmethod
    def _echoes(ctx: ExpmapParams, state: ExpmapState, cand: np.ndarray, age: np.ndarray,
                level: np.ndarray) -> np.ndarray:
        """Candidates from an earlier visit of the stretch just behind (made less than ``min_loop`` ago but
        apart from the visit in progress, whose nodes follow one another less than ``unique_gap`` apart
        up to now): the view repeats within a few metres, as a door every 4 m does."""
        young = np.flatnonzero(level & (age < ctx.min_loop))
        out = np.zeros(len(cand), bool)
        if young.size:
            young = young[np.argsort(age[young], kind="stable")]
            gaps = np.diff(np.r_[0.0, age[young]])
            first = int(np.argmax(gaps >= ctx.unique_gap)) if np.any(gaps >= ctx.unique_gap) else young.size
            out[young[first:]] = True
        return out

    def _verify(self, ctx: ExpmapParams, state: ExpmapState, cand: np.ndarray, score: np.ndarray,
                delta: np.ndarray, plausible: np.ndarray, wide: np.ndarray, echo: np.ndarray, frame: int,
                now: np.ndarray, vt: VtMatch | None) -> bool:
        """Feed one far match into the hypothesis tracking; True when it completed a verified closure. ``vt``
        is this frame's template match (None without templates).

        Every visit (run of nodes made less than ``unique_gap`` apart) among the candidates is a hypothesis
        about the map's correction: the plausible ones (within the odometric gate) can close, the rivals
        (``wide``: within ``rival_factor`` times the gate; ``echo``: a repetition of the stretch just
        behind) cannot, but are tracked. A live hypothesis (confirmed within ``seq_gap`` frames) is extended
        by a candidate whose correction agrees with it (``seq_xy``, ``seq_yaw_deg``) and that is a different
        node from its last one (new evidence); the other visits start new hypotheses. A closure is accepted
        when a plausible hypothesis has been confirmed ``seq_matches`` times in a row as the only place the
        view fits (a corner whose views fit one place), or ``seq_matches`` times while every other
        hypothesis stopped being confirmed. Where the place repeats (a door every 4 m) each repetition
        keeps its own hypothesis alive, so the match waits, e.g. for a corner. Of the candidates that
        agree, the best-scoring (eq. 14) is the node matched; ties go to the one whose correction is
        closest to the hypothesis's (or, starting one, the smallest)."""
        view = math.inf if vt is None else vt.score  # how well the view fits its template
        live = [h for h in state.hyps if frame - h.frame <= ctx.seq_gap]
        if not plausible.any():
            state.rejected += 1
            state.hyps = tuple(live)
            return False
        # The candidates' visits: runs of nodes made less than unique_gap apart. A visit with no
        # plausible member, or with an echo, is a rival: it cannot close, but it is tracked.
        idx = np.flatnonzero(plausible | wide | echo)
        idx = idx[np.argsort(state.node_odometer[cand[idx]], kind="stable")]
        visits = np.split(idx, np.flatnonzero(np.diff(state.node_odometer[cand[idx]]) >= ctx.unique_gap) + 1)
        member = np.zeros(len(cand), np.int64)
        for v, members in enumerate(visits):
            member[members] = v
        acceptable = np.array([bool(plausible[m].any() and not echo[m].any()) for m in visits])
        unique = len(visits) == 1 and bool(acceptable[0])
        explained = np.zeros(len(visits), bool)
        grown: list[Sequence] = []
        at = (float(now[0]), float(now[1]))
        for h in live:
            # Agreement as rigid corrections: a map turned by the hypothesis's yaw needs, here, its
            # translation plus the turn of the way travelled since (rotation about where it was seen).
            want = h.predicted(now)
            dpos = np.hypot(delta[0, idx] - want[0], delta[1, idx] - want[1])
            dang = np.degrees(np.abs(eg.wrap_angle(delta[3, idx] - h.delta[3])))
            fits = (dpos <= ctx.seq_xy) & (dang <= ctx.seq_yaw_deg)
            explained[np.unique(member[idx[fits]])] = True
            agree = fits & (cand[idx] != h.node)
            if agree.any():
                sel = idx[agree]
                i = int(sel[np.lexsort((dpos[agree], score[sel]))[0]])
                grown.append(Sequence(int(cand[i]), frame, tuple(float(v) for v in delta[:, i]), h.count + 1,
                                      bool(acceptable[member[i]]), h.run + 1 if unique else 0, at, min(h.fit, view)))
            elif fits.any() or (ctx.weak_view_ratio > 0 and view > h.fit * (1.0 + ctx.weak_view_ratio)):
                grown.append(h)  # the same node again, or a view too poor to speak against it: no new evidence
            else:
                grown.append(replace(h, run=0))  # not confirmed this frame
        for v in np.flatnonzero(~explained):
            i = self._best(visits[v], score, delta)
            grown.append(Sequence(int(cand[i]), frame, tuple(float(x) for x in delta[:, i]), 1, bool(acceptable[v]),
                                  int(unique), at, view))
        state.hyps = tuple(grown)
        in_a_row = [h for h in grown if h.old and h.run >= ctx.seq_matches]
        only_live = [h for h in grown if h.old and h.count >= ctx.seq_matches and len(grown) == 1]
        if not (in_a_row or only_live):
            if any(h.old and h.count >= ctx.seq_matches for h in grown):
                state.rejected += 1  # ambiguous: another place is still being confirmed
            return False
        node = (in_a_row or only_live)[0].node
        self._activate(state, node, self._view_turn(ctx, state, node, vt))
        state.hyps = ()
        state.accepted += 1
        state.travelled = state.turned = 0.0
        if ctx.solver == "graph":
            self._solve(ctx, state, ctx.online_iterations)
        return True

    @staticmethod
    def _best(idx: np.ndarray, score: np.ndarray, delta: np.ndarray) -> int:
        """Of candidates ``idx``, the best score, then the smallest correction."""
        return int(idx[np.lexsort((np.hypot(delta[0, idx], delta[1, idx]), score[idx]))[0]])

    # --- the paper's matching (verify=false) -------------------------------------------------------

    def _match_all(self, ctx: ExpmapParams, state: ExpmapState, cells: np.ndarray, frame: int) -> None:
        g = state.graph
        s = eg.scores(g.cells[:, : g.num_nodes], cells, ctx.mu_gc, ctx.mu_hdc, ctx.cells_per_ring)
        best = int(np.argmin(s))
        if s[best] < ctx.threshold:
            self._activate(state, best)
        else:
            self._create(state, cells, frame, 0)

    def _match_template(self, ctx: ExpmapParams, state: ExpmapState, cells: np.ndarray, frame: int,
                        vt: VtMatch) -> None:
        """NeuroSLAM's template-gated rule (neuroslam.md section e, steps 3-4)."""
        t = vt.template_id
        if t < 1:
            raise StageError(f"stage expmap: /vt/match at frame {frame} has template_id {t}; templates count from 1")
        g = state.graph
        members = np.flatnonzero(g.template[: g.num_nodes] == t)
        s_cur = eg.scores(g.cells[:, state.current: state.current + 1], cells, ctx.mu_gc, ctx.mu_hdc,
                          ctx.cells_per_ring)[0]
        thr = ctx.template_threshold
        if members.size == 0 or s_cur > thr:
            self._create(state, cells, frame, t)
        elif t != state.prev_template:
            s = eg.scores(g.cells[:, members], cells, ctx.mu_gc, ctx.mu_hdc, ctx.cells_per_ring)
            if np.count_nonzero(s < thr) > 1:
                state.hash_collisions += 1
            else:
                j = int(np.argmin(s))
                if s[j] < thr:
                    self._activate(state, int(members[j]))
                else:
                    self._create(state, cells, frame, t)
        state.prev_template = t

    @staticmethod
    def _graph(state: ExpmapState, frame: int, t_ns: int, *, final: bool) -> ExpmapGraph:
        g = state.graph
        n, k = g.num_nodes, g.num_links
        pose, cells, geom = g.pose[:, :n], g.cells[:, :n], g.geom[:, :k]
        return ExpmapGraph(
            frame=frame, timestamp=t_ns, current_id=state.current, num_nodes=n, num_links=k, final=final,
            node_x=_floats(pose[0]), node_y=_floats(pose[1]), node_z=_floats(pose[2]),
            node_yaw=_floats(pose[3]), node_frame=tuple(g.frame[:n].tolist()),
            link_from=tuple(g.link_from[:k].tolist()), link_to=tuple(g.link_to[:k].tolist()),
            node_template=tuple(g.template[:n].tolist()),
            node_gc_x=_floats(cells[0]), node_gc_y=_floats(cells[1]), node_gc_z=_floats(cells[2]),
            node_hdc_yaw=_floats(cells[3]), node_hdc_height=_floats(cells[4]),
            link_d_xy=_floats(geom[0]), link_d_z=_floats(geom[1]), link_heading=_floats(geom[2]),
            link_facing=_floats(geom[3]), loop_closures=state.loop_closures,
            hash_collisions=state.hash_collisions, link_closure=tuple(g.link_closure[:k].tolist()),
            link_weight=() if state.weights is None or len(state.weights) != k else _floats(state.weights),
            closures_accepted=state.accepted, closures_rejected=state.rejected)
