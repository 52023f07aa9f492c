"""``mine``: confident missing-annotated instance mining (SS3D++ Algorithm 2; rounds t > 1).

Candidates are the teacher's plain predictions on P_i (score >= ``min_score``, a class). The
per-class thresholds come from the histograms of *all* of the round's candidates; a candidate that
overlaps an annotated box or an instance the bank keeps (BEV IoU > ``overlap_iou``) is then not
new and is dropped. Three criteria, each switchable for ablations, select among them:

- DLF, dynamic loss-based filtering: the candidate's classification loss must be below lambda_u,
  set per class at the histogram breakpoint of the candidates' losses;
- DCS, dynamic consistency-guided suppression: the candidate mapped through the scene's global
  augmentation A, A(r), is paired with the best-overlapping same-class prediction on A(P_i), r~;
  the regression loss 1 - IoU3D(A(r), r~) must be below lambda_v, set per class the same way
  (``fuse_twin``: the candidate's box becomes the mean of r and A^-1(r~));
- DCF, density-aware curriculum filtering: the candidate must hold at least
  lambda_k(t) = max(d_min, d0 - (d0 - d_min) t / T_down) points, T_down = ``down_fraction`` (4/5)
  of the rounds, d_min per class; lambda_k never rises (ss3dctl.mining.curriculum.density_threshold).

Each adaptive threshold is capped by an absolute bound (``max_cls_loss``, ``max_reg_loss``): the
breakpoint follows the teacher's loss distribution, and a weak teacher's distribution is a broad
hump whose steepest fall can sit far to the right, admitting nearly every candidate. The caps keep
"confident" meaning confident: by default a mined box scores at least ~0.5 and pairs with its
augmented twin at IoU >= 0.5. A strong teacher's breakpoints lie below them, so they do not bind.

Selected instances join the bank with their points in the box frame, the round, the score and each
criterion's value. Before that the round's teacher re-checks every mined bank instance with the same
criteria (``revise``, :mod:`ss3dctl.mining.revision`); those it no longer supports are retired, so they
no longer block candidates (``retire_after`` > 1: only once that many rounds running have not
supported them; ``OUT/probation`` holds those still waiting). The bank is append-only: ``OUT/bank``
holds only this round's instances (shards aligned with the scenes), ``OUT/retired`` this round's
retirements, and ``OUT/bank/_base.json`` names the bank of round t-1 it grew from
(:func:`ss3dctl.tables.bank.resolve_bank` reads the chain).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from ss3dctl.errors import InputError, StepOrderError
from ss3dctl.tables.common import CLASSES, SOURCE_PSEUDO
from ss3dctl.tables.names import check_scenes_known
from ss3dctl.tables.bank import bank_to_table
from ss3dctl.steps.init_density import init_density  # noqa: F401  (its command's home; kept importable here)
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import CANDIDATES, CandidatePhase, PipelineStep, Stage, Task, aligned_shards, json_digest
from ss3dctl.engine.shards import shard_name
from ss3dctl.tables.common import boxes_from_table

from ss3dctl.mining.curriculum import DEFAULT_D_MIN, DOWN_FRACTION, check_density_config  # the DCF defaults live there
from ss3dctl.mining.guards import GuardConfig  # the clutter and weak-teacher guards
from ss3dctl.mining.revision import count_retired, merge_counts, overlaps_known  # the bank's self-correction
from ss3dctl.mining.twins import fuse_with_twins, paired_twins  # DCS's pairing with the augmented prediction


@dataclass(frozen=True)
class MineConfig:
    round: int
    total_rounds: int
    use_dlf: bool = True
    use_dcs: bool = True
    use_dcf: bool = True
    min_score: float = 0.1  # candidates below this score are not considered at all
    max_cls_loss: float = 0.6931471805599453  # lambda_u never above -ln(0.5): a mined box scores >= ~0.5
    max_reg_loss: float = 0.5  # lambda_v never above 0.5: paired IoU >= 0.5
    teacher_id: str | None = None  # model id the predictions must carry (None: plain and aug just agree)
    overlap_iou: float = 0.1  # BEV IoU above which a candidate is "already known"
    bins: int = 20
    d_min: tuple[tuple[str, float], ...] = DEFAULT_D_MIN
    down_fraction: float = DOWN_FRACTION  # T_down = down_fraction * total_rounds
    guards: GuardConfig = GuardConfig()  # clutter guard and weak-teacher guard (ss3dctl.mining.guards)
    revise: bool = True  # re-check every mined bank instance with this round's teacher, retire the unsupported (ss3dctl.mining.revision)
    revise_iou: float = 0.5  # 3D IoU at which a same-class candidate supports a bank instance
    retire_after: int = 1  # retire an instance once this many rounds running have not supported it (before: on probation)
    fuse_twin: bool = False  # a candidate's box is the mean of the plain box and its back-mapped augmented twin

    @property
    def keeps_probation(self) -> bool:
        """Whether this round reads and writes the ``probation`` table (revision on, ``retire_after`` > 1)."""
        return self.revise and self.retire_after > 1


@dataclass
class Candidates:
    scene_id: list = field(default_factory=list)
    label: list = field(default_factory=list)
    boxes: list = field(default_factory=list)
    score: list = field(default_factory=list)
    cls_loss: list = field(default_factory=list)
    consistency: list = field(default_factory=list)
    num_points: list = field(default_factory=list)
    points: list = field(default_factory=list)  # in the box frame


def read_d0(path: Path) -> dict[str, float]:
    path = Path(path)
    if not path.exists():
        raise StepOrderError(f"{path}: no initial density d0; run `ss3dctl init-density` after pretrain")
    from ss3dctl.mining.curriculum import d0_values
    from ss3dctl.run.layout import read_json

    d0 = d0_values(read_json(path), CLASSES)
    if d0 is None:
        raise InputError(f"{path}: not an init-density file (needs a finite d0 >= 0 for {', '.join(CLASSES)})")
    return d0


def shard_candidates(scenes, plain: dict, aug: dict, config: MineConfig) -> tuple[Candidates, dict]:
    """Every candidate of these scenes with its three criterion values (nothing selected yet; what
    overlaps the annotations or the bank is dropped after the bank's revision, in phase 2)."""
    from ss3dctl.geometry.boxes import points_to_box_frame
    from ss3dctl.geometry.inside import points_in_boxes

    cand = Candidates()
    dropped = {"below_min_score": 0, "not_a_class": 0}
    for scene in scenes:
        p = plain.get(scene.scene_id)
        if p is None or len(p) == 0:
            continue
        keep = p.scores >= config.min_score
        dropped["below_min_score"] += int((~keep).sum())
        is_class = np.array([lbl in CLASSES for lbl in p.labels], dtype=bool)
        dropped["not_a_class"] += int((keep & ~is_class).sum())
        keep &= is_class
        rows = np.nonzero(keep)[0]
        if len(rows) == 0:
            continue
        boxes = p.boxes[rows]
        a = aug.get(scene.scene_id)
        consistency, twins = paired_twins(boxes, p.labels[rows], a.augment if a is not None else None, a)
        if config.fuse_twin:
            boxes = fuse_with_twins(boxes, twins).astype(p.boxes.dtype)
        owner = points_in_boxes(scene.points[:, :3], boxes)
        for j, r in enumerate(rows):
            local = points_to_box_frame(scene.points[owner == j], boxes[j]).astype(np.float32)
            cand.scene_id.append(scene.scene_id)
            cand.label.append(p.labels[r])
            cand.boxes.append(boxes[j])
            cand.score.append(float(p.scores[r]))
            cand.cls_loss.append(float(p.cls_loss[r]))
            cand.consistency.append(float(consistency[j]))
            cand.num_points.append(len(local))
            cand.points.append(local)
    return cand, dropped


def select(cand: Candidates, d0: dict[str, float], config: MineConfig) -> tuple[np.ndarray, dict]:
    """Boolean mask of selected candidates and the per-class thresholds/histograms behind it."""
    from ss3dctl.mining.curriculum import density_schedule, density_threshold, histogram_breakpoint

    labels = np.asarray(cand.label, dtype=object)
    loss = np.asarray(cand.cls_loss, np.float64)
    reg = 1.0 - np.asarray(cand.consistency, np.float64)
    density = np.asarray(cand.num_points, np.float64)
    selected = np.ones(len(labels), dtype=bool)
    d_min = dict(config.d_min)
    loss_hi = float(-np.log(max(config.min_score, 1e-6)))
    report = {}
    for c in CLASSES:
        m = labels == c
        entry = {"candidates": int(m.sum())}
        dlf = histogram_breakpoint(loss[m], bins=config.bins, value_range=(0.0, loss_hi))
        dcs = histogram_breakpoint(reg[m], bins=config.bins, value_range=(0.0, 1.0))
        lam_k = density_threshold(d0[c], d_min[c], config.round, config.total_rounds, config.down_fraction)
        lam_u = min(dlf.threshold, config.max_cls_loss)
        lam_v = min(dcs.threshold, config.max_reg_loss)
        pass_u = loss < lam_u
        pass_v = reg < lam_v
        pass_k = density >= lam_k
        entry["dlf"] = {"enabled": config.use_dlf, "lambda_u": lam_u, "breakpoint": dlf.threshold, "capped": bool(dlf.threshold > lam_u),
                        "passed": int((m & pass_u).sum()), "histogram": dlf.to_dict()}
        entry["dcs"] = {"enabled": config.use_dcs, "lambda_v": lam_v, "breakpoint": dcs.threshold, "capped": bool(dcs.threshold > lam_v),
                        "passed": int((m & pass_v).sum()), "histogram": dcs.to_dict()}
        entry["dcf"] = {"enabled": config.use_dcf, "lambda_k": lam_k, "d0": d0[c], "d_min": d_min[c], "passed": int((m & pass_k).sum()),
                        "down_fraction": config.down_fraction,
                        "schedule": density_schedule(d0[c], d_min[c], config.total_rounds, config.down_fraction)}
        mask = m.copy()
        if config.use_dlf:
            mask &= pass_u
        if config.use_dcs:
            mask &= pass_v
        if config.use_dcf:
            mask &= pass_k
        selected[m] = mask[m]
        entry["selected"] = int(mask.sum())
        report[c] = entry
    return selected, report


def suppress_overlaps(cand: Candidates, selected: np.ndarray, overlap_iou: float) -> np.ndarray:
    """Among selected candidates of one scene keep the higher-score one of any overlapping pair."""
    from ss3dctl.geometry.iou import bev_iou

    ids = np.asarray(cand.scene_id, dtype=object)
    scores = np.asarray(cand.score)
    out = selected.copy()
    for sid in set(ids[selected]):
        rows = np.nonzero(selected & (ids == sid))[0]
        rows = rows[np.argsort(-scores[rows], kind="stable")]
        boxes = np.stack([cand.boxes[i] for i in rows])
        iou = bev_iou(boxes, boxes)
        kept: list[int] = []
        for a in range(len(rows)):
            if any(iou[a, b] > overlap_iou for b in kept):
                out[rows[a]] = False
            else:
                kept.append(a)
    return out


def apply_thresholds(cand: Candidates, report: dict, config: MineConfig) -> np.ndarray:
    """The candidates passing every enabled criterion at the step-wide thresholds of ``report``."""
    labels = np.asarray(cand.label, dtype=object)
    loss = np.asarray(cand.cls_loss, np.float64)
    reg = 1.0 - np.asarray(cand.consistency, np.float64)
    density = np.asarray(cand.num_points, np.float64)
    selected = np.zeros(len(labels), dtype=bool)
    for c in CLASSES:
        mask = labels == c
        entry = report[c]
        if config.use_dlf:
            mask &= loss < entry["dlf"]["lambda_u"]
        if config.use_dcs:
            mask &= reg < entry["dcs"]["lambda_v"]
        if config.use_dcf:
            mask &= density >= entry["dcf"]["lambda_k"]
        selected |= mask
    return selected


def _candidates_table(cand: Candidates, round_: int):
    return bank_to_table([f"{sid}/c{j}" for j, sid in enumerate(cand.scene_id)], cand.scene_id, cand.label,
                         np.array(cand.boxes).reshape(-1, 7), SOURCE_PSEUDO, round_added=round_, score=cand.score,
                         num_points=cand.num_points, difficulty=-1, points=cand.points, cls_loss=cand.cls_loss,
                         consistency=cand.consistency)


def _candidates_of(table, with_points: bool = True) -> Candidates:
    from ss3dctl.tables.common import points_from_arrow

    cand = Candidates()
    cand.scene_id = table.column("scene_id").to_pylist()
    cand.label = table.column("label").to_pylist()
    cand.cls_loss = table.column("cls_loss").to_numpy(zero_copy_only=False).astype(np.float64).tolist()
    cand.consistency = table.column("consistency").to_numpy(zero_copy_only=False).astype(np.float64).tolist()
    cand.num_points = table.column("num_points").to_numpy().astype(np.int64).tolist()
    if with_points:
        cand.score = table.column("score").to_numpy(zero_copy_only=False).astype(np.float64).tolist()
        cand.boxes = list(boxes_from_table(table))
        cand.points = points_from_arrow(table.column("points"))
    return cand


# ---------------------------------------------------------------- the step: map -> reduce -> map


class MineStep(PipelineStep):
    """``mine`` on the step engine. Map: candidates of scenes shard ``i`` (``_candidates``); reduce:
    per-class histograms and thresholds over all candidates (``thresholds.json``); map: retire the
    mined instances of those scenes the teacher no longer supports (``retired`` shard ``i``), drop
    candidates overlapping what the bank keeps, select, suppress overlaps and write bank shard ``i``
    = the new instances only (the earlier ones stay in the base bank, ``bank/_base.json``). Every
    shard is keyed by all inputs (thresholds are step-wide)."""

    name = "mine"

    def __init__(self, dataset: Path, bank: Path, plain: Path, aug: Path, d0_path: Path, out_dir: Path, config: MineConfig):
        super().__init__([out_dir])
        self.dataset, self.bank, self.plain, self.aug, self.d0_path = map(Path, (dataset, bank, plain, aug, d0_path))
        self.config = config
        self.round = config.round
        self.report: dict | None = None

    def prepare(self) -> None:
        from ss3dctl.engine.pipeline import file_sha256
        from ss3dctl.tables.predictions import scan_predictions
        from ss3dctl.engine.shards import list_shards, verify_folder
        from ss3dctl.steps.break_background import scene_ids_by_shard
        from ss3dctl.mining.revision import read_probation
        from ss3dctl.tables.bank import resolve_bank

        config = self.config
        check_density_config(config.d_min, config.down_fraction)
        if config.round < 2:
            raise StepOrderError(f"mine runs from round 2 on (the paper mines nothing in round 1), got --round {config.round}")
        self.inputs = [verify_folder(p) for p in (self.dataset, self.bank, self.plain, self.aug)]
        self.scene_files = list_shards(self.dataset, "scenes")
        shard_ids = scene_ids_by_shard(self.scene_files)
        scene_ids = set().union(*map(set, shard_ids))
        # The resolved bank (base chain followed, retired instances out): the whole of it checked, its points never held.
        self.resolved = bank = resolve_bank(self.bank, self.scene_files, shard_ids)
        if bank.max_round >= config.round:
            raise StepOrderError(f"{self.bank}: bank already holds instances of round {bank.max_round}; "
                                 f"mine round {config.round} needs the bank of round {config.round - 1}")
        self.bank_before, self.extra_roots = bank.instances, bank.folders
        self.d0 = read_d0(self.d0_path)
        self.input_files = dict([file_sha256(self.d0_path, "initial density d0")])
        # Folder-wide prediction checks from the key columns; each shard reads (and validates) its own rows.
        plain_ids, plain_model = scan_predictions(self.plain, frame="original", round_=config.round, model_id=config.teacher_id)
        aug_ids, aug_model = scan_predictions(self.aug, frame="augmented", round_=config.round, model_id=config.teacher_id)
        if plain_model and aug_model and plain_model != aug_model:
            raise InputError(f"{self.aug}: predictions of model '{aug_model}', but {self.plain} holds model '{plain_model}': "
                             "both passes must come from the same teacher")
        for where, ids in ((self.plain, plain_ids), (self.aug, aug_ids)):
            check_scenes_known(ids, scene_ids, where, "holds predictions for", self.dataset)
        self.box_files = aligned_shards(self.dataset, "boxes", self.scene_files)
        self.plain_files = aligned_shards(self.plain, "predictions", self.scene_files)
        self.aug_files = aligned_shards(self.aug, "predictions", self.scene_files)
        self.bank_digest = bank.digest
        self.probation_before = read_probation(self.bank, bank) if config.keeps_probation else {}
        self.global_digest = json_digest([self.bank_digest, self.inputs[1].table_digest("probation"), self.inputs[2].table_digest("predictions"),
                                          self.inputs[3].table_digest("predictions"), self.inputs[0].table_digest("boxes"),
                                          self.inputs[0].table_digest("scenes"), sorted(self.input_files.values())])

    def settings(self) -> dict:
        from dataclasses import asdict

        return {**asdict(self.config), "inputs": self.global_digest}

    def tasks(self) -> list[Task]:
        tables = ("bank", "retired") + (("probation",) if self.config.keeps_probation else ())
        return [Task(i, tuple((0, f"{t}/{shard_name(i)}") for t in tables), inputs=(str(p),)) for i, p in enumerate(self.scene_files)]

    def candidate_tasks(self) -> list[Task]:
        return [Task(i, ((0, f"{CANDIDATES}/{shard_name(i)}"),), inputs=(str(p),)) for i, p in enumerate(self.scene_files)]

    def stages(self) -> list[Stage]:
        """Map the candidates, reduce them to the round's thresholds, map the selection (class docstring)."""
        def thresholds() -> None:
            self.report = self.thresholds()

        return [Stage(CandidatePhase(self), self.candidate_tasks, "mine candidates", reduce=thresholds),
                Stage(self, self.tasks, "mine select")]

    def resume(self) -> list[Task] | None:
        from ss3dctl.engine.pipeline import shard_record

        tasks, thresholds = self.tasks(), self.outs[0] / "thresholds.json"
        if thresholds.exists() and all(shard_record(self, t) is not None for t in tasks):
            self.report = json.loads(thresholds.read_text())["classes"]  # a complete earlier run: nothing to redo
            return tasks
        return None

    # phase 1 (the candidate phase runs this through pipeline.CandidatePhase)
    def run_candidates(self, task: Task) -> dict:
        from ss3dctl.mining.guards import annotated_boxes, shard_guard_data, write_guard_data
        from ss3dctl.tables.predictions import load_predictions
        from ss3dctl.tables.scenes import scenes_from_arrow
        from ss3dctl.engine.shards import read_shard, write_parquet

        i, config = task.index, self.config
        ids = read_shard(Path(task.inputs[0]), "scenes", columns=["scene_id"]).column("scene_id").to_pylist()
        wanted = set(ids)
        box_tables = [read_shard(p, "boxes") for p in self.box_files[i]]
        plain = load_predictions(self.plain, frame="original", round_=config.round, model_id=config.teacher_id, shards=self.plain_files[i])
        aug = load_predictions(self.aug, frame="augmented", round_=config.round, model_id=config.teacher_id, shards=self.aug_files[i])
        scenes = [s for s in scenes_from_arrow(read_shard(Path(task.inputs[0]), "scenes")) if plain.get(s.scene_id) is not None]
        # Every prediction is a candidate here, those overlapping an annotation or a bank instance
        # included: the thresholds come from the histograms of all of the round's candidates, and
        # the overlap rule is applied after the bank's revision (phase 2).
        cand, dropped = shard_candidates(scenes, plain, aug, config)
        guard_data = shard_guard_data(scenes, cand.scene_id, cand.boxes, cand.points, annotated_boxes(box_tables, wanted), plain, config.guards)
        write_guard_data((self.outs[0] / task.outputs[0][1]).with_suffix(".guard.npz"), guard_data)  # before the shard: it marks both done
        write_parquet(self.outs[0] / task.outputs[0][1], _candidates_table(cand, config.round), "bank", self.name, self.round)
        return {"candidates": len(cand.label), "dropped": dropped}

    def _previous_bank(self, index: int, scene_ids: set[str]):
        """The previous (resolved, active) bank's instances of these scenes, without their points, from
        the bank shards of scenes shard ``index`` only."""
        from ss3dctl.tables.bank import BANK

        return self.resolved.rows(index, scene_ids, columns=[c for c in BANK.names if c != "points"])

    # reduce
    def thresholds(self) -> dict:
        from ss3dctl.mining.guards import read_guard_data, round_guards
        from ss3dctl.engine.shards import atomic_write_json, read_shard

        files = sorted((self.outs[0] / CANDIDATES).glob("part-*.parquet"))
        tables = [read_shard(p, "bank", columns=["scene_id", "label", "cls_loss", "consistency", "num_points"]) for p in files]
        cand = _candidates_of(pa.concat_tables(tables), with_points=False) if tables else Candidates()
        _, report = select(cand, self.d0, self.config)
        loss_hi = float(-np.log(max(self.config.min_score, 1e-6)))  # lambda_u with DLF off: every candidate's loss passes
        lambda_u = {c: report[c]["dlf"]["lambda_u"] if self.config.use_dlf else loss_hi for c in CLASSES}
        guards = round_guards(cand.label, apply_thresholds(cand, report, self.config), lambda_u,
                              [read_guard_data(p.with_suffix(".guard.npz")) for p in files], report, self.config.guards)
        atomic_write_json(self.outs[0] / "thresholds.json", {"round": self.config.round, "classes": report, "guards": guards})
        from ss3dctl.viz.bev import mining_histograms_png

        mining_histograms_png(report, self.outs[0] / "histograms.png", CLASSES)
        return report

    # phase 2
    def run_shard(self, task: Task) -> dict:
        from ss3dctl.mining.guards import guard_counts, guard_keep, read_guard_data
        from ss3dctl.tables.common import conform
        from ss3dctl.engine.shards import read_shard, write_parquet

        config = self.config
        cand_path = self.outs[0] / CANDIDATES / shard_name(task.index)
        phase1 = json.loads(cand_path.with_suffix(".json").read_text())["counts"]
        cand = _candidates_of(read_shard(cand_path, "bank"))
        passed = apply_thresholds(cand, self.report, config)
        guard_data = read_guard_data(cand_path.with_suffix(".guard.npz"))
        keep, why = guard_keep(cand.label, guard_data["cand_features"], self.report, config.guards)
        stopped = passed & ~keep  # what the guards stop among what passed the three criteria
        passed &= keep
        scene_ids = set(read_shard(Path(task.inputs[0]), "scenes", columns=["scene_id"]).column("scene_id").to_pylist())
        previous = self._previous_bank(task.index, scene_ids)
        retire, retired, probation = self._revise(previous, cand, passed)
        # The overlap rule, against what stays known: the annotations and the bank instances kept.
        known = [read_shard(p, "boxes") for p in self.box_files[task.index]] + [previous.filter(pa.array(~retire))]
        new = ~overlaps_known(cand, known, config.overlap_iou)
        guarded = guard_counts(cand.label, why, stopped & new)  # counted among the new candidates only
        overlapping = int((~new).sum())
        passed &= new
        selected = suppress_overlaps(cand, passed, config.overlap_iou)
        rows = np.nonzero(selected)[0]
        per_scene: dict[str, int] = {}
        ids = []
        for i in rows:
            k = per_scene.get(cand.scene_id[i], 0)
            per_scene[cand.scene_id[i]] = k + 1
            ids.append(f"{cand.scene_id[i]}/p{k}/r{config.round}")
        new_table = bank_to_table(
            ids, [cand.scene_id[i] for i in rows], [cand.label[i] for i in rows],
            np.array([cand.boxes[i] for i in rows]).reshape(-1, 7), SOURCE_PSEUDO, round_added=config.round,
            score=[cand.score[i] for i in rows], num_points=[cand.num_points[i] for i in rows], difficulty=-1,
            points=[cand.points[i] for i in rows], cls_loss=[cand.cls_loss[i] for i in rows],
            consistency=[cand.consistency[i] for i in rows])
        # Append only: this round's shard holds its new instances; the earlier ones stay in the earlier
        # rounds' shards (bank/_base.json), and its retirements go to the retired table.
        write_parquet(self.outs[0] / task.outputs[0][1], conform(new_table, "bank"), "bank", self.name, self.round)
        write_parquet(self.outs[0] / task.outputs[1][1], retired, "retired", self.name, self.round)
        if len(task.outputs) > 2:
            write_parquet(self.outs[0] / task.outputs[2][1], probation, "probation", self.name, self.round)
        labels = [cand.label[i] for i in rows]
        gone = retired.column("label").to_pylist()
        waiting = probation.column("label").to_pylist()
        return {**phase1, "dropped": {**phase1["dropped"], "overlaps_known": overlapping},
                "selected": {c: labels.count(c) for c in CLASSES}, "overlaps_selected": int(passed.sum() - selected.sum()), "guards": guarded,
                "retired": {c: gone.count(c) for c in CLASSES}, "retired_by_reason": count_retired(retired)["by_reason"],
                "on_probation": {c: waiting.count(c) for c in CLASSES},
                "bank_before": previous.num_rows, "bank_after": previous.num_rows - len(gone) + len(rows)}

    def _revise(self, previous, cand: Candidates, supported: np.ndarray):
        """Which of ``previous`` (the shard's active bank) this round retires, and their ``retired`` rows
        (none with ``revise`` off; a class the weak-teacher guard withholds is not revised)."""
        from ss3dctl.mining.revision import criterion_failures, revise_instances

        config = self.config
        skip = tuple(CLASSES) if not config.revise else tuple(
            c for c in CLASSES if not self.report.get(c, {}).get("teacher_guard", {}).get("mine", True))
        fails = criterion_failures(cand.label, cand.cls_loss, cand.consistency, cand.num_points, self.report, config)
        return revise_instances(previous, cand, supported, fails, config.round, config.revise_iou, skip_classes=skip,
                                probation_before=self.probation_before, retire_after=config.retire_after)

    def finalize(self, counts: list[dict]) -> dict:
        from ss3dctl.configs import config_to_dict
        from ss3dctl.mining.guards import guard_summary
        from ss3dctl.tables.bank import write_base

        write_base(self.outs[0], self.bank, self.resolved.digest)  # this bank = the bank it grew from + bank/ - retired/
        phase1 = counts  # each shard's counts carry its candidate phase's
        dropped = {key: sum(c["dropped"][key] for c in phase1) for key in ("below_min_score", "overlaps_known", "not_a_class")}
        dropped["overlaps_selected"] = sum(c["overlaps_selected"] for c in counts)
        report = self.report
        return {
            "step": "mine",
            "round": self.config.round,
            "output": str(self.outs[0]),
            "candidates": sum(c["candidates"] for c in phase1),
            "selected": {c: sum(n["selected"][c] for n in counts) for c in CLASSES},
            "revise": self.config.revise,
            "retired": {c: sum(n["retired"][c] for n in counts) for c in CLASSES},
            "retired_by_reason": merge_counts([n["retired_by_reason"] for n in counts]),
            "retire_after": self.config.retire_after,
            "on_probation": {c: sum(n["on_probation"][c] for n in counts) for c in CLASSES},
            "selected_total": sum(sum(c["selected"].values()) for c in counts),
            "dropped": dropped,
            "bank_before": self.bank_before,
            "bank_after": sum(c["bank_after"] for c in counts),
            "thresholds": {c: {"lambda_u": report[c]["dlf"]["lambda_u"], "lambda_v": report[c]["dcs"]["lambda_v"],
                               "lambda_k": report[c]["dcf"]["lambda_k"]} for c in CLASSES},
            "guards": guard_summary(report, [c["guards"] for c in counts]),  # ss3dctl.mining.guards
            "config": config_to_dict(self.config),  # what a replay of this round needs (bench/bench_guards.py)
        }


def mine(dataset: Path, bank: Path, plain_pred: Path, aug_pred: Path, d0_path: Path, out_dir: Path, config: MineConfig,
         executor: ExecutorConfig = ExecutorConfig(), force: bool = False) -> dict:
    """Algorithm 2: grow the bank of round t-1 into the bank of round t; returns the summary."""
    from ss3dctl.engine.pipeline import run_step

    return run_step(MineStep(dataset, bank, plain_pred, aug_pred, d0_path, out_dir, config), executor, force=force)
