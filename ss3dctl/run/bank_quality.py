"""Box accuracy of a box set against the hidden truth: evaluation only (the steps never read truth).

:func:`box_accuracy` is the one matcher: precision, recall and mean 3D IoU of a set of boxes (a bank,
a curated dataset, a part of either) per class, as ``report``, ``curate``'s summary and the benches
count them. :func:`match_counts` gives its counts, which add up over disjoint sets of scenes
(:func:`add_counts`), and :func:`accuracy` turns counts into those shares. :func:`instance_kinds`
sorts instances into correct / misplaced / other class / background (the report's breakdown of what
a round mined, and of what it retired).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from ss3dctl.tables.common import CLASSES

# 3D IoU at which a box is correct (KITTI's thresholds of the moderate benchmark).
IOU_THRESH = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}
COUNTS = ("instances", "correct", "truth", "found", "iou_sum")


def _rows_by(values: np.ndarray) -> dict:
    out: dict = {}
    for i, v in enumerate(values.tolist()):
        out.setdefault(v, []).append(i)
    return {k: np.asarray(v, dtype=np.int64) for k, v in out.items()}


def match_counts(table: pa.Table, gt, source: str | None = None) -> dict:
    """Per class, the counts of a box set against the hidden truth ``gt`` (``Boxes``): ``instances``,
    ``correct`` (best 3D IoU with a truth box of its class in its scene at least ``IOU_THRESH``),
    ``truth`` (truth boxes of the class holding at least one point), ``found`` (those some box
    matches at that IoU) and ``iou_sum`` (of the correct boxes' best IoUs). ``table``: scene_id, label
    and the box columns (and ``source`` when ``source`` picks the rows of one source). Counts of
    disjoint scene sets add up (:func:`add_counts`)."""
    from ss3dctl.geometry.iou import iou3d
    from ss3dctl.tables.common import boxes_from_table

    if source is not None:
        table = table.filter(pa.array(np.asarray(table.column("source").to_pylist(), dtype=object) == source))
    boxes = boxes_from_table(table)
    labels = np.asarray(table.column("label").to_pylist(), dtype=object)
    scenes = np.asarray(table.column("scene_id").to_pylist(), dtype=object)
    out = {}
    for c in CLASSES:
        b_rows = np.flatnonzero(labels == c)
        g_rows = np.flatnonzero((gt.label == c) & (gt.num_points > 0))
        best = np.zeros(len(b_rows))
        found = np.zeros(len(g_rows), dtype=bool)
        truth_in = _rows_by(np.asarray(gt.scene_id[g_rows], dtype=object))
        for sid, bi in _rows_by(scenes[b_rows]).items():
            gi = truth_in.get(sid)
            if gi is None:
                continue
            iou = iou3d(boxes[b_rows[bi]], gt.boxes[g_rows[gi]].astype(np.float64))
            best[bi] = iou.max(axis=1)
            found[gi] |= iou.max(axis=0) >= IOU_THRESH[c]
        correct = best >= IOU_THRESH[c]
        out[c] = {"instances": int(len(b_rows)), "correct": int(correct.sum()), "truth": int(len(g_rows)), "found": int(found.sum()),
                  "iou_sum": float(best[correct].sum())}
    return out


def add_counts(*parts: dict) -> dict:
    """The per-class counts of several disjoint box sets (:func:`match_counts`) together."""
    return {c: {k: sum(p[c][k] for p in parts) for k in COUNTS} for c in CLASSES}


def accuracy(counts: dict) -> dict:
    """Per class and over all (``all``): the counts with ``precision`` (the share of correct boxes),
    ``recall`` (the share of truth boxes found) and ``mean_iou_correct``; None where the share has no
    denominator."""

    def shares(n: dict) -> dict:
        return {"instances": n["instances"], "correct": n["correct"], "truth": n["truth"], "found": n["found"],
                "mean_iou_correct": (n["iou_sum"] / n["correct"]) if n["correct"] else None,
                "precision": (n["correct"] / n["instances"]) if n["instances"] else None,
                "recall": (n["found"] / n["truth"]) if n["truth"] else None}

    out = {c: shares(counts[c]) for c in CLASSES}
    out["all"] = shares({k: sum(counts[c][k] for c in CLASSES) for k in COUNTS})
    return out


def box_accuracy(table: pa.Table, gt, source: str | None = None) -> dict:
    """Precision, recall and mean 3D IoU of the correct boxes, per class and over all, of a box set
    (a bank table, a boxes table; ``source``: only its rows of that source) against the truth ``gt``
    (:func:`match_counts`, :func:`accuracy`)."""
    return accuracy(match_counts(table, gt, source))


def accuracy_by_source(table: pa.Table, gt, sources) -> dict:
    """:func:`box_accuracy` of the whole set (``all``) and of each of ``sources`` (``by_source``): a
    source's recall counts the truth boxes that its boxes alone find."""
    return {"all": box_accuracy(table, gt), "by_source": {s: box_accuracy(table, gt, source=s) for s in sources}}


KINDS = ("correct", "misplaced", "other_class", "background")


def instance_kinds(table: pa.Table, gt) -> dict:
    """The bank instances of ``table`` (box columns, label, scene_id) per class, by kind (``KINDS``;
    each instance's kind is :func:`instance_kind_list`'s)."""
    out = {c: dict.fromkeys(KINDS, 0) for c in CLASSES}
    for label, kind in zip(table.column("label").to_pylist(), instance_kind_list(table, gt)):
        if kind is not None:
            out[label][kind] += 1
    return out


def instance_kind_list(table: pa.Table, gt) -> list:
    """Each instance's kind (``KINDS``) against the truth ``gt``, None for a label that is not a class.

    correct: 3D IoU >= the class threshold with a ground-truth box of its class; misplaced: BEV
    IoU > 0.1 with one of its class but below that; other_class: BEV IoU > 0.1 only with a box of
    another label; background: overlaps no ground-truth box at all.
    """
    from ss3dctl.geometry.iou import bev_iou, iou3d
    from ss3dctl.tables.common import boxes_from_table

    boxes = boxes_from_table(table)
    labels = np.asarray(table.column("label").to_pylist(), dtype=object)
    scenes = np.asarray(table.column("scene_id").to_pylist(), dtype=object)
    gt_rows: dict[str, list[int]] = {}
    for j, sid in enumerate(gt.scene_id):
        gt_rows.setdefault(sid, []).append(j)
    kinds: list = []
    for i in range(len(labels)):
        if labels[i] not in CLASSES:
            kinds.append(None)
            continue
        g = np.asarray(gt_rows.get(scenes[i], []), dtype=np.int64)
        kind = "background"
        if len(g):
            box = boxes[i : i + 1].astype(np.float64)
            same = gt.label[g] == labels[i]
            bev = bev_iou(box, gt.boxes[g].astype(np.float64))[0]
            if same.any() and iou3d(box, gt.boxes[g[same]].astype(np.float64))[0].max() >= IOU_THRESH[labels[i]]:
                kind = "correct"
            elif (bev[same] > 0.1).any():
                kind = "misplaced"
            elif (bev > 0.1).any():
                kind = "other_class"
        kinds.append(kind)
    return kinds


def retired_errors(bank_dir, gt, round_: int) -> dict:
    """What the round ``round_`` retired from the bank of ``bank_dir`` (its mine output), per class:
    ``retired``, its kinds against the truth (:func:`instance_kinds`), ``wrong`` (not correct) and
    ``wrong_share``, and ``by_reason``."""
    import pyarrow.compute as pc

    from ss3dctl.tables.bank import BANK, resolve_bank

    resolved = resolve_bank(bank_dir)
    gone = resolved.retirements()
    gone = gone.filter(pc.equal(gone.column("retired_round"), round_))
    history = resolved.table(columns=[c for c in BANK.names if c != "points"], history=True)
    rows = history.filter(pc.is_in(history.column("instance_id"), value_set=gone.column("instance_id").combine_chunks()))
    kinds = instance_kinds(rows, gt)
    reasons = dict(zip(gone.column("instance_id").to_pylist(), gone.column("retire_reason").to_pylist()))
    out = {}
    for c in CLASSES:
        n = sum(kinds[c].values())
        by_reason: dict[str, int] = {}
        for iid, label in zip(rows.column("instance_id").to_pylist(), rows.column("label").to_pylist()):
            if label == c:
                by_reason[reasons[iid]] = by_reason.get(reasons[iid], 0) + 1
        wrong = n - kinds[c]["correct"]
        out[c] = {"retired": n, **kinds[c], "wrong": wrong, "wrong_share": (wrong / n) if n else None, "by_reason": by_reason}
    return out


RETURNS = ("next_round", "later", "never")


def retired_returns(bank_dir, gt, revise_iou: float = 0.5) -> dict:
    """Of the instances each round retired (the bank chain of ``bank_dir``, e.g. the last round's mine
    output), how many a later round mined again at the same place: a box of its class added after
    the retirement at 3D IoU >= ``revise_iou`` with it, in the next round (``next_round``), in a
    later one (``later``), or not by the bank's last round (``never``). ``{round: {when: {class:
    kinds}}}``, kinds against the truth (:func:`instance_kinds`). Evaluation only: what a rule that
    retires only after two unsupported rounds (``mine --retire-after 2``) would have kept."""
    import pyarrow.compute as pc

    from ss3dctl.geometry.iou import iou3d
    from ss3dctl.tables.bank import BANK, resolve_bank
    from ss3dctl.tables.common import boxes_from_table

    resolved = resolve_bank(bank_dir)
    history = resolved.table(columns=[c for c in BANK.names if c != "points"], history=True)
    boxes = boxes_from_table(history).astype(np.float64)
    scenes = np.asarray(history.column("scene_id").to_pylist(), dtype=object)
    labels = np.asarray(history.column("label").to_pylist(), dtype=object)
    added = history.column("round_added").to_numpy()
    row_of = {iid: i for i, iid in enumerate(history.column("instance_id").to_pylist())}
    gone = resolved.retirements()
    out = {}
    for r in sorted(set(gone.column("retired_round").to_pylist())):
        when = {k: [] for k in RETURNS}
        for iid in gone.filter(pc.equal(gone.column("retired_round"), r)).column("instance_id").to_pylist():
            i = row_of[iid]
            later = np.nonzero((scenes == scenes[i]) & (labels == labels[i]) & (added > r))[0]
            hit = iou3d(boxes[i : i + 1], boxes[later])[0] >= revise_iou if len(later) else np.zeros(0, dtype=bool)
            key = "next_round" if (hit & (added[later] == r + 1)).any() else "later" if hit.any() else "never"
            when[key].append(i)
        out[r] = {k: instance_kinds(history.take(pa.array(rows, pa.int64())), gt) for k, rows in when.items()}
    return out
