"""``import-predictions kitti``: an external detector's KITTI result files as a ``predictions`` table.

On the step engine: one task per scenes shard of the dataset writes ``OUT/predictions/part-NNNNN.parquet``
(same index, so the shards align with the scenes as ``predict``'s do) from the result files of its
scenes. A shard's fingerprint covers the content of the scenes shard (each scene's calib), the
content of each of its result files and which scene each belongs to, and the settings (round,
model id, augment seed, x-flip); a rerun reuses only shards whose fingerprint matches. Scenes
without a result file get no rows. Results are read with the one KITTI parser
(:func:`ss3dctl.kitti.format.read_kitti_objects`), converted to LiDAR boxes with each
scene's calib (or :data:`ss3dctl.kitti.interop.DEFAULT_CALIB`), classes other than Car, Pedestrian and
Cyclist are dropped and counted. A result line is refused (one line naming the file and the line,
nothing written) when its score lies outside [0, 1] or its box, in the LiDAR frame, breaks the value
rules of the ``predictions`` table (coordinates within 1000 m, sizes > 0, ...), so every reader of the
output accepts it. A file with more than ``ImportConfig.max_per_scene`` detections is refused before it
is parsed (``--max-per-scene``): rather than silently keeping the top-scoring ones, which would change
what break-background deletes at a low threshold, the user raises the cap or filters the results
(a million lines would otherwise take over a gigabyte to parse). With ``augment_seed`` the
results are on A(P) (``export kitti --augment-seed``) and each box is stored twice: ``augmented``
as detected and ``original`` mapped back by A's inverse. ``min_score`` drops (and counts) boxes
scored below it, so a pass holds what its threshold says whatever the detector wrote; ``pass_id``
names the pass the rows belong to (default ``external``; the loop's external detector stores
``plain``, ``aug`` and ``nonms`` as ``predict`` does).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ss3dctl.errors import ConfigError, InputError
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.kitti.interop import DEFAULT_CALIB, read_id_map
from ss3dctl.engine.pipeline import PipelineStep, Task, run_step
from ss3dctl.engine.shards import list_shards, read_shard, sha256_file, shard_name, verify_folder, write_parquet
from ss3dctl.tables.common import CLASSES

STEP = "import-predictions"
PASS_ID = "external"


@dataclass(frozen=True)
class ImportConfig:
    """Settings of ``import-predictions`` beyond the run's identity (round, model, augmentation)."""

    # OpenPCDet's KITTI configs keep at most 500 boxes a frame after NMS (NMS_POST_MAXSIZE); our own
    # predict keeps 100. A file beyond that is a detector run without NMS or a broken export.
    max_per_scene: int = 500

    def validate(self) -> None:
        if int(self.max_per_scene) < 1:
            raise ConfigError(f"--max-per-scene must be >= 1, got {self.max_per_scene}")


