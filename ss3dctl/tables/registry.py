"""Every table by name: its Arrow schema, value rules, schema version and the columns a version added."""

from __future__ import annotations

import pyarrow as pa

from ss3dctl.tables import bank, boxes, predictions, probation, refinement, retired, review, scenes
from ss3dctl.tables.common import SCHEMA_VERSION, TableRules

_MODULES = {"scenes": scenes, "boxes": boxes, "gt_boxes": boxes, "bank": bank, "predictions": predictions,
            "refinement": refinement, "review": review, "retired": retired, "probation": probation}
_SCHEMAS = {"scenes": scenes.SCENES, "boxes": boxes.BOXES, "gt_boxes": boxes.BOXES, "bank": bank.BANK,
            "predictions": predictions.PREDICTIONS, "refinement": refinement.REFINEMENT, "review": review.REVIEW,
            "retired": retired.RETIRED, "probation": probation.PROBATION}

TABLES: dict[str, pa.Schema] = dict(_SCHEMAS)
VALUE_RULES: dict[str, TableRules] = {name: module.RULES for name, module in _MODULES.items()}
TABLE_VERSIONS: dict[str, int] = {name: getattr(module, "VERSION", SCHEMA_VERSION) for name, module in _MODULES.items()}
ADDED_COLUMNS: dict[str, dict[str, int]] = {name: dict(getattr(module, "ADDED_COLUMNS", {})) for name, module in _MODULES.items()}
