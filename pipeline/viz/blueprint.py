"""The default layout, built from what was actually painted: a view whose data a run lacks (no ground
truth, no vt stage, no recorded activity) is left out, never shown empty or raised as an error.

Layout (each recording under its own root when several are shown side by side)::

    +-------------------+-------------------------------------------+
    | camera            | 3D: VO / ground truth / experience-map    |
    |                   | trails, current poses, map nodes + links  |
    +-------------------+-------------------------------------------+
    | yaw: VO, HD cells,| HD rings | HD sheet | GC rings | GC cube    |
    | ground truth      +-------------------------------------------+
    +-------------------+ tabs: HD cells | grid cells | templates |  |
    | stage ms / frame  |       experience map | odometry            |
    +-------------------+-------------------------------------------+
"""

from __future__ import annotations

from typing import Any

import rerun.blueprint as rrb

# Entities that accumulate over time (one segment per frame): drawn from the start up to the cursor.
TRAIL_SUFFIX = "/trail"
SERIES_TABS = (("hdcn", "head-direction cells"), ("gcn", "grid cells"), ("vt", "templates"),
               ("expmap", "experience map"), ("odometry", "odometry"))


def _trail_range() -> Any:
    start, end = rrb.TimeRangeBoundary.infinite(), rrb.TimeRangeBoundary.cursor_relative()
    return rrb.VisibleTimeRanges([rrb.VisibleTimeRange("frame", start=start, end=end),
                                  rrb.VisibleTimeRange("time", start=start, end=end)])


def build(views: dict[str, dict[str, list[str]]], labels: dict[str, str]) -> Any:
    """``views``: root -> view key -> entities (relative to the root) that received data."""
    roots = list(views)

    def name(root: str, text: str) -> str:
        label = labels.get(root, "")
        return f"{label}: {text}" if label and len(roots) > 1 else text

    def paths(key: str, root: str | None = None) -> list[str]:
        return [r + e for r in ([root] if root is not None else roots) for e in views[r].get(key, [])]

    cameras = [rrb.Spatial2DView(origin=paths("camera", r)[0], name=name(r, "camera"))
               for r in roots if paths("camera", r)]
    left: list[Any] = []
    if cameras:
        left.append(cameras[0] if len(cameras) == 1 else rrb.Tabs(*cameras))
    for key, title in (("yaw", "yaw (rad): VO, head-direction cells, ground truth"), ("timing", "stage ms / frame")):
        if paths(key):
            left.append(rrb.TimeSeriesView(name=title, contents=paths(key)))

    right: list[Any] = []
    world = paths("world")
    if world:
        trails = [p for p in world if p.endswith(TRAIL_SUFFIX)]
        right.append(rrb.Spatial3DView(name="trajectories and experience map", origin="/", contents=world,
                                       overrides={p: _trail_range() for p in trails}))
    cells: list[Any] = []
    for r in roots:
        for key, title, kind, origin in (("hdc_ring", "head-direction rings (yaw, height)", rrb.Spatial2DView, "/hdcn"),
                                         ("hdc_sheet", "yaw x height sheet", rrb.Spatial2DView, "/hdcn"),
                                         ("gc_rings", "grid cells (x, y, z)", rrb.Spatial2DView, "/gcn"),
                                         ("gc_cube", "grid-cell cube", rrb.Spatial3DView, "/gcn")):
            if paths(key, r):
                cells.append(kind(name=name(r, title), origin=r + origin if r else origin, contents=paths(key, r)))
    if cells:
        right.append(rrb.Horizontal(*cells))
    tabs = [rrb.TimeSeriesView(name=name(r, title), contents=paths(key, r))
            for key, title in SERIES_TABS for r in roots if paths(key, r)]
    if tabs:
        right.append(rrb.Tabs(*tabs))

    columns: list[Any] = []
    if left:
        columns.append(rrb.Vertical(*left, row_shares=[2] + [1] * (len(left) - 1)) if cameras else rrb.Vertical(*left))
    if right:
        shares = {1: [1], 2: [3, 2], 3: [3, 2, 1.5]}[len(right)]
        columns.append(rrb.Vertical(*right, row_shares=shares))
    if not columns:
        return rrb.Blueprint(auto_views=True)
    layout = columns[0] if len(columns) == 1 else rrb.Horizontal(*columns, column_shares=[2, 3])
    return rrb.Blueprint(layout, auto_views=False, collapse_panels=False)
