"""Protobuf field numbers of our own messages, pinned: recordings on disk name fields by number, so a
field reordered, renamed into another's place or removed would silently misread every old recording.
Fields may only be appended (``schemas/__init__.py``); this table is the record of what has shipped.
A new field is added at the end of its tuple here too; nothing here is ever changed or removed."""

from __future__ import annotations

import pytest

from pipeline import codec
from schemas import ALL_SCHEMAS

PINNED: dict[str, tuple[str, ...]] = {
    "pipeline.VoOdometry": (
        "frame", "timestamp", "trans_v", "yaw_rot_v_rad", "height_v", "mode", "yaw_offset_px", "yaw_score",
        "height_offset_px", "height_score", "trans_accepted", "yaw_accepted", "height_accepted"
    ),
    "pipeline.StageTiming": ("frame", "timestamp", "stage", "step_ms"),
    "pipeline.HdcState": (
        "frame", "timestamp", "backend", "yaw_rad", "height_rad", "yaw_cells", "height_cells",
        "yaw_input_rad", "height_input_rad", "yaw_num", "yaw_den", "height_num", "height_den",
        "yaw_activity", "height_activity", "sheet", "sheet_shape"
    ),
    "pipeline.GcState": (
        "frame", "timestamp", "backend", "x_cells", "y_cells", "z_cells", "input_x_cells", "input_y_cells",
        "input_z_cells", "heading_rad", "x_num", "x_den", "y_num", "y_den", "z_num", "z_den", "activity",
        "active_index", "active_value", "cube_shape"
    ),
    "pipeline.VtMatch": (
        "frame", "timestamp", "template_id", "created", "score", "num_templates", "inject", "energy",
        "decay", "shift_x_px", "shift_y_px", "gc_x_cells", "gc_y_cells", "gc_z_cells", "hdc_yaw_cells",
        "hdc_height_cells", "best_template_id", "stored_gc_valid", "stored_hdc_valid"
    ),
    "pipeline.ExpmapGraph": (
        "frame", "timestamp", "current_id", "num_nodes", "num_links", "final", "node_x", "node_y", "node_z",
        "node_yaw", "node_frame", "link_from", "link_to", "node_template", "node_gc_x", "node_gc_y",
        "node_gc_z", "node_hdc_yaw", "node_hdc_height", "link_d_xy", "link_d_z", "link_heading",
        "link_facing", "loop_closures", "hash_collisions", "delta", "base_nodes", "base_links", "moved_id",
        "moved_x", "moved_y", "moved_z", "moved_yaw", "link_closure", "link_weight", "closures_accepted",
        "closures_rejected"
    ),
    "pipeline.Trajectory": ("frame", "timestamp", "frames", "timestamps", "x", "y", "z", "yaw", "node_id"),
}
"""Field names by field number (1 first), as recorded since their messages shipped."""


@pytest.mark.parametrize("cls", [c for c in ALL_SCHEMAS if c.PROTO_NAME.startswith("pipeline.")],
                         ids=lambda c: c.PROTO_NAME)
def test_field_numbers_are_pinned(cls: type) -> None:
    fields = {f.number: f.name for f in codec.message_class(cls).DESCRIPTOR.fields}
    pinned = PINNED[cls.PROTO_NAME]
    for number, name in enumerate(pinned, start=1):
        assert fields.get(number) == name, (f"{cls.PROTO_NAME} field {number} is {fields.get(number)!r}, "
                                            f"recorded as {name!r}: fields may only be appended")
    assert sorted(fields) == list(range(1, len(fields) + 1))  # no gaps: nothing removed


def test_every_message_is_pinned() -> None:
    ours = {c.PROTO_NAME for c in ALL_SCHEMAS if c.PROTO_NAME.startswith("pipeline.")}
    assert ours == set(PINNED)
