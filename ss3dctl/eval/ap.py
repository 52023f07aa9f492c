"""KITTI-protocol 3D / BEV average precision (AP R40 and AP R11), in percent.

This follows the official KITTI object devkit (``evaluate_object.cpp``) as ported to Python in
OpenPCDet's ``kitti_object_eval_python/eval.py``; the numbers are meant to be comparable with the
paper's tables, so the devkit's behaviour is kept even where it is surprising.

Protocol
--------
- Classes and IoU thresholds (``EvalConfig``): Car 0.7, Pedestrian 0.5, Cyclist 0.5, the same for
  the ``3d`` and ``bev`` metrics. A detection matches a ground-truth (GT) box only if the IoU is
  *strictly greater* than the threshold (devkit ``overlap > min_overlap``). IoUs come from
  :mod:`ss3dctl.geometry.iou` (``iou3d`` / ``bev_iou``) in the LiDAR frame.
- Difficulty levels easy / moderate / hard = 0 / 1 / 2. A GT row carries ``difficulty`` = the easiest
  level it qualifies for (-1 = none; :func:`ss3dctl.kitti.format.kitti_difficulty` computes it from a KITTI label). At level
  ``L`` a GT of the evaluated class is *valid* iff ``0 <= difficulty <= L``; a GT of the class with
  ``difficulty > L`` or ``-1`` is *ignored*, and so is every GT of the neighbour class (``Van`` for
  ``Car``, ``Person_sitting`` for ``Pedestrian``; label comparison is case-insensitive). An ignored GT
  is neither a miss nor a hit, and a detection matched to it is neither TP nor FP. GT rows of any
  other class play no part. ``DontCare`` rows are skipped: the devkit uses them only for the 2D
  image-box metric, never for 3D/BEV.
- Detections: only those labelled with the evaluated class. When a frame's predictions carry
  ``bbox_height`` (the 2D image box height in pixels, as KITTI result files do), detections lower
  than ``MIN_HEIGHT[L]`` = 40 / 25 / 25 px are *ignored detections* at level ``L`` (devkit
  ``height < MIN_HEIGHT``): they may absorb a GT without counting, and are never FP. LiDAR-only
  predictions have no image box (``bbox_height`` is None, or NaN per row): no height filter.
- Matching per frame, GT by GT in row order, exactly as the devkit's ``compute_statistics``: first a
  pass that takes, for each GT, the unassigned detection above the IoU threshold with the highest
  score; the scores of the TPs of valid GTs give the score thresholds (``get_thresholds``, 41 sample
  points over the number of valid GTs of all frames). Then, at each threshold, detections scoring
  below it are dropped, each GT takes the unassigned non-ignored detection of highest IoU (an
  ignored detection only if no other matches), and tp / fp / fn are counted over all frames.
  Precision at threshold ``i`` is ``tp / (tp + fp)`` (0 when both are 0; the devkit would give NaN,
  which cannot arise from a real TP threshold except in contrived cases), interpolated as
  ``max(precision[i:])``, and stored in a 41-entry array whose unused tail is 0.
- ``AP_R40`` = ``mean(precision[1:41]) * 100`` (``get_mAP_R40``); ``AP_R11`` =
  ``mean(precision[0:41:4]) * 100`` (``get_mAP``, the same 41-point array at recall 0, 0.1, ..., 1).

Devkit quirk kept on purpose: entry ``i`` of the precision array is the ``i``-th *selected
threshold*, which sits at recall ``~i/40`` only when there are more than 40 valid GTs. With fewer,
every TP score becomes a threshold and the array is zero-padded, so perfect detections of 2 GTs give
AP_R40 = 2.5 and AP_R11 = 9.09, of 40 GTs 97.5 and 90.91, of 41 or more GTs 100. Evaluate on a
realistic number of objects.

Deviations from the devkit, all outside the cases above: the devkit also turns detections of *other*
classes lower than ``MIN_HEIGHT`` into ignored detections of the evaluated class; here only
detections of the evaluated class are considered (LiDAR-only predictions have no heights, so this
never differs for them). Heights are compared as floats (the C++ devkit truncates detection heights
to int; the Python port, like this module, does not).

A class with zero valid GT at a level gets ``None`` (JSON ``null``) at that level for R40 and R11
(the devkit would print 0 there).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numba
import numpy as np

from ss3dctl.errors import InputError
from ss3dctl.kitti.format import LEVELS, MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT

__all__ = [
    "EvalConfig",
    "EvalInputError",
    "FrameBoxes",
    "LEVELS",
    "MIN_HEIGHT",
    "MAX_OCCLUSION",
    "MAX_TRUNCATION",
    "evaluate",
    "format_table",
]

METRICS: tuple[str, ...] = ("3d", "bev")
N_SAMPLE_PTS = 41

# Neighbour class of each evaluated class (lower case): its GTs are ignored, never missed.
NEIGHBOUR_CLASS: dict[str, str] = {"car": "van", "pedestrian": "person_sitting"}
DONTCARE = "dontcare"

_DEFAULT_CLASSES: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
_DEFAULT_IOU: tuple[tuple[str, float], ...] = (("Car", 0.7), ("Pedestrian", 0.5), ("Cyclist", 0.5))
_NO_DETECTION = -10000000.0  # the devkit's sentinel score


class EvalInputError(InputError, ValueError):
    """Bad evaluation input (frames, tables). A ``ValueError`` for library callers
    and an ``SS3DError`` so the CLI reports it in one line."""


# --------------------------------------------------------------------------------------------------
# Configuration and frames
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate. ``iou_thresholds`` is a tuple of ``(class, threshold)`` pairs (a mapping is
    accepted and frozen into pairs); the threshold applies to both metrics."""

    classes: tuple[str, ...] = _DEFAULT_CLASSES
    iou_thresholds: tuple[tuple[str, float], ...] = _DEFAULT_IOU
    metrics: tuple[str, ...] = METRICS

    def __post_init__(self) -> None:
        classes = (self.classes,) if isinstance(self.classes, str) else tuple(str(c) for c in self.classes)
        metrics = (self.metrics,) if isinstance(self.metrics, str) else tuple(str(m) for m in self.metrics)
        items = self.iou_thresholds.items() if isinstance(self.iou_thresholds, Mapping) else self.iou_thresholds
        thresholds = tuple((str(k), float(v)) for k, v in items)
        if not classes:
            raise EvalInputError("EvalConfig.classes is empty")
        if len(set(c.lower() for c in classes)) != len(classes):
            raise EvalInputError(f"EvalConfig.classes has duplicates: {classes}")
        bad = [m for m in metrics if m not in METRICS]
        if bad or not metrics:
            raise EvalInputError(f"EvalConfig.metrics must be a non-empty subset of {METRICS}, got {metrics}")
        known = {k.lower(): v for k, v in thresholds}
        for c in classes:
            if c.lower() not in known:
                raise EvalInputError(f"EvalConfig.iou_thresholds has no threshold for class '{c}'")
        for k, v in thresholds:
            if not 0.0 <= v < 1.0:
                raise EvalInputError(f"EvalConfig.iou_thresholds['{k}'] = {v} is not in [0, 1)")
        object.__setattr__(self, "classes", classes)
        object.__setattr__(self, "metrics", metrics)
        object.__setattr__(self, "iou_thresholds", thresholds)

    def iou_threshold(self, cls: str) -> float:
        """The IoU threshold of ``cls`` (case-insensitive)."""
        for k, v in self.iou_thresholds:
            if k.lower() == cls.lower():
                return v
        raise KeyError(cls)


