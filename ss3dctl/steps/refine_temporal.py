"""``refine-temporal``: pseudo-instance refinement with the sequence (SS3D++ appendix, Algorithm "refine").

Runs after mining (line 7 of Algorithm 1). For every sequence of the sparse dataset:

1. the bank's boxes of its frames go into the world frame with the scenes' ego poses;
2. they are linked into tracks across frames (:func:`ss3dctl.tracking.link_tracks`: per class,
   Hungarian assignment on BEV IoU >= 0.1 with a constant-velocity prediction);
3. within a track every pseudo instance takes the size (dx, dy, dz) of the track's annotated box
   (``sparse_annotation``; with several, the one with the most points), else of the track's most
   confident pseudo instance (highest score, then most points), and is moved to still cover its
   points (:func:`ss3dctl.tracking.fit_box`: by default the centre stays, the bottom stays on the
   ground, and the box then moves only as far as its points need). Annotated boxes are never changed.

Beyond the paper: ``motion="linear"`` (the default) also puts each pseudo instance's BEV centre on
the track's constant-velocity line (weighted least squares over the world centres, through the
annotation where there is one) and its heading on the track's axial mean (the annotation's), before
the same fit to its points (reason ``moved_to_track`` where only that changed); ``motion="none"`` is
the paper's algorithm. It is the default because a track without an annotation otherwise takes one
detection's size and pose, as wrong as the others; `make bench-temporal` compares the two
(bench/RESULTS.md).
``size_from="median"`` (off by default) gives a track without an annotation the score-weighted
median size of its pseudo instances (one detection's size error is not every frame's).

A changed instance's points are collected again from its scene inside the new box (so the bank
keeps its rule: an instance's points are the scene's points inside its box, in the box frame), and
its ``num_points`` recounted. Every other bank row is copied unchanged.

Output: ``OUT/bank`` (the refined bank: same schema and instances, shard ``i`` holding those of
``scenes`` shard ``i`` in their input order), ``OUT/refinement`` (one row per instance: its track, old
and new size, shift, reason; ``schemas/README.md``) and ``summary.json``.

Runs on the step engine (:class:`RefineTemporalStep`): the plan of every sequence is the pure
:func:`refine_sequence` (one sequence's instances in -> track ids, new boxes, reasons), made in
``prepare`` because a sequence may span scene shards; each output shard is the pure
:func:`refine_shard` (a scenes shard's bank rows, their plan and scenes -> bank and refinement rows).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from ss3dctl.errors import ConfigError, StepOrderError
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import PipelineStep, Task, cached, json_digest, run_step
from ss3dctl.tables.common import CLASSES, SOURCE_PSEUDO, SOURCE_SPARSE
from ss3dctl.tables.names import check_scenes_known
from ss3dctl.sequence_meta import read_scene_meta
from ss3dctl.engine.shards import shard_name
from ss3dctl.tracking import TrackerConfig

STEP = "refine-temporal"
SIZE_TOL = 1e-4  # m: a size closer than this to the reference's is already aligned (float32 storage)

# reasons (refinement.reason)
ANNOTATION = "annotation"  # an annotated box: never changed
REFERENCE = "reference"  # the track's most confident pseudo instance, the others' size reference
LONE = "lone"  # the only instance of its track
SAME_SIZE = "same_size"  # already had the reference's size
NOT_REFINED = "class_not_refined"  # its class is not in RefineConfig.classes
TO_ANNOTATION = "aligned_to_annotation"
TO_CONFIDENT = "aligned_to_confident"
TO_MEDIAN = "aligned_to_track_median"  # size_from="median": the score-weighted median size of the track's pseudo instances
TO_TRACK = "moved_to_track"  # kept its size, but its centre and heading moved to the track's motion (motion="linear")
REASONS = (ANNOTATION, REFERENCE, LONE, SAME_SIZE, NOT_REFINED, TO_ANNOTATION, TO_CONFIDENT, TO_MEDIAN, TO_TRACK)
CHANGED = (TO_ANNOTATION, TO_CONFIDENT, TO_MEDIAN, TO_TRACK)
SIZE_SOURCES = ("confident", "median")  # a track without an annotation: its most confident instance's size, or the score-weighted median
MOTIONS = ("none", "linear")  # centres and headings as detected, or on the track's fitted constant-velocity line


@dataclass(frozen=True)
class RefineConfig:
    round: int = 1
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    classes: tuple[str, ...] = CLASSES  # classes whose tracks are size-aligned (all are tracked)
    anchor: str = "centre"  # what stays in place when a box is resized (ss3dctl.tracking.ANCHORS)
    margin: float = 1e-3  # m every instance point stays inside its refined box
    # Beyond the paper (which aligns sizes only: size_from="confident", motion="none"):
    size_from: str = "confident"  # SIZE_SOURCES: the size of a track without an annotation
    motion: str = "linear"  # MOTIONS: "linear" also puts each pseudo instance's BEV centre on the track's
    # constant-velocity line (weighted by score, through the annotation where there is one) and its heading
    # on the track's mean, then fits it to its points as a resize does
    motion_min_instances: int = 3  # instances a track without an annotation needs for motion="linear"


# ---------------------------------------------------------------- one sequence (pure)


@dataclass(frozen=True, eq=False)
class SequenceInstances:
    """The bank instances of one sequence. ``frame_of (N,)`` indexes ``frame_times`` / ``poses`` (time order)."""

    sequence_id: str
    frame_times: np.ndarray  # (F,)
    poses: np.ndarray  # (F, 4, 4) world <- LiDAR
    frame_of: np.ndarray  # (N,)
    rows: np.ndarray  # (N,) rows of the bank table
    instance_id: np.ndarray  # (N,) str
    label: np.ndarray  # (N,) str
    boxes: np.ndarray  # (N, 7) LiDAR frame of each instance's scene
    annotated: np.ndarray  # (N,) bool
    score: np.ndarray  # (N,)
    num_points: np.ndarray  # (N,)
    points: list  # (n_i, 4) in each box's frame


@dataclass(frozen=True, eq=False)
class SequenceRefinement:
    rows: np.ndarray  # (N,) bank rows
    track_id: np.ndarray  # (N,) str
    track_length: np.ndarray  # (N,) int
    reference_id: np.ndarray  # (N,) str or None
    reason: np.ndarray  # (N,) str
    new_boxes: np.ndarray  # (N, 7)
    shift: np.ndarray  # (N, 3) centre displacement in the scene's LiDAR frame
    points_fit: np.ndarray  # (N,) bool


def _reference(members: np.ndarray, seq: SequenceInstances) -> tuple[int, bool]:
    """Index of the track's size reference and whether it is an annotation."""
    annotated = members[seq.annotated[members]]
    if len(annotated):
        return int(annotated[np.lexsort((-seq.num_points[annotated],))][0]), True
    order = np.lexsort((-seq.num_points[members], -seq.score[members]))  # score first, then points
    return int(members[order[0]]), False


