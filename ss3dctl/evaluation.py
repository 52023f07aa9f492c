"""Evaluation entry points for the CLI: a dataset's hidden ground truth against a predictions folder,
or KITTI-format label and result folders (e.g. OpenPCDet output)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ss3dctl.errors import InputError
from ss3dctl.shards import has_table, read_table


def ground_truth_table(dataset: Path):
    """DATASET/gt_boxes if present (a sparse split hides the full truth there), else DATASET/boxes."""
    dataset = Path(dataset)
    name = "gt_boxes" if has_table(dataset, "gt_boxes") else "boxes"
    return read_table(dataset, name)


def evaluate_dataset(dataset: Path, pred_dir: Path, pass_id: str | None = None, config=None) -> dict:
    from ss3dctl.evaluate import EvalConfig, evaluate, frames_from_tables

    gt = ground_truth_table(dataset)
    pred = read_table(Path(pred_dir), "predictions")
    frame = np.asarray(pred.column("frame").to_pylist(), dtype=object)
    keep = frame == "original"
    if pass_id is not None:
        keep &= np.asarray(pred.column("pass_id").to_pylist(), dtype=object) == pass_id
    pred = pred.filter(keep)
    scene_ids = read_table(Path(dataset), "scenes", columns=["scene_id"]).column("scene_id").to_pylist()
    unknown = set(pred.column("scene_id").to_pylist()) - set(scene_ids)
    if unknown:
        raise InputError(f"{pred_dir}: predictions for scene '{sorted(unknown)[0]}' which is not in {dataset}")
    gt_frames, pred_frames = frames_from_tables(gt, pred, scene_ids=scene_ids)
    return evaluate(gt_frames, pred_frames, config or EvalConfig())


def evaluate_kitti_dirs(label_dir: Path, result_dir: Path, split: Path | None = None, config=None) -> dict:
    from ss3dctl.evaluate import EvalConfig, evaluate, read_kitti_label_dir

    label_dir, result_dir = Path(label_dir), Path(result_dir)
    for folder in (label_dir, result_dir):
        if not folder.is_dir():
            raise InputError(f"{folder}: no such folder")
    ids = None
    if split is not None:
        try:
            ids = [line.strip() for line in Path(split).read_text().splitlines() if line.strip()]
        except FileNotFoundError:
            raise InputError(f"{split}: no such split file") from None
    if ids is None:
        ids = sorted(p.stem for p in label_dir.glob("*.txt"))
    try:
        gt = read_kitti_label_dir(label_dir, split_ids=ids)
        pred = read_kitti_label_dir(result_dir, split_ids=ids, with_score=True)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    return evaluate(gt, pred, config or EvalConfig())