@dataclass
class FrameBoxes:
    """The boxes of one frame (ground truth or predictions).

    ``labels (N,)`` str, ``boxes (N, 7)`` LiDAR frame, ``scores (N,)`` (required for predictions,
    ignored for GT), ``difficulty (N,)`` int (required for GT, ignored for predictions),
    ``bbox_height (N,)`` 2D image box height in px or None (used for predictions only; NaN = none).
    Arrays are coerced on construction (labels -> str, boxes -> float64 (N, 7), ...).
    """

    scene_id: str
    labels: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray | None = None
    difficulty: np.ndarray | None = None
    bbox_height: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.scene_id = str(self.scene_id)
        self.labels = np.asarray(self.labels).astype(str).reshape(-1)
        n = self.labels.shape[0]
        boxes = np.asarray(self.boxes, dtype=np.float64)
        if boxes.size == 0:
            boxes = boxes.reshape(0, 7)
        if boxes.ndim != 2 or boxes.shape != (n, 7):
            raise EvalInputError(
                f"scene {self.scene_id}: boxes must have shape ({n}, 7) to match the labels, got {boxes.shape}"
            )
        self.boxes = boxes
        for name, dtype in (("scores", np.float64), ("difficulty", np.int64), ("bbox_height", np.float64)):
            value = getattr(self, name)
            if value is None:
                continue
            arr = np.asarray(value, dtype=dtype).reshape(-1)
            if arr.shape[0] != n:
                raise EvalInputError(f"scene {self.scene_id}: {name} has {arr.shape[0]} values for {n} boxes")
            setattr(self, name, arr)

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    @classmethod
    def empty(cls, scene_id: str, with_scores: bool = False) -> "FrameBoxes":
        """A frame without boxes (ground truth with ``difficulty``, or predictions with ``scores``)."""
        z = np.zeros(0)
        return cls(
            scene_id,
            np.zeros(0, dtype=str),
            np.zeros((0, 7)),
            scores=z if with_scores else None,
            difficulty=None if with_scores else np.zeros(0, np.int64),
        )