class ImportPredictionsStep(PipelineStep):
    """Shard ``i``: the predictions of the scenes of scenes shard ``i`` (module docstring)."""

    name = STEP

    def __init__(self, result_dir: Path, dataset: Path, out_dir: Path, round_: int = 0, model_id: str | None = None,
                 augment_seed: int | None = None, id_map: Path | None = None, forward_only: bool = True,
                 config: ImportConfig = ImportConfig(), pass_id: str = PASS_ID, min_score: float = 0.0):
        super().__init__([out_dir])
        self.config = config
        self.result_dir, self.dataset, self.id_map = Path(result_dir), Path(dataset), id_map
        self.round, self.augment_seed, self.forward_only = int(round_), augment_seed, bool(forward_only)
        self.pass_id, self.min_score = str(pass_id), float(min_score)
        self.model_id = model_id or f"external:{self.result_dir.name}"

    def prepare(self) -> None:
        from ss3dctl.tables.common import check_unique_across

        if not self.result_dir.is_dir():
            raise InputError(f"{self.result_dir}: no such result folder")
        mapping = read_id_map(self.id_map)
        self.inputs = [verify_folder(self.dataset)]
        self.extra_roots = [self.result_dir]
        self.scene_files = list_shards(self.dataset, "scenes")
        ids = [read_shard(p, "scenes", columns=["scene_id"]) for p in self.scene_files]
        check_unique_across(zip(map(str, self.scene_files), ids), "scenes")
        self.ids_by_shard = [t.column("scene_id").to_pylist() for t in ids]
        known = {sid for shard in self.ids_by_shard for sid in shard}
        files = {p.stem: p for p in sorted(self.result_dir.glob("*.txt"))}
        scene_of = {k: mapping.get(k, k) for k in files}
        unknown = sorted(k for k, sid in scene_of.items() if sid not in known)
        if unknown:
            raise InputError(f"{files[unknown[0]]}: no scene '{scene_of[unknown[0]]}' in {self.dataset} "
                             "(pass --id-map ROOT/scene_ids.txt from export)")
        self.file_of = {}
        for k, sid in scene_of.items():
            if sid in self.file_of:
                raise InputError(f"{files[k]}: a second result file of scene '{sid}' (also {self.file_of[sid].name})")
            self.file_of[sid] = files[k]
        self.n_files = len(files)
        self.input_files = {str(p.resolve()): sha256_file(p) for p in files.values()}

    def settings(self) -> dict:
        return {"round": self.round, "model_id": self.model_id, "augment_seed": self.augment_seed, "forward_only": self.forward_only,
                "max_per_scene": int(self.config.max_per_scene), "pass_id": self.pass_id, "min_score": self.min_score}

    def tasks(self) -> list[Task]:
        out = []
        for i, (path, ids) in enumerate(zip(self.scene_files, self.ids_by_shard)):
            with_results = [sid for sid in ids if sid in self.file_of]
            results = [str(self.file_of[sid]) for sid in with_results]
            out.append(Task(i, ((0, f"predictions/{shard_name(i)}"),), inputs=(str(path), *results),
                            params={"scenes": with_results}, payload=list(zip(with_results, results))))
        return out

    def run_shard(self, task: Task) -> dict:
        from ss3dctl.kitti.format import Calib, camera_to_lidar_boxes, line_beyond, read_kitti_objects
        from ss3dctl.geometry.augment import scene_augment
        from ss3dctl.tables.predictions import predictions_to_table

        table = read_shard(Path(task.inputs[0]), "scenes", columns=["scene_id", "calib"])
        calib_of = dict(zip(table.column("scene_id").to_pylist(), table.column("calib").to_pylist()))
        rows = {k: [] for k in ("scene_id", "label", "boxes", "score", "frame", "augment")}
        counts = {"files": len(task.payload), "boxes": {c: 0 for c in CLASSES}, "dropped_other_classes": 0, "below_min_score": 0}
        for sid, result in task.payload:
            beyond = line_beyond(Path(result), self.config.max_per_scene)
            if beyond is not None:
                raise InputError(f"{result}:{beyond}: more than {self.config.max_per_scene} detections for scene '{sid}' "
                                 "(--max-per-scene); raise it, or keep each scene's top-scoring boxes before importing")
            objects = read_kitti_objects(Path(result), with_score=True)
            labels, cam, scores = objects.names, objects.boxes_cam, objects.scores.astype(np.float32)
            bad = ~((scores >= 0) & (scores <= 1))  # NaN too; every later reader refuses such scores
            if bad.any():
                raise InputError(f"{result}:{objects.lines[bad][0]}: score {scores[bad][0]:g} is not a probability in [0, 1] "
                                 "(apply a sigmoid to logits before importing)")
            keep = np.array([lbl in CLASSES for lbl in labels], dtype=bool)
            counts["dropped_other_classes"] += int((~keep).sum())
            low = keep & (scores < self.min_score)
            counts["below_min_score"] += int(low.sum())
            keep &= ~low
            labels = [lbl for lbl, k in zip(labels, keep) if k]
            cam, scores, lines = cam[keep], scores[keep], objects.lines[keep]
            calib = Calib.from_dict(json.loads(calib_of[sid]) if calib_of.get(sid) else DEFAULT_CALIB)
            boxes = camera_to_lidar_boxes(cam, calib) if len(cam) else np.zeros((0, 7))
            check_box_ranges(boxes, lines, result)
            for lbl in labels:
                counts["boxes"][lbl] += 1
            frames = [("original", boxes, None)]
            if self.augment_seed is not None:
                aug = scene_augment(self.augment_seed, sid, forward_only=self.forward_only)
                aug_json = json.dumps(aug.to_dict())
                frames = [("augmented", boxes, aug_json), ("original", aug.invert_boxes(boxes), aug_json)]
            for frame, b, aug_json in frames:
                rows["scene_id"] += [sid] * len(b)
                rows["label"] += labels
                rows["boxes"].append(b)
                rows["score"].append(scores)
                rows["frame"] += [frame] * len(b)
                rows["augment"] += [aug_json] * len(b)
        boxes = np.concatenate(rows["boxes"]) if rows["boxes"] else np.zeros((0, 7))
        scores = np.concatenate(rows["score"]) if rows["score"] else np.zeros(0, np.float32)
        out = predictions_to_table(rows["scene_id"], rows["label"], boxes, scores, round_=self.round, pass_id=self.pass_id,
                                   frame=rows["frame"], augment=rows["augment"], model_id=self.model_id)
        write_parquet(self.outs[0] / task.outputs[0][1], out, "predictions", STEP, self.round)
        return counts

    def finalize(self, counts: list[dict]) -> dict:
        return {"step": STEP, "results": str(self.result_dir), "dataset": str(self.dataset), "output": str(self.outs[0]),
                "files": sum(c["files"] for c in counts), "boxes": {cls: sum(c["boxes"][cls] for c in counts) for cls in CLASSES},
                "dropped_other_classes": sum(c["dropped_other_classes"] for c in counts),
                "below_min_score": sum(c["below_min_score"] for c in counts), "min_score": self.min_score, "round": self.round,
                "pass_id": self.pass_id, "model_id": self.model_id, "augmented": self.augment_seed is not None}

    def manifest_extra(self) -> dict:
        return {"predict": {"model_id": self.model_id, "pass_id": self.pass_id, "augment_seed": self.augment_seed}}


