"""How much a scene's points and a second, augmented look of the detector back a claim about one box.

``review`` raises claims ("a label is missing here", "this label is misplaced", "nothing supports
this label"); the detector's score alone ranks a confident false positive on a handful of clutter
points above a real object. Independent evidence separates them:

- points under the claim (:func:`point_counts`): :func:`points_term` ``1 - exp(-n / scale)`` of
  the detection's ``n`` points, so a box over a handful of points is weak evidence whatever its
  score, while beyond a dozen points the count says little more (the detector's score judges those);
- for a label the detection disagrees with (misplaced, mis-sized, misoriented): the share of the
  two boxes' points that only one of them holds, ``|L xor D| / |L or D|`` (:func:`points_apart`),
  taken as its square root. A detection that merely jitters around a right label holds the same
  points as the label and shows a reviewer nothing; a label 1-2 m off its object holds few of the
  detection's points, though a long car moved along its length still shares many (hence the root);
- agreement of the augmented pass: the detector run once more on ``A(P)`` (the scene under its own
  global augmentation, :func:`ss3dctl.geometry.augment.scene_augment`), paired with the box the
  way ``mine`` pairs its twins (:func:`ss3dctl.mining.twins.paired_twins`). :func:`agreement_term`:
  a detection that reappears in the second view (twin IoU at ``full_iou`` or above) counts fully,
  one without a twin keeps only ``floor``. For ``unsupported`` the roles turn: a label the
  augmented pass does find is hardly unsupported.

:func:`evidence_score` multiplies them with the rule's own score (module doc of
:mod:`ss3dctl.steps.review`); every factor lies in [0, 1], and so does the product.
"""

from __future__ import annotations

import numpy as np

# claims that a detection makes (the rest, 'unsupported', rest on the label's box alone)
DETECTION_BACKED = ("missing", "wrong_class", "misplaced", "mis_sized", "misoriented")
LABEL_VS_DETECTION = ("misplaced", "mis_sized", "misoriented")  # a label and the detection of its class that disagree


def point_counts(points: np.ndarray, label_box: np.ndarray | None, det_box: np.ndarray | None) -> tuple[int | None, int | None, int | None]:
    """Points inside the label's box, inside the detection's, and inside both (None for an absent box)."""
    from ss3dctl.geometry.inside import points_in_boxes_mask

    boxes = [b for b in (label_box, det_box) if b is not None]
    if not boxes:
        return None, None, None
    inside = points_in_boxes_mask(np.asarray(points)[:, :3], np.asarray(boxes, np.float64).reshape(-1, 7))
    counts = iter(inside.sum(axis=0).tolist())
    n_label = None if label_box is None else int(next(counts))
    n_det = None if det_box is None else int(next(counts))
    both = int(inside.all(axis=1).sum()) if len(boxes) == 2 else None
    return n_label, n_det, both


def twin_ious(boxes: np.ndarray, labels: np.ndarray, aug_pred) -> np.ndarray:
    """For boxes ``(M, 7)`` of P with their classes: the best 3D IoU of ``A(box)`` with a same-class
    detection of the augmented pass (0 where none pairs); ``aug_pred``: that scene's predictions in
    the augmented frame (carrying ``augment``), or None when the detector found nothing there."""
    from ss3dctl.mining.twins import paired_twins

    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    augment = None if aug_pred is None else aug_pred.augment
    return paired_twins(boxes, np.asarray(labels, object), augment, aug_pred)[0]


def points_term(n: float, scale: float) -> float:
    return 1.0 - float(np.exp(-float(n) / scale))


def points_apart(n_label: int, n_det: int, n_both: int) -> float:
    """The share of the points in label or detection that only one of the two holds (0 when both are empty)."""
    union = n_label + n_det - n_both
    return (union - n_both) / union if union > 0 else 0.0


def agreement_term(twin_iou: float, full_iou: float, floor: float, against: bool = False) -> float:
    """``floor + (1 - floor) * a`` with ``a = min(1, twin_iou / full_iou)``, or ``1 - a`` when the
    augmented pass agreeing speaks ``against`` the claim (an 'unsupported' label it finds)."""
    a = min(1.0, max(0.0, twin_iou) / full_iou)
    return floor + (1.0 - floor) * ((1.0 - a) if against else a)


def evidence_score(reason: str, rule_score: float, n_label: int | None, n_det: int | None, n_both: int | None, twin_iou: float | None,
                   full_iou: float, points_scale: float, floor: float) -> float:
    """The evidence ranking score of one item, in [0, 1] (module doc): the rule's score times the
    augmented pass's agreement (1 without that pass) times, for a detection-backed claim, the
    detection's points term, and for a label the detection disagrees with, also the root of the points apart.
    ``unsupported`` takes no points term here: its rule score already grows with the label's points."""
    agree = 1.0 if twin_iou is None else agreement_term(twin_iou, full_iou, floor, against=reason not in DETECTION_BACKED)
    if reason not in DETECTION_BACKED:
        return rule_score * agree
    score = rule_score * points_term(n_det or 0, points_scale) * agree
    if reason in LABEL_VS_DETECTION:
        score *= points_apart(n_label or 0, n_det or 0, n_both or 0) ** 0.5
    return score


def weigh_items(items: list, labels, dets, points: np.ndarray, aug, config) -> tuple[list, list]:
    """One scene's ``review`` items (:class:`ss3dctl.steps.review.Item`; ``labels``, ``dets`` and
    ``config`` its ``Labels``, ``Dets`` and ``ReviewConfig``): count the points under every item,
    pair its box with the augmented pass (``aug``: the scene's predictions on A(P) in the augmented
    frame, None where there were none) and set its ranking score by ``config.ranking``. Returns the
    items listed (ranking score at least ``config.listed_from`` times the most the item's reason
    can score, ``config.ceiling``) and those left out."""
    listed, left = [], []
    for it in items:
        label_box = None if it.label_index is None else np.asarray(labels.boxes[it.label_index], np.float64)
        det_box = None if it.det_index is None else np.asarray(dets.boxes[it.det_index], np.float64)
        n_label, it.det_points, it.shared_points = point_counts(points, label_box, det_box)
        it.points = n_label if n_label is not None else it.det_points
        backed = it.reason in DETECTION_BACKED  # the claim rests on the detection (else on the label alone)
        cls = str(dets.label[it.det_index]) if backed else it.label  # the class the twin must have
        if config.augmented:
            it.twin_iou = float(twin_ious(det_box if backed else label_box, [cls], aug)[0])
        it.rule_score = it.score
        if config.ranking == "evidence":
            it.score = evidence_score(it.reason, it.rule_score, n_label, it.det_points, it.shared_points, it.twin_iou, config.twin_full_iou,
                                      config.evidence_points_scale, config.twin_floor)
        (listed if it.score >= config.listed_from * config.ceiling(it.reason) else left).append(it)
    return listed, left