# --------------------------------------------------------------------------------------------------
# Numba kernels (the devkit's compute_statistics / fused_compute_statistics / get_thresholds)
# --------------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _frame_stats(ov, o0, n_det, n_gt, gt_ign, g0, dt_ign, scores, d0, min_overlap, thresh, compute_fp, tp_out):
    """Match one frame. ``ov[o0 + j * n_gt + i]`` is the IoU of detection j and GT i; ``gt_ign`` /
    ``dt_ign`` are 0 (valid) or 1 (ignored). Writes TP scores to ``tp_out[:tp]``; returns tp, fp, fn."""
    assigned = np.zeros(n_det, np.bool_)
    tp = 0
    fp = 0
    fn = 0
    for i in range(n_gt):
        det_idx = -1
        valid_detection = _NO_DETECTION
        max_overlap = 0.0
        assigned_ignored_det = False
        for j in range(n_det):
            if assigned[j]:
                continue
            if compute_fp and scores[d0 + j] < thresh:
                continue
            overlap = ov[o0 + j * n_gt + i]
            if overlap <= min_overlap:
                continue
            if not compute_fp:
                if scores[d0 + j] > valid_detection:
                    det_idx = j
                    valid_detection = scores[d0 + j]
            elif (overlap > max_overlap or assigned_ignored_det) and dt_ign[d0 + j] == 0:
                max_overlap = overlap
                det_idx = j
                valid_detection = 1.0
                assigned_ignored_det = False
            elif valid_detection == _NO_DETECTION and dt_ign[d0 + j] == 1:
                det_idx = j
                valid_detection = 1.0
                assigned_ignored_det = True
        if valid_detection == _NO_DETECTION:
            if gt_ign[g0 + i] == 0:
                fn += 1
        elif gt_ign[g0 + i] == 1 or dt_ign[d0 + det_idx] == 1:
            assigned[det_idx] = True
        else:
            tp_out[tp] = scores[d0 + det_idx]
            tp += 1
            assigned[det_idx] = True
    if compute_fp:
        for j in range(n_det):
            if not assigned[j] and dt_ign[d0 + j] == 0 and not scores[d0 + j] < thresh:
                fp += 1
    return tp, fp, fn


@numba.njit(cache=True)
def _collect_tp_scores(ov, ov_off, gt_off, dt_off, gt_ign, dt_ign, scores, min_overlap):
    """Scores of the TPs (valid GT, valid detection) of the highest-score pass, over all frames."""
    out = np.empty(gt_off[-1], np.float64)
    n = 0
    for f in range(gt_off.shape[0] - 1):
        n_gt = gt_off[f + 1] - gt_off[f]
        n_det = dt_off[f + 1] - dt_off[f]
        if n_gt == 0:
            continue
        tp, fp, fn = _frame_stats(
            ov, ov_off[f], n_det, n_gt, gt_ign, gt_off[f], dt_ign, scores, dt_off[f],
            min_overlap, 0.0, False, out[n:],
        )
        n += tp
    return out[:n]


