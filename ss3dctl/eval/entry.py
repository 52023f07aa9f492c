"""Evaluation entry points for the CLI and report: a dataset's hidden ground truth against a
predictions folder (tables -> frames), or KITTI-format label and result folders (e.g. OpenPCDet
output), both scored by :func:`ss3dctl.eval.ap.evaluate`."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from ss3dctl.errors import InputError, read_text_file
from ss3dctl.eval.ap import EvalConfig, EvalInputError, FrameBoxes, evaluate
from ss3dctl.kitti.format import UNCALIBRATED, camera_to_lidar_boxes, kitti_difficulty, read_kitti_objects
from ss3dctl.engine.shards import has_table, list_shards, read_table, verify_folder
from ss3dctl.tables.dataset import scenes_without_labels
from ss3dctl.tables.names import check_name, check_scenes_known, check_shards_in_scenes

__all__ = ["evaluate_dataset", "evaluate_kitti_dirs", "frames_from_tables", "ground_truth_table", "read_kitti_label_dir"]


# ---------------------------------------------------------------- Arrow tables -> frames

_BOX_COLUMNS = ("x", "y", "z", "dx", "dy", "dz", "heading")


def _column(table, name: str, dtype, what: str) -> np.ndarray:
    import pyarrow as pa

    col = table.column(name)
    if pa.types.is_dictionary(col.type):
        col = col.cast(col.type.value_type)
    if dtype is str:
        if col.null_count:
            raise EvalInputError(f"{what} table: column '{name}' has null values")
        return np.asarray(col.to_pylist(), dtype=object).astype(str)
    if col.null_count and dtype is not np.float64:
        raise EvalInputError(f"{what} table: column '{name}' has null values")
    arr = col.to_numpy()
    return np.asarray(arr, dtype=dtype)


def _frames_from_table(table, what: str, need: tuple[str, ...], scene_ids=None) -> list[FrameBoxes]:
    required = ("scene_id", "label", *_BOX_COLUMNS, *need)
    missing = [c for c in required if c not in table.column_names]
    if missing:
        raise EvalInputError(f"{what} table lacks column(s) {', '.join(missing)}")
    sids = _column(table, "scene_id", str, what)
    labels = _column(table, "label", str, what)
    if len(sids):
        boxes = np.stack([_column(table, c, np.float64, what) for c in _BOX_COLUMNS], axis=1)
    else:
        boxes = np.zeros((0, 7))
    scores = _column(table, "score", np.float64, what) if "score" in table.column_names else None
    difficulty = _column(table, "difficulty", np.int64, what) if "difficulty" in table.column_names else None
    height = _column(table, "bbox_height", np.float64, what) if "bbox_height" in table.column_names else None

    order_ids: list[str] = [str(s) for s in (scene_ids or [])]
    groups: dict[str, np.ndarray] = {}
    if len(sids):
        uniq, first, inv = np.unique(sids, return_index=True, return_inverse=True)
        rows = np.argsort(inv, kind="stable")
        bounds = np.concatenate([[0], np.cumsum(np.bincount(inv, minlength=len(uniq)))])
        for u in np.argsort(first, kind="stable"):
            groups[str(uniq[u])] = rows[bounds[u] : bounds[u + 1]]
    seen = set(order_ids)
    if len(seen) != len(order_ids):
        raise EvalInputError(f"{what}: scene_ids has duplicates")
    order_ids += [s for s in groups if s not in seen]

    frames = []
    for sid in order_ids:
        idx = groups.get(sid, np.zeros(0, np.int64))
        frames.append(
            FrameBoxes(
                sid,
                labels[idx] if len(idx) else np.zeros(0, dtype=str),
                boxes[idx] if len(idx) else np.zeros((0, 7)),
                scores=scores[idx] if scores is not None else None,
                difficulty=difficulty[idx] if difficulty is not None else None,
                bbox_height=height[idx] if height is not None else None,
            )
        )
    return frames


def frames_from_tables(gt_table, pred_table, scene_ids: Sequence[str] | None = None):
    """Convert pyarrow Tables to ``(gt_frames, pred_frames)``.

    Both tables need ``scene_id, label, x, y, z, dx, dy, dz, heading``; the GT table also
    ``difficulty``, the prediction table ``score``; an optional ``bbox_height`` column (null = none)
    is kept. Null / NaN box values pass here (DontCare rows of an ingested KITTI table carry NaN
    boxes); :func:`evaluate` rejects them on the rows it uses. Rows keep their table order within a
    scene. The GT frames are ``scene_ids`` (if given, in that order, so that scenes without GT boxes
    count) followed by every other scene of ``gt_table`` in order of first appearance. ``pred_table``
    may be None (no predictions at all).
    """
    gt_frames = _frames_from_table(gt_table, "ground truth", ("difficulty",), scene_ids)
    pred_frames = [] if pred_table is None else _frames_from_table(pred_table, "predictions", ("score",))
    return gt_frames, pred_frames


# ---------------------------------------------------------------- KITTI folders -> frames


def _read_kitti_file(path: Path, scene_id: str, with_score: bool) -> FrameBoxes:
    """One label (GT) or result file as a frame: DontCare rows dropped, boxes in the
    calibration-free LiDAR-like frame (:data:`~ss3dctl.kitti.format.UNCALIBRATED`)."""
    objects = read_kitti_objects(path, with_score=with_score, ignore_extra=not with_score)
    keep = ~objects.dont_care if len(objects) else np.zeros(0, bool)
    cam = objects.boxes_cam[keep]
    boxes = camera_to_lidar_boxes(cam, UNCALIBRATED) if len(cam) else np.zeros((0, 7))
    bbox = objects.bbox_2d[keep]
    height = np.abs(bbox[:, 3] - bbox[:, 1])
    names = [n for n, k in zip(objects.names, keep) if k]
    lab = np.asarray(names, dtype=str) if names else np.zeros(0, dtype=str)
    if with_score:
        return FrameBoxes(scene_id, lab, boxes, scores=objects.scores[keep], bbox_height=height)
    difficulty = kitti_difficulty(bbox[:, 3] - bbox[:, 1], objects.occlusion[keep], objects.truncation[keep]).astype(np.int64)
    return FrameBoxes(scene_id, lab, boxes, difficulty=difficulty, bbox_height=height)


def _split_id(s) -> str:
    if isinstance(s, (int, np.integer)):
        return f"{int(s):06d}"
    return str(s).strip()


def read_kitti_label_dir(label_dir, split_ids: Sequence | None = None, with_score: bool = False) -> list[FrameBoxes]:
    """Read KITTI object label files (``with_score=False``: 15 columns, a 16th is ignored) or result
    files (``with_score=True``: 16 columns) ``type trunc occ alpha x1 y1 x2 y2 h w l x y z ry [score]``
    from ``label_dir/<id>.txt``, one frame per id (``split_ids``, ints are zero-padded to 6 digits;
    default: every ``*.txt`` in the folder, sorted); ``scene_id`` = the id.

    Lines are parsed by :func:`ss3dctl.kitti.format.read_kitti_objects`. Camera boxes are mapped
    into a LiDAR-like frame without calibration (:data:`~ss3dctl.kitti.format.UNCALIBRATED`, the
    fixed rotation ``x_l = z_c, y_l = -x_c, z_l = -y_c + h/2``), ``dx, dy, dz = l, w, h``,
    ``heading = -(ry + pi/2)`` wrapped. The true LiDAR frame differs from this one only by a rigid motion (the calibration),
    and IoU is invariant under rigid motions: the (x_c, z_c) ground plane maps to (x_l, y_l) by a
    rotation and camera height (y down) to z up, so BEV and 3D IoU equal those the devkit computes in
    the camera frame. Only the IoUs are meaningful; do not mix these boxes with real LiDAR boxes.

    GT files get ``difficulty`` from :func:`kitti_difficulty` (box height ``y2 - y1``, occlusion,
    truncation); every file's rows get ``bbox_height = |y2 - y1|``, which turns on the detection
    height filter for result files. ``DontCare`` rows are skipped. A missing result file means no
    detections for that frame; a missing label file raises. A malformed line raises
    ``KittiFormatError`` (a ``ValueError``) ``"{path}:{lineno}: ..."``.
    """
    d = Path(label_dir)
    if not d.is_dir():
        raise EvalInputError(f"{d}: not a directory")
    ids = sorted(p.stem for p in d.glob("*.txt")) if split_ids is None else [check_name(_split_id(s), "frame id", d, EvalInputError) for s in split_ids]
    frames = []
    for sid in ids:
        path = d / f"{sid}.txt"
        if not path.is_file():
            if with_score:
                frames.append(FrameBoxes.empty(sid, with_scores=True))
                continue
            raise EvalInputError(f"{path}: label file missing")
        frames.append(_read_kitti_file(path, sid, with_score))
    return frames


# ---------------------------------------------------------------- entry points


def ground_truth_name(dataset: Path) -> str:
    """``gt_boxes`` if DATASET has one (a sparse split hides the full truth there), else ``boxes``."""
    return "gt_boxes" if has_table(Path(dataset), "gt_boxes") else "boxes"


def ground_truth_table(dataset: Path):
    """DATASET's ground truth (:func:`ground_truth_name`)."""
    return read_table(Path(dataset), ground_truth_name(dataset))


