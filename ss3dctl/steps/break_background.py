"""``break-background``: reliable background mining (SS3D++ Algorithm 3).

For every scene: take the teacher's predictions made with NMS off and score threshold tau_low
(0.1; the paper uses 0.01 for its detector, see TAU_LOW), delete every point inside any predicted box (optionally enlarged by a margin) and inside any
of the scene's bank boxes, then put back the points of the scene's bank instances (the sparse
annotation and the instances mined so far and not retired: the resolved bank of
:func:`ss3dctl.tables.bank.resolve_bank`). What remains outside the bank instances is background
the detector has no reason to call foreground: reliable background.

Output: ``OUT/scenes`` (the broken scenes) and ``OUT/boxes`` (their bank boxes), aligned with the
input's scene shards.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ss3dctl.errors import ConfigError, InputError
from ss3dctl.mining.gt_sampling import InstancePool
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import PipelineStep, Task, aligned_shards, run_step
from ss3dctl.tables.boxes import boxes_to_table, concat_boxes, make_boxes
from ss3dctl.tables.scenes import Scene, scenes_from_arrow, scenes_to_table
from ss3dctl.tables.common import CLASSES, COORD_LIMIT_M, SOURCE_PSEUDO, SOURCE_SPARSE
from ss3dctl.tables.names import check_scenes_known
from ss3dctl.engine.shards import list_shards, read_shard, shard_name, verify_folder, write_parquet

# Chosen from the removal curve (make bench-removal; bench/RESULTS.md): at the paper's 0.01 the
# built-in detector's no-NMS boxes cover a large share of the background for little more removal; a
# higher tau_low with a margin around each box removes about as much of the missing objects' points,
# keeps far more background, and trained better.
TAU_LOW = 0.1


@dataclass(frozen=True)
class BackgroundConfig:
    score_thresh: float = TAU_LOW
    margin: float = 0.2  # metres added on every side of a predicted box before deleting its points
    round: int = 1
    delete_predicted: bool = True  # False: keep every point (the "CMIM only" ablation: no RBMM)
    teacher_id: str | None = None  # model id the predictions must carry

    def __post_init__(self) -> None:
        if not 0.0 <= self.score_thresh < 1.0:  # NaN fails here too
            raise ConfigError(f"--score-thresh must be in [0, 1), got {self.score_thresh}")
        if not 0.0 <= self.margin <= COORD_LIMIT_M:
            raise ConfigError(f"--margin must be a finite number of metres >= 0, got {self.margin}")


def scene_ids_by_shard(scene_files) -> list[list[str]]:
    """The scene ids of each scenes shard (the key column only)."""
    return [read_shard(Path(p), "scenes", columns=["scene_id"]).column("scene_id").to_pylist() for p in scene_files]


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


class BreakBackgroundStep(PipelineStep):
    """``break-background`` on the step engine: broken scenes/boxes shard ``i`` from scenes shard ``i``."""

    name = "break-background"

    def __init__(self, dataset: Path, predictions: Path, bank: Path, out_dir: Path, config: BackgroundConfig):
        super().__init__([out_dir])
        self.dataset, self.predictions, self.bank, self.config = Path(dataset), Path(predictions), Path(bank), config
        self.round = config.round

    def prepare(self) -> None:
        from ss3dctl.tables.bank import resolve_bank
        from ss3dctl.tables.predictions import scan_predictions

        self.inputs = [verify_folder(self.dataset), verify_folder(self.predictions), verify_folder(self.bank)]
        self.scene_files = list_shards(self.dataset, "scenes")
        shard_ids = scene_ids_by_shard(self.scene_files)
        all_ids = set().union(*map(set, shard_ids))
        c = self.config
        pred_ids, _ = scan_predictions(self.predictions, frame="original", round_=c.round, min_score=c.score_thresh, model_id=c.teacher_id)
        check_scenes_known(pred_ids, all_ids, self.predictions, "holds predictions for", self.dataset)
        # The resolved bank (base chain followed, retired instances out), refused before anything is written if bad.
        self.resolved = resolve_bank(self.bank, self.scene_files, shard_ids)
        self.extra_roots = self.resolved.folders
        self.pred_files = aligned_shards(self.predictions, "predictions", self.scene_files)
        self.bank_digest = self.resolved.digest

    def settings(self) -> dict:
        c = self.config
        return {"score_thresh": c.score_thresh, "margin": c.margin, "delete_predicted": c.delete_predicted, "teacher_id": c.teacher_id,
                "bank": self.bank_digest}

    def tasks(self) -> list[Task]:
        return [Task(i, ((0, f"scenes/{shard_name(i)}"), (0, f"boxes/{shard_name(i)}")), inputs=(str(p), *map(str, self.pred_files[i])))
                for i, p in enumerate(self.scene_files)]

    def run_shard(self, task: Task) -> dict:
        from ss3dctl.tables.predictions import load_predictions

        c = self.config
        scene_table = read_shard(Path(task.inputs[0]), "scenes")
        pool, by_scene = _pool_by_scene(self.resolved.rows(task.index, scene_table.column("scene_id").to_pylist()))
        preds = load_predictions(self.predictions, frame="original", round_=c.round, min_score=c.score_thresh, model_id=c.teacher_id,
                                 shards=[Path(p) for p in task.inputs[1:]])
        totals = {"scenes": 0, "points_before": 0, "points_after": 0, "points_deleted": 0, "points_restored": 0,
                  "predicted_boxes": 0, "bank_instances": 0}
        broken, box_parts = [], []
        for scene in scenes_from_arrow(scene_table):
            p = preds.get(scene.scene_id)
            pred_boxes = p.boxes if p is not None and c.delete_predicted else np.zeros((0, 7))
            rows = np.asarray(by_scene.get(scene.scene_id, []), dtype=np.int64)
            points, deleted, restored = break_scene(scene, pred_boxes, pool, rows, c.margin)
            broken.append(Scene(scene.scene_id, points, scene.sequence_id, scene.frame_index, scene.timestamp_ns,
                                scene.ego_pose, scene.sensor, f"break-background:{scene.scene_id}", scene.calib))
            box_parts.append(bank_boxes(pool, rows, scene.scene_id))
            for key, n in (("scenes", 1), ("points_before", len(scene.points)), ("points_after", len(points)), ("points_deleted", deleted),
                           ("points_restored", restored), ("predicted_boxes", len(pred_boxes)), ("bank_instances", len(rows))):
                totals[key] += int(n)
        out = self.outs[0]
        write_parquet(out / task.outputs[0][1], scenes_to_table(broken), "scenes", self.name, self.round)
        write_parquet(out / task.outputs[1][1], boxes_to_table(concat_boxes(box_parts)), "boxes", self.name, self.round)
        return totals

    def finalize(self, counts: list[dict]) -> dict:
        totals = {key: sum(c[key] for c in counts) for key in counts[0]} if counts else {}
        return {"step": self.name, "round": self.round, "output": str(self.outs[0]), **totals,
                "deleted_share": totals.get("points_deleted", 0) / max(totals.get("points_before", 0), 1)}


def _pool_by_scene(bank_rows) -> tuple[InstancePool, dict[str, list[int]]]:
    pool = InstancePool.from_bank(bank_rows)
    by_scene: dict[str, list[int]] = {}
    for i, sid in enumerate(pool.scene_id):
        by_scene.setdefault(sid, []).append(i)
    return pool, by_scene


def break_background(dataset: Path, predictions: Path, bank: Path, out_dir: Path, config: BackgroundConfig = BackgroundConfig(),
                     executor: ExecutorConfig = ExecutorConfig(), force: bool = False) -> dict:
    """Algorithm 3 over every scene of ``dataset``; returns the summary (also summary.json)."""
    summary = run_step(BreakBackgroundStep(dataset, predictions, bank, out_dir, config), executor, force=force)
    if summary.get("finalized"):
        summary["shards_skipped"] = summary["shards_reused"]
    return summary


def bank_boxes(pool: InstancePool, rows: np.ndarray, scene_id: str):
    """The bank instances ``rows`` as a scene's box list (source kept: sparse annotation or pseudo;
    ``instance_id`` traces every box back to the bank; ``track_id`` is unknown here, so null)."""

    labels = pool.label[rows] if len(rows) else np.zeros(0, dtype=object)
    sources = pool.source[rows] if len(rows) else np.zeros(0, dtype=object)
    for s in sources:
        if s not in (SOURCE_SPARSE, SOURCE_PSEUDO):
            raise InputError(f"bank instance of scene '{scene_id}' has unknown source '{s}'")
    for lbl in labels:
        if lbl not in CLASSES:
            raise InputError(f"bank instance of scene '{scene_id}' has unknown label '{lbl}'")
    counts = pool.num_points[rows].astype(np.int32)
    return make_boxes(scene_id, labels, pool.boxes[rows] if len(rows) else np.zeros((0, 7)), difficulty=0,
                      num_points=counts, source=sources, box_index=np.arange(len(rows)),
                      instance_id=pool.instance_id[rows] if len(rows) else None)
