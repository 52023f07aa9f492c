"""Label-free guards of ``mine``: pure functions and their typed config.

**Clutter guard.** The teacher can detect clutter consistently (a pole as a Pedestrian, a parked
bicycle as a Cyclist): such candidates pass DLF and DCS. The guard learns a prior per class from the
*annotated* instances (the sparse labels, which are true by construction) and rejects a candidate
whose box or points lie far outside it. Features of a box (:data:`FEATURES`):

- ``log_length``, ``log_width``, ``log_height``: the box size (log metres);
- ``ground_gap``: box bottom minus the ground, the ground being a low percentile of the scene's z
  within ``ground_radius`` of the box centre (points inside the box left out);
- ``points_bottom``, ``points_top``: the lowest and highest point as a share of the box height
  (0 = box bottom, 1 = box top): a bicycle without rider fills only the lower part of a Cyclist box,
  a bin the lower part of a Pedestrian box;
- ``bev_spread``: the points' horizontal spread (sqrt of var x + var y, box frame) over the box's
  BEV diagonal: a pole is a thin column in a person-sized box;
- ``log_density``: log(points * range^2), the point count with the 1/range^2 fall-off taken out.

With ``ground_clearance`` > 0 the point features use only the box's points that far above its
bottom (leaving out ground returns); on the street world's oracle measurement 0.15 m lost more true
pedestrians than it removed clutter, so the default is 0.

Each candidate feature gets a robust z-score ``(f - median) / max(1.4826 MAD, floor)`` against its
class's prior, on the side where clutter lies (``sides``: a pole is thinner than a person, a riderless
bicycle shorter than a cyclist; ``points_bottom`` is not scored, occlusion raises it for true objects);
a candidate is rejected if any z exceeds ``clutter_z``, with the feature of the largest z as the
reason. The floors matter: with about one annotated instance per scene the prior's MAD can be tiny. Point features are scored only when the box holds ``min_points`` points
and the prior was fitted from at least ``min_prior`` instances, else that class is not guarded.

**Weak-teacher guard.** The teacher was trained on the annotated boxes; if at the round's mining
thresholds it does not even reproduce those (a same-class plain prediction with 3D IoU >=
``match_iou`` and classification loss below lambda_u), its new boxes are not to be trusted. Per
class, when that recall is below ``min_teacher_recall`` the round mines nothing of the class (the
bank carries over) and the decision with its numbers is recorded. That recall moves with lambda_u
as well as with the teacher: when lambda_u tightens over the rounds, the same teacher reproduces fewer
of its annotated boxes below it while its recall at a fixed score holds (bench/RESULTS.md). With
``teacher_score`` set, the recall is taken at that fixed score instead (loss below -ln(score)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ss3dctl.tables.common import CLASSES

FEATURES = ("log_length", "log_width", "log_height", "ground_gap", "points_bottom", "points_top", "bev_spread", "log_density")
# The smallest spread a prior may have per feature (in the feature's units).
DEFAULT_FLOORS: tuple[tuple[str, float], ...] = (
    ("log_length", 0.08), ("log_width", 0.08), ("log_height", 0.08), ("ground_gap", 0.15),
    ("points_bottom", 0.08), ("points_top", 0.08), ("bev_spread", 0.03), ("log_density", 0.4),
)
# Which side of the prior a feature is suspicious on: 0 both, -1 only below (clutter is thinner or shorter
# than the class: a pole's spread, a bin's or a riderless bicycle's top), +1 only above; a feature left
# out is measured but not scored (points_bottom: a high bottom is what occlusion by a parked row gives
# true objects, and clutter stands on the ground as they do).
DEFAULT_SIDES: tuple[tuple[str, int], ...] = (
    ("log_length", 0), ("log_width", 0), ("log_height", 0), ("ground_gap", 0), ("points_top", -1), ("bev_spread", -1), ("log_density", 0),
)
DEFAULT_MIN_RECALL: tuple[tuple[str, float], ...] = (("Car", 0.5), ("Pedestrian", 0.5), ("Cyclist", 0.5))


@dataclass(frozen=True)
class GuardConfig:
    use_clutter_guard: bool = True
    use_teacher_guard: bool = True
    clutter_z: float = 4.0  # reject a candidate with a robust z above this on any scored feature
    min_prior: int = 8  # annotated instances a class needs for a prior (else it is not guarded)
    min_points: int = 5  # point features are scored only for boxes with this many points
    ground_radius: float = 4.0  # metres around the box centre whose points give the ground
    ground_percentile: float = 5.0
    min_ground_points: int = 10
    ground_clearance: float = 0.0  # point features use the points this far above the box bottom (0.15 measured worse)
    floors: tuple[tuple[str, float], ...] = DEFAULT_FLOORS
    sides: tuple[tuple[str, int], ...] = DEFAULT_SIDES  # the features scored, and on which side
    match_iou: float = 0.5  # an annotated box is reproduced by a same-class prediction at this 3D IoU
    min_teacher_recall: tuple[tuple[str, float], ...] = DEFAULT_MIN_RECALL
    min_annotated: int = 5  # fewer annotated boxes of a class: too few to judge, the class mines
    teacher_score: float | None = None  # None: reproduced at the round's lambda_u; a score: at this fixed score, whatever lambda_u is

    def __post_init__(self) -> None:
        from ss3dctl.errors import ConfigError

        if not 0.0 < self.clutter_z < float("inf"):  # NaN fails here too
            raise ConfigError(f"--clutter-z must be a finite number > 0, got {self.clutter_z}")
        if self.teacher_score is not None and not 0.0 < self.teacher_score <= 1.0:
            raise ConfigError(f"--teacher-guard-score must be in (0, 1], got {self.teacher_score}")
        for c, v in self.min_teacher_recall:
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"--min-teacher-recall-{c.lower()} must be in [0, 1], got {v}")


# ---------------------------------------------------------------- features


def box_features(points: np.ndarray, boxes: np.ndarray, local_points: list[np.ndarray], config: GuardConfig) -> np.ndarray:
    """Features (:data:`FEATURES`) of ``boxes (M, 7)`` in one scene of ``points (N, >=3)``;
    ``local_points[j]`` are box j's points in its own frame. NaN where a feature is not measurable."""
    from ss3dctl.geometry.inside import points_in_boxes

    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    out = np.full((len(boxes), len(FEATURES)), np.nan)
    if len(boxes) == 0:
        return out
    xyz = np.asarray(points[:, :3], np.float64)
    inside = points_in_boxes(xyz, boxes) >= 0 if len(xyz) else np.zeros(0, bool)
    outside = xyz[~inside]
    dims = np.maximum(boxes[:, 3:6], 1e-3)
    out[:, 0:3] = np.log(dims)
    for j, box in enumerate(boxes):
        d2 = (outside[:, 0] - box[0]) ** 2 + (outside[:, 1] - box[1]) ** 2
        near = outside[d2 <= config.ground_radius ** 2, 2]
        if len(near) >= config.min_ground_points:
            out[j, 3] = (box[2] - 0.5 * box[5]) - np.percentile(near, config.ground_percentile)
        local = np.asarray(local_points[j], np.float64)
        if config.ground_clearance > 0:  # ground returns caught in the box's bottom left out
            local = local[local[:, 2] > config.ground_clearance - 0.5 * box[5]]
        if len(local) >= config.min_points:
            z = (local[:, 2] + 0.5 * box[5]) / dims[j, 2]
            out[j, 4], out[j, 5] = z.min(), z.max()
            out[j, 6] = np.sqrt(local[:, 0].var() + local[:, 1].var()) / np.hypot(dims[j, 0], dims[j, 1])
            out[j, 7] = np.log(len(local)) + 2.0 * np.log(max(float(np.hypot(box[0], box[1])), 1.0))
    return out


