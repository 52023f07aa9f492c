"""Tests of ss3dctl.eval: KITTI-protocol AP (R40 / R11, 3D / BEV), readers and printing.

Expected APs are computed by hand from the devkit's rules; remember its threshold sampling: with N
valid GTs and n TP scores, ``get_thresholds`` keeps TP score i (descending, 0-based) when
``k / 40 <= (i + 1.5) / N`` (k = thresholds kept so far) or when it is the last one. Entry k of the
41-point precision array belongs to the k-th kept threshold; the tail is 0. AP_R40 = sum(p[1:41]) / 40,
AP_R11 = sum(p[0:41:4]) / 11, both x100.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pyarrow as pa
import pytest
import shapely

from ss3dctl.eval import ap as ev
from ss3dctl.eval.ap import EvalConfig, FrameBoxes, evaluate, format_table
from ss3dctl.eval.entry import frames_from_tables, read_kitti_label_dir
from ss3dctl.kitti.format import UNCALIBRATED, camera_to_lidar_boxes, kitti_difficulty
from ss3dctl.geometry import iou as iou_mod
from ss3dctl.tables.names import NAME_RULE

LEVELS = ("easy", "moderate", "hard")


# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------


def box(x, y=0.0, z=-1.0, l=3.9, w=1.6, h=1.5, yaw=0.0):
    return [x, y, z, l, w, h, yaw]


def gtf(sid, rows):
    """rows: (label, box, difficulty)."""
    if not rows:
        return FrameBoxes(sid, [], np.zeros((0, 7)), difficulty=[])
    return FrameBoxes(sid, [r[0] for r in rows], [r[1] for r in rows], difficulty=[r[2] for r in rows])


def dtf(sid, rows, heights=None):
    """rows: (label, box, score)."""
    if not rows:
        return FrameBoxes(sid, [], np.zeros((0, 7)), scores=[])
    return FrameBoxes(
        sid, [r[0] for r in rows], [r[1] for r in rows], scores=[r[2] for r in rows], bbox_height=heights
    )


def ap(res, cls="Car", metric="3d", kind="R40", level="easy"):
    return res[cls][metric][kind][level]


def all_aps(res, cls="Car"):
    return [res[cls][m][k][lv] for m in ("3d", "bev") for k in ("R40", "R11") for lv in LEVELS]


def scores_for(i, lo=0.5, hi=0.9, n=100):
    """Distinct descending scores."""
    return hi - (hi - lo) * i / n


# ------------------------------------------------------------------------------------------------
# hand-computed precision / recall cases
# ------------------------------------------------------------------------------------------------


def test_perfect_detections_give_100_and_missing_levels_none():
    gt, pr = [], []
    for i in range(45):
        rows = [("Car", box(10.0), 0), ("Pedestrian", box(20.0, l=0.8, w=0.6, h=1.7), 1),
                ("Cyclist", box(30.0, l=1.8, w=0.6, h=1.7), 2)]
        gt.append(gtf(f"s{i}", rows))
        pr.append(dtf(f"s{i}", [(lab, b, scores_for(i)) for lab, b, _ in rows]))
    res = evaluate(gt, pr)
    assert all_aps(res, "Car") == pytest.approx([100.0] * 12)
    for m in ("3d", "bev"):
        for k in ("R40", "R11"):
            # Pedestrians are moderate: no valid GT at easy -> None.
            assert res["Pedestrian"][m][k] == pytest.approx({"easy": None, "moderate": 100.0, "hard": 100.0})
            assert res["Cyclist"][m][k] == pytest.approx({"easy": None, "moderate": None, "hard": 100.0})


@pytest.mark.parametrize(
    "n_gt, r40, r11",
    [
        # n TP scores with n <= 40 GTs: every score is a threshold, precision 1 at entries 0..n-1.
        (2, 100 * 1 / 40, 100 * 1 / 11),
        (40, 100 * 39 / 40, 100 * 10 / 11),
        (41, 100.0, 100.0),
    ],
)
def test_devkit_threshold_sampling_with_few_gts(n_gt, r40, r11):
    gt = [gtf("a", [("Car", box(10.0 * j), 0) for j in range(n_gt)])]
    pr = [dtf("a", [("Car", box(10.0 * j), scores_for(j)) for j in range(n_gt)])]
    res = evaluate(gt, pr)
    assert ap(res, kind="R40") == pytest.approx(r40)
    assert ap(res, kind="R11") == pytest.approx(r11)


def test_one_tp_one_fp_lower_score_two_gt():
    # 2 GT, det A on GT 1 (0.9), det B on nothing (0.5). TP scores [0.9], N = 2 -> thresholds [0.9];
    # at 0.9: tp 1, fp 0 (B below) -> p[0] = 1, rest 0. R40 = 0, R11 = 1/11.
    gt = [gtf("a", [("Car", box(10.0), 0), ("Car", box(20.0), 0)])]
    pr = [dtf("a", [("Car", box(10.0), 0.9), ("Car", box(40.0), 0.5)])]
    res = evaluate(gt, pr)
    for m in ("3d", "bev"):
        assert ap(res, metric=m, kind="R40") == pytest.approx(0.0)
        assert ap(res, metric=m, kind="R11") == pytest.approx(100.0 / 11)


def test_one_tp_one_fp_repeated_r40_and_r11_differ():
    # 40 such frames: N = 80, 40 TP scores. Kept: i = 0, then i = 2k - 1 for k = 1..19 (k/40 <= (i+1.5)/80),
    # then the last: 21 thresholds, precision 1 at each (every FP scores below every TP).
    # R40 = 20/40 = 50 %, R11 = entries {0,4,8,12,16,20} = 6/11 = 54.55 %.
    gt, pr = [], []
    for i in range(40):
        gt.append(gtf(f"s{i}", [("Car", box(10.0), 0), ("Car", box(20.0), 0)]))
        pr.append(dtf(f"s{i}", [("Car", box(10.0), scores_for(i, 0.6, 0.9)), ("Car", box(40.0), 0.5 - i / 1000)]))
    res = evaluate(gt, pr)
    assert ap(res, kind="R40") == pytest.approx(50.0)
    assert ap(res, kind="R11") == pytest.approx(600.0 / 11)
    assert ap(res, kind="R40") != pytest.approx(ap(res, kind="R11"))


def test_fp_above_every_tp_interpolates_precision():
    # As above but every FP scores above every TP: at the threshold of the (i+1)-th TP, tp = i + 1,
    # fp = 40 -> precision (i+1)/(i+41), increasing in i; max to the right gives 40/80 = 0.5 at all 21
    # entries. R40 = 20 * 0.5 / 40 = 25 %, R11 = 6 * 0.5 / 11 = 27.27 %.
    gt, pr = [], []
    for i in range(40):
        gt.append(gtf(f"s{i}", [("Car", box(10.0), 0), ("Car", box(20.0), 0)]))
        pr.append(dtf(f"s{i}", [("Car", box(10.0), scores_for(i, 0.5, 0.9)), ("Car", box(40.0), 0.95 + i / 1000)]))
    res = evaluate(gt, pr)
    assert ap(res, kind="R40") == pytest.approx(25.0)
    assert ap(res, kind="R11") == pytest.approx(300.0 / 11)


def _hard_only_case(detect_hard: bool, hard_det_x: float = 30.0):
    gt, pr = [], []
    for i in range(41):
        gt.append(gtf(f"s{i}", [("Car", box(10.0), 0), ("Car", box(30.0), 2)]))
        dets = [("Car", box(10.0), scores_for(i, 0.5, 0.8))]
        if detect_hard:  # scores above every TP of the easy car: as an FP it would hurt precision
            dets.append(("Car", box(hard_det_x), scores_for(i, 0.85, 0.99)))
        pr.append(dtf(f"s{i}", dets))
    return evaluate(gt, pr)


def test_detection_of_hard_only_gt_is_neither_tp_nor_fp_at_easy():
    res = _hard_only_case(detect_hard=True)
    for m in ("3d", "bev"):
        for k in ("R40", "R11"):
            # easy / moderate: the hard car is ignored and so is the det on it; hard: 82 valid, 82 TP.
            assert res["Car"][m][k] == pytest.approx({"easy": 100.0, "moderate": 100.0, "hard": 100.0})


def test_undetected_hard_only_gt_is_not_a_miss_at_easy():
    res = _hard_only_case(detect_hard=False)
    # easy: the hard car is ignored (no FN) -> 100. hard: N = 82, 41 TPs -> 21 thresholds -> R40 50 %.
    assert ap(res, level="easy") == pytest.approx(100.0)
    assert ap(res, level="moderate") == pytest.approx(100.0)
    assert ap(res, level="hard") == pytest.approx(50.0)
    assert ap(res, level="hard", kind="R11") == pytest.approx(600.0 / 11)


def test_control_unmatched_high_score_det_is_fp():
    # Same det moved off the hard car: now an FP above every TP -> easy AP well below 100.
    res = _hard_only_case(detect_hard=True, hard_det_x=50.0)
    # p = (i+1)/(i+42) at the i-th TP, max to the right = 41/82 = 0.5 at entries 0..40 -> R40 50 %.
    assert ap(res, level="easy") == pytest.approx(50.0)


def test_van_gt_is_ignored_for_car_and_person_sitting_for_pedestrian():
    gt, pr_on, pr_off, pr_none = [], [], [], []
    for i in range(41):
        gt.append(gtf(f"s{i}", [("Car", box(10.0), 0), ("Van", box(30.0, l=5.0, h=2.2), 0),
                                ("Pedestrian", box(50.0, l=0.8, w=0.6, h=1.7), 0),
                                ("Person_sitting", box(60.0, l=0.8, w=0.6, h=1.2), 0)]))
        base = [("Car", box(10.0), scores_for(i, 0.5, 0.8)),
                ("Pedestrian", box(50.0, l=0.8, w=0.6, h=1.7), scores_for(i, 0.5, 0.8))]
        hi = scores_for(i, 0.85, 0.99)
        pr_on.append(dtf(f"s{i}", base + [("Car", box(30.0, l=5.0, h=2.2), hi),
                                          ("Pedestrian", box(60.0, l=0.8, w=0.6, h=1.2), hi)]))
        pr_off.append(dtf(f"s{i}", base + [("Car", box(-30.0), hi)]))
        pr_none.append(dtf(f"s{i}", base))
    on, off, none = evaluate(gt, pr_on), evaluate(gt, pr_off), evaluate(gt, pr_none)
    assert all_aps(on, "Car") == pytest.approx([100.0] * 12)
    assert all_aps(on, "Pedestrian") == pytest.approx([100.0] * 12)
    assert all_aps(none, "Car") == pytest.approx([100.0] * 12)  # undetected Van: not a miss
    assert ap(off, level="easy") == pytest.approx(50.0)  # control: the same det elsewhere is an FP


def test_other_classes_and_dontcare_are_not_considered():
    gt, pr = [], []
    for i in range(41):
        gt.append(gtf(f"s{i}", [("Car", box(10.0), 0), ("Truck", box(30.0), 0),
                                ("DontCare", [-1000.0, -1000.0, -1000.0, -1.0, -1.0, -1.0, -10.0], -1),
                                ("DontCare", box(50.0), -1)]))
        pr.append(dtf(f"s{i}", [("Car", box(10.0), scores_for(i, 0.5, 0.8)),
                                ("Car", box(30.0), scores_for(i, 0.85, 0.9)),  # on the Truck: FP
                                ("Car", box(50.0), scores_for(i, 0.91, 0.99)),  # on DontCare: FP in 3D/BEV
                                ("Van", box(10.0), 0.99)]))  # other-class detection: not considered
    res = evaluate(gt, pr)
    # 82 FPs (Truck, DontCare) above every TP; N = 41 keeps all 41 TP scores (k/40 <= (i+1.5)/41 for
    # all i) -> entries 0..40. p = (i+1)/(i+1+82) at the i-th TP, max to the right = 41/123 = 1/3.
    assert ap(res, level="easy") == pytest.approx(100.0 / 3)
    assert ap(res, level="easy", kind="R11") == pytest.approx(100.0 / 3)


def test_scene_without_predictions_lowers_recall():
    gt = [gtf(f"s{i}", [("Car", box(10.0), 0)]) for i in range(82)]
    pr = [dtf(f"s{i}", [("Car", box(10.0), scores_for(i))]) for i in range(41)]
    # N = 82, 41 TPs at precision 1 -> 21 thresholds -> R40 = 20/40, R11 = 6/11.
    res = evaluate(gt, pr)
    assert ap(res, kind="R40") == pytest.approx(50.0)
    assert ap(res, kind="R11") == pytest.approx(600.0 / 11)
    # An explicit empty prediction frame is the same as none.
    res2 = evaluate(gt, pr + [FrameBoxes.empty(f"s{i}", with_scores=True) for i in range(41, 82)])
    assert res2 == res
    # Without the GT-only scenes: 100.
    assert ap(evaluate(gt[:41], pr)) == pytest.approx(100.0)


@pytest.mark.parametrize("cls, thr, size", [("Car", 0.7, (3.9, 1.6, 1.5)), ("Pedestrian", 0.5, (0.8, 0.6, 1.7))])
@pytest.mark.parametrize("delta, expect", [(-0.01, 0.0), (0.01, 100.0)])
def test_iou_just_under_and_over_threshold(cls, thr, size, delta, expect):
    l, w, h = size
    target = thr + delta
    shift = l * (1 - target) / (1 + target)  # same-size boxes shifted along x: IoU = (l - d) / (l + d)
    gb = box(10.0, l=l, w=w, h=h)
    db = box(10.0 + shift, l=l, w=w, h=h)
    assert iou_mod.iou3d(np.array([db]), np.array([gb]))[0, 0] == pytest.approx(target)
    assert iou_mod.bev_iou(np.array([db]), np.array([gb]))[0, 0] == pytest.approx(target)
    gt = [gtf(f"s{i}", [(cls, gb, 0)]) for i in range(41)]
    pr = [dtf(f"s{i}", [(cls, db, scores_for(i))]) for i in range(41)]
    res = evaluate(gt, pr)
    assert all_aps(res, cls) == pytest.approx([expect] * 12)


@pytest.mark.parametrize("value, expect", [(0.7, 0.0), (float(np.nextafter(0.7, 1.0)), 100.0)])
def test_match_needs_iou_strictly_above_threshold(monkeypatch, value, expect):
    const = lambda a, b: np.full((len(a), len(b)), value)  # noqa: E731
    monkeypatch.setattr(iou_mod, "iou3d", const)
    monkeypatch.setattr(iou_mod, "bev_iou", const)
    gt = [gtf(f"s{i}", [("Car", box(10.0), 0)]) for i in range(41)]
    pr = [dtf(f"s{i}", [("Car", box(10.0), scores_for(i))]) for i in range(41)]
    assert all_aps(evaluate(gt, pr)) == pytest.approx([expect] * 12)


def test_detection_height_filter_only_with_bbox_height():
    gt, pr_h, pr_noh = [], [], []
    for i in range(41):
        gt.append(gtf(f"s{i}", [("Car", box(10.0), 0)]))
        rows = [("Car", box(10.0), scores_for(i, 0.5, 0.8)), ("Car", box(40.0), scores_for(i, 0.85, 0.99))]
        pr_h.append(dtf(f"s{i}", rows, heights=[60.0, 30.0]))  # FP is 30 px: < 40 ignored, >= 25 counts
        pr_noh.append(dtf(f"s{i}", rows))
    with_h, no_h = evaluate(gt, pr_h), evaluate(gt, pr_noh)
    assert ap(with_h, level="easy") == pytest.approx(100.0)
    assert ap(with_h, level="moderate") == pytest.approx(50.0)  # p = 41/82 at every entry
    assert [ap(no_h, level=lv) for lv in LEVELS] == pytest.approx([50.0] * 3)
    # NaN heights mean "no image box": no filter.
    pr_nan = [dtf(f.scene_id, list(zip(f.labels, f.boxes, f.scores)), heights=[np.nan, np.nan]) for f in pr_h]
    assert evaluate(gt, pr_nan) == no_h


def test_class_without_gt_is_none_and_json_ready():
    gt = [gtf(f"s{i}", [("Car", box(10.0), 0)]) for i in range(41)]
    pr = [dtf(f"s{i}", [("Car", box(10.0), scores_for(i)), ("Pedestrian", box(30.0, l=0.8, w=0.6), 0.9)])
          for i in range(41)]
    res = evaluate(gt, pr)
    for cls in ("Pedestrian", "Cyclist"):
        assert all(v is None for v in all_aps(res, cls))
    assert set(res) == {"Car", "Pedestrian", "Cyclist"}
    assert set(res["Car"]) == {"3d", "bev"} and set(res["Car"]["3d"]) == {"R40", "R11"}
    text = json.dumps(res)
    assert json.loads(text)["Cyclist"]["bev"]["R11"]["hard"] is None
    assert all(type(v) is float for v in all_aps(res, "Car"))


def test_no_frames_at_all():
    res = evaluate([], [])
    assert all(v is None for cls in res for v in all_aps(res, cls))


def test_predictions_for_unknown_scene_raise():
    gt = [gtf("a", [("Car", box(10.0), 0)])]
    pr = [dtf("a", [("Car", box(10.0), 0.9)]), dtf("zz_unknown", [("Car", box(10.0), 0.9)])]
    with pytest.raises(ValueError, match="zz_unknown"):
        evaluate(gt, pr)


def test_duplicate_scene_and_bad_inputs_raise():
    g = gtf("a", [("Car", box(10.0), 0)])
    with pytest.raises(ValueError, match="more than once"):
        evaluate([g, g], [])
    with pytest.raises(ValueError, match="difficulty"):
        evaluate([FrameBoxes("a", ["Car"], [box(1.0)])], [])
    with pytest.raises(ValueError, match="scores"):
        evaluate([g], [FrameBoxes("a", ["Car"], [box(1.0)])])
    with pytest.raises(ValueError, match="shape"):
        FrameBoxes("a", ["Car", "Car"], [box(1.0)])


def test_nan_boxes_allowed_only_on_unused_rows():
    nan_box = [np.nan] * 7
    gt = [gtf(f"s{i}", [("Car", box(10.0), 0), ("DontCare", nan_box, -1), ("Misc", nan_box, -1)]) for i in range(41)]
    pr = [dtf(f"s{i}", [("Car", box(10.0), scores_for(i)), ("Truck", nan_box, 0.5)]) for i in range(41)]
    assert all_aps(evaluate(gt, pr)) == pytest.approx([100.0] * 12)
    with pytest.raises(ValueError, match="NaN"):
        evaluate([gtf("a", [("Van", nan_box, 0)])], [])
    with pytest.raises(ValueError, match="NaN"):
        evaluate([gtf("a", [])], [dtf("a", [("Car", nan_box, 0.5)])])
    with pytest.raises(ValueError, match="scores"):
        evaluate([gtf("a", [])], [dtf("a", [("Car", box(1.0), np.nan)])])


def test_config_thresholds_and_metrics():
    cfg = EvalConfig()
    assert cfg.iou_threshold("Car") == 0.7 and cfg.iou_threshold("cyclist") == 0.5
    hash(cfg)
    # IoU 0.6 (shift along x): a miss at 0.7, a hit at 0.5.
    shift = 3.9 * 0.4 / 1.6
    gt = [gtf(f"s{i}", [("Car", box(10.0), 0)]) for i in range(41)]
    pr = [dtf(f"s{i}", [("Car", box(10.0 + shift), scores_for(i))]) for i in range(41)]
    assert ap(evaluate(gt, pr)) == pytest.approx(0.0)
    loose = EvalConfig(classes=("Car",), iou_thresholds={"Car": 0.5}, metrics=("bev",))
    res = evaluate(gt, pr, loose)
    assert set(res) == {"Car"} and set(res["Car"]) == {"bev"}
    assert ap(res, metric="bev") == pytest.approx(100.0)
    with pytest.raises(ValueError):
        EvalConfig(metrics=("2d",))
    with pytest.raises(ValueError):
        EvalConfig(classes=("Truck",))


# ------------------------------------------------------------------------------------------------
# cross-check against a plain-Python transliteration of the devkit (all GT rows kept, with -1 ones)
# ------------------------------------------------------------------------------------------------


def _ref_ap(gt_frames, pred_frames, cls, metric, level, min_overlap):
    iou_fn = {"3d": iou_mod.iou3d, "bev": iou_mod.bev_iou}[metric]
    neighbour = {"car": "van", "pedestrian": "person_sitting"}.get(cls.lower())
    preds = {f.scene_id: f for f in pred_frames}
    per_frame, num_valid = [], 0
    for g in gt_frames:
        ig_gt = []
        for lab, d in zip(g.labels, g.difficulty):
            lab = lab.lower()
            vc = 1 if lab == cls.lower() else (0 if lab == neighbour else -1)
            ignore = not (0 <= d <= level)
            if vc == 1 and not ignore:
                ig_gt.append(0)
                num_valid += 1
            elif vc == 0 or (ignore and vc == 1):
                ig_gt.append(1)
            else:
                ig_gt.append(-1)
        p = preds.get(g.scene_id)
        if p is None:
            p = FrameBoxes.empty(g.scene_id, with_scores=True)
        ig_dt = []
        for j, lab in enumerate(p.labels):
            if lab.lower() != cls.lower():
                ig_dt.append(-1)
            elif p.bbox_height is not None and p.bbox_height[j] < ev.MIN_HEIGHT[level]:
                ig_dt.append(1)
            else:
                ig_dt.append(0)
        ov = iou_fn(p.boxes, g.boxes) if len(p) and len(g) else np.zeros((len(p), len(g)))
        per_frame.append((ov, ig_gt, ig_dt, p.scores if len(p) else np.zeros(0)))
    if num_valid == 0:
        return None, None

    def stats(ov, ig_gt, ig_dt, sc, thresh, compute_fp):
        nd = len(ig_dt)
        assigned = [False] * nd
        tp = fp = fn = 0
        tps = []
        for i in range(len(ig_gt)):
            if ig_gt[i] == -1:
                continue
            det_idx, valid, max_ov, ass_ign = -1, -1e7, 0.0, False
            for j in range(nd):
                if ig_dt[j] == -1 or assigned[j] or (compute_fp and sc[j] < thresh):
                    continue
                o = ov[j, i]
                if not compute_fp and o > min_overlap and sc[j] > valid:
                    det_idx, valid = j, sc[j]
                elif compute_fp and o > min_overlap and (o > max_ov or ass_ign) and ig_dt[j] == 0:
                    max_ov, det_idx, valid, ass_ign = o, j, 1, False
                elif compute_fp and o > min_overlap and valid == -1e7 and ig_dt[j] == 1:
                    det_idx, valid, ass_ign = j, 1, True
            if valid == -1e7 and ig_gt[i] == 0:
                fn += 1
            elif valid != -1e7 and (ig_gt[i] == 1 or ig_dt[det_idx] == 1):
                assigned[det_idx] = True
            elif valid != -1e7:
                tp += 1
                tps.append(sc[det_idx])
                assigned[det_idx] = True
        if compute_fp:
            fp = sum(1 for j in range(nd) if not (assigned[j] or ig_dt[j] in (-1, 1) or sc[j] < thresh))
        return tp, fp, fn, tps

    tps = []
    for fr in per_frame:
        tps += stats(*fr, 0.0, False)[3]
    scores = sorted(tps, reverse=True)
    thresholds, cur = [], 0.0
    for i, s in enumerate(scores):
        lr = (i + 1) / num_valid
        rr = (i + 2) / num_valid if i < len(scores) - 1 else lr
        if (rr - cur) < (cur - lr) and i < len(scores) - 1:
            continue
        thresholds.append(s)
        cur += 1 / 40.0
    prec = np.zeros(41)
    for t, th in enumerate(thresholds):
        tp = fp = 0
        for fr in per_frame:
            a, b, _, _ = stats(*fr, th, True)
            tp, fp = tp + a, fp + b
        prec[t] = tp / (tp + fp)
    for t in range(len(thresholds)):
        prec[t] = prec[t:].max()
    return sum(prec[1:]) / 40 * 100, sum(prec[::4]) / 11 * 100


def _random_frames(rng, n_scenes, with_heights):
    names = np.array(["Car", "Van", "Pedestrian", "Person_sitting", "Cyclist", "Truck", "DontCare"])
    gt, pr = [], []
    for s in range(n_scenes):
        ng = int(rng.integers(0, 9))
        centres = np.c_[rng.uniform(0, 40, ng), rng.uniform(-15, 15, ng)]
        lab = rng.choice(names, ng, p=[0.4, 0.1, 0.2, 0.05, 0.15, 0.05, 0.05])
        small = np.isin(lab, ["Pedestrian", "Person_sitting", "Cyclist"])[:, None]
        size = np.where(small, [0.9, 0.7, 1.7], [4.0, 1.7, 1.5])
        gb = np.c_[centres, rng.uniform(-1.2, -0.8, ng), size, rng.uniform(-np.pi, np.pi, ng)]
        gt.append(FrameBoxes(f"f{s}", lab, gb, difficulty=rng.integers(-1, 3, ng)))
        nd = int(rng.integers(0, 12))
        src = rng.integers(0, max(ng, 1), nd)
        if ng:
            db = gb[src] + rng.normal(0, 1, (nd, 7)) * [0.3, 0.3, 0.15, 0.1, 0.05, 0.05, 0.1]
            dl = np.where(rng.random(nd) < 0.8, lab[src], rng.choice(["Car", "Pedestrian", "Cyclist"], nd))
        else:
            db = np.c_[rng.uniform(0, 40, nd), rng.uniform(-15, 15, nd), np.full((nd, 5), [-1, 4, 1.7, 1.5, 0])]
            dl = rng.choice(["Car", "Pedestrian", "Cyclist"], nd)
        db[:, 3:6] = np.abs(db[:, 3:6])
        heights = rng.uniform(15, 80, nd) if with_heights else None
        if s % 7 == 3:
            continue  # no prediction frame for this scene
        pr.append(FrameBoxes(f"f{s}", dl, db, scores=rng.random(nd), bbox_height=heights))
    return gt, pr


@pytest.mark.parametrize("seed, with_heights", [(0, False), (1, True), (2, False)])
def test_matches_plain_python_devkit(seed, with_heights):
    rng = np.random.default_rng(seed)
    gt, pr = _random_frames(rng, 60, with_heights)
    res = evaluate(gt, pr)
    checked = 0
    for cls, thr in (("Car", 0.7), ("Pedestrian", 0.5), ("Cyclist", 0.5)):
        for m in ("3d", "bev"):
            for level, name in enumerate(LEVELS):
                r40, r11 = _ref_ap(gt, pr, cls, m, level, thr)
                assert res[cls][m]["R40"][name] == pytest.approx(r40, abs=1e-9)
                assert res[cls][m]["R11"][name] == pytest.approx(r11, abs=1e-9)
                checked += r40 is not None and r40 > 0
    assert checked >= 6  # the random case does exercise non-trivial APs


# ------------------------------------------------------------------------------------------------
# tables
# ------------------------------------------------------------------------------------------------


def _table(rows, extra):
    names = ["scene_id", "label", "x", "y", "z", "dx", "dy", "dz", "heading"]
    cols = {k: [r[i] for r in rows] for i, k in enumerate(names)}
    for k, vals in extra.items():
        cols[k] = vals
    return pa.table(cols)


def test_frames_from_tables_round_trip():
    g_rows = [("b", "Car", *box(10.0)), ("a", "Car", *box(12.0)), ("b", "Van", *box(30.0)), ("a", "Car", *box(40.0))]
    gt_table = _table(g_rows, {"difficulty": pa.array([0, 1, 0, 2], pa.int8())})
    p_rows = [("a", "Car", *box(12.0)), ("b", "Car", *box(10.0))]
    pred_table = _table(p_rows, {"score": pa.array([0.9, 0.8], pa.float32()),
                                 "bbox_height": pa.array([None, 50.0], pa.float32())})
    gt_table = gt_table.set_column(1, "label", gt_table.column("label").dictionary_encode())
    gts, preds = frames_from_tables(gt_table, pred_table, scene_ids=["empty", "a"])
    assert [f.scene_id for f in gts] == ["empty", "a", "b"]
    assert len(gts[0]) == 0
    assert gts[1].labels.tolist() == ["Car", "Car"] and gts[1].difficulty.tolist() == [1, 2]
    np.testing.assert_allclose(gts[1].boxes[:, 0], [12.0, 40.0])
    assert gts[2].labels.tolist() == ["Car", "Van"]
    assert [f.scene_id for f in preds] == ["a", "b"]
    assert preds[0].scores == pytest.approx([0.9]) and np.isnan(preds[0].bbox_height[0])
    direct = evaluate(
        [gtf("empty", []), gtf("a", [("Car", box(12.0), 1), ("Car", box(40.0), 2)]),
         gtf("b", [("Car", box(10.0), 0), ("Van", box(30.0), 0)])],
        [dtf("a", [("Car", box(12.0), 0.9)], heights=[np.nan]), dtf("b", [("Car", box(10.0), 0.8)], heights=[50.0])],
    )
    assert evaluate(gts, preds) == direct
    gts2, preds2 = frames_from_tables(gt_table, None)
    assert [f.scene_id for f in gts2] == ["b", "a"] and preds2 == []
    with pytest.raises(ValueError, match="score"):
        frames_from_tables(gt_table, _table(p_rows, {}))
    with pytest.raises(ValueError, match="difficulty"):
        frames_from_tables(_table(g_rows, {}), pred_table)


# ------------------------------------------------------------------------------------------------
# KITTI text files
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "height, occ, trunc, expect",
    [
        (41.0, 0, 0.0, 0),
        (40.0, 0, 0.0, 1),  # the devkit ignores height <= MIN_HEIGHT: 40 px is not easy
        (40.01, 0, 0.15, 0),
        (50.0, 0, 0.16, 1),
        (50.0, 1, 0.0, 1),
        (50.0, 1, 0.30, 1),
        (50.0, 1, 0.31, 2),
        (50.0, 2, 0.0, 2),
        (50.0, 2, 0.50, 2),
        (50.0, 2, 0.51, -1),
        (50.0, 3, 0.0, -1),
        (25.5, 0, 0.0, 1),
        (25.0, 0, 0.0, -1),
        (25.5, 2, 0.4, 2),
        (10.0, 0, 0.0, -1),
        (float("nan"), 0, 0.0, -1),
    ],
)
def test_kitti_difficulty_cases(height, occ, trunc, expect):
    out = kitti_difficulty([height], [occ], [trunc])
    assert out.dtype == np.int8 and out.tolist() == [expect]


def test_kitti_difficulty_broadcasts():
    out = kitti_difficulty(np.array([45.0, 30.0, 30.0]), 0, np.array([0.0, 0.0, 0.4]))
    assert out.tolist() == [0, 1, 2] and out.dtype == np.int8


LABEL_LINES = [
    "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59",
    "Pedestrian 0.00 0 0.21 423.17 173.67 433.17 224.03 1.87 0.50 0.90 -5.91 1.61 34.73 0.04",
    "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10",
    "",
    "Van 0.40 1 2.00 100.0 150.0 300.0 250.0 2.20 1.90 5.00 4.00 1.60 12.00 3.10",
]


def test_read_kitti_labels_and_results(tmp_path):
    labels = tmp_path / "label_2"
    results = tmp_path / "results"
    labels.mkdir()
    results.mkdir()
    (labels / "000003.txt").write_text("\n".join(LABEL_LINES) + "\n")
    (labels / "000007.txt").write_text("")
    (results / "000003.txt").write_text(
        "Car -1 -1 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59 0.93\n"
    )
    gts = read_kitti_label_dir(labels)
    assert [f.scene_id for f in gts] == ["000003", "000007"]
    g = gts[0]
    assert g.labels.tolist() == ["Car", "Pedestrian", "Van"]  # DontCare skipped
    # x_l = z_c, y_l = -x_c, z_l = -y_c + h/2, dx = l, dy = w, dz = h, heading = -(ry + pi/2)
    np.testing.assert_allclose(g.boxes[0], [46.70, 0.65, -1.71 + 0.825, 3.64, 1.67, 1.65, -(-1.59 + np.pi / 2)])
    np.testing.assert_allclose(g.boxes[2, 6], -(3.10 + np.pi / 2) + 2 * np.pi)  # wrapped to [-pi, pi)
    assert -np.pi <= g.boxes[2, 6] < np.pi
    # heights 26.79 (occ 0, trunc 0) -> moderate; 50.36 -> easy; Van 100 px, occ 1, trunc 0.4 -> hard
    assert g.difficulty.tolist() == [1, 0, 2]
    np.testing.assert_allclose(g.bbox_height, [26.79, 50.36, 100.0])
    assert len(gts[1]) == 0 and gts[1].difficulty is not None

    preds = read_kitti_label_dir(results, split_ids=[3, "000007"], with_score=True)
    assert [f.scene_id for f in preds] == ["000003", "000007"]
    assert preds[0].scores.tolist() == [0.93] and len(preds[1]) == 0  # missing file: no detections
    np.testing.assert_allclose(preds[0].boxes, g.boxes[:1])
    np.testing.assert_allclose(preds[0].bbox_height, [26.79])

    res = evaluate(gts, preds)
    # One moderate car, detected: easy has no valid Car (None), moderate N = 1 -> R11 = 1/11 (devkit sampling)
    assert ap(res, level="easy") is None
    assert ap(res, level="moderate", kind="R11") == pytest.approx(100.0 / 11)

    with pytest.raises(ValueError, match="label file missing"):
        read_kitti_label_dir(labels, split_ids=["000009"])


def test_kitti_malformed_lines_raise(tmp_path):
    d = tmp_path / "labels"
    d.mkdir()
    path = d / "000001.txt"
    path.write_text(LABEL_LINES[0] + "\nCar 0.00 0 -1.58 587.01 173.33\n")
    with pytest.raises(ValueError, match=re.escape(f"{path}:2: expected 15 columns")):
        read_kitti_label_dir(d)
    path.write_text(LABEL_LINES[0] + "\n\n" + LABEL_LINES[0].replace("46.70", "abc") + "\n")
    with pytest.raises(ValueError, match=re.escape(f"{path}:3: non-numeric")):
        read_kitti_label_dir(d)
    path.write_text(LABEL_LINES[0] + "\n")  # 15 columns is not a result line
    with pytest.raises(ValueError, match=re.escape(f"{path}:1: expected 16 columns")):
        read_kitti_label_dir(d, with_score=True)


def _camera_devkit_iou(a, b):
    """Devkit-style IoU in the camera frame: BEV on (x, z), length along (cos ry, -sin ry), height
    from y - h (top) to y (bottom). a, b: (h, w, l, x, y, z, ry)."""

    def poly(c):
        h, w, l, x, y, z, ry = c
        u = np.array([np.cos(ry), -np.sin(ry)])
        v = np.array([np.sin(ry), np.cos(ry)])
        ctr = np.array([x, z])
        signs = ((1, 1), (-1, 1), (-1, -1), (1, -1))
        return shapely.Polygon([ctr + su * l / 2 * u + sv * w / 2 * v for su, sv in signs])

    pa_, pb = poly(a), poly(b)
    inter = pa_.intersection(pb).area
    bev = inter / (pa_.area + pb.area - inter)
    dh = max(0.0, min(a[4], b[4]) - max(a[4] - a[0], b[4] - b[0]))
    va, vb = a[0] * a[1] * a[2], b[0] * b[1] * b[2]
    return bev, inter * dh / (va + vb - inter * dh)


def test_camera_to_lidar_like_preserves_devkit_iou():
    rng = np.random.default_rng(5)
    for _ in range(40):
        xyz = [rng.uniform(-5, 5), rng.uniform(1, 2), rng.uniform(5, 40)]
        a = np.array([1.5, 1.6, 4.0, *xyz, rng.uniform(-np.pi, np.pi)])
        b = a + rng.normal(0, 1, 7) * [0.1, 0.1, 0.3, 0.8, 0.2, 0.8, 0.4]
        cams = np.stack([a, b])
        lid = camera_to_lidar_boxes(np.c_[cams[:, 3:6], cams[:, 0:3], cams[:, 6]], UNCALIBRATED)  # x y z h w l ry
        bev_ref, d3_ref = _camera_devkit_iou(a, b)
        assert iou_mod.bev_iou(lid[:1], lid[1:])[0, 0] == pytest.approx(bev_ref, abs=1e-9)
        assert iou_mod.iou3d(lid[:1], lid[1:])[0, 0] == pytest.approx(d3_ref, abs=1e-9)


# ------------------------------------------------------------------------------------------------
# printing and speed
# ------------------------------------------------------------------------------------------------


def test_format_table():
    gt = [gtf(f"s{i}", [("Car", box(10.0), 0)]) for i in range(41)]
    pr = [dtf(f"s{i}", [("Car", box(10.0), scores_for(i))]) for i in range(41)]
    text = format_table(evaluate(gt, pr))
    lines = text.splitlines()
    assert "AP R40" in lines[0] and "AP R11" in lines[0]
    assert "Easy" in lines[1] and "Mod" in lines[1] and "Hard" in lines[1]
    car3d = next(line for line in lines if line.startswith("Car") and "3D" in line)
    assert car3d.count("100.00") == 6
    ped = next(line for line in lines if line.startswith("Pedestrian") and "BEV" in line)
    assert ped.count("-") == 6
    assert len(lines) == 3 + 6


def test_200_random_scenes():
    """Many frames of every class at once (the timing lives in bench/bench_eval.py, which makes the same frames)."""
    from bench.bench_eval import random_frames

    gt, pr = random_frames(200, seed=11)
    res = evaluate(gt, pr)
    assert any(v for v in all_aps(res, "Car"))


@pytest.mark.parametrize("frame_id", ["../secret", "../../secret", "/tmp/secret", "000003/../../secret", "..", "00 03"])
def test_kitti_split_ids_never_reach_outside_the_folders(tmp_path, frame_id):
    """eval --format kitti --split: an id is <id>.txt under --gt and --pred, so the id rule (tables.common.NAME_RULE)
    refuses one that would name a file elsewhere; a valid label file planted outside is never read."""
    from click.testing import CliRunner

    from ss3dctl.cli import main

    labels, results = tmp_path / "kitti" / "label_2", tmp_path / "kitti" / "results"
    labels.mkdir(parents=True)
    results.mkdir()
    (labels / "000003.txt").write_text(LABEL_LINES[0] + "\n")
    (tmp_path / "kitti" / "secret.txt").write_text(LABEL_LINES[0] + "\n")  # what '../secret' would read
    split = tmp_path / "split.txt"
    split.write_text(f"000003\n{frame_id}\n")
    r = CliRunner().invoke(main, ["-q", "eval", "--format", "kitti", "--gt", str(labels), "--pred", str(results), "--split", str(split),
                                  "--json", str(tmp_path / "ap.json")])
    assert r.exit_code == 2 and r.stderr.strip().splitlines() == [f"error: {split}:2: frame id {frame_id!r} is not a valid name "
                                                                  f"({NAME_RULE})"], r.output
    assert not (tmp_path / "ap.json").exists()
    with pytest.raises(ValueError, match="is not a valid name"):
        read_kitti_label_dir(labels, split_ids=[frame_id])