@numba.njit(cache=True)
def _get_thresholds(tp_scores, num_gt, num_sample_pts):
    """The devkit's ``get_thresholds``: score thresholds at recall steps of 1 / (num_sample_pts - 1)."""
    s = np.sort(tp_scores)[::-1]
    n = s.shape[0]
    out = np.empty(n, np.float64)
    k = 0
    current_recall = 0.0
    for i in range(n):
        l_recall = (i + 1) / num_gt
        if i < n - 1:
            r_recall = (i + 2) / num_gt
        else:
            r_recall = l_recall
        if (r_recall - current_recall) < (current_recall - l_recall) and i < n - 1:
            continue
        out[k] = s[i]
        k += 1
        current_recall += 1.0 / (num_sample_pts - 1.0)
    return out[:k]


@numba.njit(cache=True)
def _pr_counts(ov, ov_off, gt_off, dt_off, gt_ign, dt_ign, scores, min_overlap, thresholds):
    """tp / fp / fn summed over frames at each score threshold: ``(T, 3)`` int64."""
    n_thr = thresholds.shape[0]
    pr = np.zeros((n_thr, 3), np.int64)
    max_gt = 0
    for f in range(gt_off.shape[0] - 1):
        max_gt = max(max_gt, gt_off[f + 1] - gt_off[f])
    scratch = np.empty(max(max_gt, 1), np.float64)
    for f in range(gt_off.shape[0] - 1):
        n_gt = gt_off[f + 1] - gt_off[f]
        n_det = dt_off[f + 1] - dt_off[f]
        for t in range(n_thr):
            tp, fp, fn = _frame_stats(
                ov, ov_off[f], n_det, n_gt, gt_ign, gt_off[f], dt_ign, scores, dt_off[f],
                min_overlap, thresholds[t], True, scratch,
            )
            pr[t, 0] += tp
            pr[t, 1] += fp
            pr[t, 2] += fn
    return pr


# --------------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------------


def _lower(labels: np.ndarray) -> np.ndarray:
    return np.char.lower(labels.astype(str)) if labels.size else labels.astype(str)


def _index_frames(frames: Sequence[FrameBoxes], what: str) -> dict[str, FrameBoxes]:
    out: dict[str, FrameBoxes] = {}
    for fr in frames:
        if not isinstance(fr, FrameBoxes):
            raise EvalInputError(f"{what} frames must be FrameBoxes, got {type(fr).__name__}")
        if fr.scene_id in out:
            raise EvalInputError(f"{what} has scene '{fr.scene_id}' more than once")
        out[fr.scene_id] = fr
    return out


def _check_finite(boxes: np.ndarray, labels: np.ndarray, scene_id: str, what: str) -> None:
    """Only rows that take part are checked (DontCare rows may carry NaN boxes)."""
    bad = ~np.isfinite(boxes).all(axis=1)
    if bad.any():
        raise EvalInputError(f"{what} scene '{scene_id}': {labels[bad][0]} box has NaN/inf values")


@dataclass
class _ClassData:
    """One class's flattened per-frame arrays for one metric."""

    ov: np.ndarray  # concatenated (D_f, G_f) IoU blocks, row-major
    ov_off: np.ndarray  # (F + 1,)
    gt_off: np.ndarray  # (F + 1,)
    dt_off: np.ndarray  # (F + 1,)
    gt_is_class: np.ndarray  # bool: evaluated class (else neighbour)
    gt_difficulty: np.ndarray  # int64
    dt_scores: np.ndarray  # float64
    dt_height: np.ndarray  # float64, NaN = no image box