def reproduction_loss(boxes: np.ndarray, labels, pred, match_iou: float) -> np.ndarray:
    """Per annotated box: the lowest classification loss of a same-class prediction of ``pred``
    (``Predictions`` of its scene, or None) with 3D IoU >= ``match_iou``; inf where none matches."""
    from ss3dctl.geometry.iou import iou3d

    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    out = np.full(len(boxes), np.inf)
    if pred is None or len(pred) == 0 or len(boxes) == 0:
        return out
    iou = iou3d(boxes, np.asarray(pred.boxes, np.float64))
    same = np.asarray(labels, dtype=object)[:, None] == np.asarray(pred.labels, dtype=object)[None, :]
    loss = np.where(same & (iou >= match_iou), np.asarray(pred.cls_loss, np.float64)[None, :], np.inf)
    return loss.min(axis=1)


# ---------------------------------------------------------------- clutter prior


def fit_priors(features: np.ndarray, labels, config: GuardConfig) -> dict:
    """Per class: ``{"instances", "median": {feature: v}, "scale": {feature: s}}`` from the annotated
    instances' ``features (N, F)``; a feature no instance measured has median None."""
    labels = np.asarray(labels, dtype=object)
    features = np.asarray(features, np.float64).reshape(-1, len(FEATURES))
    floors = dict(config.floors)
    priors = {}
    for c in CLASSES:
        f = features[labels == c]
        entry = {"instances": int(len(f)), "median": {}, "scale": {}}
        for k, name in enumerate(FEATURES):
            col = f[:, k][np.isfinite(f[:, k])] if len(f) else np.zeros(0)
            if len(col) == 0:
                entry["median"][name] = entry["scale"][name] = None
                continue
            med = float(np.median(col))
            mad = float(np.median(np.abs(col - med)))
            entry["median"][name] = med
            entry["scale"][name] = max(1.4826 * mad, floors.get(name, 0.0))
        priors[c] = entry
    return priors