def _median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cum = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cum, 0.5 * cum[-1])])


def _track_size(members: np.ndarray, ref: int, ref_annotated: bool, seq: SequenceInstances, config: RefineConfig) -> np.ndarray:
    """The size every pseudo instance of a track takes: the annotation's, else per ``config.size_from``."""
    if ref_annotated or config.size_from == "confident":
        return seq.boxes[ref, 3:6].astype(np.float64)
    pseudo = members[~seq.annotated[members]]
    weights = np.maximum(seq.score[pseudo], 1e-6)
    return np.array([_median(seq.boxes[pseudo, 3 + j].astype(np.float64), weights) for j in range(3)])


def _track_motion(members: np.ndarray, seq: SequenceInstances, world: np.ndarray, config: RefineConfig) -> dict[int, np.ndarray] | None:
    """World BEV centre and heading ``(3,)`` of each pseudo member on the track's fitted motion (None: not enough instances)."""
    from ss3dctl.tracking import fit_motion, track_heading

    annotated = members[seq.annotated[members]]
    if not len(annotated) and len(members) < config.motion_min_instances:
        return None
    times = seq.frame_times[seq.frame_of[members]]
    weights = np.where(seq.annotated[members], 1.0, np.maximum(seq.score[members], 1e-6))
    if len(annotated):
        a = int(annotated[np.lexsort((-seq.num_points[annotated],))][0])
        centres = fit_motion(times, world[members, :2], weights, fixed=(seq.frame_times[seq.frame_of[a]], world[a, :2]))
        headings = track_heading(world[members, 6], np.where(members == a, 1.0, 0.0) + 1e-9)  # the annotation's heading
    else:
        centres = fit_motion(times, world[members, :2], weights)
        headings = track_heading(world[members, 6], weights)
    return {int(i): np.array([c[0], c[1], h]) for i, c, h in zip(members, centres, headings)}


