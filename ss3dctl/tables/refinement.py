"""The ``refinement`` table: refine-temporal's sidecar, what it did to each bank instance (key
``instance_id``); its schema and value rules (rows are built in :mod:`ss3dctl.steps.refine_temporal`)."""

from __future__ import annotations

import pyarrow as pa

from ss3dctl.tables.common import BANK_SOURCES, CLASSES, COORDINATE, NON_NEGATIVE, SIZE, TableRules

# What refine-temporal did to each bank instance (a sidecar of its refined bank; key: instance_id).
REFINEMENT = pa.schema(
    [
        pa.field("instance_id", pa.string(), nullable=False),
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("sequence_id", pa.string(), nullable=False),
        pa.field("label", pa.string(), nullable=False),
        pa.field("source", pa.string(), nullable=False),  # the bank row's source
        pa.field("track_id", pa.string(), nullable=False),  # "<sequence_id>/T<k>"
        pa.field("track_length", pa.int32(), nullable=False),  # bank instances in the track
        pa.field("reference_id", pa.string(), nullable=True),  # instance whose size it was aligned to
        pa.field("reason", pa.string(), nullable=False),  # see ss3dctl.steps.refine_temporal.REASONS
        pa.field("resized", pa.bool_(), nullable=False),
        pa.field("moved", pa.bool_(), nullable=False),
        *[pa.field(f"{w}_{c}", pa.float32(), nullable=False) for w in ("old", "new") for c in ("dx", "dy", "dz")],
        *[pa.field(f"shift_{c}", pa.float32(), nullable=False) for c in ("x", "y", "z")],  # LiDAR frame, m
        pa.field("points_before", pa.int32(), nullable=False),
        pa.field("points_after", pa.int32(), nullable=False),
        pa.field("points_fit", pa.bool_(), nullable=False),  # the points (above the ground band) fit the new box
    ]
)

RULES = TableRules(
    ranges={**{f"{w}_{c}": SIZE for w in ("old", "new") for c in ("dx", "dy", "dz")},
            **{f"shift_{c}": COORDINATE for c in ("x", "y", "z")},
            "track_length": NON_NEGATIVE, "points_before": NON_NEGATIVE, "points_after": NON_NEGATIVE},
    allowed={"label": CLASSES, "source": BANK_SOURCES},
    non_empty=("instance_id", "scene_id", "track_id", "reason"),
    key=("instance_id",),
    row_label=("instance_id", "instance"),
)
KEY = RULES.key
