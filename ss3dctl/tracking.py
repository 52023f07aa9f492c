"""Boxes across a sequence: world frame, AB3DMOT-style tracking, and fitting a box to a new size.

Pure numpy/scipy over the numba IoU kernels; used by ``refine-temporal`` (SS3D++ appendix,
Algorithm "refine").

- :func:`rigid_problem` says why a 4x4 pose is not a rigid transform (non-finite, last row,
  ``R^T R != I``, ``det R != 1``; tolerance :data:`RIGID_TOL`).
- :func:`boxes_to_world` moves LiDAR-frame boxes into the world frame with the scene's ego pose
  (world <- LiDAR): centre ``R c + t``, heading ``+ yaw(R)`` (the BEV part: roll and pitch of a road
  vehicle are small, and tracking compares BEV boxes).
- :func:`link_tracks` links boxes frame by frame, per class (AB3DMOT, Weng et al. 2020, without its
  Kalman filter): every live track predicts its box at the frame's time with a constant velocity,
  the Hungarian algorithm (``scipy.optimize.linear_sum_assignment``) pairs predictions and boxes on
  BEV IoU, pairs below ``iou_threshold`` (0.1, as in the paper) are not matches, unmatched boxes
  start tracks, and a track unmatched for more than ``max_age`` frames ends.
- :func:`fit_box` gives a box a new size and moves it so that it still covers its points: along
  length and width the face the sensor sees stays where it was (a LiDAR sees the near side of an
  object, so that side is the measured one), the bottom stays on the ground, and the centre is then
  clamped so every point of the instance stays inside.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["ANCHORS", "TrackerConfig", "rigid_problem", "pose_yaw", "boxes_to_world", "boxes_from_world", "link_tracks",
           "fit_motion", "track_heading", "fit_box"]

ANCHORS = ("centre", "near_face")  # what fit_box keeps in place along length and width
RIGID_TOL = 1e-6  # |R^T R - I| and |det R - 1| a pose may have (AV2's are ~1e-16)
GROUND_BAND = 0.2  # m above a box's bottom: points lower than this may be ground, so they do not bind its length and width


@dataclass(frozen=True)
class TrackerConfig:
    iou_threshold: float = 0.1  # BEV IoU a prediction and a box need to match (the paper's 0.1)
    max_age: int = 2  # frames a track may go unmatched and still match again (AB3DMOT's default)
    velocity_weight: float = 0.5  # weight of the newest velocity observation in the running estimate


def rigid_problem(matrix: np.ndarray) -> str | None:
    """Why a 4x4 matrix is not a rigid transform (None if it is)."""
    m = np.asarray(matrix, np.float64).reshape(4, 4)
    if not np.isfinite(m).all():
        return "has NaN or infinite values"
    if np.abs(m[3] - [0, 0, 0, 1]).max() > RIGID_TOL:
        return "last row is not [0, 0, 0, 1]"
    r = m[:3, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > RIGID_TOL:
        return "rotation is not orthonormal (R^T R != I)"
    if abs(np.linalg.det(r) - 1.0) > RIGID_TOL:
        return "rotation has det != 1"
    return None


def pose_yaw(pose: np.ndarray) -> float:
    """Yaw about +z of a 4x4 pose's rotation."""
    pose = np.asarray(pose, np.float64).reshape(4, 4)
    return float(np.arctan2(pose[1, 0], pose[0, 0]))