def check_box_ranges(boxes: np.ndarray, lines: np.ndarray, result) -> None:
    """Refuse (one InputError naming ``result`` and the line) a LiDAR box outside the value ranges of
    the predictions table (tables.predictions.RULES), the ones every reader of the output applies."""
    from ss3dctl.tables.common import BOX_COLUMNS, out_of_range
    from ss3dctl.tables.predictions import RULES

    for j, column in enumerate(BOX_COLUMNS):
        ok = RULES.ranges[column].holds(boxes[:, j])
        if not ok.all():
            row = int(np.argmin(ok))
            raise InputError(f"{result}:{lines[row]}: box {out_of_range(column, boxes[row, j], RULES.ranges[column])} "
                             "in the LiDAR frame (the predictions table's range)")


def import_kitti_predictions(result_dir: Path, dataset: Path, out_dir: Path, round_: int = 0, model_id: str | None = None,
                             augment_seed: int | None = None, id_map: Path | None = None, forward_only: bool = True,
                             executor: ExecutorConfig | None = None, force: bool = False, config: ImportConfig = ImportConfig(),
                             pass_id: str = PASS_ID, min_score: float = 0.0) -> dict:
    """KITTI result files -> ``OUT/predictions`` aligned with the dataset's scene shards; returns the summary."""
    config.validate()
    step = ImportPredictionsStep(result_dir, dataset, out_dir, round_=round_, model_id=model_id, augment_seed=augment_seed,
                                 id_map=id_map, forward_only=forward_only, config=config, pass_id=pass_id, min_score=min_score)
    return run_step(step, executor or ExecutorConfig(), force=force)
