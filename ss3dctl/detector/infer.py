"""Batch inference: scenes shards -> aligned ``predictions`` shards, on the step engine.

:func:`ss3dctl.steps.predict.predict` (``predict(dataset, model, out, config)``) writes ``OUT/predictions/part-NNNNN.parquet`` (one per
scenes shard, same index) through :mod:`ss3dctl.engine.pipeline` (step ``predict``): shards are keyed by
the checkpoint's and the scenes' content, a rerun recomputes only what changed, a failed run
leaves nothing of its own; ``--workers``/``--executor ray`` run shards in parallel. With
``nonms_out`` one forward pass also gives the no-NMS predictions (``NONMS/predictions``).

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
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from ss3dctl.tables.dataset import read_scenes, scene_shards
from ss3dctl.detector.base import BaseDetector, Detections, config_to_dict, load_detector, model_id_of
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.geometry.augment import AugmentConfig, GlobalAugment
from ss3dctl.geometry.augment import scene_augment as geometry_scene_augment
from ss3dctl.engine.pipeline import PipelineStep, Task, cached, file_sha256
from ss3dctl.engine.shards import shard_name, verify_folder, write_parquet

__all__ = ["PredictConfig", "PredictStep", "scene_augment", "detections_table"]

STEP = "predict"


@dataclass(frozen=True)
class PredictConfig:
    score_thresh: float = 0.1
    nms: bool = True
    nms_iou: float | tuple[float, ...] = 0.1  # one value, or one per class (Car, Pedestrian, Cyclist)
    max_dets: int = 100  # per scene, with NMS
    # Per scene without NMS (highest scores first); None: no cap, every box above the threshold (tau_low).
    # A fixed cap binds on crowded scenes, and then the cap, not tau_low, decides what
    # break-background deletes.
    nonms_max_dets: int | None = None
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
        if self.batch_size < 1 or self.max_dets < 1 or (self.nonms_max_dets is not None and self.nonms_max_dets < 1):
            raise ConfigError("predict: batch_size, max_dets and nonms_max_dets must be >= 1")


def scene_augment(augment_seed: int, scene_id: str, config: AugmentConfig = AugmentConfig(), point_range=None) -> GlobalAugment:
    """The augmentation ``predict`` applies to ``scene_id`` for ``augment_seed`` (the same A that
    ``export kitti --augment-seed`` gives an external detector; no x-flip for a forward-only range)."""
    forward_only = point_range is not None and point_range[0] >= 0
    return geometry_scene_augment(augment_seed, scene_id, config, forward_only=forward_only)


def detections_table(scene_ids: Sequence[str], dets: Sequence[Detections], classes: Sequence[str], *, round_: int, pass_id: str,
                     frame: str, augments: Sequence[str | None], model_id: str) -> pa.Table:
    """Rows of the ``predictions`` table for detections of several scenes."""
    from ss3dctl.tables.predictions import predictions_to_table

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


def _detect_passes(detector: BaseDetector, clouds, passes, nms_iou, scene_ids) -> list[list[Detections]]:
    """Every pass's detections of ``clouds``; one forward pass where the detector offers it."""
    if hasattr(detector, "detect_passes"):
        return detector.detect_passes(clouds, passes, nms_iou, scene_ids=scene_ids)
    return [detector.detect(clouds, score_thresh=t, nms=n, nms_iou=nms_iou, max_dets=m, scene_ids=scene_ids) for t, n, m in passes]


def _load_for_predict(model_path: str, precision: str | None, device: str) -> BaseDetector:
    detector = load_detector(Path(model_path), precision=precision)
    detector.module.to(device)
    detector.device = device
    detector.module.eval()
    return detector