def evaluate_dataset(dataset: Path, pred_dir: Path, pass_id: str | None = None, config=None) -> dict:
    """AP of ``pred_dir``'s original-frame predictions against ``dataset``'s full ground truth, over
    its scenes but those it has no annotation for at all (:func:`~ss3dctl.tables.dataset.scenes_without_labels`)."""
    verify_folder(dataset)  # manifests as every step checks them: nothing half-written is scored
    verify_folder(pred_dir)
    gt = ground_truth_table(dataset)
    pred = read_table(Path(pred_dir), "predictions")
    frame = np.asarray(pred.column("frame").to_pylist(), dtype=object)
    keep = frame == "original"
    if pass_id is not None:
        keep &= np.asarray(pred.column("pass_id").to_pylist(), dtype=object) == pass_id
    pred = pred.filter(keep)
    scene_ids = read_table(Path(dataset), "scenes", columns=["scene_id"]).column("scene_id").to_pylist()
    truth = ground_truth_name(dataset)
    check_shards_in_scenes(list_shards(dataset, truth), truth, scene_ids, "holds boxes of", dataset)
    check_scenes_known(pred.column("scene_id").to_pylist(), scene_ids, pred_dir, "holds predictions for", dataset)
    without = scenes_without_labels(dataset)  # no truth to score against: left out, with their detections
    if without:
        scene_ids = [sid for sid in scene_ids if sid not in without]
        pred = pred.filter(pa.array([sid not in without for sid in pred.column("scene_id").to_pylist()], pa.bool_()))
    gt_frames, pred_frames = frames_from_tables(gt, pred, scene_ids=scene_ids)
    return evaluate(gt_frames, pred_frames, config or EvalConfig())


def evaluate_kitti_dirs(label_dir: Path, result_dir: Path, split: Path | None = None, config=None) -> dict:
    label_dir, result_dir = Path(label_dir), Path(result_dir)
    for folder in (label_dir, result_dir):
        if not folder.is_dir():
            raise InputError(f"{folder}: no such folder")
    ids = None
    if split is not None:
        text = read_text_file(split, "split file")
        # An id names the files <id>.txt under --gt and --pred: the name rule keeps it there ('../x' is refused).
        ids = [check_name(line.strip(), "frame id", f"{split}:{n}") for n, line in enumerate(text.splitlines(), 1) if line.strip()]
    if ids is None:
        ids = sorted(p.stem for p in label_dir.glob("*.txt"))
    try:
        gt = read_kitti_label_dir(label_dir, split_ids=ids)
        pred = read_kitti_label_dir(result_dir, split_ids=ids, with_score=True)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    return evaluate(gt, pred, config or EvalConfig())