def boxes_to_world(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """LiDAR-frame boxes ``(N, 7)`` -> world-frame boxes ``(N, 7)`` with pose (world <- LiDAR)."""
    from ss3dctl.geometry.boxes import wrap_angle

    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    pose = np.asarray(pose, np.float64).reshape(4, 4)
    out = boxes.copy()
    out[:, :3] = boxes[:, :3] @ pose[:3, :3].T + pose[:3, 3]
    out[:, 6] = np.asarray(wrap_angle(boxes[:, 6] + pose_yaw(pose)), np.float64).reshape(-1)
    return out


def boxes_from_world(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World-frame boxes ``(N, 7)`` -> the LiDAR frame of ``pose`` (world <- LiDAR): the inverse of :func:`boxes_to_world`."""
    from ss3dctl.geometry.boxes import wrap_angle

    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    pose = np.asarray(pose, np.float64).reshape(4, 4)
    out = boxes.copy()
    out[:, :3] = (boxes[:, :3] - pose[:3, 3]) @ pose[:3, :3]
    out[:, 6] = np.asarray(wrap_angle(boxes[:, 6] - pose_yaw(pose)), np.float64).reshape(-1)
    return out


def fit_motion(times: np.ndarray, centres: np.ndarray, weights: np.ndarray, fixed: tuple[float, np.ndarray] | None = None) -> np.ndarray:
    """A track's BEV centres ``(n, 2)`` at ``times (n,)`` replaced by a constant-velocity line fitted by
    weighted least squares (``weights (n,)`` > 0): static objects get their weighted mean. With
    ``fixed = (time, centre (2,))`` (an annotated box) the line goes through that centre."""
    t = np.asarray(times, np.float64)
    p = np.asarray(centres, np.float64).reshape(-1, 2)
    w = np.asarray(weights, np.float64)
    if fixed is not None:
        t0, p0 = float(fixed[0]), np.asarray(fixed[1], np.float64).reshape(2)
        dt = t - t0
        denom = float((w * dt * dt).sum())
        v = (w[:, None] * dt[:, None] * (p - p0)).sum(axis=0) / denom if denom > 0 else np.zeros(2)
        return p0 + dt[:, None] * v
    t_mean = float((w * t).sum() / w.sum())
    p_mean = (w[:, None] * p).sum(axis=0) / w.sum()
    dt = t - t_mean
    denom = float((w * dt * dt).sum())
    v = (w[:, None] * dt[:, None] * (p - p_mean)).sum(axis=0) / denom if denom > 0 else np.zeros(2)
    return p_mean + dt[:, None] * v


def track_heading(headings: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Each heading ``(n,)`` replaced by the track's weighted axial mean (headings taken modulo pi, so
    a box flipped by pi counts as the same direction), turned by pi where that is nearer the box's own."""
    from ss3dctl.geometry.boxes import wrap_angle

    h = np.asarray(headings, np.float64)
    w = np.asarray(weights, np.float64)
    mean = 0.5 * np.arctan2((w * np.sin(2 * h)).sum(), (w * np.cos(2 * h)).sum())
    flip = np.abs(np.asarray(wrap_angle(h - mean), np.float64)) > np.pi / 2
    return np.asarray(wrap_angle(mean + np.where(flip, np.pi, 0.0)), np.float64).reshape(-1)


@dataclass
class _Track:
    track_id: int
    box: np.ndarray  # last matched world box (7,)
    time: float  # time of that box
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))  # BEV m per time unit
    hits: int = 1
    misses: int = 0

    def predict(self, time: float) -> np.ndarray:
        box = self.box.copy()
        box[:2] += self.velocity * (time - self.time)
        return box

    def update(self, box: np.ndarray, time: float, weight: float) -> None:
        dt = time - self.time
        if dt > 0:
            observed = (box[:2] - self.box[:2]) / dt
            self.velocity = observed if self.hits == 1 else weight * observed + (1.0 - weight) * self.velocity
        self.box = box.copy()
        self.time = time
        self.hits += 1
        self.misses = 0


