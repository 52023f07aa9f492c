"""``review``: a queue of suspected label errors, ranked by the evidence for each.

On a labeled dataset the built-in detector runs over every scene (the ``predict`` step's own
per-shard inference, :class:`ss3dctl.detector.infer.PredictStep`), and :func:`review_scene` (a pure
function of one scene's labels and detections) lists two kinds of item, each with a rule score
(how strongly the detector disagrees):

- ``missing``: a detection with score >= ``min_missing_score`` whose BEV IoU with every label of the
  scene (any class; DontCare and ignored labels count) is below ``match_iou``: a suspected missing
  label. Rule score: the detection's score.
- a reviewed label (difficulty != -1, a detector class, centre inside the detector's range) that no
  detection supports. Detections are first matched one-to-one to labels of their class (3D IoU >=
  ``support_iou`` of the class, greedily by IoU; ignored labels take part so they absorb their
  detections). An unmatched label is then explained by an unmatched detection:
  - ``wrong_class``: one of another class overlaps it with 3D IoU >= that class's support IoU;
    rule score: that detection's score;
  - ``misplaced`` / ``mis_sized`` / ``misoriented``: the best unmatched detection of its class whose
    centre lies within ``neighbour_m`` (plus half the label's BEV diagonal) of the label's; the
    reason is the largest of centre shift / ``shift_tol_m``, worst log size ratio / ``size_tol``
    and heading error (mod pi) / ``heading_tol``; rule score: ``detection score * disagreement``
    with :func:`disagreement` the larger of ``1 - IoU3D / support_iou`` and ``1 - exp(-(shift / 0.5 m)^2)``;
  - ``unsupported``: no such detection; rule score: ``unsupported_weight * n / (n + points_half)``
    with ``n`` the label's points (a label over many points the detector calls nothing is suspect;
    an absent detection is weaker evidence than a confident one elsewhere, hence the weight < 1).
  A detection that explains a label this way is not listed again as ``missing``.

Ranking (``ranking``): ``evidence`` (the default) also runs the detector on every scene under its
own global augmentation A (``augment_seed``) and weighs the rule score by the points under the claim
and that pass's agreement (:mod:`ss3dctl.mining.evidence`); ``score`` ranks by the rule score alone.
Items under ``min_score`` of their reason's ceiling (:meth:`ReviewConfig.ceiling`) are not listed
(``not_listed`` counts them by reason).

With ``bank`` the reviewed labels are the instance bank's instances (every one, whatever its
difficulty) and no ``missing`` items are listed. All scores lie in [0, 1]; rank 1 is the most suspect
(ties by item id).

Outputs: ``OUT/review/part-00000.parquet`` (every listed item, ranked), ``OUT/index.html`` and
``OUT/items/<item_id>.png`` for the top ``top`` items (:mod:`ss3dctl.viz.review_page`), summary.json.
Two phases on the step engine (like ``mine``): per scenes shard, inference (both passes) and the
shard's items (``OUT/_candidates``, ranked within each scene; removed at the end); then one task
ranks them and draws the page.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from ss3dctl.errors import ConfigError, InputError
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import CANDIDATES, CandidatePhase, PipelineStep, Stage, Task, aligned_shards, cached, file_sha256
from ss3dctl.tables.common import BOX_COLUMNS, CLASSES
from ss3dctl.tables.names import check_scenes_known
from ss3dctl.tables.review import REVIEW_REASONS
from ss3dctl.engine.shards import list_shards, read_shard, read_table, shard_name, verify_folder, write_parquet
from ss3dctl.mining.evidence import weigh_items

STEP = "review"
RANKINGS = ("evidence", "score")
DEFAULT_MIN_SCORE = {"evidence": 0.6, "score": 0.0}
RANKED = f"review/{shard_name(0)}"
AUGMENTED = "augmented/predictions"  # under _candidates: the augmented pass's predictions
PAGE = "index.html"


@dataclass(frozen=True)
class ReviewConfig:
    support_iou: tuple = (("Car", 0.7), ("Pedestrian", 0.5), ("Cyclist", 0.5))  # 3D IoU a supporting detection needs
    match_iou: float = 0.1  # BEV IoU with any label that keeps a detection from being 'missing'
    min_missing_score: float = 0.3
    score_thresh: float = 0.1  # detections below are not read
    neighbour_m: float = 2.5  # how far (beyond half the label's diagonal) a displaced detection may lie
    shift_tol_m: float = 0.3
    shift_scale_m: float = 0.5  # centre shift at which a displaced detection's disagreement reaches 1 - 1/e
    size_tol: float = 0.15  # |log(label size / detection size)|
    heading_tol: float = 0.3  # rad, mod pi
    points_half: float = 30.0
    unsupported_weight: float = 0.5
    min_range_share: float = 0.25  # refuse a checkpoint whose range holds fewer of the reviewed labels
    top: int = 200  # items on the page (the table holds all)
    batch_size: int = 4
    # 'evidence': the rule's score times the points under the claim and the augmented pass's
    # agreement (ss3dctl.mining.evidence); 'score': the rule's score alone, no augmented pass
    ranking: str = "evidence"
    augment_seed: int = 0  # draws each scene's A for the augmented pass (evidence ranking)
    evidence_points_scale: float = 3.0  # points term 1 - exp(-n / scale): a handful of points is weak evidence
    twin_full_iou: float = 0.5  # twin IoU at which the augmented pass counts as finding the box again (mine's pairing IoU)
    twin_floor: float = 0.5  # the agreement term of a detection the augmented pass does not find again
    # Items scoring less than min_score times the most their reason can score (ceiling) are not
    # listed; None: DEFAULT_MIN_SCORE of the ranking
    min_score: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "support_iou", tuple((str(k), float(v)) for k, v in dict(self.support_iou).items()))
        for name in ("match_iou", "min_missing_score", "score_thresh", "unsupported_weight", "min_range_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"review: {name} must be in [0, 1], got {getattr(self, name)}")
        if any(not 0.0 < v <= 1.0 for _, v in self.support_iou):
            raise ConfigError("review: support_iou values must be in (0, 1]")
        if min(self.neighbour_m, self.shift_tol_m, self.shift_scale_m, self.size_tol, self.heading_tol, self.points_half) <= 0:
            raise ConfigError("review: neighbour_m, shift_tol_m, size_tol, heading_tol and points_half must be > 0")
        if self.top < 1 or self.batch_size < 1:
            raise ConfigError("review: top and batch_size must be >= 1")
        if self.ranking not in RANKINGS:
            raise ConfigError(f"review: ranking must be one of {', '.join(RANKINGS)}, got {self.ranking!r}")
        if self.evidence_points_scale <= 0 or not 0.0 <= self.twin_floor <= 1.0 or not 0.0 < self.twin_full_iou <= 1.0:
            raise ConfigError("review: evidence_points_scale must be > 0, twin_floor in [0, 1] and twin_full_iou in (0, 1]")
        if self.min_score is not None and not 0.0 <= self.min_score <= 1.0:
            raise ConfigError(f"review: min_score must be in [0, 1], got {self.min_score}")

    @property
    def augmented(self) -> bool:
        """Whether the detector also runs on the augmented scenes (the evidence ranking needs it)."""
        return self.ranking == "evidence"

    @property
    def listed_from(self) -> float:
        """The share of its reason's ceiling that an item's ranking score needs to be listed."""
        return self.min_score if self.min_score is not None else DEFAULT_MIN_SCORE[self.ranking]

    def ceiling(self, reason: str) -> float:
        """The most an item of ``reason`` can score: 1, but ``unsupported_weight`` for 'unsupported'."""
        return self.unsupported_weight if reason == "unsupported" else 1.0

    def support(self, label: str) -> float:
        return dict(self.support_iou).get(label, 0.7)


# ---------------------------------------------------------------- the ranking logic (pure)


@dataclass
class Labels:
    """One scene's labels: ``boxes (N, 7)`` (NaN for DontCare), ``label``, which are ``reviewed``,
    their ``num_points``, ``source`` and ``ref`` (box_index or bank instance_id, as text)."""

    boxes: np.ndarray
    label: np.ndarray
    reviewed: np.ndarray
    num_points: np.ndarray
    source: np.ndarray
    ref: np.ndarray


@dataclass
class Dets:
    boxes: np.ndarray
    label: np.ndarray
    score: np.ndarray


@dataclass
class Item:
    reason: str
    score: float
    label: str  # the item's class (the label's, or the detection's for 'missing')
    label_index: int | None = None  # row in Labels
    det_index: int | None = None  # row in Dets
    iou_3d: float | None = None
    iou_bev: float | None = None
    shift_m: float | None = None
    extra: dict = field(default_factory=dict)
    points: int = 0  # inside the item's box: the label's, or the detection's for 'missing'
    det_points: int | None = None  # inside the detection's box
    shared_points: int | None = None  # inside both (an item with a label and a detection)
    twin_iou: float | None = None  # the augmented pass's agreement (ss3dctl.mining.evidence.twin_ious)
    rule_score: float | None = None  # the rule's score, before the evidence weighs it (``score`` then ranks)


def _finite_rows(boxes: np.ndarray) -> np.ndarray:
    return np.isfinite(boxes).all(axis=1) & (boxes[:, 3:6] > 0).all(axis=1) if len(boxes) else np.zeros(0, bool)


def _heading_error(a: float, b: float) -> float:
    d = abs((a - b) % np.pi)
    return float(min(d, np.pi - d))


def _dominant_error(label_box: np.ndarray, det_box: np.ndarray, config: ReviewConfig) -> tuple[str, float]:
    shift = float(np.hypot(*(label_box[:2] - det_box[:2])))
    size = float(np.abs(np.log(label_box[3:6] / det_box[3:6])).max())
    heading = _heading_error(label_box[6], det_box[6])
    ratios = {"misplaced": shift / config.shift_tol_m, "mis_sized": size / config.size_tol, "misoriented": heading / config.heading_tol}
    return max(ratios, key=lambda k: (ratios[k], k == "misplaced")), shift


def disagreement(iou: float, support: float, shift_m: float, config: ReviewConfig) -> float:
    """How far a nearby detection is from supporting a label, in [0, 1]: the larger of how far its
    3D IoU falls short of the support threshold (``1 - iou / support``) and of its centre shift
    (``1 - exp(-(shift / shift_scale_m)^2)``: a metre off is a clear error even where a long box
    still overlaps well; detector jitter of a decimetre is not)."""
    return max(0.0, 1.0 - iou / support, 1.0 - float(np.exp(-((shift_m / config.shift_scale_m) ** 2))))


def review_scene(labels: Labels, dets: Dets, config: ReviewConfig, missing: bool = True) -> list[Item]:
    """The items of one scene (see the module doc for the rules and scores)."""
    from ss3dctl.geometry.iou import bev_iou, iou3d

    lb = np.asarray(labels.boxes, np.float64).reshape(-1, 7)
    db = np.asarray(dets.boxes, np.float64).reshape(-1, 7)
    usable = _finite_rows(lb)
    n, m = len(lb), len(db)
    i3 = np.zeros((n, m))
    ib = np.zeros((n, m))
    if usable.any() and m:
        i3[usable] = iou3d(lb[usable], db)
        ib[usable] = bev_iou(lb[usable], db)
    same = np.asarray(labels.label, object)[:, None] == np.asarray(dets.label, object)[None, :]
    thr = np.array([config.support(str(c)) for c in labels.label]).reshape(n, 1)
    # one-to-one support, greedily by 3D IoU
    matched_label, matched_det = np.zeros(n, bool), np.zeros(m, bool)
    pairs = np.argwhere(same & (i3 >= thr))
    for i, j in sorted(map(tuple, pairs), key=lambda p: (-i3[p], p)):
        if not matched_label[i] and not matched_det[j]:
            matched_label[i] = matched_det[j] = True
    items: list[Item] = []
    partners: set[int] = set()
    centre_d = np.hypot(lb[:, None, 0] - db[None, :, 0], lb[:, None, 1] - db[None, :, 1]) if n and m else np.zeros((n, m))
    for i in np.flatnonzero(np.asarray(labels.reviewed, bool) & usable & ~matched_label):
        cls = str(labels.label[i])
        free = ~matched_det
        det_thr = np.array([config.support(str(c)) for c in dets.label])
        other = np.flatnonzero(free & ~same[i] & (i3[i] >= det_thr)) if m else np.zeros(0, int)
        if len(other):
            j = int(other[np.argmax(dets.score[other])])
            partners.add(j)
            items.append(Item("wrong_class", float(dets.score[j]), cls, i, j, float(i3[i, j]), float(ib[i, j]), float(centre_d[i, j])))
            continue
        reach = config.neighbour_m + 0.5 * float(np.hypot(lb[i, 3], lb[i, 4]))
        near = np.flatnonzero(free & same[i] & (centre_d[i] <= reach)) if m else np.zeros(0, int)
        if len(near):
            j = int(min(near, key=lambda k: (-i3[i, k], centre_d[i, k], k)))
            partners.add(j)
            reason, shift = _dominant_error(lb[i], db[j], config)
            score = float(dets.score[j]) * disagreement(float(i3[i, j]), config.support(cls), shift, config)
            items.append(Item(reason, score, cls, i, j, float(i3[i, j]), float(ib[i, j]), shift))
            continue
        pts = float(labels.num_points[i])
        items.append(Item("unsupported", config.unsupported_weight * pts / (pts + config.points_half), cls, i))
    if missing and m:
        best = ib[usable].max(axis=0) if usable.any() else np.zeros(m)
        for j in np.flatnonzero((best < config.match_iou) & (np.asarray(dets.score) >= config.min_missing_score)):
            if int(j) not in partners:
                items.append(Item("missing", float(dets.score[j]), str(dets.label[j]), None, int(j), None, float(best[j])))
    return items


def safe_id(text: str) -> str:
    """``text`` as a file name: other characters become '_', plus a short hash when any changed."""
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", text)
    return safe if safe == text else f"{safe}~{hashlib.sha256(text.encode()).hexdigest()[:6]}"


def items_table(scene_id: str, items: list[Item], labels: Labels, dets: Dets, bank: bool) -> pa.Table:
    """Rows of the ``review`` table for one scene's items (rank: within the list, by score)."""
    rows = []
    for it in items:
        li, dj = it.label_index, it.det_index
        if li is not None:
            tag = ("B" if bank else "L") + str(labels.ref[li])
        else:
            tag = f"D{dj}"
        row = {"item_id": safe_id(f"{scene_id}-{tag}"), "scene_id": scene_id, "reason": it.reason, "score": it.score, "label": it.label,
               "source": None if li is None else str(labels.source[li]), "label_ref": None if li is None else str(labels.ref[li]),
               "label_points": None if li is None else int(labels.num_points[li]), "points": it.points, "det_points": it.det_points,
               "shared_points": it.shared_points, "twin_iou": it.twin_iou, "rule_score": it.score if it.rule_score is None else it.rule_score,
               "det_label": None if dj is None else str(dets.label[dj]), "det_score": None if dj is None else float(dets.score[dj]),
               "iou_3d": it.iou_3d, "iou_bev": it.iou_bev, "shift_m": it.shift_m}
        for k, c in enumerate(BOX_COLUMNS):
            row[f"label_{c}"] = None if li is None else float(labels.boxes[li][k])
            row[f"det_{c}"] = None if dj is None else float(dets.boxes[dj][k])
        rows.append(row)
    return rank_rows(rows)


