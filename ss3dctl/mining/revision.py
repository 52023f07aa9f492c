"""Bank self-correction: each mining round's teacher re-checks the mined instances.

Every instance of the bank that was mined (``source`` is not the sparse annotation) is checked on
its scene against the round's candidates, which are all of the teacher's plain predictions there
(score >= ``min_score``, a class), each with its criterion values (DLF loss, DCS paired IoU with the
augmented pass, DCF point count) exactly as for new candidates. The instance is *supported* when a
same-class candidate overlaps it with 3D IoU >= ``revise_iou`` and passes the round's thresholds
(and the guards, where they run). An unsupported instance is *retired*: ``mine`` writes a row of
the ``retired`` table (round, reason, the best match's values) and the instance's own row stays in
the bank's history; the resolved bank (:func:`ss3dctl.tables.bank.resolve_bank`) leaves it out, so
break-background no longer restores it, compose and GT-sampling no longer paste it, and it no longer
blocks candidates. Annotated instances are never retired. A class the weak-teacher guard withholds
this round is not revised either (a teacher not trusted to mine is not trusted to retire).

With ``retire_after`` N > 1 (``mine --retire-after``) an unsupported instance is retired only when N
teachers running have not supported it; until then it stays active, on probation (the
``probation`` table, :mod:`ss3dctl.tables.probation`), and a round that supports it again clears it.
On the street world most retired instances were correct and the next round mined them again.

Reasons (:data:`ss3dctl.tables.retired.RETIRE_REASONS`): ``no_prediction`` (no same-class
candidate at ``revise_iou``), else the criteria the best-matching candidate fails at the round's
thresholds (``dlf``, ``dcs``, ``dcf``, joined by ``+``), or ``guard`` when it passes all three
but a guard rejects it.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from ss3dctl.tables.common import CLASSES, SOURCE_SPARSE

CRITERIA = ("dlf", "dcs", "dcf")


def criterion_failures(labels, cls_loss, consistency, num_points, report: dict, config) -> dict[str, np.ndarray]:
    """Per enabled criterion, which candidates fail it at the round's thresholds (``report``: the
    per-class entries of ``mine``'s thresholds.json); a switched-off criterion fails nothing."""
    labels = np.asarray(labels, dtype=object)
    loss = np.asarray(cls_loss, np.float64)
    reg = 1.0 - np.asarray(consistency, np.float64)
    density = np.asarray(num_points, np.float64)
    fails = {k: np.zeros(len(labels), dtype=bool) for k in CRITERIA}
    for c in CLASSES:
        m = labels == c
        if not m.any():
            continue
        if config.use_dlf:
            fails["dlf"][m] = ~(loss[m] < report[c]["dlf"]["lambda_u"])
        if config.use_dcs:
            fails["dcs"][m] = ~(reg[m] < report[c]["dcs"]["lambda_v"])
        if config.use_dcf:
            fails["dcf"][m] = ~(density[m] >= report[c]["dcf"]["lambda_k"])
    return fails


def revise_instances(bank: pa.Table, cand, supported: np.ndarray, fails: dict[str, np.ndarray], round_: int, revise_iou: float,
                     skip_classes=(), probation_before: dict[str, dict] | None = None,
                     retire_after: int = 1) -> tuple[np.ndarray, pa.Table, pa.Table]:
    """Which rows of ``bank`` (active instances of some scenes; no points needed) the round retires,
    their ``retired`` rows, and the ``probation`` rows of the instances kept unsupported.
    ``cand``: the round's candidates of those scenes (``mine.Candidates``); ``supported[j]``:
    candidate ``j`` passes every criterion and guard at the round's thresholds. An unsupported
    instance is retired once ``retire_after`` rounds running have not supported it
    (``probation_before``: the previous round's probation rows by instance id); before that it is
    kept on probation. An instance of a skipped class keeps its probation row as it was (a round
    that does not revise a class neither counts against its instances nor clears them)."""
    from ss3dctl.geometry.iou import iou3d
    from ss3dctl.tables.common import boxes_from_table
    from ss3dctl.tables.probation import probation_to_table
    from ss3dctl.tables.retired import retired_to_table

    probation_before = probation_before or {}
    n = bank.num_rows
    retire = np.zeros(n, dtype=bool)
    rows: dict[str, list] = {k: [] for k in ("instance_id", "scene_id", "label", "source", "round_added", "reason", "match_iou",
                                               "score", "cls_loss", "consistency", "num_points")}
    kept: dict[str, list] = {k: [] for k in ("instance_id", "scene_id", "label", "round", "strikes", "reason", "match_iou")}

    def done():
        return retire, retired_to_table(**_args(rows, round_)), probation_to_table(kept)

    if n == 0:
        return done()
    labels = np.asarray(bank.column("label").to_pylist(), dtype=object)
    scenes = np.asarray(bank.column("scene_id").to_pylist(), dtype=object)
    sources = np.asarray(bank.column("source").to_pylist(), dtype=object)
    ids = bank.column("instance_id").to_pylist()
    skipped = np.isin(labels, list(skip_classes))
    for j in np.nonzero(skipped)[0]:  # carried as it was
        if ids[j] in probation_before:
            for key in kept:
                kept[key].append(probation_before[ids[j]][key])
    mined = (sources != SOURCE_SPARSE) & ~skipped
    if not mined.any():
        return done()
    boxes = boxes_from_table(bank).astype(np.float64)
    added = bank.column("round_added").to_numpy()
    c_scene = np.asarray(cand.scene_id, dtype=object)
    c_label = np.asarray(cand.label, dtype=object)
    c_boxes = np.asarray(cand.boxes, np.float64).reshape(-1, 7)
    supported = np.asarray(supported, dtype=bool)
    for sid in sorted(set(scenes[mined].tolist())):
        bi = np.nonzero(mined & (scenes == sid))[0]
        ci = np.nonzero(c_scene == sid)[0]
        iou = np.zeros((len(bi), len(ci)))
        if len(ci):
            iou = np.where(labels[bi][:, None] == c_label[ci][None, :], iou3d(boxes[bi], c_boxes[ci]), 0.0)
        for a, j in enumerate(bi):
            match = iou[a] >= revise_iou
            if (match & supported[ci]).any():
                continue
            best = int(np.argmax(iou[a])) if len(ci) else -1
            if not match.any():
                reason, k = "no_prediction", None
            else:
                k = ci[best]
                reason = "+".join(c for c in CRITERIA if fails[c][k]) or "guard"
            match_iou = float(min(iou[a, best], 1.0)) if best >= 0 else 0.0
            strikes = probation_before.get(ids[j], {}).get("strikes", 0) + 1
            if strikes < retire_after:
                for key, value in (("instance_id", ids[j]), ("scene_id", sid), ("label", labels[j]), ("round", round_),
                                   ("strikes", strikes), ("reason", reason), ("match_iou", match_iou)):
                    kept[key].append(value)
                continue
            retire[j] = True
            for key, value in (("instance_id", ids[j]), ("scene_id", sid), ("label", labels[j]), ("source", sources[j]),
                               ("round_added", int(added[j])), ("reason", reason),
                               ("match_iou", match_iou),
                               ("score", None if k is None else float(cand.score[k])),
                               ("cls_loss", None if k is None else float(cand.cls_loss[k])),
                               ("consistency", None if k is None else float(min(cand.consistency[k], 1.0))),
                               ("num_points", None if k is None else int(cand.num_points[k]))):
                rows[key].append(value)
    return done()