def link_tracks(frame_of_box: np.ndarray, frame_times: np.ndarray, labels: np.ndarray, world_boxes: np.ndarray,
                config: TrackerConfig = TrackerConfig()) -> np.ndarray:
    """Track index of every box (``0..K-1``, unique across classes).

    ``frame_of_box (N,)``: position of each box's frame in the sequence (0..F-1, in time order);
    ``frame_times (F,)``: increasing time of each frame (any unit; the velocity is per that unit);
    ``labels (N,)``: class of each box (boxes of different classes never share a track);
    ``world_boxes (N, 7)``: the boxes in one world frame.
    """
    from scipy.optimize import linear_sum_assignment

    from ss3dctl.geometry.iou import bev_iou

    frame_of_box = np.asarray(frame_of_box, np.int64)
    frame_times = np.asarray(frame_times, np.float64)
    labels = np.asarray(labels, dtype=object)
    world_boxes = np.asarray(world_boxes, np.float64).reshape(-1, 7)
    out = np.full(len(labels), -1, np.int64)
    next_id = 0
    for label in sorted(set(labels.tolist())):
        tracks: list[_Track] = []
        for f in range(len(frame_times)):
            now = float(frame_times[f])
            det = np.nonzero((frame_of_box == f) & (labels == label))[0]
            matched_tracks: set[int] = set()
            matched_dets: set[int] = set()
            if tracks and len(det):
                predicted = np.stack([t.predict(now) for t in tracks])
                iou = bev_iou(predicted, world_boxes[det])
                rows, cols = linear_sum_assignment(-iou)
                for r, c in zip(rows, cols):
                    if iou[r, c] >= config.iou_threshold:
                        tracks[r].update(world_boxes[det[c]], now, config.velocity_weight)
                        out[det[c]] = tracks[r].track_id
                        matched_tracks.add(int(r))
                        matched_dets.add(int(c))
            for r, track in enumerate(tracks):
                if r not in matched_tracks:
                    track.misses += 1
            for c, i in enumerate(det):
                if c not in matched_dets:
                    tracks.append(_Track(next_id, world_boxes[i].copy(), now))
                    out[i] = next_id
                    next_id += 1
            tracks = [t for t in tracks if t.misses <= config.max_age]
    return out


def fit_box(box: np.ndarray, local_points: np.ndarray, size: np.ndarray, anchor: str = "centre",
            margin: float = 1e-3) -> tuple[np.ndarray, np.ndarray, bool]:
    """``box (7,)`` resized to ``size (3,)`` and moved to still cover ``local_points (n, 3+)`` (its points
    in the box's own frame). Returns ``(new box (7,), shift (3,) in the box frame, all points fit)``.

    Height: the bottom stays where it was (the object stands on the ground), raised only as far as
    the highest point needs. Length and width: the shift starts from the ``anchor``
    (:data:`ANCHORS`): ``centre`` keeps the centre, ``near_face`` keeps the sensor-facing face
    where it was (along an axis where the sensor lies outside the box's extent, so that it sees one
    face; else the centre stays); it is then clamped so each point lies at least ``margin`` inside.
    Points less than :data:`GROUND_BAND` above the new bottom may be ground and do not bind length
    and width. If the others span more than the new length or width, the box is centred on them
    along that axis and ``all points fit`` is False.
    """
    box = np.asarray(box, np.float64).reshape(7)
    size = np.asarray(size, np.float64).reshape(3)
    old_half = box[3:6] / 2.0
    new_half = size / 2.0
    cos_h, sin_h = np.cos(box[6]), np.sin(box[6])
    # the LiDAR origin in the box frame (BEV)
    sensor = np.array([-(box[0] * cos_h + box[1] * sin_h), box[0] * sin_h - box[1] * cos_h])
    if anchor not in ANCHORS:
        raise ValueError(f"anchor must be one of {', '.join(ANCHORS)}, got {anchor!r}")
    shift = np.zeros(3)
    if anchor == "near_face":
        for a in range(2):
            if abs(sensor[a]) > old_half[a]:
                shift[a] = np.sign(sensor[a]) * (old_half[a] - new_half[a])
    shift[2] = new_half[2] - old_half[2]  # bottom face fixed
    fits = True
    pts = np.asarray(local_points, np.float64)
    pts = pts if pts.ndim == 2 else pts.reshape(-1, 3)
    if len(pts):
        # height first: the top points bind; points below the kept bottom are ground, not the object
        shift[2] = max(shift[2], pts[:, 2].max() - new_half[2] + margin)
        body = pts[pts[:, 2] >= shift[2] - new_half[2] + GROUND_BAND]
        if len(body):
            p_min, p_max = body[:, :2].min(axis=0), body[:, :2].max(axis=0)
            for a in range(2):
                low, high = p_max[a] - new_half[a] + margin, p_min[a] + new_half[a] - margin
                if low <= high:
                    shift[a] = min(max(shift[a], low), high)
                else:
                    shift[a] = 0.5 * (p_min[a] + p_max[a])
                    fits = False
    out = box.copy()
    out[0] += shift[0] * cos_h - shift[1] * sin_h
    out[1] += shift[0] * sin_h + shift[1] * cos_h
    out[2] += shift[2]
    out[3:6] = size
    return out, shift, fits
