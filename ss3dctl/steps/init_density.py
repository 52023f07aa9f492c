"""``init-density``: d0 per class (Eq. con:init), the start of mine's density curriculum.

A map over the dataset's scenes shards (points inside the pretrained detector's boxes, summed per
class in each shard, on any executor) and a reduce to the mean per class, written to one JSON file.
A class the detector never predicted above ``min_score`` falls back to the mean point count of its
annotated boxes (the sparse annotations), and one with neither starts at d_min; no d0 is below its
class's d_min (:func:`ss3dctl.mining.curriculum.floor_d0`), so the curriculum starts at or above where it
ends and never rises. The file records the detector's own mean (``d0_detected``) and where each d0
came from (``d0_source``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ss3dctl.errors import ConfigError
from ss3dctl.mining.curriculum import DEFAULT_D_MIN
from ss3dctl.engine.executor import ExecutorConfig, execute
from ss3dctl.tables.common import CLASSES
from ss3dctl.tables.names import check_scenes_known

STEP = "init-density"
# The boxes d0 averages over: the pretrained detector's boxes scoring at least this. Eq. (con:init)
# averages over every box the detector outputs (0: all of the plain pass, already cut at predict's
# score threshold), which is what the loop's paper preset uses.
MIN_SCORE = 0.3


@dataclass(frozen=True)
class DensityTask:
    scenes: str  # one scenes shard
    predictions: str  # the predictions folder
    prediction_files: tuple[str, ...]  # the shards of it that can hold these scenes' rows
    min_score: float
    round: int | None


def shard_density(task: DensityTask) -> dict:
    """``{class: [points inside its boxes, boxes]}`` over one scenes shard (pure; writes nothing)."""
    from ss3dctl.geometry.inside import count_points_in_boxes
    from ss3dctl.tables.predictions import load_predictions
    from ss3dctl.tables.scenes import scenes_from_arrow
    from ss3dctl.engine.shards import read_shard

    preds = load_predictions(Path(task.predictions), frame="original", round_=task.round, min_score=task.min_score,
                             shards=[Path(p) for p in task.prediction_files])
    sums = {c: [0, 0] for c in CLASSES}
    for scene in scenes_from_arrow(read_shard(Path(task.scenes), "scenes")):
        p = preds.get(scene.scene_id)
        if p is None or len(p) == 0:
            continue
        counts = count_points_in_boxes(scene.points[:, :3], p.boxes)
        for label, n in zip(p.labels, counts):
            if label in sums:
                sums[label][0] += int(n)
                sums[label][1] += 1
    return sums


def init_density(dataset: Path, predictions: Path, out_path: Path, min_score: float = MIN_SCORE, round_: int | None = None,
                 executor: ExecutorConfig = ExecutorConfig(), d_min=DEFAULT_D_MIN) -> dict:
    """d0 per class: the mean points inside the pretrained detector's boxes (floored, see the module
    docstring); writes ``out_path``."""
    from ss3dctl.mining.curriculum import check_density_config, floor_d0
    from ss3dctl.engine.pipeline import aligned_shards
    from ss3dctl.tables.predictions import scan_predictions
    from ss3dctl.engine.shards import atomic_write_json, list_shards, read_table, verify_folder

    check_density_config(d_min, 1.0)
    if not 0.0 <= min_score <= 1.0:  # NaN fails here too
        raise ConfigError(f"--min-score must be in [0, 1], got {min_score}")
    d_min = {c: float(v) for c, v in dict(d_min).items()}
    dataset, predictions = Path(dataset), Path(predictions)
    verify_folder(dataset)
    verify_folder(predictions)
    pred_ids, _ = scan_predictions(predictions, frame="original", round_=round_, min_score=min_score)  # round/model checks before any work
    scene_files = list_shards(dataset, "scenes")
    known = read_table(dataset, "scenes", columns=["scene_id"]).column("scene_id").to_pylist()
    check_scenes_known(pred_ids, known, predictions, "holds predictions for", dataset)
    pred_files = aligned_shards(predictions, "predictions", scene_files)
    tasks = [DensityTask(str(s), str(predictions), tuple(map(str, p)), float(min_score), round_) for s, p in zip(scene_files, pred_files)]
    totals = {c: [0, 0] for c in CLASSES}
    for sums in execute(shard_density, tasks, ExecutorConfig(workers=executor.workers, kind=executor.kind,
                                                              ray_address=executor.ray_address), desc=STEP):
        for c in CLASSES:
            totals[c][0] += sums[c][0]
            totals[c][1] += sums[c][1]
    detected = {c: (totals[c][0] / totals[c][1]) if totals[c][1] else None for c in CLASSES}
    annotated = annotated_density(read_table(dataset, "boxes", columns=["label", "num_points"], required=False))
    d0, source = {}, {}
    for c in CLASSES:
        d0[c], source[c] = floor_d0(detected[c], annotated[c], d_min[c])
    result = {"step": STEP, "d0": d0, "d0_source": source, "d0_detected": detected, "d0_annotated": annotated, "d_min": d_min,
              "boxes": {c: totals[c][1] for c in CLASSES}, "min_score": min_score,
              "fallback_to_bank": [c for c in CLASSES if detected[c] is None], "predictions": str(predictions)}
    atomic_write_json(Path(out_path), result)
    return result


def annotated_density(boxes) -> dict[str, float | None]:
    """Mean points inside the annotated boxes of each class (boxes with points only; None: no such box)."""
    out = {c: None for c in CLASSES}
    if boxes is None or boxes.num_rows == 0:
        return out
    labels = np.asarray(boxes.column("label").to_pylist(), dtype=object)
    counts = boxes.column("num_points").to_numpy(zero_copy_only=False).astype(np.float64)
    for c in CLASSES:
        n = counts[(labels == c) & (counts > 0)]
        out[c] = float(n.mean()) if len(n) else None
    return out
