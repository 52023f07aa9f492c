"""``curate``: the curated dataset of a run, the sparse split's own scenes with every box the loop found.

``curate RUN --out DIR [--round t] [--harvest-score S]`` writes a dataset in the usual layout:

- ``DIR/scenes``: a reference to the scenes of the run's sparse split (not copied);
- ``DIR/boxes``: per scene, every annotated box of the split (source ``annotated``: the sparse
  split's ``boxes``, with their KITTI fields), then every active instance the bank of round ``t``
  mined (source ``mined``: box in the scene's frame, score, ``round_added``, ``cls_loss`` and
  ``consistency`` as the bank recorded them), and with ``harvest_score`` the predictions of round
  ``t``'s teacher scoring at least S that overlap no box kept so far (source ``harvested``, highest
  score first, so harvested boxes do not overlap each other either). ``box_index`` numbers a
  scene's boxes in that order; mined and harvested boxes get the KITTI label fields computed from
  the scene's boxes (:func:`ss3dctl.kitti.fields.computed_fields`, as compose does);
- ``DIR/predictions`` (with ``harvest_score``): the teacher's predictions the harvest chose from,
  made by the predict step's own inference (pass ``harvest``, round t). The loop never holds them
  already: round t's own predictions come from round t-1's teacher, and its val predictions are of
  the validation scenes;
- ``summary.json``: boxes by source and class, and where the sparse split holds the hidden truth
  (``gt_boxes``: synthetic data, the benches) precision and recall per class, over all and per
  source (:func:`ss3dctl.run.bank_quality.accuracy_by_source`, the matcher of ``report``). The truth
  is read after the boxes are written, for that summary only.

The round t defaults to the run's last finished round (its ``eval.json`` written). Its bank is the
run layout's (:meth:`ss3dctl.run.layout.RunLayout.bank_dir`, its settings read from the run folder), read through
:func:`ss3dctl.tables.bank.resolve_bank`; it must belong to the run's sparse split (hold exactly its
annotations and only its scenes). On the step engine: one task per scenes shard of the split.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa

from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import PipelineStep, Task, aligned_shards, file_sha256, run_step
from ss3dctl.engine.shards import list_shards, read_shard, shard_name, table_dir, verify_folder, write_parquet, write_reference
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.tables.boxes import Boxes, boxes_from_arrow, boxes_to_table, concat_boxes, make_boxes
from ss3dctl.tables.common import (
    BOX_COLUMNS,
    CLASSES,
    CURATED_SOURCES,
    SOURCE_ANNOTATED,
    SOURCE_HARVESTED,
    SOURCE_MINED,
    SOURCE_PSEUDO,
    SOURCE_SPARSE,
)

STEP = "curate"
HARVEST_PASS = "harvest"


@dataclass(frozen=True)
class CurateConfig:
    round: int | None = None  # None: the run's last finished round
    harvest_score: float | None = None  # None: no harvest
    # A harvested prediction is kept only if its BEV IoU with every kept box of its scene is at most this.
    harvest_overlap_iou: float = 0.0
    # The teacher's harvest pass: predict's NMS, cap and batch size (its score threshold is harvest_score);
    # None: predict's defaults (a PredictConfig, not imported here: that would import torch).
    predict: object = None

    def validate(self) -> None:
        if self.round is not None and self.round < 1:
            raise ConfigError(f"--round must be >= 1 (round 0 has no bank), got {self.round}")
        if self.harvest_score is not None and not 0.0 <= self.harvest_score < 1.0:
            raise ConfigError(f"--harvest-score must be in [0, 1), got {self.harvest_score}")
        if not 0.0 <= self.harvest_overlap_iou < 1.0:
            raise ConfigError(f"harvest_overlap_iou must be in [0, 1), got {self.harvest_overlap_iou}")


# ---------------------------------------------------------------- what a run offers


@dataclass(frozen=True)
class RunRound:
    """The parts of a finished round that curate reads."""

    run: Path
    sparse: Path
    t: int
    folder: Path
    bank: Path
    teacher: Path


def finished_round(run: Path, t: int | None = None, teacher: bool = False) -> RunRound:
    """Round ``t`` of the run folder ``run`` (default: its last finished round), refused with one
    line naming the folder when the run has no sparse split or the round has not finished (no
    ``eval.json``, the loop's last file of a round; ``teacher``: or no teacher checkpoint)."""
    from ss3dctl.run.layout import RunLayout

    layout = RunLayout(run)
    if not layout.root.is_dir():
        raise InputError(f"{layout.root}: no such run folder")
    sparse = layout.sparse()
    if sparse is None:
        raise InputError(f"{layout.root}: no run.json naming the sparse split (not a loop run folder)")
    if t is None:
        done = [k for k, r in layout.rounds().items() if k >= 1 and r.eval_json.exists()]
        if not done:
            raise InputError(f"{layout.root}: no round has finished yet (round 1 on); run `make rounds` first")
        t = max(done)
    r = layout.round(t)
    bank = layout.bank_dir(t, sparse, mine=None, temporal=None)  # the settings read from the run folder
    missing = [p for p in (r.eval_json, *([r.teacher] if teacher else ())) if not p.exists()]
    if teacher and not r.teacher.exists() and (r.model / "external.json").exists():
        raise InputError(f"{r.folder}: --harvest-score runs the built-in detector's teacher.pt, and this round's model is an external "
                         "detector's (DETECTOR=external): curate without --harvest-score")
    if missing or bank is None:
        what = missing[0].relative_to(r.folder) if missing else "bank"
        raise InputError(f"{r.folder}: round {t} has not finished (no {what}); finish it (make round-{t}) or choose an earlier --round")
    return RunRound(layout.root, Path(sparse), t, r.folder, Path(bank), r.teacher)


def check_bank_belongs(bank: Path, sparse: Path, scene_ids: set) -> None:
    """Refuse a bank that is not the sparse split's, in one line naming it: it must hold only the
    split's scenes and exactly the split's annotations (a bank grows from the split's and never
    loses an annotation)."""
    from ss3dctl.tables.bank import resolve_bank

    def annotations(table: pa.Table) -> set:
        return {i for i, s in zip(table.column("instance_id").to_pylist(), table.column("source").to_pylist()) if s == SOURCE_SPARSE}

    held = resolve_bank(bank).table(columns=["instance_id", "scene_id", "source"])
    foreign = set(held.column("scene_id").to_pylist()) - scene_ids
    own = annotations(resolve_bank(sparse).table(columns=["instance_id", "source"]))
    if foreign or own != annotations(held):
        why = (f"it holds scene '{sorted(foreign)[0]}', which the split does not" if foreign else
               f"annotation '{sorted(annotations(held) ^ own)[0]}' is in one of them only")
        raise InputError(f"{bank}: its bank does not belong to the run's sparse split {sparse} ({why})")


# ---------------------------------------------------------------- one scene (pure)


def _kept_rows(bank_rows: pa.Table) -> pa.Table:
    """The bank rows curate takes as mined boxes: its pseudo instances (its annotation instances are
    the split's annotated boxes, taken from the split's ``boxes`` with their label fields)."""
    src = np.asarray(bank_rows.column("source").to_pylist(), dtype=object)
    return bank_rows.filter(pa.array(src == SOURCE_PSEUDO))


def mined_boxes(scene_id: str, rows: pa.Table) -> Boxes:
    """A scene's mined bank instances (``rows``: their bank rows) as boxes of source ``mined``."""
    from ss3dctl.tables.common import boxes_from_table

    def col(name, dtype, fill):
        return np.asarray(rows.column(name).fill_null(fill).to_numpy(zero_copy_only=False), dtype=dtype)

    return make_boxes(scene_id, rows.column("label").to_pylist(), boxes_from_table(rows), num_points=col("num_points", np.int32, 0),
                      source=SOURCE_MINED, score=col("score", np.float32, 0.0), instance_id=rows.column("instance_id").to_pylist(),
                      round_added=col("round_added", np.int32, -1), cls_loss=col("cls_loss", np.float32, np.nan),
                      consistency=col("consistency", np.float32, np.nan))


def harvest(kept: np.ndarray, pred_boxes: np.ndarray, pred_scores: np.ndarray, overlap_iou: float) -> np.ndarray:
    """Indices of the predictions (``(M, 7)`` boxes, scores) a scene harvests, highest score first:
    those whose BEV IoU with every kept box (``(N, 7)``) and every prediction harvested before them
    is at most ``overlap_iou``."""
    from ss3dctl.geometry.iou import bev_iou

    order = np.argsort(-np.asarray(pred_scores, np.float64), kind="stable")
    taken: list[int] = []
    boxes = list(np.asarray(kept, np.float64).reshape(-1, 7))
    for i in order:
        box = np.asarray(pred_boxes[i], np.float64)[None]
        if boxes and bev_iou(box, np.stack(boxes))[0].max() > overlap_iou:
            continue
        taken.append(int(i))
        boxes.append(box[0])
    return np.asarray(taken, dtype=np.int64)


def curated_scene(scene_id: str, calib, annotated: Boxes, mined: Boxes, harvested: Boxes) -> Boxes:
    """A scene's curated boxes: annotated (their own label fields), mined and harvested (label fields
    computed from every box of the scene), numbered in that order."""
    from ss3dctl.kitti.fields import computed_fields

    annotated = annotated.take(np.argsort(annotated.box_index, kind="stable"))
    annotated.source = np.full(len(annotated), SOURCE_ANNOTATED, dtype=object)
    annotated.round_added = np.zeros(len(annotated), np.int32)
    found = concat_boxes([mined, harvested])
    if len(found):
        everything = np.concatenate([annotated.boxes, found.boxes]) if len(annotated) else found.boxes
        labels = np.concatenate([annotated.label, found.label]) if len(annotated) else found.label
        fields = computed_fields(labels, everything, calib).rows(slice(len(annotated), None))
        found.difficulty = fields["difficulty"].astype(np.int8)
        found.truncation = fields["truncation"].astype(np.float32)
        found.occlusion = fields["occlusion"].astype(np.int8)
        found.bbox_2d = fields["bbox_2d"].astype(np.float32)
    out = concat_boxes([annotated, found])
    out.scene_id = np.full(len(out), scene_id, dtype=object)
    out.box_index = np.arange(len(out), dtype=np.int32)
    return out


def _count(boxes: Boxes) -> dict:
    return {s: {c: int(((boxes.source == s) & (boxes.label == c)).sum()) for c in CLASSES} for s in CURATED_SOURCES}


# ---------------------------------------------------------------- the step


class CurateStep(PipelineStep):
    """``curate`` on the step engine: boxes shard ``i`` (and with a harvest, predictions shard ``i``)
    from scenes shard ``i`` of the run's sparse split, its boxes and the round's bank."""

    name = STEP

    def __init__(self, run: Path, out: Path, config: CurateConfig, device: str = "cpu"):
        super().__init__([out])
        self.run, self.config, self.device = Path(run), config, device

    def prepare(self) -> None:
        from ss3dctl.detector.infer import PredictConfig, PredictStep
        from ss3dctl.steps.break_background import scene_ids_by_shard
        from ss3dctl.tables.bank import resolve_bank

        self.source = src = finished_round(self.run, self.config.round, teacher=self.config.harvest_score is not None)
        self.round = src.t
        self.inputs = [verify_folder(src.sparse)]
        self.scene_files = list_shards(src.sparse, "scenes")
        self.box_files = aligned_shards(src.sparse, "boxes", self.scene_files)
        self.shard_ids = scene_ids_by_shard(self.scene_files)
        check_bank_belongs(src.bank, src.sparse, set().union(*map(set, self.shard_ids)))
        self.resolved = resolve_bank(src.bank, self.scene_files, self.shard_ids)
        self.extra_roots = [*self.resolved.folders, src.folder]
        self.predictor = None
        if self.config.harvest_score is not None:
            self.input_files = dict([file_sha256(src.teacher, "checkpoint")])
            predict = replace(self.config.predict or PredictConfig(), score_thresh=self.config.harvest_score, round=src.t, pass_id=HARVEST_PASS, augment_seed=None)
            self.predictor = PredictStep(None, src.teacher, src.sparse, self.outs[0], predict, device=self.device)
            self.predictor.prepare()

    def settings(self) -> dict:
        c = self.config
        harvest = None if self.predictor is None else {"score": c.harvest_score, "overlap_iou": c.harvest_overlap_iou,
                                                       "predict": self.predictor.settings()}  # its config and the teacher's sha256
        return {"round": self.round, "bank": self.resolved.digest, "harvest": harvest}

    def tasks(self) -> list[Task]:
        tasks = []
        for i, scenes in enumerate(self.scene_files):
            outputs = ((0, f"boxes/{shard_name(i)}"),) + (((0, f"predictions/{shard_name(i)}"),) if self.predictor else ())
            tasks.append(Task(i, outputs, inputs=(str(scenes), *map(str, self.box_files[i])), params={"scenes": self.shard_ids[i]}))
        return tasks

    def run_shard(self, task: Task) -> dict:
        from ss3dctl.geometry.inside import count_points_in_boxes
        from ss3dctl.tables.bank import BANK
        from ss3dctl.tables.scenes import scenes_from_arrow

        ids = self.shard_ids[task.index]
        harvesting = self.predictor is not None
        scene_table = read_shard(Path(task.inputs[0]), "scenes", columns=None if harvesting else ["scene_id", "calib"])
        calib = {sid: json.loads(text) if text else None
                 for sid, text in zip(scene_table.column("scene_id").to_pylist(), scene_table.column("calib").to_pylist())}
        annotated = boxes_from_arrow(pa.concat_tables([read_shard(Path(p), "boxes") for p in task.inputs[1:]]))
        bank = _kept_rows(self.resolved.rows(task.index, ids, columns=[c for c in BANK.names if c != "points"]))
        bank_of = _group(bank.column("scene_id").to_pylist())
        preds, points = {}, {}
        if harvesting:
            from ss3dctl.tables.predictions import load_predictions

            self.predictor.run_shard(Task(task.index, (task.outputs[1],), inputs=(task.inputs[0],)))  # predict's own inference
            preds = load_predictions(self.outs[0], frame="original", round_=self.round, shards=[self.outs[0] / task.outputs[1][1]])
            points = {s.scene_id: s.points for s in scenes_from_arrow(scene_table)}
        parts, overlapping, candidates = [], 0, 0
        for sid in ids:
            own = annotated.take(np.flatnonzero(annotated.scene_id == sid))
            mined = mined_boxes(sid, bank.take(pa.array(bank_of.get(sid, []), pa.int64())))
            found = Boxes.empty()
            p = preds.get(sid)
            if p is not None:
                wanted = np.isin(np.asarray(p.labels, object), list(CLASSES))
                candidates += int(wanted.sum())
                rows = np.flatnonzero(wanted)
                take = rows[harvest(np.concatenate([own.boxes, mined.boxes]), p.boxes[rows], p.scores[rows], self.config.harvest_overlap_iou)]
                overlapping += len(rows) - len(take)
                boxes = np.asarray(p.boxes[take], np.float64).reshape(-1, 7)
                found = make_boxes(sid, np.asarray(p.labels, object)[take], boxes, source=SOURCE_HARVESTED, score=p.scores[take],
                                   num_points=count_points_in_boxes(points[sid][:, :3], boxes) if len(take) else 0,
                                   round_added=self.round, cls_loss=p.cls_loss[take], consistency=np.full(len(take), np.nan))
            parts.append(curated_scene(sid, calib[sid], own, mined, found))
        boxes = concat_boxes(parts)
        write_parquet(self.outs[0] / task.outputs[0][1], boxes_to_table(boxes), "boxes", STEP, self.round)
        return {"scenes": len(ids), "boxes": _count(boxes),
                "harvest": {"predictions": candidates, "overlaps_kept": overlapping, "harvested": candidates - overlapping}}

    def finalize(self, counts: list[dict]) -> dict:
        src, out = self.source, self.outs[0]
        write_reference(out, "scenes", table_dir(src.sparse, "scenes").parent)  # the split's scenes, where they are held
        boxes = {s: {c: sum(k["boxes"][s][c] for k in counts) for c in CLASSES} for s in CURATED_SOURCES}
        summary = {"step": STEP, "run": str(src.run), "round": src.t, "sparse": str(src.sparse), "bank": str(src.bank),
                   "output": str(out), "scenes": sum(k["scenes"] for k in counts),
                   "boxes": {**boxes, "all": {c: sum(boxes[s][c] for s in CURATED_SOURCES) for c in CLASSES}},
                   "boxes_total": sum(sum(v.values()) for v in boxes.values()),
                   "harvest_score": self.config.harvest_score, "teacher": str(src.teacher) if self.predictor else None}
        if self.predictor is not None:
            summary["harvest"] = {k: sum(c["harvest"][k] for c in counts) for k in ("predictions", "overlaps_kept", "harvested")}
        truth = curated_truth(out, src.sparse)
        if truth is not None:
            summary["truth"] = truth
        return summary


def _group(values) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for i, v in enumerate(values):
        out.setdefault(v, []).append(i)
    return out


def bank_as_curated(bank: pa.Table) -> pa.Table:
    """The boxes ``curate`` makes of a bank without a harvest, as scene, label, box and source columns:
    its annotation instances are the split's annotated boxes, its pseudo instances the mined ones
    (report's curated figures of every round)."""
    named = {SOURCE_SPARSE: SOURCE_ANNOTATED, SOURCE_PSEUDO: SOURCE_MINED}
    table = bank.select(["scene_id", "label", *BOX_COLUMNS])
    return table.append_column("source", pa.array([named[s] for s in bank.column("source").to_pylist()], pa.string()))


def curated_truth(curated: Path, sparse: Path) -> dict | None:
    """Evaluation only: precision and recall per class of the curated boxes (of ``curated``'s shards),
    over all and per source, against the sparse split's hidden truth; None where it has none."""
    from ss3dctl.engine.shards import has_table, read_table
    from ss3dctl.run.bank_quality import accuracy_by_source

    if not has_table(sparse, "gt_boxes"):
        return None
    gt = boxes_from_arrow(read_table(sparse, "gt_boxes"))
    table = read_table(curated, "boxes", columns=["scene_id", "label", "source", *BOX_COLUMNS])
    return accuracy_by_source(table, gt, CURATED_SOURCES)


def curate(run: Path, out: Path, config: CurateConfig = CurateConfig(), executor: ExecutorConfig = ExecutorConfig(), force: bool = False,
           device: str = "auto") -> dict:
    """The curated dataset of the run folder ``run`` in ``out``; returns the summary (also summary.json)."""
    config.validate()
    if config.harvest_score is not None:
        from ss3dctl.detector.base import resolve_device

        device = resolve_device(device)
    return run_step(CurateStep(Path(run), Path(out), config, device), executor, force=force)


def format_curated(summary: dict) -> str:
    """What ``curate`` prints: boxes by source and class, and the truth's precision / recall if measured."""
    short = {"Car": "Car", "Pedestrian": "Ped", "Cyclist": "Cyc"}
    rows = (*(s for s in CURATED_SOURCES if s != SOURCE_HARVESTED or summary["harvest_score"] is not None), "all")
    lines = [f"curated {summary['scenes']} scenes of {summary['sparse']} (round {summary['round']}'s bank) into {summary['output']}: "
             f"{summary['boxes_total']} boxes", "  boxes      | " + " ".join(f"{short[c]:>5}" for c in CLASSES)]
    lines += [f"  {s:10s} | " + " ".join(f"{summary['boxes'][s][c]:5d}" for c in CLASSES) for s in rows]
    truth = summary.get("truth")
    if truth:
        def cell(acc):
            pct = lambda v: "  -  " if v is None else f"{100 * v:5.1f}"  # noqa: E731
            return f"{pct(acc['precision'])}/{pct(acc['recall'])}"

        lines.append("  against the hidden truth (gt_boxes), precision / recall %: " + "   ".join(short[c] for c in CLASSES))
        for s in rows:
            acc = truth["all"] if s == "all" else truth["by_source"][s]
            lines.append(f"  {s:10s} | " + "  ".join(cell(acc[c]) for c in CLASSES))
    return "\n".join(lines)
