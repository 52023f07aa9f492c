"""Batch inference: scenes shards -> aligned ``predictions`` shards.

``predict(dataset, model, out, config)`` writes ``OUT/predictions/part-NNNNN.parquet`` (one per
scenes shard, same index) through :class:`ss3dctl.shards.StepOutput` (step ``predict``): a failed
run leaves nothing of its own, a rerun skips complete shards, ``manifest.json`` and
``summary.json`` are written at the end.

With ``augment_seed`` every scene gets its own global augmentation
``A = ss3dctl.geometry.augment.scene_augment(augment_seed, scene_id)`` applied to
its points; the detections on ``A(P)`` are stored twice: ``frame="augmented"`` (boxes as detected,
i.e. ``r~``) and ``frame="original"`` (mapped back with ``A.invert_boxes``), each row carrying the
JSON of ``A`` in ``augment``. For a detector whose range only looks forward (x_min >= 0) the flip of
x (``flip_y``) is not drawn: the scene would leave the range; the stored JSON is the augmentation
actually applied.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from ss3dctl.dataset import read_scenes, scene_shards
from ss3dctl.detector.base import BaseDetector, Detections, config_to_dict, load_detector
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.geometry.augment import AugmentConfig, GlobalAugment
from ss3dctl.geometry.augment import scene_augment as geometry_scene_augment
from ss3dctl.progress import progress
from ss3dctl.shards import StepOutput

__all__ = ["PredictConfig", "predict", "predict_with", "scene_augment", "detections_table"]

STEP = "predict"


@dataclass(frozen=True)
class PredictConfig:
    score_thresh: float = 0.1
    nms: bool = True
    nms_iou: float | tuple[float, ...] = 0.1  # one value, or one per class (Car, Pedestrian, Cyclist)
    max_dets: int = 100  # per scene, with NMS
    nonms_max_dets: int = 500  # per scene, without NMS (highest scores first)
    augment_seed: int | None = None
    augment: AugmentConfig = AugmentConfig()
    batch_size: int = 4
    round: int = 0
    pass_id: str = "plain"
    precision: str | None = None  # override the checkpoint's (auto | bf16 | fp32)

    def __post_init__(self):
        if isinstance(self.nms_iou, (list, tuple)):
            object.__setattr__(self, "nms_iou", tuple(float(v) for v in self.nms_iou))
        if not 0.0 <= self.score_thresh < 1.0:
            raise ConfigError(f"predict: score_thresh must be in [0, 1), got {self.score_thresh}")
        if self.batch_size < 1 or self.max_dets < 1 or self.nonms_max_dets < 1:
            raise ConfigError("predict: batch_size, max_dets and nonms_max_dets must be >= 1")


def scene_augment(augment_seed: int, scene_id: str, config: AugmentConfig = AugmentConfig(), point_range=None) -> GlobalAugment:
    """The augmentation ``predict`` applies to ``scene_id`` for ``augment_seed`` (the same A that
    ``export kitti --augment-seed`` gives an external detector; no x-flip for a forward-only range)."""
    forward_only = point_range is not None and point_range[0] >= 0
    return geometry_scene_augment(augment_seed, scene_id, config, forward_only=forward_only)


def detections_table(scene_ids: Sequence[str], dets: Sequence[Detections], classes: Sequence[str], *, round_: int, pass_id: str,
                     frame: str, augments: Sequence[str | None], model_id: str) -> pa.Table:
    """Rows of the ``predictions`` table for detections of several scenes."""
    from ss3dctl.predictions import predictions_to_table

    n = [len(d) for d in dets]
    total = int(sum(n))
    boxes = np.concatenate([d.boxes for d in dets]).reshape(-1, 7) if total else np.zeros((0, 7), np.float32)
    labels = np.concatenate([d.labels for d in dets]) if total else np.zeros(0, np.int64)
    probs = np.concatenate([d.class_probs for d in dets]).reshape(-1, len(classes)) if total else np.zeros((0, len(classes)), np.float32)
    scores = np.concatenate([d.scores for d in dets]) if total else np.zeros(0, np.float32)
    losses = np.concatenate([d.cls_loss for d in dets]) if total else np.zeros(0, np.float32)
    return predictions_to_table(
        [sid for sid, k in zip(scene_ids, n) for _ in range(k)], [classes[int(i)] for i in labels], boxes, scores,
        round_=round_, pass_id=pass_id, frame=frame, model_id=model_id,
        augment=[a for a, k in zip(augments, n) for _ in range(k)], cls_loss=losses, class_probs=probs, classes=tuple(classes))


def _invert(det: Detections, aug: GlobalAugment) -> Detections:
    return dataclasses.replace(det, boxes=aug.invert_boxes(det.boxes.astype(np.float64)).astype(np.float32))


def predict_with(detector: BaseDetector, dataset: Path, out: Path, config: PredictConfig = PredictConfig(),
                 model_path: Path | None = None) -> dict:
    """Run ``detector`` over every scene of ``dataset`` into ``OUT/predictions`` (see module doc)."""
    dataset, out = Path(dataset), Path(out)
    if not dataset.exists():
        raise InputError(f"{dataset}: no such dataset folder")
    shards = scene_shards(dataset)
    classes = tuple(getattr(detector.config, "classes", ()))
    if not classes:
        raise ConfigError(f"detector '{detector.name}' has no classes")
    model_id = detector.model_id or f"{detector.name}:untracked"
    settings = {
        "dataset": str(dataset.resolve()),
        "model": str(Path(model_path).resolve()) if model_path else None,
        "model_id": model_id,
        "predict_config": config_to_dict(config),
    }
    t0 = time.time()
    n_scenes = n_dets = written = skipped = 0
    with StepOutput(out, STEP, config.round, config=settings) as so:
        previous_summary = out / "summary.json"
        if so.finished and previous_summary.exists() and all(so.complete("predictions", i) for i in range(len(shards))):
            summary = json.loads(previous_summary.read_text())
            summary["skipped"] = True
            return summary
        detector.module.eval()
        for index, shard in enumerate(progress(shards, desc=f"predict {config.pass_id}", total=len(shards), unit="shard")):
            if so.complete("predictions", index):
                skipped += 1
                continue
            scenes = read_scenes(shard)
            tables = []
            for start in range(0, len(scenes), config.batch_size):
                chunk = scenes[start : start + config.batch_size]
                ids = [s.scene_id for s in chunk]
                clouds = []
                augs: list[GlobalAugment | None] = []
                for s in chunk:
                    pts = np.asarray(s.points, np.float32)
                    if len(pts) == 0:
                        raise InputError(f"{shard}: scene '{s.scene_id}' is empty (no points)")
                    if config.augment_seed is not None:
                        aug = scene_augment(config.augment_seed, s.scene_id, config.augment, detector.point_range)
                        pts = aug.apply_points(pts).astype(np.float32)
                    else:
                        aug = None
                    clouds.append(pts)
                    augs.append(aug)
                dets = detector.detect(
                    clouds,
                    score_thresh=config.score_thresh,
                    nms=config.nms,
                    nms_iou=config.nms_iou,
                    max_dets=config.max_dets if config.nms else config.nonms_max_dets,
                    scene_ids=[f"{shard}: scene '{sid}'" for sid in ids],
                )
                kw = dict(round_=config.round, pass_id=config.pass_id, model_id=model_id)
                if config.augment_seed is None:
                    tables.append(detections_table(ids, dets, classes, frame="original", augments=[None] * len(ids), **kw))
                else:
                    aj = [json.dumps(a.to_dict(), sort_keys=True) for a in augs]
                    tables.append(detections_table(ids, dets, classes, frame="augmented", augments=aj, **kw))
                    back = [_invert(d, a) for d, a in zip(dets, augs)]
                    tables.append(detections_table(ids, back, classes, frame="original", augments=aj, **kw))
                n_dets += sum(len(d) for d in dets)
            n_scenes += len(scenes)
            table = pa.concat_tables(tables) if tables else detections_table([], [], classes, frame="original", augments=[], **dict(round_=config.round, pass_id=config.pass_id, model_id=model_id))
            so.write("predictions", index, table)
            written += 1
        seconds = time.time() - t0
        summary = {
            "step": STEP,
            "dataset": str(dataset),
            "out": str(out),
            "model_id": model_id,
            "pass_id": config.pass_id,
            "round": config.round,
            "augmented": config.augment_seed is not None,
            "nms": config.nms,
            "scenes": n_scenes,
            "detections": n_dets,
            "shards_written": written,
            "shards_skipped": skipped,
            "seconds": seconds,
            "scenes_per_s": n_scenes / max(seconds, 1e-9),
            "skipped": False,
        }
        so.write_summary(summary)
        so.finish({"predict": settings})
    return summary


def predict(dataset: Path, model: Path, out: Path, config: PredictConfig = PredictConfig()) -> dict:
    """Load the checkpoint ``model`` and predict every scene of ``dataset`` into ``OUT/predictions``."""
    detector = load_detector(Path(model), precision=config.precision)
    return predict_with(detector, dataset, out, config, model_path=Path(model))
