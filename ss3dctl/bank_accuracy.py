"""Box accuracy of an instance bank against the hidden truth: evaluation only (the steps never read truth).

For the with/without ``refine-temporal`` measurement of issue 10: mean 3D IoU of the correct
instances, precision and recall, per class (``bench/bank_accuracy.py`` runs it on two banks).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from ss3dctl.tables.common import CLASSES, SOURCE_PSEUDO


def bank_accuracy(bank: pa.Table, gt, pseudo_only: bool = False) -> dict:
    """Box accuracy of a bank against the hidden truth ``gt`` (``Boxes``), per class and over all.

    An instance is correct when its best 3D IoU with a truth box of its class in its scene reaches
    the report's threshold (0.7 Car, 0.5 Pedestrian/Cyclist): ``mean_iou_correct`` is the mean of
    those best IoUs, ``precision`` the share of correct instances, ``recall`` the share of truth
    boxes with at least one point that some instance matches. ``pseudo_only`` scores the mined
    instances alone (precision and mean IoU; recall then counts only what they found).
    """
    from ss3dctl.geometry.iou import iou3d
    from ss3dctl.report import IOU_THRESH
    from ss3dctl.tables.common import boxes_from_table

    if pseudo_only:
        src = np.asarray(bank.column("source").to_pylist(), dtype=object)
        bank = bank.filter(pa.array(src == SOURCE_PSEUDO))
    boxes = boxes_from_table(bank)
    labels = np.asarray(bank.column("label").to_pylist(), dtype=object)
    scenes = np.asarray(bank.column("scene_id").to_pylist(), dtype=object)
    out = {}
    all_ious: list[float] = []
    all_n = all_correct = 0
    for c in CLASSES:
        b_rows = np.nonzero(labels == c)[0]
        g_rows = np.nonzero((gt.label == c) & (gt.num_points > 0))[0]
        best = np.zeros(len(b_rows))
        found = np.zeros(len(g_rows), dtype=bool)
        for sid in set(scenes[b_rows].tolist()):
            bi = np.nonzero(scenes[b_rows] == sid)[0]
            gi = np.nonzero(gt.scene_id[g_rows] == sid)[0]
            if len(gi) == 0:
                continue
            iou = iou3d(boxes[b_rows[bi]], gt.boxes[g_rows[gi]].astype(np.float64))
            best[bi] = iou.max(axis=1)
            found[gi] |= iou.max(axis=0) >= IOU_THRESH[c]
        correct = best >= IOU_THRESH[c]
        all_ious.extend(best[correct].tolist())
        all_n += len(b_rows)
        all_correct += int(correct.sum())
        out[c] = {"instances": int(len(b_rows)), "correct": int(correct.sum()),
                  "mean_iou_correct": float(best[correct].mean()) if correct.any() else None,
                  "precision": float(correct.mean()) if len(b_rows) else None,
                  "recall": float(found.mean()) if len(g_rows) else None}
    out["all"] = {"instances": all_n, "correct": all_correct, "mean_iou_correct": float(np.mean(all_ious)) if all_ious else None,
                  "precision": (all_correct / all_n) if all_n else None}
    return out
