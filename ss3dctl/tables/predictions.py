"""The ``predictions`` table: detector output (no key: many boxes per scene, pass and frame); its
schema, value rules, its one builder and the reader the curation steps use (any detector)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ss3dctl.errors import InputError
from ss3dctl.engine.shards import list_shards, read_shard, shard_meta
from ss3dctl.tables.common import box_columns, boxes_from_table
from ss3dctl.tables.common import BOX_RANGES, CLASSES, FRAMES, NON_NEGATIVE, UNIT, TableRules, _box_fields

PREDICTIONS = pa.schema(
    [
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("label", pa.string(), nullable=False),
        *_box_fields(),
        pa.field("score", pa.float32(), nullable=False),
        pa.field("class_probs", pa.list_(pa.float32(), len(CLASSES)), nullable=True),
        pa.field("cls_loss", pa.float32(), nullable=True),
        pa.field("round", pa.int32(), nullable=False),
        pa.field("pass_id", pa.string(), nullable=False),  # plain | aug | nonms | external
        pa.field("frame", pa.string(), nullable=False),  # "original" or "augmented"
        pa.field("augment", pa.string(), nullable=True),  # JSON of the GlobalAugment, if any
        pa.field("model_id", pa.string(), nullable=False),
    ]
)

RULES = TableRules(
    ranges={**BOX_RANGES, "score": UNIT, "class_probs": UNIT, "cls_loss": NON_NEGATIVE},
    allowed={"label": CLASSES, "frame": FRAMES},
    non_empty=("scene_id", "pass_id", "model_id"),
    key=(),  # many boxes per (scene_id, pass_id, frame); load_predictions checks that across shards
    row_label=("scene_id", "scene"),
    json_rules=(("augment", lambda data: _augment_problem(data)),),
)
KEY = RULES.key


def _augment_problem(data: dict) -> str | None:
    from ss3dctl.geometry.augment import augment_problem  # imported when first needed (geometry loads numba)

    return augment_problem(data)


def _per_row(value, n: int) -> list:
    """A scalar repeated ``n`` times, or a sequence of ``n`` values checked for length."""
    if isinstance(value, (str, type(None))):
        return [value] * n
    values = list(value)
    if len(values) != n:
        raise ValueError(f"expected {n} values, got {len(values)}")
    return values


def predictions_to_table(scene_ids, labels, boxes: np.ndarray, scores: np.ndarray, *, round_: int, pass_id: str, frame,
                         model_id: str, augment=None, cls_loss: np.ndarray | None = None,
                         class_probs: np.ndarray | None = None, classes: tuple[str, ...] = CLASSES) -> pa.Table:
    """Rows of the ``predictions`` table, the one builder every producer uses (torch-free).

    ``boxes`` ``(N, 7) [x, y, z, dx, dy, dz, heading]``; ``scene_ids`` and ``labels`` one per row;
    ``frame`` and ``augment`` (A's JSON) one per row or one for all. Without ``cls_loss`` the loss is
    the binary cross-entropy of each box taken as its own label, -log(score); without
    ``class_probs`` ``(N, len(classes))`` the column is null (an external detector gives scores only).
    """
    boxes = np.asarray(boxes, np.float32).reshape(-1, 7)
    n = len(boxes)
    scores = np.asarray(scores, np.float32).reshape(-1)
    if cls_loss is None:
        cls_loss = -np.log(np.clip(scores, 1e-6, 1.0))
    cols = {
        "scene_id": pa.array(_per_row(scene_ids, n), pa.string()),
        "label": pa.array(_per_row(labels, n), pa.string()),
        **{name: pa.array(values, pa.float32()) for name, values in box_columns(boxes).items()},
        "score": pa.array(scores, pa.float32()),
    }
    if class_probs is not None:
        probs = np.asarray(class_probs, np.float32).reshape(n, len(classes))
        cols["class_probs"] = pa.FixedSizeListArray.from_arrays(pa.array(probs.reshape(-1), pa.float32()), len(classes))
    cols.update({
        "cls_loss": pa.array(np.asarray(cls_loss, np.float32).reshape(-1), pa.float32()),
        "round": pa.array(np.full(n, round_, np.int32), pa.int32()),
        "pass_id": pa.array([pass_id] * n, pa.string()),
        "frame": pa.array(_per_row(frame, n), pa.string()),
        "augment": pa.array(_per_row(augment, n), pa.string()),
        "model_id": pa.array([model_id] * n, pa.string()),
    })
    return pa.table(cols)


@dataclass
class ScenePredictions:
    """One scene's predicted boxes ``(N, 7)`` with labels, scores and classification losses."""

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    cls_loss: np.ndarray
    augment: dict | None = None
    model_id: str | None = None

    def __len__(self) -> int:
        return len(self.labels)

    @staticmethod
    def empty() -> "ScenePredictions":
        return ScenePredictions(np.zeros((0, 7)), np.zeros(0, dtype=object), np.zeros(0, np.float32), np.zeros(0, np.float32))


def model_id_of(path: Path) -> str:
    """The id a checkpoint's predictions carry: its file stem and the sha256 (first 16 hex) of its first MB."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        h.update(fh.read(1 << 20))
    return f"{Path(path).stem}:{h.hexdigest()[:16]}"


def teacher_model_id(checkpoint: Path | None) -> str | None:
    """``model_id_of`` a teacher checkpoint given on the command line (None passes through)."""
    if checkpoint is None:
        return None
    if not Path(checkpoint).is_file():
        raise InputError(f"{checkpoint}: no such teacher checkpoint")
    return model_id_of(Path(checkpoint))


def _claim_groups(table: pa.Table, path: Path, shard_of: dict) -> None:
    """A scene's predictions of one pass and frame live in one shard; the same group in a second
    shard is a duplicate (a copied or re-appended shard) and would double every box."""
    keys = ["scene_id", "pass_id", "frame"]
    for group in table.select(keys).group_by(keys).aggregate([]).to_pylist():
        key = (group["scene_id"], group["pass_id"], group["frame"])
        if key in shard_of:
            raise InputError(f"{path}: predictions of scene '{key[0]}' (pass '{key[1]}', frame '{key[2]}') "
                             f"are also in {shard_of[key]}")
        shard_of[key] = path


def _check_models(table: pa.Table, path: Path, model_id: str | None, seen_model: str | None) -> str | None:
    """The one model of a folder so far, after ``table`` (one shard of it); refuses a second model or
    one that is not ``model_id``."""
    for mid in sorted(pc.unique(table.column("model_id")).to_pylist()):
        if model_id is not None and mid != model_id:
            raise InputError(f"{path}: predictions of model '{mid}', expected the teacher '{model_id}'")
        if seen_model is not None and mid != seen_model:
            raise InputError(f"{path}: predictions of two models ('{seen_model}' and '{mid}') in one folder")
        seen_model = mid
    return seen_model


SCAN_COLUMNS = ("scene_id", "pass_id", "frame", "model_id", "score")  # all that the folder-wide checks need


def scan_predictions(pred_dir: Path, frame: str = "original", round_: int | None = None, min_score: float = 0.0,
                     model_id: str | None = None) -> tuple[set[str], str | None]:
    """The folder-wide checks of :func:`load_predictions` (round, one model, no group in two shards)
    from the key columns only, one shard at a time, so a step can refuse a folder in ``prepare``
    without holding it: returns the scenes with a row in ``frame`` at ``min_score`` or more, and the
    model (None when there is no such row). The other columns are validated where a shard reads them."""
    ids: set[str] = set()
    seen_model: str | None = None
    shard_of: dict[tuple, Path] = {}
    for path in list_shards(Path(pred_dir), "predictions"):
        meta = shard_meta(path, "predictions")
        if round_ is not None and meta.round != round_:
            raise InputError(f"{path}: predictions of round {meta.round}, expected round {round_}")
        table = read_shard(path, "predictions", columns=list(SCAN_COLUMNS))
        if table.num_rows == 0:
            continue
        _claim_groups(table, path, shard_of)
        seen_model = _check_models(table, path, model_id, seen_model)
        keep = pc.and_(pc.equal(table.column("frame"), frame), pc.greater_equal(table.column("score"), np.float32(min_score)))
        ids.update(pc.unique(table.filter(keep).column("scene_id")).to_pylist())
    return ids, (seen_model if ids else None)


def load_predictions(pred_dir: Path, frame: str = "original", round_: int | None = None, min_score: float = 0.0,
                     model_id: str | None = None, shards: list[Path] | None = None) -> dict[str, ScenePredictions]:
    """Predictions of ``pred_dir`` in ``frame``, grouped by scene (``shards``: only these files of it).

    ``round_`` given: every file must say it serves that round, else InputError (predictions of
    another round must not leak into this one). Every row must come from one model, and from
    ``model_id`` where that is given (the teacher of this round), else InputError.
    """
    out: dict[str, ScenePredictions] = {}
    seen_model: str | None = None
    shard_of: dict[tuple, Path] = {}  # (scene_id, pass_id, frame) -> the shard holding those rows
    for path in (list_shards(Path(pred_dir), "predictions") if shards is None else shards):
        meta = shard_meta(path, "predictions")
        if round_ is not None and meta.round != round_:
            raise InputError(f"{path}: predictions of round {meta.round}, expected round {round_}")
        table = read_shard(path, "predictions")  # values validated on read (tables.registry.VALUE_RULES)
        if table.num_rows == 0:
            continue
        _claim_groups(table, path, shard_of)
        seen_model = _check_models(table, path, model_id, seen_model)
        frames = np.asarray(table.column("frame").to_pylist(), dtype=object)
        scores = table.column("score").to_numpy().astype(np.float32)
        keep = np.nonzero((frames == frame) & (scores >= min_score))[0]
        table = table.take(keep)
        if table.num_rows == 0:
            continue
        ids = np.asarray(table.column("scene_id").to_pylist(), dtype=object)
        boxes = boxes_from_table(table)
        labels = np.asarray(table.column("label").to_pylist(), dtype=object)
        scores = table.column("score").to_numpy().astype(np.float32)
        losses = table.column("cls_loss").to_numpy(zero_copy_only=False).astype(np.float32)
        # A missing loss is the binary cross-entropy of the box taken as its own label.
        losses = np.where(np.isfinite(losses), losses, -np.log(np.clip(scores, 1e-6, 1.0))).astype(np.float32)
        augments = table.column("augment").to_pylist()
        order = np.argsort(ids, kind="stable")
        ids_sorted = ids[order]
        starts = np.flatnonzero(np.r_[True, ids_sorted[1:] != ids_sorted[:-1]])
        ends = np.r_[starts[1:], len(ids_sorted)]
        for s, e in zip(starts, ends):
            rows = order[s:e]
            sid = ids_sorted[s]
            aug = augments[rows[0]]
            out[sid] = ScenePredictions(boxes[rows], labels[rows], scores[rows], losses[rows], json.loads(aug) if aug else None,
                                        model_id=seen_model)
    return out