def clutter_scores(features: np.ndarray, labels, priors: dict, config: GuardConfig) -> tuple[np.ndarray, list]:
    """Per candidate: the largest robust |z| over the features against its class's prior and the
    feature giving it (None where nothing was scored: no prior for the class, nothing measured)."""
    labels = np.asarray(labels, dtype=object)
    features = np.asarray(features, np.float64).reshape(-1, len(FEATURES))
    worst = np.zeros(len(labels))
    reason: list = [None] * len(labels)
    for c in CLASSES:
        prior = priors.get(c)
        rows = np.nonzero(labels == c)[0]
        if prior is None or prior["instances"] < config.min_prior or len(rows) == 0:
            continue
        z = np.zeros((len(rows), len(FEATURES)))
        sides = dict(config.sides)
        for k, name in enumerate(FEATURES):
            med, scale = prior["median"].get(name), prior["scale"].get(name)
            if med is None or not scale or name not in sides:
                continue
            v = (features[rows, k] - med) / scale
            v = np.abs(v) if sides[name] == 0 else np.maximum(sides[name] * v, 0.0)
            z[:, k] = np.where(np.isfinite(v), v, 0.0)
        best = z.argmax(axis=1)
        worst[rows] = z[np.arange(len(rows)), best]
        for i, r in enumerate(rows):
            if z[i, best[i]] > 0:
                reason[r] = FEATURES[best[i]]
    return worst, reason


def clutter_reject(features: np.ndarray, labels, priors: dict, config: GuardConfig) -> tuple[np.ndarray, list]:
    """Boolean mask of candidates the clutter guard rejects, and each one's reason (a feature name)."""
    worst, reason = clutter_scores(features, labels, priors, config)
    reject = worst > config.clutter_z
    if not config.use_clutter_guard:
        reject[:] = False
    return reject, [r if x else None for r, x in zip(reason, reject)]


def count_reasons(reasons, labels, mask: np.ndarray | None = None) -> dict:
    """``{class: {reason: n}}`` of the rejected (``reasons`` not None) rows, within ``mask``."""
    out = {c: {} for c in CLASSES}
    for i, (r, c) in enumerate(zip(reasons, labels)):
        if r is not None and c in out and (mask is None or mask[i]):
            out[c][r] = out[c].get(r, 0) + 1
    return out


# ---------------------------------------------------------------- weak teacher


def teacher_decision(labels, losses: np.ndarray, lambda_u: dict[str, float], config: GuardConfig) -> dict:
    """Per class: whether the round mines it, from the recall of the annotated boxes (``labels``,
    ``losses`` from :func:`reproduction_loss`) at the class's loss threshold ``lambda_u[c]``, or at
    ``-ln(config.teacher_score)`` where that is set."""
    labels = np.asarray(labels, dtype=object)
    losses = np.asarray(losses, np.float64)
    need = dict(config.min_teacher_recall)
    out = {}
    for c in CLASSES:
        m = labels == c
        n = int(m.sum())
        threshold = float(lambda_u[c]) if config.teacher_score is None else float(-np.log(config.teacher_score))
        hit = int((losses[m] < threshold).sum())
        recall = hit / n if n else None
        entry = {"enabled": config.use_teacher_guard, "annotated": n, "reproduced": hit, "recall": recall,
                 "loss_threshold": threshold, "min_recall": float(need.get(c, 0.0)), "mine": True}
        if not config.use_teacher_guard:
            entry["reason"] = "guard off"
        elif n < config.min_annotated:
            entry["reason"] = f"only {n} annotated boxes: too few to judge"
        elif recall < entry["min_recall"]:
            entry["mine"] = False
            entry["reason"] = f"teacher reproduces {hit}/{n} annotated boxes ({100 * recall:.1f}% < {100 * entry['min_recall']:.1f}%)"
        else:
            entry["reason"] = f"teacher reproduces {hit}/{n} annotated boxes ({100 * recall:.1f}%)"
        out[c] = entry
    return out