def rank_rows(rows: list[dict]) -> pa.Table:
    from ss3dctl.tables.registry import TABLES

    rows = sorted(rows, key=lambda r: (-r["score"], r["item_id"]))
    for k, r in enumerate(rows):
        r["rank"] = k + 1
    return pa.Table.from_pylist(rows, schema=TABLES["review"]) if rows else TABLES["review"].empty_table()


# ---------------------------------------------------------------- the step


def _labels_of(table: pa.Table, bank: bool, classes: tuple[str, ...], point_range) -> dict[str, Labels]:
    """Labels by scene from a boxes or bank table (reviewed: see the module doc)."""
    from ss3dctl.tables.common import boxes_from_table

    if table.num_rows == 0:
        return {}
    sids = np.asarray(table.column("scene_id").to_pylist(), object)
    boxes = boxes_from_table(table).astype(np.float64)
    label = np.asarray(table.column("label").to_pylist(), object)
    diff = table.column("difficulty").to_numpy().astype(int)
    reviewed = np.isin(label, list(classes)) & (True if bank else diff != -1)
    reviewed &= in_range(boxes, point_range)
    ref = table.column("instance_id" if bank else "box_index").to_pylist()
    out = {}
    for sid in dict.fromkeys(sids):
        rows = np.flatnonzero(sids == sid)
        out[sid] = Labels(boxes[rows], label[rows], reviewed[rows], table.column("num_points").to_numpy()[rows],
                          np.asarray(table.column("source").to_pylist(), object)[rows], np.asarray([str(ref[r]) for r in rows], object))
    return out


