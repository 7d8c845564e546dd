"""Reading rerun data back: what an .rrd file holds, and what rerun's own MCAP loader makes of a
recording. Used by the tests and benchmarks (rerun is imported only under ``pipeline/viz``)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

from rerun.chunk import McapReader, RrdReader

Contents = dict[str, dict[str, dict[str, int]]]
"""entity -> archetype -> timeline (or ``static``) -> rows."""


def _contents(chunks: Any) -> Contents:
    out: Contents = defaultdict(lambda: defaultdict(lambda: defaultdict(int)))
    for c in chunks:
        names = c.to_record_batch().schema.names
        archetypes = {n.split(":")[0] for n in names if ":" in n}
        for arch in archetypes:
            for timeline in (["static"] if c.is_static else c.timeline_names):
                out[c.entity_path][arch][timeline] += c.num_rows
    return {e: {a: dict(t) for a, t in archs.items()} for e, archs in out.items()}


def rrd_contents(path: Path) -> Contents:
    """Rows of the recording store of an .rrd file (the first recording; blueprints aside)."""
    reader = RrdReader(str(path))
    return _contents(reader.stream(store=reader.recordings()[0]).to_chunks())


def rrd_stores(path: Path) -> dict[str, list[str]]:
    """Store kind -> recording ids."""
    reader = RrdReader(str(path))
    return {"recording": [s.recording_id for s in reader.recordings()],
            "blueprint": [s.recording_id for s in reader.blueprints()]}


def rrd_column(path: Path, entity: str, component: str) -> list[tuple[int, int, Any]]:
    """(frame, time ns, value) of one component of one entity, in frame order."""
    reader = RrdReader(str(path))
    rows: list[tuple[int, int, Any]] = []
    for c in reader.stream(store=reader.recordings()[0]).to_chunks():
        if c.entity_path != entity or c.is_static:
            continue
        rb = c.to_record_batch()
        if component not in rb.schema.names:
            continue
        frames = rb.column("frame").to_pylist()
        times = rb.column("time").cast("int64").to_pylist()
        rows.extend(zip(frames, times, rb.column(component).to_pylist(), strict=True))
    return sorted(rows, key=lambda r: r[0])


def rrd_time_type(path: Path, entity: str) -> str:
    """Arrow type of the ``time`` timeline of an entity (``duration[ns]`` or ``timestamp[ns]``)."""
    reader = RrdReader(str(path))
    for c in reader.stream(store=reader.recordings()[0]).to_chunks():
        if c.entity_path == entity and not c.is_static:
            return str(c.to_record_batch().schema.field("time").type)
    raise KeyError(entity)


def rrd_views(path: Path) -> list[dict[str, Any]]:
    """The views of the (first) blueprint stored in an .rrd: kind, name, origin, contents, overrides."""
    reader = RrdReader(str(path))
    views: dict[str, dict[str, Any]] = defaultdict(dict)
    for c in reader.stream(store=reader.blueprints()[0]).to_chunks():
        parts = c.entity_path.strip("/").split("/")
        if len(parts) < 2 or parts[0] != "view":
            continue
        view = views[parts[1]]
        rb = c.to_record_batch()
        for name, key in (("ViewBlueprint:class_identifier", "kind"), ("ViewBlueprint:display_name", "name"),
                          ("ViewBlueprint:space_origin", "origin"), ("ViewContents:query", "contents")):
            if name in rb.schema.names:
                value = rb.column(name).to_pylist()[-1]
                view[key] = value if key == "contents" else value[0]
        if "VisibleTimeRanges:ranges" in rb.schema.names:
            view.setdefault("time_ranges", []).append(c.entity_path)
    return [v for v in views.values() if "kind" in v]


def mcap_loader_contents(path: Path) -> Contents:
    """What rerun's own MCAP loader (the one behind ``rerun RUN.mcap``) makes of a recording."""
    return _contents(McapReader(str(path)).stream().to_chunks())