def _ap_for_level(data: _ClassData, level: int, min_overlap: float) -> tuple[float | None, float | None]:
    diff = data.gt_difficulty
    valid = data.gt_is_class & (diff >= 0) & (diff <= level)
    num_valid = int(valid.sum())
    if num_valid == 0:
        return None, None
    gt_ign = np.where(valid, 0, 1).astype(np.int64)
    with np.errstate(invalid="ignore"):
        dt_ign = np.where(data.dt_height < MIN_HEIGHT[level], 1, 0).astype(np.int64)
    args = (data.ov, data.ov_off, data.gt_off, data.dt_off, gt_ign, dt_ign, data.dt_scores, float(min_overlap))
    tp_scores = _collect_tp_scores(*args)
    thresholds = _get_thresholds(tp_scores, num_valid, N_SAMPLE_PTS)
    if thresholds.shape[0] > N_SAMPLE_PTS:  # cannot happen: get_thresholds selects at most 41
        raise RuntimeError(f"get_thresholds selected {thresholds.shape[0]} > {N_SAMPLE_PTS} thresholds")
    precision = np.zeros(N_SAMPLE_PTS)
    if thresholds.shape[0]:
        pr = _pr_counts(*args, thresholds)
        tp = pr[:, 0].astype(np.float64)
        denom = tp + pr[:, 1]
        precision[: thresholds.shape[0]] = np.divide(tp, denom, out=np.zeros_like(tp), where=denom > 0)
        precision = np.maximum.accumulate(precision[::-1])[::-1]
    ap_r40 = math.fsum(precision[1:].tolist()) / (N_SAMPLE_PTS - 1) * 100.0
    ap_r11 = math.fsum(precision[::4].tolist()) / 11.0 * 100.0
    return float(ap_r40), float(ap_r11)


def evaluate(gt: Sequence[FrameBoxes], pred: Sequence[FrameBoxes], config: EvalConfig = EvalConfig()) -> dict:
    """KITTI AP of ``pred`` against ``gt`` (see the module docstring for the protocol).

    Frames are matched by ``scene_id``; a GT scene without a prediction frame has no detections (its
    valid GTs are misses). Prediction frames of scenes absent from ``gt`` raise ``EvalInputError``
    (a ``ValueError``). Returns a JSON-ready dict
    ``{class: {metric: {"R40": {"easy", "moderate", "hard"}, "R11": {...}}}}`` of AP in percent, with
    ``None`` where the class has no valid GT at that level.
    """
    from ss3dctl.geometry.iou import bev_iou, iou3d

    gt_by_id = _index_frames(gt, "ground truth")
    pred_by_id = _index_frames(pred, "predictions")
    unknown = [sid for sid in pred_by_id if sid not in gt_by_id]
    if unknown:
        shown = ", ".join(f"'{s}'" for s in unknown[:5]) + (" ..." if len(unknown) > 5 else "")
        raise EvalInputError(f"predictions for {len(unknown)} scene(s) absent from the ground truth: {shown}")

    classes_lc = [c.lower() for c in config.classes]
    gt_relevant = set(classes_lc) | {NEIGHBOUR_CLASS[c] for c in classes_lc if c in NEIGHBOUR_CLASS}
    iou_fn = {"3d": iou3d, "bev": bev_iou}

    # Per frame: relevant GT rows / evaluated-class detections and their IoU matrices per metric.
    frames = []
    for sid, g in gt_by_id.items():
        g_lab = _lower(g.labels)
        if len(g) and g.difficulty is None:
            raise EvalInputError(f"ground truth scene '{sid}' has no difficulty values")
        g_keep = np.flatnonzero(np.isin(g_lab, list(gt_relevant)) & (g_lab != DONTCARE))
        g_lab = g_lab[g_keep]
        g_boxes = g.boxes[g_keep]
        _check_finite(g_boxes, g.labels[g_keep], sid, "ground truth")
        g_diff = g.difficulty[g_keep] if g.difficulty is not None else np.zeros(0, np.int64)

        p = pred_by_id.get(sid)
        if p is not None and len(p):
            if p.scores is None:
                raise EvalInputError(f"predictions scene '{sid}' has no scores")
            p_lab = _lower(p.labels)
            p_keep = np.flatnonzero(np.isin(p_lab, classes_lc))
            p_lab = p_lab[p_keep]
            p_boxes = p.boxes[p_keep]
            p_scores = p.scores[p_keep]
            _check_finite(p_boxes, p.labels[p_keep], sid, "predictions")
            if not np.isfinite(p_scores).all():
                raise EvalInputError(f"predictions scene '{sid}': scores have NaN/inf values")
            p_height = p.bbox_height[p_keep] if p.bbox_height is not None else np.full(p_keep.shape[0], np.nan)
        else:
            p_lab = np.zeros(0, dtype=str)
            p_boxes = np.zeros((0, 7))
            p_scores = np.zeros(0)
            p_height = np.zeros(0)

        ovs = {}
        for m in config.metrics:
            if p_boxes.shape[0] and g_boxes.shape[0]:
                ov = np.asarray(iou_fn[m](p_boxes, g_boxes), dtype=np.float64)
                want = (p_boxes.shape[0], g_boxes.shape[0])
                if ov.shape != want:
                    raise RuntimeError(f"{m} IoU returned shape {ov.shape}, expected {want}")
            else:
                ov = np.zeros((p_boxes.shape[0], g_boxes.shape[0]))
            ovs[m] = ov
        frames.append((g_lab, g_diff, p_lab, p_scores, p_height, ovs))

    results: dict = {}
    for cls, cls_lc in zip(config.classes, classes_lc):
        neighbour = NEIGHBOUR_CLASS.get(cls_lc)
        gi_list, di_list = [], []
        for g_lab, _, p_lab, _, _, _ in frames:
            gi_list.append(np.flatnonzero((g_lab == cls_lc) | (g_lab == neighbour)))
            di_list.append(np.flatnonzero(p_lab == cls_lc))
        gt_counts = np.array([len(x) for x in gi_list], np.int64)
        dt_counts = np.array([len(x) for x in di_list], np.int64)
        gt_off = np.concatenate([[0], np.cumsum(gt_counts)]).astype(np.int64)
        dt_off = np.concatenate([[0], np.cumsum(dt_counts)]).astype(np.int64)
        ov_off = np.concatenate([[0], np.cumsum(gt_counts * dt_counts)]).astype(np.int64)
        cat = lambda parts, dtype: np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)  # noqa: E731
        gt_is_class = cat([fr[0][gi] == cls_lc for fr, gi in zip(frames, gi_list)], np.bool_)
        gt_difficulty = cat([fr[1][gi] for fr, gi in zip(frames, gi_list)], np.int64)
        dt_scores = cat([fr[3][di] for fr, di in zip(frames, di_list)], np.float64)
        dt_height = cat([fr[4][di] for fr, di in zip(frames, di_list)], np.float64)
        min_overlap = config.iou_threshold(cls)

        per_metric = {}
        for m in config.metrics:
            ov = cat([fr[5][m][np.ix_(di, gi)].ravel() for fr, gi, di in zip(frames, gi_list, di_list)], np.float64)
            data = _ClassData(ov, ov_off, gt_off, dt_off, gt_is_class, gt_difficulty, dt_scores, dt_height)
            r40, r11 = {}, {}
            for level, name in enumerate(LEVELS):
                r40[name], r11[name] = _ap_for_level(data, level, min_overlap)
            per_metric[m] = {"R40": r40, "R11": r11}
        results[cls] = per_metric
    return results


