"""The ``review`` table: suspected label errors (key ``item_id``); its schema and value rules (rows
are built in :mod:`ss3dctl.steps.review`)."""

from __future__ import annotations

import pyarrow as pa

from ss3dctl.tables.common import BOX_COLUMNS, BOX_RANGES, CLASSES, IOU, NON_NEGATIVE, UNIT, Range, TableRules

# The review queue of suspected label errors (ss3dctl.steps.review; key: item_id). Label columns are
# null for a 'missing' item, detection columns where no detection explains a label.
REVIEW_REASONS = ("missing", "unsupported", "wrong_class", "misplaced", "mis_sized", "misoriented")
REVIEW = pa.schema(
    [
        pa.field("item_id", pa.string(), nullable=False),  # unique; the page's image is items/<item_id>.png
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("rank", pa.int32(), nullable=False),  # 1 = most suspect
        pa.field("reason", pa.string(), nullable=False),  # one of REVIEW_REASONS
        pa.field("score", pa.float32(), nullable=False),  # in [0, 1]; the ranking score (ReviewConfig.ranking)
        pa.field("rule_score", pa.float32(), nullable=False),  # in [0, 1]; how strongly the detector disagrees (the rule's score)
        pa.field("label", pa.string(), nullable=False),  # the item's class
        pa.field("source", pa.string(), nullable=True),  # the label's source (boxes.source or bank.source)
        pa.field("label_ref", pa.string(), nullable=True),  # the label's box_index, or the bank's instance_id
        pa.field("label_points", pa.int32(), nullable=True),
        *[pa.field(f"label_{c}", pa.float32(), nullable=True) for c in BOX_COLUMNS],
        pa.field("det_label", pa.string(), nullable=True),
        pa.field("det_score", pa.float32(), nullable=True),
        *[pa.field(f"det_{c}", pa.float32(), nullable=True) for c in BOX_COLUMNS],
        pa.field("iou_3d", pa.float32(), nullable=True),  # label vs detection
        pa.field("iou_bev", pa.float32(), nullable=True),  # 'missing': the best BEV IoU with any label
        pa.field("shift_m", pa.float32(), nullable=True),  # BEV centre distance label - detection
        pa.field("points", pa.int32(), nullable=False),  # points inside the item's box (the label's; the detection's for 'missing')
        pa.field("det_points", pa.int32(), nullable=True),  # points inside the detection's box
        pa.field("shared_points", pa.int32(), nullable=True),  # points inside both boxes (an item with both)
        pa.field("twin_iou", pa.float32(), nullable=True),  # the augmented pass's agreement; null without that pass
    ]
)

RULES = TableRules(
    ranges={**{f"{w}_{c}": r for w in ("label", "det") for c, r in BOX_RANGES.items()}, "rank": Range(1, float("inf"), ">= 1"),
            "score": UNIT, "rule_score": UNIT, "det_score": UNIT, "iou_3d": IOU, "iou_bev": IOU, "twin_iou": IOU, "shift_m": NON_NEGATIVE,
            **{c: NON_NEGATIVE for c in ("label_points", "points", "det_points", "shared_points")}},
    allowed={"reason": REVIEW_REASONS, "label": CLASSES},  # det_label (nullable) not here: pc.is_in calls a null unknown
    non_empty=("item_id", "scene_id"),
    key=("item_id",),
    row_label=("item_id", "item"),
)
KEY = RULES.key