def _moved_box(i: int, seq: SequenceInstances, world: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Instance ``i``'s box with its world BEV centre and heading set to ``target (3,)`` (size and z kept),
    in its scene's LiDAR frame, and its points in that box's frame."""
    from ss3dctl.geometry.boxes import points_from_box_frame, points_to_box_frame
    from ss3dctl.tracking import boxes_from_world

    moved = world[i].copy()
    moved[0], moved[1], moved[6] = target
    box = boxes_from_world(moved[None], seq.poses[seq.frame_of[i]])[0]
    box[2] = seq.boxes[i, 2]
    pts = np.asarray(seq.points[i], np.float64).reshape(-1, 4)
    return box, points_to_box_frame(points_from_box_frame(pts, seq.boxes[i].astype(np.float64)), box)


def refine_sequence(seq: SequenceInstances, config: RefineConfig = RefineConfig()) -> SequenceRefinement:
    """Track the sequence's instances and align each pseudo instance's size within its track (with
    ``config.motion == "linear"`` also its centre and heading to the track's motion)."""
    from ss3dctl.tracking import boxes_to_world, fit_box, link_tracks

    n = len(seq.label)
    world = np.zeros((n, 7))
    for f in np.unique(seq.frame_of):
        rows = np.nonzero(seq.frame_of == f)[0]
        world[rows] = boxes_to_world(seq.boxes[rows], seq.poses[f])
    track = link_tracks(seq.frame_of, seq.frame_times, seq.label, world, config.tracker)
    new_boxes = seq.boxes.astype(np.float64).copy()
    shift = np.zeros((n, 3))
    reason = np.full(n, LONE, dtype=object)
    reference = np.full(n, None, dtype=object)
    fit = np.ones(n, dtype=bool)
    length = np.zeros(n, np.int64)
    for k in np.unique(track):
        members = np.nonzero(track == k)[0]
        length[members] = len(members)
        ref, ref_annotated = _reference(members, seq)
        size = _track_size(members, ref, ref_annotated, seq, config) if len(members) > 1 else None
        motion = _track_motion(members, seq, world, config) if config.motion == "linear" and len(members) > 1 else None
        for i in members:
            if seq.annotated[i]:
                reason[i] = ANNOTATION
                continue
            if len(members) == 1:
                continue
            reference[i] = seq.instance_id[ref]
            if i == ref and config.size_from == "confident" and motion is None:
                reason[i] = REFERENCE
                continue
            if seq.label[i] not in config.classes:
                reason[i] = NOT_REFINED
                continue
            resize = not (i == ref and config.size_from == "confident") and np.abs(size - seq.boxes[i, 3:6]).max() > SIZE_TOL
            if not resize and motion is None:
                reason[i] = REFERENCE if i == ref else SAME_SIZE
                continue
            box, points = (seq.boxes[i].astype(np.float64), seq.points[i]) if motion is None else _moved_box(i, seq, world, motion[int(i)])
            new_boxes[i], _, fit[i] = fit_box(box, points, size if resize else seq.boxes[i, 3:6].astype(np.float64), config.anchor, config.margin)
            shift[i] = new_boxes[i, :3] - seq.boxes[i, :3]
            reason[i] = (TO_ANNOTATION if ref_annotated else TO_CONFIDENT if config.size_from == "confident" else TO_MEDIAN) if resize else TO_TRACK
    track_ids = np.asarray([f"{seq.sequence_id}/T{int(k)}" for k in track], dtype=object)
    return SequenceRefinement(seq.rows, track_ids, length, reference, reason, new_boxes, shift, fit)


def collect_points(scene_points: dict[str, np.ndarray], scene_id: np.ndarray, boxes: np.ndarray) -> list[np.ndarray]:
    """Points of each box ``(N, 7)`` in its scene, in the box's own frame (float32 ``(n_i, 4)``)."""
    from ss3dctl.geometry.boxes import points_to_box_frame
    from ss3dctl.geometry.inside import points_in_boxes

    out: list[np.ndarray] = [np.zeros((0, 4), np.float32)] * len(boxes)
    for sid in sorted(set(scene_id.tolist())):
        rows = np.nonzero(scene_id == sid)[0]
        points = scene_points[sid]
        for i in rows:  # one box at a time: a point may belong to two refined boxes
            inside = points_in_boxes(points[:, :3], boxes[i : i + 1]) == 0
            out[i] = points_to_box_frame(points[inside], boxes[i]).astype(np.float32)
    return out


# ---------------------------------------------------------------- the plan (pure): every sequence refined


@dataclass(frozen=True, eq=False)
class Plan:
    """What refinement does to each bank row: arrays over the bank's rows, in its order."""

    sequence_id: np.ndarray  # (N,) str
    track_id: np.ndarray  # (N,) str
    track_length: np.ndarray  # (N,) int
    reference_id: np.ndarray  # (N,) str or None
    reason: np.ndarray  # (N,) str
    new_boxes: np.ndarray  # (N, 7)
    shift: np.ndarray  # (N, 3) LiDAR frame
    points_fit: np.ndarray  # (N,) bool

    @property
    def changed(self) -> np.ndarray:
        return np.isin(self.reason, CHANGED)

    def take(self, rows) -> "Plan":
        rows = np.asarray(rows, np.int64)
        return Plan(*(getattr(self, f)[rows] for f in self.__dataclass_fields__))


def _sequences(meta: pa.Table, bank: pa.Table) -> list[SequenceInstances]:
    from ss3dctl.tables.common import boxes_from_table, points_from_arrow

    ids = meta.column("scene_id").to_pylist()
    seq_of = dict(zip(ids, meta.column("sequence_id").to_pylist()))
    frame_index = dict(zip(ids, meta.column("frame_index").to_pylist()))
    stamp = dict(zip(ids, meta.column("timestamp_ns").to_pylist()))
    pose = dict(zip(ids, meta.column("ego_pose").combine_chunks().flatten().to_numpy().reshape(-1, 4, 4)))
    scene = np.asarray(bank.column("scene_id").to_pylist(), dtype=object)
    boxes = boxes_from_table(bank)
    points = points_from_arrow(bank.column("points"))
    instance_id = np.asarray(bank.column("instance_id").to_pylist(), dtype=object)
    label = np.asarray(bank.column("label").to_pylist(), dtype=object)
    source = np.asarray(bank.column("source").to_pylist(), dtype=object)
    score = bank.column("score").to_numpy().astype(np.float64)
    num_points = bank.column("num_points").to_numpy().astype(np.int64)
    by_seq: dict[str, list[str]] = {}
    for sid in ids:
        by_seq.setdefault(seq_of[sid], []).append(sid)
    bank_seq = np.asarray([seq_of[s] for s in scene], dtype=object)
    out = []
    for seq_id in sorted(set(bank_seq.tolist())):
        frames = sorted(by_seq[seq_id], key=lambda s: frame_index[s])
        position = {s: f for f, s in enumerate(frames)}
        timed = all(stamp[s] > 0 for s in frames)  # seconds when the sensor times are known, else frames
        times = np.array([stamp[s] * 1e-9 if timed else frame_index[s] for s in frames], np.float64)
        rows = np.nonzero(bank_seq == seq_id)[0]
        out.append(SequenceInstances(
            sequence_id=seq_id, frame_times=times, poses=np.stack([pose[s] for s in frames]),
            frame_of=np.array([position[s] for s in scene[rows]], np.int64), rows=rows, instance_id=instance_id[rows],
            label=label[rows], boxes=boxes[rows], annotated=source[rows] == SOURCE_SPARSE, score=score[rows],
            num_points=num_points[rows], points=[points[i] for i in rows]))
    return out


def plan_refinement(meta: pa.Table, bank: pa.Table, config: RefineConfig) -> Plan:
    """Track and size-align every sequence of the bank (:func:`refine_sequence` per sequence)."""
    from ss3dctl.engine.progress import progress
    from ss3dctl.tables.common import boxes_from_table

    n = bank.num_rows
    seq_of = dict(zip(meta.column("scene_id").to_pylist(), meta.column("sequence_id").to_pylist()))
    plan = Plan(np.asarray([seq_of[s] for s in bank.column("scene_id").to_pylist()], dtype=object), np.full(n, None, dtype=object),
                np.zeros(n, np.int64), np.full(n, None, dtype=object), np.full(n, LONE, dtype=object), boxes_from_table(bank),
                np.zeros((n, 3)), np.ones(n, dtype=bool))
    for seq in progress(_sequences(meta, bank), desc="refine-temporal", unit="sequence"):
        r = refine_sequence(seq, config)
        plan.track_id[r.rows], plan.track_length[r.rows], plan.reference_id[r.rows] = r.track_id, r.track_length, r.reference_id
        plan.reason[r.rows], plan.new_boxes[r.rows], plan.shift[r.rows], plan.points_fit[r.rows] = r.reason, r.new_boxes, r.shift, r.points_fit
    return plan


# ---------------------------------------------------------------- one output shard (pure)


def refinement_table(bank: pa.Table, plan: Plan, points_after: np.ndarray) -> pa.Table:
    """The ``refinement`` rows of ``bank``'s rows (``plan`` taken for the same rows)."""
    from ss3dctl.tables.common import boxes_from_table

    old = boxes_from_table(bank)
    new32 = plan.new_boxes.astype(np.float32)
    resized = np.abs(new32[:, 3:6] - old[:, 3:6]).max(axis=1, initial=0.0) > 0
    moved = np.abs(new32[:, :3] - old[:, :3]).max(axis=1, initial=0.0) > 0
    f32 = pa.float32()
    return pa.table({
        "instance_id": bank.column("instance_id"),
        "scene_id": bank.column("scene_id"),
        "sequence_id": pa.array(list(plan.sequence_id), pa.string()),
        "label": bank.column("label"),
        "source": bank.column("source"),
        "track_id": pa.array(list(plan.track_id), pa.string()),
        "track_length": pa.array(plan.track_length, pa.int32()),
        "reference_id": pa.array(list(plan.reference_id), pa.string()),
        "reason": pa.array(list(plan.reason), pa.string()),
        "resized": pa.array(resized, pa.bool_()),
        "moved": pa.array(moved, pa.bool_()),
        **{f"old_{c}": pa.array(old[:, 3 + j], f32) for j, c in enumerate(("dx", "dy", "dz"))},
        **{f"new_{c}": pa.array(new32[:, 3 + j], f32) for j, c in enumerate(("dx", "dy", "dz"))},
        **{f"shift_{c}": pa.array(plan.shift[:, j], f32) for j, c in enumerate(("x", "y", "z"))},
        "points_before": bank.column("num_points"),
        "points_after": pa.array(points_after, pa.int32()),
        "points_fit": pa.array(plan.points_fit, pa.bool_()),
    })


def refined_bank(bank: pa.Table, changed: np.ndarray, new_boxes: np.ndarray, new_points: dict[int, np.ndarray]) -> tuple[pa.Table, np.ndarray]:
    """``bank`` with the changed rows' box, points and num_points replaced; every other value as it was."""
    from ss3dctl.tables.common import BOX_COLUMNS
    from ss3dctl.tables.common import points_from_arrow, points_to_arrow

    points = points_from_arrow(bank.column("points"))
    counts = bank.column("num_points").to_numpy().astype(np.int32).copy()
    table = bank
    for j, name in enumerate(BOX_COLUMNS):
        values = table.column(name).to_numpy().astype(np.float32).copy()
        values[changed] = new_boxes[changed, j].astype(np.float32)
        table = table.set_column(table.schema.get_field_index(name), name, pa.array(values, pa.float32()))
    for i, pts in new_points.items():
        points[i] = pts
        counts[i] = len(pts)
    table = table.set_column(table.schema.get_field_index("num_points"), "num_points", pa.array(counts, pa.int32()))
    table = table.set_column(table.schema.get_field_index("points"), "points", points_to_arrow(points))
    return table, counts


def refine_shard(bank: pa.Table, plan: Plan, scenes: list) -> tuple[pa.Table, pa.Table]:
    """One output shard: the bank rows of a scenes shard, their plan and the shard's scenes ->
    (refined bank rows, refinement rows). A changed instance's points are the scene's points inside
    its new box."""
    changed = plan.changed
    scene_id = np.asarray(bank.column("scene_id").to_pylist(), dtype=object)
    rows = np.nonzero(changed)[0]
    clouds = {s.scene_id: s.points for s in scenes if s.scene_id in set(scene_id[rows].tolist())}
    new_points = {int(i): pts for i, pts in zip(rows, collect_points(clouds, scene_id[rows], plan.new_boxes[rows]))}
    refined, counts = refined_bank(bank, changed, plan.new_boxes, new_points)
    return refined, refinement_table(bank, plan, counts)


def shard_counts(refinement: pa.Table) -> dict:
    """The summary's per-shard counts (JSON-able)."""
    reason = np.asarray(refinement.column("reason").to_pylist(), dtype=object)
    label = np.asarray(refinement.column("label").to_pylist(), dtype=object)
    source = np.asarray(refinement.column("source").to_pylist(), dtype=object)
    resized = refinement.column("resized").to_numpy(zero_copy_only=False).astype(bool)
    moved = refinement.column("moved").to_numpy(zero_copy_only=False).astype(bool)
    fit = refinement.column("points_fit").to_numpy(zero_copy_only=False).astype(bool)
    return {
        "instances": int(len(reason)),
        "pseudo_instances": int((source == SOURCE_PSEUDO).sum()),
        "resized": int(resized.sum()),
        "moved": int(moved.sum()),
        "unchanged": int((~(resized | moved)).sum()),
        "by_reason": {r: int((reason == r).sum()) for r in REASONS},
        "resized_per_class": {c: int((resized & (label == c)).sum()) for c in CLASSES},
        "points_do_not_fit": int((~fit).sum()),
    }


# ---------------------------------------------------------------- the step


class RefineTemporalStep(PipelineStep):
    """``refine-temporal`` on the step engine. Prepare: check the scenes' poses and frame order and
    plan every sequence (tracks and new boxes: whole sequences, so whole-bank); map: bank and
    refinement shard ``i`` = the instances of scenes shard ``i``, their points collected again where
    the box changed. Every shard is keyed by the whole bank and every scene's pose (the plan is)."""

    name = STEP

    def __init__(self, dataset: Path, bank: Path, out_dir: Path, config: RefineConfig):
        super().__init__([out_dir])
        self.dataset, self.bank, self.config = Path(dataset), Path(bank), config
        self.round = config.round

    def prepare(self) -> None:
        from ss3dctl.engine.shards import verify_folder
        from ss3dctl.tables.bank import resolve_bank
        from ss3dctl.tracking import ANCHORS

        for name, allowed in (("anchor", ANCHORS), ("size_from", SIZE_SOURCES), ("motion", MOTIONS)):
            if getattr(self.config, name) not in allowed:
                raise ConfigError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self.config, name)!r}")
        self.inputs = [verify_folder(self.dataset), verify_folder(self.bank)]
        meta, self.scene_files, shard_ids = read_scene_meta(self.dataset)
        self.resolved = resolved = resolve_bank(self.bank)  # the active bank (base chain followed, retired instances out)
        self.extra_roots = resolved.folders
        bank = resolved.table()
        scene = np.asarray(bank.column("scene_id").to_pylist(), dtype=object)
        check_scenes_known(scene.tolist(), meta.column("scene_id").to_pylist(), self.bank, "bank holds instances of", self.dataset)
        rounds = bank.column("round_added").to_numpy()
        if len(rounds) and rounds.max() > self.config.round:
            raise StepOrderError(f"{self.bank}: bank holds instances of round {int(rounds.max())}; "
                                 f"refine-temporal --round {self.config.round} needs a bank of round {self.config.round} or earlier")
        plan = plan_refinement(meta, bank, self.config)
        self.shard_rows = [np.nonzero(np.isin(scene, ids))[0] for ids in shard_ids]
        self.shard_plans = [plan.take(rows) for rows in self.shard_rows]
        self.tracks = _track_stats(plan, bank)
        self.bank_digest = resolved.digest
        self.global_digest = json_digest([self.bank_digest, self.inputs[0].table_digest("scenes")])

    def settings(self) -> dict:
        c = self.config
        return {"iou_threshold": c.tracker.iou_threshold, "max_age": c.tracker.max_age, "velocity_weight": c.tracker.velocity_weight,
                "classes": list(c.classes), "anchor": c.anchor, "margin": c.margin, "size_from": c.size_from, "motion": c.motion,
                "motion_min_instances": c.motion_min_instances, "inputs": self.global_digest}

    def tasks(self) -> list[Task]:
        return [Task(i, ((0, f"bank/{shard_name(i)}"), (0, f"refinement/{shard_name(i)}")), inputs=(str(p),))
                for i, p in enumerate(self.scene_files)]

    def run_shard(self, task: Task) -> dict:
        from ss3dctl.tables.scenes import scenes_from_arrow
        from ss3dctl.engine.shards import read_shard, write_parquet
        bank = cached(("bank", self.bank_digest), lambda: self.resolved.table())
        rows, plan = self.shard_rows[task.index], self.shard_plans[task.index]
        part = bank.take(pa.array(rows, pa.int64()))
        scenes = scenes_from_arrow(read_shard(Path(task.inputs[0]), "scenes")) if plan.changed.any() else []
        refined, refinement = refine_shard(part, plan, scenes)
        write_parquet(self.outs[0] / task.outputs[0][1], refined, "bank", self.name, self.round)
        write_parquet(self.outs[0] / task.outputs[1][1], refinement, "refinement", self.name, self.round)
        return shard_counts(refinement)

    def finalize(self, counts: list[dict]) -> dict:
        total = {k: sum(c[k] for c in counts) for k in ("instances", "pseudo_instances", "resized", "moved", "unchanged", "points_do_not_fit")}
        return {"step": STEP, "round": self.round, "output": str(self.outs[0]), **self.tracks, **total,
                "by_reason": {r: sum(c["by_reason"][r] for c in counts) for r in REASONS},
                "resized_per_class": {k: sum(c["resized_per_class"][k] for c in counts) for k in CLASSES}}


def _track_stats(plan: Plan, bank: pa.Table) -> dict:
    label = np.asarray(bank.column("label").to_pylist(), dtype=object)
    source = np.asarray(bank.column("source").to_pylist(), dtype=object)
    lengths: dict[str, int] = {}
    for t in plan.track_id:
        lengths[t] = lengths.get(t, 0) + 1
    return {"tracks": len(lengths), "tracks_per_class": {c: len(set(plan.track_id[label == c].tolist())) for c in CLASSES},
            "tracks_with_annotation": len(set(plan.track_id[source == SOURCE_SPARSE].tolist())),
            "tracks_longer_than_one": int(sum(v > 1 for v in lengths.values())), "longest_track": int(max(lengths.values(), default=0))}


def refine_temporal(dataset: Path, bank_dir: Path, out_dir: Path, config: RefineConfig = RefineConfig(),
                    executor: ExecutorConfig | None = None, force: bool = False) -> dict:
    """Algorithm "refine" over every sequence of ``dataset``'s bank instances; returns the summary."""
    return run_step(RefineTemporalStep(dataset, bank_dir, out_dir, config), executor or ExecutorConfig(), force=force)