# --------------------------------------------------------------------------------------------------
# Printing
# --------------------------------------------------------------------------------------------------


def format_table(results: dict) -> str:
    """A printable table of :func:`evaluate` results like the paper's Table 1: one row per class and
    metric, columns Easy / Mod / Hard of AP R40, then of AP R11; ``-`` where the AP is None."""

    def cell(v) -> str:
        return f"{v:6.2f}" if isinstance(v, (int, float)) and v is not None else f"{'-':>6}"

    names = {"3d": "3D", "bev": "BEV"}
    head_levels = " ".join(f"{x:>6}" for x in ("Easy", "Mod", "Hard"))
    cls_w = max([len("Class")] + [len(str(c)) for c in results])
    lines = [
        f"{'':<{cls_w}}  {'':<6} | {'AP R40 (%)':^20} | {'AP R11 (%)':^20}",
        f"{'Class':<{cls_w}}  {'Metric':<6} | {head_levels} | {head_levels}",
    ]
    lines.append("-" * len(lines[1]))
    for cls, per_metric in results.items():
        for metric, vals in per_metric.items():
            parts = []
            for key in ("R40", "R11"):
                row = (vals or {}).get(key) or {}
                parts.append(" ".join(cell(row.get(level)) for level in LEVELS))
            lines.append(f"{cls:<{cls_w}}  {names.get(metric, metric):<6} | {parts[0]} | {parts[1]}")
    return "\n".join(lines)
