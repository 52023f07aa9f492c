"""The ``probation`` table: the mined instances a round's teacher did not support but that stay in the
bank, because ``mine --retire-after N`` retires an instance only once N teachers running have not
supported it (key ``instance_id``). ``mine`` writes it beside the round's ``retired`` table, one row per
instance on probation after the round with its ``strikes`` (rounds running unsupported, this one
included, fewer than N). The next round reads it from the bank folder it grows from: an instance
unsupported again gets one more strike (retired at N), one supported again leaves probation. An
instance on probation is active: restored as foreground, pasted, and it blocks candidates."""

from __future__ import annotations

import pyarrow as pa

from ss3dctl.tables.common import CLASSES, IOU, NON_NEGATIVE, Range, TableRules
from ss3dctl.tables.retired import RETIRE_REASONS

PROBATION = pa.schema(
    [
        pa.field("instance_id", pa.string(), nullable=False),  # the bank instance on probation
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("label", pa.string(), nullable=False),
        pa.field("round", pa.int32(), nullable=False),  # the round whose teacher last did not support it
        pa.field("strikes", pa.int32(), nullable=False),  # rounds running its teachers did not support it (>= 1)
        pa.field("reason", pa.string(), nullable=False),  # why this round's teacher did not (one of RETIRE_REASONS)
        pa.field("match_iou", pa.float32(), nullable=False),  # 3D IoU of the best same-class prediction (0: none)
    ]
)

RULES = TableRules(
    ranges={"round": NON_NEGATIVE, "strikes": Range(1, float("inf"), ">= 1"), "match_iou": IOU},
    allowed={"label": CLASSES, "reason": RETIRE_REASONS},
    non_empty=("instance_id", "scene_id"),
    key=("instance_id",),
    row_label=("instance_id", "instance"),
)
KEY = RULES.key


def probation_to_table(columns: dict[str, list]) -> pa.Table:
    """A ``probation`` table from ``{column: per-row values}`` (every column of :data:`PROBATION`)."""
    return pa.Table.from_pydict({name: list(columns[name]) for name in PROBATION.names}, schema=PROBATION)