def in_range(boxes: np.ndarray, point_range) -> np.ndarray:
    if point_range is None or len(boxes) == 0:
        return np.ones(len(boxes), bool)
    x0, y0, _, x1, y1, _ = point_range
    with np.errstate(invalid="ignore"):
        return (boxes[:, 0] >= x0) & (boxes[:, 0] < x1) & (boxes[:, 1] >= y0) & (boxes[:, 1] < y1)


class ReviewStep(PipelineStep):
    """Phase 2 (one task): rank every shard's items, write the table and the page."""

    name = STEP

    def __init__(self, dataset: Path, model: Path, out: Path, config: ReviewConfig, bank: Path | None = None, device: str = "cpu"):
        super().__init__([out])
        self.dataset, self.model, self.config, self.device = Path(dataset), Path(model), config, device
        self.bank = None if bank is None else Path(bank)
        self.round = 0

    def prepare(self) -> None:
        from ss3dctl.detector.base import load_detector
        from ss3dctl.detector.infer import PredictConfig, PredictStep

        if not self.dataset.exists():
            raise InputError(f"{self.dataset}: no such dataset folder")
        self.input_files = dict([file_sha256(self.model, "checkpoint")])
        detector = load_detector(self.model)  # one line naming the file if it is no checkpoint or its weights do not fit
        self.classes = tuple(detector.config.classes)
        self.point_range = detector.point_range
        self.inputs = [verify_folder(self.dataset)] + ([verify_folder(self.bank)] if self.bank else [])
        self.scene_files = list_shards(self.dataset, "scenes")
        scene_ids = set(read_table(self.dataset, "scenes", columns=["scene_id"]).column("scene_id").to_pylist())
        if self.bank:
            from ss3dctl.tables.bank import resolve_bank

            self.resolved = resolved = resolve_bank(self.bank)  # the active bank (base chain followed, retired instances out)
            self.extra_roots = resolved.folders
            table = resolved.table(columns=["scene_id", "label", "difficulty", *BOX_COLUMNS])
            check_scenes_known(table.column("scene_id").to_pylist(), scene_ids, self.bank, "bank holds instances of", self.dataset)
            self.label_files = None
            self.bank_digest = resolved.digest
        else:
            table = read_table(self.dataset, "boxes", columns=["scene_id", "label", "difficulty", *BOX_COLUMNS])
            self.label_files = aligned_shards(self.dataset, "boxes", self.scene_files)
            self.bank_digest = None
        self._check_fit(table)
        predict_config = PredictConfig(score_thresh=self.config.score_thresh, batch_size=self.config.batch_size, pass_id="review")
        self.predictor = PredictStep(None, self.model, self.dataset, self.outs[0], predict_config, device=self.device)
        self.predictor.prepare()
        self.aug_predictor = None
        if self.config.augmented:  # the second look at every scene, on A(P), that the evidence ranking pairs with
            aug_config = dataclasses.replace(predict_config, augment_seed=self.config.augment_seed, pass_id="review-aug")
            self.aug_predictor = PredictStep(None, self.model, self.dataset, self.outs[0], aug_config, device=self.device)
            self.aug_predictor.prepare()
        self.model_id = self.predictor.model_id

    def _check_fit(self, table: pa.Table) -> None:
        """Refuse a checkpoint whose classes or range do not fit the labels under review."""
        from ss3dctl.tables.common import boxes_from_table

        label = np.asarray(table.column("label").to_pylist(), object)
        wanted = np.isin(label, list(CLASSES)) & (True if self.bank else table.column("difficulty").to_numpy() != -1)
        unknown = sorted(set(label[wanted]) - set(self.classes))
        if unknown:
            raise InputError(f"{self.model}: the detector knows {', '.join(self.classes)}, not {unknown[0]}, a class of the labels under review")
        boxes = boxes_from_table(table)[wanted]
        inside = int(in_range(boxes, self.point_range).sum())
        if len(boxes) and inside < self.config.min_range_share * len(boxes):
            x0, y0, _, x1, y1, _ = self.point_range
            raise InputError(f"{self.model}: the detector's range (x {x0:g}..{x1:g}, y {y0:g}..{y1:g} m) holds only {inside} of the "
                             f"{len(boxes)} labels under review; it was trained for other data")

    def settings(self) -> dict:
        from ss3dctl.detector.base import config_to_dict

        return {"config": config_to_dict(self.config), "model": sorted(self.input_files.values()), "bank": self.bank_digest}

    def run_provenance(self) -> dict:
        return self.predictor.run_provenance()  # the network's precision and device (phase 1)

    def candidate_tasks(self) -> list[Task]:
        aug = lambda i: ((0, f"{CANDIDATES}/{AUGMENTED}/{shard_name(i)}"),) if self.config.augmented else ()  # noqa: E731
        return [Task(i, ((0, f"{CANDIDATES}/predictions/{shard_name(i)}"), (0, f"{CANDIDATES}/{shard_name(i)}"), *aug(i)),
                     inputs=(str(p), *(map(str, self.label_files[i]) if self.label_files else ())))
                for i, p in enumerate(self.scene_files)]

    # phase 1
    def run_candidates(self, task: Task) -> dict:
        from ss3dctl.tables.dataset import read_scenes
        from ss3dctl.tables.predictions import load_predictions

        shard = Path(task.inputs[0])
        sub = Task(task.index, (task.outputs[0],), inputs=(str(shard),))
        self.predictor.run_shard(sub)  # the predict step's own inference, into _candidates/predictions
        preds = load_predictions(self.outs[0], frame="original", shards=[self.outs[0] / task.outputs[0][1]])
        aug_preds = {}
        if self.aug_predictor is not None:
            self.aug_predictor.run_shard(Task(task.index, (task.outputs[2],), inputs=(str(shard),)))
            aug_preds = load_predictions(self.outs[0], frame="augmented", shards=[self.outs[0] / task.outputs[2][1]])
        points = {s.scene_id: s.points for s in read_scenes(shard)}
        ids = list(points)
        if self.bank:
            bank = cached(("review-bank", self.bank_digest), lambda: self.resolved.table(columns=[
                "instance_id", "scene_id", "label", *BOX_COLUMNS, "source", "num_points", "difficulty"]))
            mask = np.isin(np.asarray(bank.column("scene_id").to_pylist(), object), ids)
            table = bank.filter(pa.array(mask))
        else:
            table = pa.concat_tables([read_shard(Path(p), "boxes") for p in task.inputs[1:]])
        by_scene = _labels_of(table, self.bank is not None, self.classes, self.point_range)
        parts, counts = [], {"scenes": len(ids), "detections": 0, "labels_reviewed": 0, "labels_not_reviewed": 0, "not_listed": {}}
        for sid in ids:
            p = preds.get(sid)
            dets = Dets(np.zeros((0, 7)), np.zeros(0, object), np.zeros(0)) if p is None else Dets(p.boxes, p.labels, p.scores)
            labels = by_scene.get(sid) or Labels(np.zeros((0, 7)), *(np.zeros(0, t) for t in (object, bool, int, object, object)))
            items = review_scene(labels, dets, self.config, missing=self.bank is None)
            items, left = weigh_items(items, labels, dets, points[sid], aug_preds.get(sid), self.config)
            for it in left:
                counts["not_listed"][it.reason] = counts["not_listed"].get(it.reason, 0) + 1
            parts.append(items_table(sid, items, labels, dets, self.bank is not None))
            counts["detections"] += len(dets.score)
            counts["labels_reviewed"] += int(labels.reviewed.sum())
            counts["labels_not_reviewed"] += int((~labels.reviewed).sum())
        write_parquet(self.outs[0] / task.outputs[1][1], pa.concat_tables(parts) if parts else rank_rows([]), "review", STEP)
        return counts

    # phase 2
    def rank_task(self, keys: list[str]) -> Task:
        files = sorted((self.outs[0] / CANDIDATES).glob("part-*.parquet"))
        table = rank_rows(pa.concat_tables([read_shard(p, "review") for p in files]).to_pylist()) if files else rank_rows([])
        self.ranked = table
        top = table.slice(0, self.config.top)
        scenes = set(top.column("scene_id").to_pylist())
        shards = [p for p in self.scene_files if scenes & set(read_shard(p, "scenes", columns=["scene_id"]).column("scene_id").to_pylist())]
        outputs = ((0, RANKED), (0, PAGE), *((0, f"items/{i}.png") for i in top.column("item_id").to_pylist()))
        return Task(0, outputs, params=keys, payload=shards)  # keyed by phase 1's keys: the same inputs and settings

    def stages(self) -> list[Stage]:
        """Per scenes shard inference and items, then (in this process) one task ranks them all."""
        keys = self.rank_keys()
        return [Stage(CandidatePhase(self), self.candidate_tasks, "review: detect"),
                Stage(self, lambda: [self.rank_task(keys)], "review: rank", here=True)]

    def rank_keys(self) -> list[str]:
        phase = CandidatePhase(self)
        return [phase.fingerprint(t) for t in self.candidate_tasks()]  # the ranking depends on exactly what phase 1 depends on

    def resume(self) -> list[Task] | None:
        from ss3dctl.engine.pipeline import shard_record

        task = self.previous_task(self.rank_keys())
        return [task] if task is not None and shard_record(self, task) is not None else None

    def previous_task(self, keys: list[str]) -> Task | None:
        """The ranking task an earlier run recorded, if any (its outputs are read from its sidecar)."""
        try:
            files = json.loads((self.outs[0] / self.sidecar_dir / "part-00000.json").read_text())["files"]
        except (FileNotFoundError, ValueError, KeyError, OSError, TypeError):
            return None
        return Task(0, tuple((0, rel) for rel in sorted(files)), params=keys)

    def run_shard(self, task: Task) -> dict:
        from ss3dctl.viz.review_page import write_page

        table = self.ranked  # set by rank_task, in this process
        write_parquet(self.outs[0] / RANKED, table, "review", STEP)
        write_page(self.outs[0], table.slice(0, self.config.top), task.payload or [], total=table.num_rows)
        phase1 = [json.loads(p.read_text())["counts"] for p in sorted((self.outs[0] / CANDIDATES).glob("part-*.json"))]
        reasons = table.column("reason").to_pylist()
        not_listed = {r: sum(c["not_listed"].get(r, 0) for c in phase1) for r in REVIEW_REASONS}
        return {**{k: sum(c[k] for c in phase1) for k in ("scenes", "detections", "labels_reviewed", "labels_not_reviewed")},
                "items": table.num_rows, "by_reason": {r: reasons.count(r) for r in REVIEW_REASONS}, "shown": min(self.config.top, table.num_rows),
                "ranking": self.config.ranking, "min_score": self.config.listed_from, "not_listed": not_listed}

    def finalize(self, counts: list[dict]) -> dict:
        keep = {p.name for p in (self.outs[0] / "items").glob("*.png")}
        listed = set(json.loads((self.outs[0] / self.sidecar_dir / "part-00000.json").read_text())["files"])
        for name in keep:
            if f"items/{name}" not in listed:
                (self.outs[0] / "items" / name).unlink()  # an earlier run's top items
        return {"step": STEP, "dataset": str(self.dataset), "model_id": self.model_id, "bank": None if self.bank is None else str(self.bank),
                "out": str(self.outs[0]), "page": str(self.outs[0] / PAGE), **counts[0]}


def review(dataset: Path, model: Path, out: Path, config: ReviewConfig = ReviewConfig(), bank: Path | None = None, device: str = "auto",
           executor: ExecutorConfig = ExecutorConfig(), force: bool = False) -> dict:
    """Rank suspected label errors of ``dataset`` (or of ``bank``'s instances); returns the summary."""
    from ss3dctl.detector.base import resolve_device
    from ss3dctl.engine.pipeline import run_step

    return run_step(ReviewStep(dataset, model, out, config, bank, resolve_device(device)), executor, force=force)
