"""``sparsify``: make the sparse split (one annotated box per scene) and the initial instance bank.

Algorithm 1, line 1 of SS3D++: from a fully-annotated dataset keep K boxes per scene, chosen by

- ``random`` (the paper's default): uniformly among the scene's annotatable objects;
- ``easy``: prefer easy objects (KITTI difficulty 0 before 1 before 2 before ignored), nearest first;
- ``hard``: prefer hard objects (ignored/truncated before 2 before 1 before 0), farthest first,

(the appendix's three annotation strategies). An object is *annotatable* if it is of a detection
class and holds at least one LiDAR point: an annotator cannot draw a box around nothing.

Only a ``labeled_fraction`` of the scenes keep boxes; the others become unlabeled scenes (the paper's
offline setting). ``noise_ratio`` perturbs that share of the kept boxes so their 3D IoU with the
truth lies in [0.45, 0.55] (the appendix's annotation-noise study).

Output (``OUT``): ``boxes`` (kept annotations, source ``sparse_annotation``), ``gt_boxes`` (the full
ground truth, read by evaluation only), ``bank`` (the kept boxes with their points in the box frame),
``scenes`` (a reference to the input's scenes), ``split.json`` (labeled / unlabeled scene ids) and
``summary.json`` with the annotation cost (boxes kept / total boxes).
Every random choice is drawn from a generator seeded by ``(seed, scene_id)``, so the result depends
only on the seed, never on sharding or worker count.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from ss3dctl.errors import ConfigError, InputError
from ss3dctl.tables.bank import bank_to_table
from ss3dctl.tables.boxes import Boxes, boxes_from_arrow, boxes_to_table, check_box_values
from ss3dctl.tables.dataset import scenes_without_labels
from ss3dctl.tables.scenes import scenes_from_arrow
from ss3dctl.tables.common import CLASSES, SOURCE_SPARSE, check_unique_across
from ss3dctl.tables.names import check_scenes_known
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import PipelineStep, Task, run_step
from ss3dctl.engine.shards import atomic_write_json, list_shards, read_shard, shard_name, verify_folder, write_parquet, write_reference

STRATEGIES = ("random", "easy", "hard")
NOISE_IOU_RANGE = (0.45, 0.55)


@dataclass(frozen=True)
class SparsifyConfig:
    per_scene: int = 1
    strategy: str = "random"
    labeled_fraction: float = 1.0
    noise_ratio: float = 0.0
    seed: int = 0

    def validate(self) -> None:
        if self.per_scene < 1:
            raise ConfigError(f"--per-scene must be >= 1, got {self.per_scene}")
        if self.strategy not in STRATEGIES:
            raise ConfigError(f"--strategy must be one of {', '.join(STRATEGIES)}, got '{self.strategy}'")
        if not 0.0 < self.labeled_fraction <= 1.0:
            raise ConfigError(f"--labeled-fraction must be in (0, 1], got {self.labeled_fraction}")
        if not 0.0 <= self.noise_ratio <= 1.0:
            raise ConfigError(f"--noise-ratio must be in [0, 1], got {self.noise_ratio}")


def scene_rng(seed: int, scene_id: str, purpose: int) -> np.random.Generator:
    """A generator that depends only on (seed, scene, purpose)."""
    return np.random.default_rng([seed, zlib.crc32(scene_id.encode()), purpose])


def choose_labeled_scenes(scene_ids: list[str], fraction: float, seed: int) -> set[str]:
    """The scenes that keep annotations: ``round(fraction * n)`` (at least 1) drawn by the seed."""
    if fraction >= 1.0:
        return set(scene_ids)
    ordered = sorted(scene_ids)
    n_keep = max(1, int(round(fraction * len(ordered))))
    rng = np.random.default_rng([seed, 7])
    return {ordered[i] for i in rng.permutation(len(ordered))[:n_keep]}


def annotatable(b: Boxes) -> np.ndarray:
    """Boolean mask: of a detection class and holding at least one point."""
    return np.array([lbl in CLASSES for lbl in b.label], dtype=bool) & (b.num_points > 0)


def select_boxes(b: Boxes, config: SparsifyConfig, rng: np.random.Generator) -> np.ndarray:
    """Indices (into ``b``, one scene's boxes) of the boxes to keep, by the strategy."""
    candidates = np.nonzero(annotatable(b))[0]
    if len(candidates) == 0:
        return candidates
    k = min(config.per_scene, len(candidates))
    tiebreak = rng.random(len(candidates))
    if config.strategy == "random":
        return np.sort(candidates[np.argsort(tiebreak)[:k]])
    difficulty = b.difficulty[candidates].astype(np.int64)
    rank = np.where(difficulty < 0, 3, difficulty)  # ignored (truncated/occluded/tiny) = hardest
    distance = np.hypot(b.boxes[candidates, 0], b.boxes[candidates, 1])
    if config.strategy == "easy":
        order = np.lexsort((tiebreak, distance, rank))
    else:
        order = np.lexsort((tiebreak, -distance, -rank))
    return np.sort(candidates[order[:k]])


def perturb_box(box: np.ndarray, rng: np.random.Generator, iou_range=NOISE_IOU_RANGE, max_tries: int = 2000) -> np.ndarray:
    """A noisy copy of ``box (7,)`` whose 3D IoU with it lies in ``iou_range``.

    Draws a random shift (centre), scale (size) and yaw error at a growing magnitude until the IoU
    falls in the range (rejection sampling; typically a few dozen draws).
    """
    from ss3dctl.geometry.boxes import wrap_angle
    from ss3dctl.geometry.iou import iou3d_pairs

    lo, hi = iou_range
    for attempt in range(max_tries):
        magnitude = 0.15 + 0.6 * rng.random()
        noisy = box.astype(np.float64).copy()
        noisy[0:3] += rng.normal(0.0, magnitude, 3) * box[3:6]
        noisy[3:6] *= np.exp(rng.normal(0.0, magnitude * 0.5, 3))
        noisy[6] = wrap_angle(noisy[6] + rng.normal(0.0, magnitude * 0.5))
        iou = float(iou3d_pairs(box[None].astype(np.float64), noisy[None])[0])
        if lo <= iou <= hi:
            return noisy
    raise InputError(f"could not perturb box {box.tolist()} into IoU range {iou_range}")


def _bank_table(kept: Boxes, points_by_scene: dict[str, np.ndarray]) -> pa.Table:
    from ss3dctl.geometry.boxes import points_to_box_frame
    from ss3dctl.geometry.inside import points_in_boxes

    clouds, counts = [], []
    for i in range(len(kept)):
        pts = points_by_scene[kept.scene_id[i]]
        box = kept.boxes[i]
        inside = points_in_boxes(pts[:, :3], box[None])
        local = points_to_box_frame(pts[inside == 0], box).astype(np.float32)
        clouds.append(local)
        counts.append(len(local))
    ids = [f"{kept.scene_id[i]}/{int(kept.box_index[i])}/r0" for i in range(len(kept))]
    return bank_to_table(ids, kept.scene_id, kept.label, kept.boxes, SOURCE_SPARSE, round_added=0, score=1.0,
                         num_points=counts, difficulty=kept.difficulty, points=clouds)


def sparsify_shard(scenes_path: Path, boxes_path: Path, labeled: set[str], config: SparsifyConfig) -> tuple[Boxes, Boxes, pa.Table, dict]:
    """One aligned shard: scenes in; the kept boxes, the full ground truth, the bank and counts out."""
    scenes_table = read_shard(scenes_path, "scenes", columns=["scene_id"])
    ids = scenes_table.column("scene_id").to_pylist()
    gt = boxes_from_arrow(read_shard(boxes_path, "boxes"))
    check_box_values(gt, str(boxes_path))
    check_scenes_known(gt.scene_id, ids, boxes_path, "holds boxes of", scenes_path)
    class_mask = np.array([lbl in CLASSES for lbl in gt.label], dtype=bool)
    by_scene: dict[str, list[int]] = {}
    for i, sid in enumerate(gt.scene_id):
        by_scene.setdefault(sid, []).append(i)
    keep_rows: list[int] = []
    no_candidates = 0
    for sid in ids:
        if sid not in labeled:
            continue
        rows = np.asarray(by_scene.get(sid, []), dtype=np.int64)
        chosen = select_boxes(gt.take(rows), config, scene_rng(config.seed, sid, 1)) if len(rows) else rows
        if len(chosen) == 0:
            no_candidates += 1
        keep_rows.extend(rows[chosen].tolist())
    kept = gt.take(np.asarray(keep_rows, dtype=np.int64))
    kept.source = np.full(len(kept), SOURCE_SPARSE, dtype=object)
    perturbed = 0
    if config.noise_ratio > 0 and len(kept):
        for i in range(len(kept)):
            rng = scene_rng(config.seed, f"{kept.scene_id[i]}/{int(kept.box_index[i])}", 2)
            if rng.random() < config.noise_ratio:
                kept.boxes[i] = perturb_box(kept.boxes[i], rng)
                perturbed += 1

    needed = set(kept.scene_id)
    points_by_scene = {}
    if needed:
        for scene in scenes_from_arrow(read_shard(scenes_path, "scenes")):
            if scene.scene_id in needed:
                points_by_scene[scene.scene_id] = scene.points
    if len(kept):
        from ss3dctl.geometry.inside import count_points_in_boxes

        for sid in needed:
            rows = np.nonzero(kept.scene_id == sid)[0]
            kept.num_points[rows] = count_points_in_boxes(points_by_scene[sid][:, :3], kept.boxes[rows])
    counts = {"scenes": len(ids), "labeled_scenes": sum(s in labeled for s in ids), "total_boxes": len(gt),
              "class_boxes": int(class_mask.sum()), "kept": {c: int(sum(1 for v in kept.label if v == c)) for c in CLASSES},
              "perturbed": perturbed, "no_candidate_scenes": no_candidates}
    return kept, gt, _bank_table(kept, points_by_scene), counts


class SparsifyStep(PipelineStep):
    """``sparsify`` on the step engine: shard ``i`` of boxes, gt_boxes and bank from scenes/boxes shard ``i``."""

    name = "sparsify"
    round = 0

    def __init__(self, in_dir: Path, out_dir: Path, config: SparsifyConfig):
        super().__init__([out_dir])
        self.in_dir, self.config = Path(in_dir), config

    def prepare(self) -> None:
        self.inputs = [verify_folder(self.in_dir)]
        self.scene_files = list_shards(self.in_dir, "scenes")
        self.box_files = list_shards(self.in_dir, "boxes")
        if [p.name for p in self.scene_files] != [p.name for p in self.box_files]:
            raise InputError(f"{self.in_dir}: scenes and boxes shards are not aligned ({len(self.scene_files)} vs {len(self.box_files)} files)")
        id_tables = [read_shard(p, "scenes", columns=["scene_id"]) for p in self.scene_files]
        check_unique_across(zip(map(str, self.scene_files), id_tables), "scenes")  # names the file and row
        self.ids_by_shard = [t.column("scene_id").to_pylist() for t in id_tables]
        self.all_ids = [sid for ids in self.ids_by_shard for sid in ids]
        # scenes the dataset has no annotation for at all are unlabeled whatever the fraction
        self.without_labels = scenes_without_labels(self.in_dir) & set(self.all_ids)
        candidates = [sid for sid in self.all_ids if sid not in self.without_labels]
        self.labeled = choose_labeled_scenes(candidates, self.config.labeled_fraction, self.config.seed)

    def settings(self) -> dict:
        return dict(vars(self.config))

    def tasks(self) -> list[Task]:
        out = []
        for i, (s, b) in enumerate(zip(self.scene_files, self.box_files)):
            labeled = sorted(set(self.ids_by_shard[i]) & self.labeled)
            out.append(Task(i, tuple((0, f"{t}/{shard_name(i)}") for t in ("boxes", "gt_boxes", "bank")),
                            inputs=(str(s), str(b)), params={"labeled": labeled}, payload=labeled))
        return out

    def run_shard(self, task: Task) -> dict:
        kept, gt, bank, counts = sparsify_shard(Path(task.inputs[0]), Path(task.inputs[1]), set(task.payload), self.config)
        out = self.outs[0]
        write_parquet(out / task.outputs[0][1], boxes_to_table(kept), "boxes", self.name, self.round)
        write_parquet(out / task.outputs[1][1], boxes_to_table(gt), "gt_boxes", self.name, self.round)
        write_parquet(out / task.outputs[2][1], bank, "bank", self.name, self.round)
        return counts

    def finalize(self, counts: list[dict]) -> dict:
        out, config = self.outs[0], self.config
        # The scenes are the input's, by reference, tied to their content (ss3dctl.engine.refs).
        write_reference(out, "scenes", self.in_dir, self.inputs[0].table_digest("scenes"))
        atomic_write_json(out / "split.json", {"labeled": sorted(self.labeled), "unlabeled": sorted(set(self.all_ids) - self.labeled)})
        kept_total = sum(sum(c["kept"].values()) for c in counts)
        class_total = sum(c["class_boxes"] for c in counts)
        return {
            "step": "sparsify",
            "input": str(self.in_dir),
            "output": str(out),
            "config": dict(vars(config)),
            "scenes": sum(c["scenes"] for c in counts),
            "labeled_scenes": sum(c["labeled_scenes"] for c in counts),
            "unlabeled_scenes": sum(c["scenes"] - c["labeled_scenes"] for c in counts),
            "labeled_scenes_without_annotatable_box": sum(c["no_candidate_scenes"] for c in counts),
            "scenes_without_labels": len(self.without_labels),
            "boxes_total": sum(c["total_boxes"] for c in counts),
            "class_boxes_total": class_total,
            "kept": {cls: sum(c["kept"][cls] for c in counts) for cls in CLASSES},
            "kept_total": kept_total,
            "dropped": class_total - kept_total,
            "perturbed": sum(c["perturbed"] for c in counts),
            "annotation_cost": (kept_total / class_total) if class_total else 0.0,
        }


def sparsify(in_dir: Path, out_dir: Path, config: SparsifyConfig = SparsifyConfig(), executor: ExecutorConfig = ExecutorConfig(),
             force: bool = False) -> dict:
    """Make the sparse split of ``in_dir`` in ``out_dir``; returns the summary (also summary.json).

    ``shards_reused`` counts shards kept from an earlier run of the same input content and settings."""
    config.validate()
    summary = run_step(SparsifyStep(Path(in_dir), Path(out_dir), config), executor, force=force)
    if summary.get("finalized"):
        summary["shards_skipped"] = summary["shards_reused"]
    return summary