class PredictStep(PipelineStep):
    """``predict`` on the step engine: predictions shard ``i`` from scenes shard ``i``.

    With ``nonms_out`` the same forward pass also writes the no-NMS predictions (score threshold
    ``nonms_score_thresh``, pass ``nonms``) into a second folder, shard for shard."""

    name = STEP

    def __init__(self, detector: BaseDetector | None, model_path: Path | None, dataset: Path, out: Path, config: PredictConfig,
                 nonms_out: Path | None = None, nonms_score_thresh: float = 0.01, device: str = "cpu"):
        super().__init__([out] + ([nonms_out] if nonms_out is not None else []))
        self.detector, self.model_path, self.dataset, self.config = detector, model_path, Path(dataset), config
        self.nonms = nonms_out is not None
        self.nonms_score_thresh = float(nonms_score_thresh)
        self.device = device
        self.round = config.round
        if self.nonms and config.augment_seed is not None:
            raise ConfigError("predict: --no-nms-out serves the plain pass; it cannot go with --augment-seed")
        if self.nonms and not 0.0 <= self.nonms_score_thresh < 1.0:
            raise ConfigError(f"predict: --no-nms-score-thresh must be in [0, 1), got {self.nonms_score_thresh}")

    def __getstate__(self):
        state = dict(self.__dict__)
        if self.model_path is not None:
            state["detector"] = None  # workers load the checkpoint themselves (once each)
        return state

    def prepare(self) -> None:
        if not self.dataset.exists():
            raise InputError(f"{self.dataset}: no such dataset folder")
        self.inputs = [verify_folder(self.dataset)]
        self.shards = scene_shards(self.dataset)
        if self.model_path is not None:
            self.input_files = dict([file_sha256(self.model_path, "checkpoint")])
            self.model_id = model_id_of(Path(self.model_path))
        else:
            self.model_id = self.detector.model_id or f"{self.detector.name}:untracked"

    def settings(self) -> dict:
        return {"predict_config": config_to_dict(self.config), "model_id": self.model_id,
                "model": sorted(self.input_files.values()),
                "nonms": [self.nonms_score_thresh, self.config.nonms_max_dets] if self.nonms else None}

    def tasks(self) -> list[Task]:
        outs = (0, 1) if self.nonms else (0,)
        return [Task(i, tuple((o, f"predictions/{shard_name(i)}") for o in outs), inputs=(str(p),)) for i, p in enumerate(self.shards)]

    def _detector(self) -> BaseDetector:
        if self.detector is not None:
            return self.detector
        key = ("detector", self.input_files[str(Path(self.model_path).resolve())], self.config.precision, self.device)
        return cached(key, lambda: _load_for_predict(str(self.model_path), self.config.precision, self.device))

    def run_shard(self, task: Task) -> dict:
        detector, config = self._detector(), self.config
        detector.module.eval()
        self.ran_with = {"precision": getattr(detector, "precision", None), "device": str(getattr(detector, "device", self.device))}
        classes = tuple(getattr(detector.config, "classes", ()))
        if not classes:
            raise ConfigError(f"detector '{detector.name}' has no classes")
        shard = Path(task.inputs[0])
        scenes = read_scenes(shard)
        passes = [(config.score_thresh, config.nms, config.max_dets if config.nms else config.nonms_max_dets)]
        pass_ids = [config.pass_id]
        if self.nonms:
            passes.append((self.nonms_score_thresh, False, config.nonms_max_dets))
            pass_ids.append("nonms")
        tables: list[list[pa.Table]] = [[] for _ in passes]
        for start in range(0, len(scenes), config.batch_size):
            chunk = scenes[start : start + config.batch_size]
            ids = [s.scene_id for s in chunk]
            clouds, augs = [], []
            for s in chunk:
                pts = np.asarray(s.points, np.float32)
                if len(pts) == 0:
                    raise InputError(f"{shard}: scene '{s.scene_id}' is empty (no points)")
                aug = None
                if config.augment_seed is not None:
                    aug = scene_augment(config.augment_seed, s.scene_id, config.augment, detector.point_range)
                    pts = aug.apply_points(pts).astype(np.float32)
                clouds.append(pts)
                augs.append(aug)
            results = _detect_passes(detector, clouds, passes, config.nms_iou, [f"{shard}: scene '{sid}'" for sid in ids])
            for k, dets in enumerate(results):
                kw = dict(round_=config.round, pass_id=pass_ids[k], model_id=self.model_id)
                if config.augment_seed is None:
                    tables[k].append(detections_table(ids, dets, classes, frame="original", augments=[None] * len(ids), **kw))
                else:
                    aj = [json.dumps(a.to_dict(), sort_keys=True) for a in augs]
                    tables[k].append(detections_table(ids, dets, classes, frame="augmented", augments=aj, **kw))
                    back = [_invert(d, a) for d, a in zip(dets, augs)]
                    tables[k].append(detections_table(ids, back, classes, frame="original", augments=aj, **kw))
        detections = []
        for k, (o, rel) in enumerate(task.outputs):
            empty = detections_table([], [], classes, frame="original", augments=[], round_=config.round, pass_id=pass_ids[k], model_id=self.model_id)
            table = pa.concat_tables(tables[k]) if tables[k] else empty
            write_parquet(self.outs[o] / rel, table, "predictions", STEP, config.round)
            detections.append(sum(1 for f in table.column("frame").to_pylist() if f == "original"))
        return {"scenes": len(scenes), "detections": detections}

    def finalize(self, counts: list[dict]) -> list[dict]:
        config = self.config
        n_scenes = sum(c["scenes"] for c in counts)
        summaries = []
        for k, out in enumerate(self.outs):
            nonms = k == 1
            summaries.append({
                "step": STEP, "dataset": str(self.dataset), "out": str(out), "model_id": self.model_id,
                "pass_id": "nonms" if nonms else config.pass_id, "round": config.round,
                "augmented": config.augment_seed is not None, "nms": False if nonms else config.nms,
                "score_thresh": self.nonms_score_thresh if nonms else config.score_thresh, "device": self.device,
                "scenes": n_scenes, "detections": sum(c["detections"][k] for c in counts),
            })
        return summaries

    def manifest_extra(self) -> dict:
        return {"predict": {"model_id": self.model_id, "predict_config": config_to_dict(self.config)}}

    def run_provenance(self) -> dict:
        return dict(getattr(self, "ran_with", {}))  # set by run_shard in this process