def guard_step(cand_labels, cand_features: np.ndarray, ann_labels, ann_features: np.ndarray, ann_losses: np.ndarray,
               lambda_u: dict[str, float], passed: np.ndarray, config: GuardConfig) -> tuple[dict, np.ndarray]:
    """The reduce of both guards over a whole round: per class ``{"clutter_guard": ..., "teacher_guard": ...}``
    and the mask of candidates still kept among ``passed`` (those passing the other criteria)."""
    priors = fit_priors(ann_features, ann_labels, config)
    teacher = teacher_decision(ann_labels, ann_losses, lambda_u, config)
    labels = np.asarray(cand_labels, dtype=object)
    reject, reasons = clutter_reject(cand_features, labels, priors, config)
    counts = count_reasons(reasons, labels, passed)
    keep = passed & ~reject
    out = {}
    for c in CLASSES:
        m = labels == c
        skipped = not teacher[c]["mine"]
        out[c] = {
            "clutter_guard": {"enabled": config.use_clutter_guard, "clutter_z": config.clutter_z,
                              "guarded": priors[c]["instances"] >= config.min_prior, "prior": priors[c],
                              "rejected": int((m & passed & reject).sum()), "rejected_by_reason": counts[c]},
            "teacher_guard": {**teacher[c], "withheld": int((m & keep).sum()) if skipped else 0},
        }
        if skipped:
            keep = keep & ~m
    return out, keep


def guard_keep(cand_labels, cand_features: np.ndarray, report: dict, config: GuardConfig) -> tuple[np.ndarray, list]:
    """Per shard, with the round's ``report`` (classes -> entries of :func:`guard_step`): the mask of
    candidates both guards let through, and why each other one is stopped (a feature name: the clutter
    guard; ``"weak_teacher"``: its class mines nothing this round)."""
    labels = np.asarray(cand_labels, dtype=object)
    priors = {c: report[c]["clutter_guard"]["prior"] for c in CLASSES if "clutter_guard" in report.get(c, {})}
    reject, reasons = clutter_reject(cand_features, labels, priors, config)
    keep = ~reject
    for c in CLASSES:
        entry = report.get(c, {}).get("teacher_guard")
        if entry is not None and not entry["mine"]:
            m = labels == c
            for i in np.nonzero(m & keep)[0]:
                reasons[i] = "weak_teacher"
            keep &= ~m
    return keep, reasons


def guard_counts(cand_labels, reasons: list, mask: np.ndarray) -> dict:
    """What the guards stopped among ``mask``: ``{"clutter": {class: {reason: n}}, "teacher": {class: n}}``."""
    clutter = count_reasons([None if r == "weak_teacher" else r for r in reasons], cand_labels, mask)
    teacher = {c: n.get("weak_teacher", 0) for c, n in count_reasons(reasons, cand_labels, mask).items()}
    return {"clutter": clutter, "teacher": teacher}


# ---------------------------------------------------------------- mine's per-shard sidecar


def shard_guard_data(scenes, cand_scene_ids, cand_boxes, cand_points, annotated: dict, plain: dict, config: GuardConfig) -> dict:
    """What the guards need of one shard: candidate features (in candidate order), and the annotated
    boxes' labels, features and reproduction losses. ``annotated``: scene id -> [(label, box)]."""
    from ss3dctl.geometry.boxes import points_to_box_frame
    from ss3dctl.geometry.inside import points_in_boxes

    sids = np.asarray(cand_scene_ids, dtype=object)
    cand_f = np.full((len(sids), len(FEATURES)), np.nan)
    ann_labels, ann_f, ann_loss = [], [], []
    for scene in scenes:
        rows = np.nonzero(sids == scene.scene_id)[0]
        if len(rows):
            cand_f[rows] = box_features(scene.points, np.stack([cand_boxes[i] for i in rows]), [cand_points[i] for i in rows], config)
        ann = [(lbl, box) for lbl, box in annotated.get(scene.scene_id, []) if lbl in CLASSES]
        if not ann:
            continue
        boxes = np.stack([np.asarray(b, np.float64) for _, b in ann])
        owner = points_in_boxes(scene.points[:, :3], boxes)
        local = [points_to_box_frame(scene.points[owner == j], boxes[j]) for j in range(len(boxes))]
        ann_f.append(box_features(scene.points, boxes, local, config))
        labels = [lbl for lbl, _ in ann]
        ann_labels += labels
        ann_loss.append(reproduction_loss(boxes, labels, plain.get(scene.scene_id), config.match_iou))
    return {"cand_features": cand_f,
            "ann_labels": np.asarray(ann_labels, dtype=str),
            "ann_features": np.concatenate(ann_f) if ann_f else np.zeros((0, len(FEATURES))),
            "ann_losses": np.concatenate(ann_loss) if ann_loss else np.zeros(0)}