def read_probation(bank_dir, resolved) -> dict[str, dict]:
    """The probation rows (by instance id) the bank folder ``bank_dir`` (the previous round's mine)
    wrote; each must name an active mined instance of its resolved bank ``resolved``."""
    from pathlib import Path

    from ss3dctl.errors import InputError
    from ss3dctl.engine.shards import list_shards, read_shard

    files = list_shards(Path(bank_dir), "probation", required=False)
    if not files:
        return {}
    active = set(resolved.table(columns=["instance_id"]).column("instance_id").to_pylist())
    rows: dict[str, dict] = {}
    for path in files:
        for row in read_shard(path, "probation").to_pylist():
            if row["instance_id"] not in active or row["instance_id"] in rows:
                raise InputError(f"{path}: probation names instance '{row['instance_id']}', "
                                 + ("which the bank does not hold active" if row["instance_id"] not in active else "twice"))
            rows[row["instance_id"]] = row
    return rows


def _args(rows: dict, round_: int) -> dict:
    return {"instance_id": rows["instance_id"], "scene_id": rows["scene_id"], "label": rows["label"], "source": rows["source"],
            "round_added": rows["round_added"], "retired_round": round_, "reason": rows["reason"], "match_iou": rows["match_iou"],
            "score": rows["score"], "cls_loss": rows["cls_loss"], "consistency": rows["consistency"], "num_points": rows["num_points"]}


def count_retired(retired: pa.Table) -> dict:
    """``{"per_class": {class: n}, "by_reason": {reason: n}}`` of a ``retired`` table."""
    labels = retired.column("label").to_pylist()
    reasons = retired.column("retire_reason").to_pylist()
    by_reason: dict[str, int] = {}
    for r in reasons:
        by_reason[r] = by_reason.get(r, 0) + 1
    return {"per_class": {c: labels.count(c) for c in CLASSES}, "by_reason": by_reason}


def merge_counts(parts) -> dict:
    """The sum of ``{key: n}`` dicts."""
    out: dict = {}
    for part in parts:
        for key, n in part.items():
            out[key] = out.get(key, 0) + n
    return out


def overlaps_known(cand, known_tables, overlap_iou: float) -> np.ndarray:
    """Which candidates are "already known": BEV IoU above ``overlap_iou`` with a box of one of
    ``known_tables`` (tables with scene and box columns: the annotations and the bank kept) in their scene."""
    from ss3dctl.geometry.iou import bev_iou
    from ss3dctl.tables.common import boxes_from_table

    known: dict[str, list[np.ndarray]] = {}
    for table in known_tables:
        for sid, box in zip(table.column("scene_id").to_pylist(), boxes_from_table(table)):
            known.setdefault(sid, []).append(box)
    scenes = np.asarray(cand.scene_id, dtype=object)
    out = np.zeros(len(scenes), dtype=bool)
    for sid in set(scenes.tolist()) & set(known):
        rows = np.nonzero(scenes == sid)[0]
        boxes = np.stack([cand.boxes[i] for i in rows])
        out[rows] = bev_iou(boxes, np.stack(known[sid])).max(axis=1) > overlap_iou
    return out
