"""``break-background``: reliable background mining (SS3D++ Algorithm 3).

For every scene: take the teacher's predictions made with NMS off and score threshold tau_low
(0.01), delete every point inside any predicted box (optionally enlarged by a margin) and inside any
of the scene's bank boxes, then put back the points of the scene's bank instances (the sparse
annotation and the instances mined so far). What remains outside the bank instances is background
the detector has no reason to call foreground: reliable background.

Output: ``OUT/scenes`` (the broken scenes) and ``OUT/boxes`` (their bank boxes), aligned with the
input's scene shards.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ss3dctl.errors import InputError
from ss3dctl.gt_sampling import InstancePool
from ss3dctl.records import Scene, concat_boxes, make_boxes, scenes_from_arrow
from ss3dctl.schema import CLASSES, SOURCE_PSEUDO, SOURCE_SPARSE
from ss3dctl.shards import StepOutput, list_shards, read_shard, read_table

TAU_LOW = 0.01


@dataclass(frozen=True)
class BackgroundConfig:
    score_thresh: float = TAU_LOW
    margin: float = 0.0  # metres added on every side of a predicted box before deleting its points
    round: int = 1
    delete_predicted: bool = True  # False: keep every point (the "CMIM only" ablation: no RBMM)
    teacher_id: str | None = None  # model id the predictions must carry


def load_bank(bank_dir: Path, scene_ids: set[str] | None = None) -> InstancePool:
    """The instance bank of ``bank_dir``; refuses a bank holding scenes not in ``scene_ids``."""
    table = read_table(Path(bank_dir), "bank")
    if scene_ids is not None and table.num_rows:
        foreign = set(table.column("scene_id").to_pylist()) - scene_ids
        if foreign:
            raise InputError(f"{bank_dir}: bank holds instances of scene '{sorted(foreign)[0]}' which is not in this dataset")
    return InstancePool.from_bank(table)


def break_scene(scene: Scene, pred_boxes: np.ndarray, pool: InstancePool, rows: np.ndarray, margin: float) -> tuple[np.ndarray, int, int]:
    """Broken copy of ``scene.points``; returns (points, points deleted, points restored)."""
    from ss3dctl.geometry.inside import points_in_boxes

    points = scene.points
    remove = np.zeros(len(points), dtype=bool)
    if len(pred_boxes):
        remove |= points_in_boxes(points[:, :3], pred_boxes, margin=margin) >= 0
    if len(rows):
        remove |= points_in_boxes(points[:, :3], pool.boxes[rows]) >= 0
    restored = [pool.world_points(i) for i in rows]
    kept = points[~remove]
    out = np.concatenate([kept] + restored).astype(np.float32) if restored else kept.astype(np.float32)
    return out, int(remove.sum()), int(sum(len(r) for r in restored))


def break_background(dataset: Path, predictions: Path, bank: Path, out_dir: Path, config: BackgroundConfig = BackgroundConfig()) -> dict:
    """Algorithm 3 over every scene of ``dataset``; returns the summary (also summary.json)."""
    from ss3dctl.dataset import write_scene_shard
    from ss3dctl.predictions import load_predictions
    from ss3dctl.progress import progress

    dataset, predictions, bank, out_dir = Path(dataset), Path(predictions), Path(bank), Path(out_dir)
    scene_files = list_shards(dataset, "scenes")
    all_ids = set(read_table(dataset, "scenes", columns=["scene_id"]).column("scene_id").to_pylist())
    preds = load_predictions(predictions, frame="original", round_=config.round, min_score=config.score_thresh, model_id=config.teacher_id)
    unknown = set(preds) - all_ids
    if unknown:
        raise InputError(f"{predictions}: predictions for scene '{sorted(unknown)[0]}' which is not in {dataset}")
    pool = load_bank(bank, all_ids)
    by_scene: dict[str, list[int]] = {}
    for i, sid in enumerate(pool.scene_id):
        by_scene.setdefault(sid, []).append(i)

    settings = {"dataset": str(dataset.resolve()), "predictions": str(predictions.resolve()), "bank": str(bank.resolve()),
                "score_thresh": config.score_thresh, "margin": config.margin, "delete_predicted": config.delete_predicted,
                "teacher_id": config.teacher_id}
    totals = {"scenes": 0, "points_before": 0, "points_after": 0, "points_deleted": 0, "points_restored": 0,
              "predicted_boxes": 0, "bank_instances": 0, "shards_skipped": 0}
    with StepOutput(out_dir, "break-background", round_=config.round, config=settings) as out:
        for index, path in progress(list(enumerate(scene_files)), desc="break-background", unit="shard"):
            if out.complete("scenes", index) and out.complete("boxes", index):
                totals["shards_skipped"] += 1
                continue
            scenes = scenes_from_arrow(read_shard(path, "scenes"))
            broken, box_parts = [], []
            for scene in scenes:
                p = preds.get(scene.scene_id)
                pred_boxes = p.boxes if p is not None else np.zeros((0, 7))
                rows = np.asarray(by_scene.get(scene.scene_id, []), dtype=np.int64)
                if not config.delete_predicted:
                    pred_boxes = np.zeros((0, 7))
                points, deleted, restored = break_scene(scene, pred_boxes, pool, rows, config.margin)
                broken.append(Scene(scene.scene_id, points, scene.sequence_id, scene.frame_index, scene.timestamp_ns,
                                    scene.ego_pose, scene.sensor, f"break-background:{scene.scene_id}", scene.calib))
                box_parts.append(bank_boxes(pool, rows, scene.scene_id))
                totals["scenes"] += 1
                totals["points_before"] += len(scene.points)
                totals["points_after"] += len(points)
                totals["points_deleted"] += deleted
                totals["points_restored"] += restored
                totals["predicted_boxes"] += len(pred_boxes)
                totals["bank_instances"] += len(rows)
            write_scene_shard(out, index, broken, concat_boxes(box_parts))
        summary = {"step": "break-background", "round": config.round, "output": str(out_dir), **totals,
                   "deleted_share": totals["points_deleted"] / max(totals["points_before"], 1)}
        out.write_summary(summary)
        out.finish()
    return summary


def bank_boxes(pool: InstancePool, rows: np.ndarray, scene_id: str):
    """The bank instances ``rows`` as a scene's box list (source kept: sparse annotation or pseudo;
    ``track_id`` holds the bank ``instance_id`` so every box can be traced back to the bank)."""

    labels = pool.label[rows] if len(rows) else np.zeros(0, dtype=object)
    sources = pool.source[rows] if len(rows) else np.zeros(0, dtype=object)
    for s in sources:
        if s not in (SOURCE_SPARSE, SOURCE_PSEUDO):
            raise InputError(f"bank instance of scene '{scene_id}' has unknown source '{s}'")
    for lbl in labels:
        if lbl not in CLASSES:
            raise InputError(f"bank instance of scene '{scene_id}' has unknown label '{lbl}'")
    counts = np.array([len(pool.points[i]) for i in rows], dtype=np.int32)
    return make_boxes(scene_id, labels, pool.boxes[rows] if len(rows) else np.zeros((0, 7)), difficulty=0,
                      num_points=counts, source=sources, box_index=np.arange(len(rows)),
                      track_id=pool.instance_id[rows] if len(rows) else None)