def write_guard_data(path, data: dict) -> None:
    import io

    from ss3dctl.engine.shards import atomic_write_bytes

    buf = io.BytesIO()
    np.savez(buf, **data)
    atomic_write_bytes(path, buf.getvalue())


def read_guard_data(path) -> dict:
    from ss3dctl.errors import InputError

    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable guard sidecar of mine's candidate phase ({exc})") from None


def annotated_boxes(tables, scene_ids: set[str]) -> dict:
    """scene id -> [(label, box)] of the class boxes of ``tables`` (a dataset's boxes: the annotations)."""
    from ss3dctl.tables.common import boxes_from_table

    out: dict = {}
    for table in tables:
        for sid, lbl, box in zip(table.column("scene_id").to_pylist(), table.column("label").to_pylist(), boxes_from_table(table)):
            if sid in scene_ids and lbl in CLASSES:
                out.setdefault(sid, []).append((lbl, box))
    return out


# ---------------------------------------------------------------- mine's reduce and summary


def round_guards(cand_labels, passed: np.ndarray, lambda_u: dict[str, float], sidecars: list[dict], report: dict,
                 config: GuardConfig) -> dict:
    """Both guards over a whole round from every shard's sidecar (:func:`shard_guard_data`, in the
    candidates' order): adds ``clutter_guard`` / ``teacher_guard`` to each class of mine's ``report``
    (phase 2 reads them there), sets its ``selected`` to what passes the guards as well, and returns
    the guards' settings for thresholds.json."""
    from dataclasses import asdict

    def stack(key, width=None):
        parts = [d[key] for d in sidecars]
        return np.concatenate(parts) if parts else np.zeros((0, width) if width else 0)

    width = len(FEATURES)
    per_class, keep = guard_step(cand_labels, stack("cand_features", width), stack("ann_labels").astype(object),
                                 stack("ann_features", width), stack("ann_losses"), lambda_u, np.asarray(passed, bool), config)
    labels = np.asarray(cand_labels, dtype=object)
    for c in CLASSES:
        report[c].update(per_class[c])
        report[c]["selected"] = int((keep & (labels == c)).sum())
    return {"config": asdict(config), "features": list(FEATURES)}


def guard_summary(report: dict, shard_counts: list[dict]) -> dict:
    """mine's summary of the guards: candidates (that passed DLF/DCS/DCF) the clutter guard rejected, by
    class and reason; per class the weak-teacher decision, why, and how many candidates it withheld."""
    clutter = {c: {} for c in CLASSES}
    withheld = dict.fromkeys(CLASSES, 0)
    for counts in shard_counts:
        for c in CLASSES:
            for reason, n in counts["clutter"].get(c, {}).items():
                clutter[c][reason] = clutter[c].get(reason, 0) + n
            withheld[c] += counts["teacher"].get(c, 0)
    teacher = {}
    for c in CLASSES:
        entry = report[c].get("teacher_guard", {})
        teacher[c] = {"mine": entry.get("mine", True), "recall": entry.get("recall"), "reason": entry.get("reason"), "withheld": withheld[c]}
    return {"clutter_rejected": clutter, "clutter_rejected_total": sum(sum(v.values()) for v in clutter.values()), "teacher": teacher}


def guard_lines(summary: dict) -> list[str]:
    """mine's guard summary (:func:`guard_summary`) as two short lines for the terminal."""
    clutter = summary["clutter_rejected"]
    rej = ", ".join(f"{c}={sum(clutter[c].values())}" for c in CLASSES)
    teacher = ", ".join(f"{c}={'mines' if t['mine'] else 'skipped'}" + (f" ({100 * t['recall']:.0f}%)" if t["recall"] is not None else "")
                        for c, t in summary["teacher"].items())
    return [f"  clutter guard rejected: {rej}", f"  weak-teacher guard: {teacher}"]
