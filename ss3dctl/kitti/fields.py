"""KITTI label fields of LiDAR boxes: 2D box, truncation, occlusion level, and the difficulty they give.

Real KITTI labels carry these fields (``ingest kitti`` keeps them in the ``boxes`` table). Scenes
without a camera (synthetic, composed) get them here, as the KITTI devkit defines them, seen by the
scene's calib or :data:`DEFAULT_CALIB` (a KITTI-like camera at the LiDAR origin looking along +x):

- ``bbox_2d``: the image rectangle of the box's projection, ``left, top, right, bottom`` pixels.
  The box is first cut at the near plane (rectified depth ``NEAR_M``), so a box straddling the
  camera plane projects to the part in front; the rectangle is clipped to the image
  ``[0, W-1] x [0, H-1]``. A box with nothing in the image gets ``0, 0, 0, 0``.
- ``truncation`` ("the object leaving image boundaries"): the share of the box's volume that is not
  seen, i.e. lies behind the near plane or projects outside the image, measured on a
  ``TRUNCATION_GRID``-cubed grid of cell centres; 1 for a box with nothing in the image.
- ``occlusion`` level (0 fully visible, 1 partly, 2 largely occluded, 3 unknown) from a hidden share
  with :data:`OCCLUSION_LEVELS`: below 0.25 -> 0, below 0.6 -> 1, below 0.9 -> 2, else 3. ``synth``
  measures the hidden share by ray casting (rays blocked by nearer objects); for composed scenes,
  which have no rays, :func:`computed_fields` takes the share of the 2D box covered by the 2D boxes
  of nearer objects (by camera distance of the box centre).
- ``difficulty``: KITTI's rule (:func:`ss3dctl.kitti.format.kitti_difficulty`, the devkit's
  ``clean_data``) on ``y2 - y1``, occlusion and truncation; -1 for labels other than the classes.

Every value is rounded to 0.01 as label files write it, and the difficulty is computed from the
rounded values, so the difficulty a reader recomputes from a written label equals the stored one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

IMAGE_SIZE = (1242, 375)  # width, height of a KITTI colour image

# A KITTI-like calibration for LiDAR-only data: KITTI's P2, camera axes aligned with the LiDAR's.
DEFAULT_CALIB = {
    "P2": [[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]],
    "R0_rect": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    "Tr_velo_to_cam": [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]],
}

NEAR_M = 0.1  # the near plane (rectified depth) a box is cut at before projecting
TRUNCATION_GRID = 8  # volume samples per box axis for the truncation share
OCCLUSION_LEVELS = (0.25, 0.6, 0.9)  # hidden share upper limits of levels 0, 1, 2 (3 above)
DECIMALS = 2  # label files write two decimals

# Box-frame signs of a unit box's corners (any order: every corner pair is cut, see image_extent).
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
_PAIRS = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)])


@dataclass(frozen=True)
class KittiFields:
    """Label fields of N boxes (float64 / int8, rounded as written)."""

    bbox_2d: np.ndarray  # (N, 4) left, top, right, bottom
    truncation: np.ndarray  # (N,)
    occlusion: np.ndarray  # (N,) int8 level 0..3
    difficulty: np.ndarray  # (N,) int8 0/1/2, -1 ignored

    def rows(self, rows: slice) -> dict:
        """The fields of ``rows`` as ``make_boxes`` keyword arguments."""
        return {"difficulty": self.difficulty[rows], "truncation": self.truncation[rows], "occlusion": self.occlusion[rows],
                "bbox_2d": self.bbox_2d[rows]}


def _calib(calib):
    from ss3dctl.kitti.format import Calib

    return calib if isinstance(calib, Calib) else Calib.from_dict(calib or DEFAULT_CALIB)


def _local_to_lidar(boxes: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Box-frame offsets ``(K, 3)`` of unit-half-size signs or fractions -> LiDAR points ``(N, K, 3)``."""
    scaled = local[None, :, :] * boxes[:, None, 3:6] / 2.0
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = c * scaled[..., 0] - s * scaled[..., 1] + boxes[:, None, 0]
    y = s * scaled[..., 0] + c * scaled[..., 1] + boxes[:, None, 1]
    z = scaled[..., 2] + boxes[:, None, 2]
    return np.stack([x, y, z], -1)


def _project_rect(rect: np.ndarray, p2: np.ndarray) -> np.ndarray:
    hom = rect @ p2[:, :3].T + p2[:, 3]
    return hom[..., :2] / hom[..., 2:3]


def image_extent(boxes, calib=None) -> tuple[np.ndarray, np.ndarray]:
    """``(bbox_2d (N, 4), truncation (N,))`` of LiDAR boxes ``(N, 7)``, rounded to 0.01 (module docstring)."""
    from ss3dctl.kitti.format import lidar_to_rect

    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    n = len(boxes)
    bbox = np.zeros((n, 4))
    trunc = np.ones(n)
    if n == 0:
        return bbox, trunc
    calib = _calib(calib)
    width, height = IMAGE_SIZE[0] - 1.0, IMAGE_SIZE[1] - 1.0
    # 2D box: the corners in front of the near plane plus where each corner pair crosses it. The
    # crossings of the 12 edges span the cut face; other pairs' crossings lie inside it, so the hull
    # (and the rectangle) is that of the cut box.
    rect = lidar_to_rect(_local_to_lidar(boxes, _SIGNS).reshape(-1, 3), calib).reshape(n, 8, 3)
    a, b = rect[:, _PAIRS[:, 0]], rect[:, _PAIRS[:, 1]]
    da, db = a[..., 2] - NEAR_M, b[..., 2] - NEAR_M
    crosses = (da * db) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, da / (da - db), 0.0)
    cut = a + t[..., None] * (b - a)
    candidates = np.concatenate([rect, cut], axis=1)
    usable = np.concatenate([rect[..., 2] >= NEAR_M, crosses], axis=1)
    cut_depth = np.where(usable, np.maximum(candidates[..., 2], NEAR_M), 1.0)
    uv = _project_rect(np.concatenate([candidates[..., :2], cut_depth[..., None]], -1), calib.P2)
    big = np.finfo(np.float64).max
    u_min = np.where(usable, uv[..., 0], big).min(1)
    u_max = np.where(usable, uv[..., 0], -big).max(1)
    v_min = np.where(usable, uv[..., 1], big).min(1)
    v_max = np.where(usable, uv[..., 1], -big).max(1)
    seen = usable.any(1)
    x1, x2 = np.clip(u_min, 0.0, width), np.clip(u_max, 0.0, width)
    y1, y2 = np.clip(v_min, 0.0, height), np.clip(v_max, 0.0, height)
    bbox = np.round(np.stack([x1, y1, x2, y2], 1), DECIMALS)
    inside = seen & (bbox[:, 2] > bbox[:, 0]) & (bbox[:, 3] > bbox[:, 1])
    bbox[~inside] = 0.0
    # Truncation: the share of volume samples not seen in the image.
    g = (np.arange(TRUNCATION_GRID) + 0.5) / TRUNCATION_GRID * 2.0 - 1.0
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    samples = lidar_to_rect(_local_to_lidar(boxes, grid).reshape(-1, 3), calib).reshape(n, len(grid), 3)
    front = samples[..., 2] >= NEAR_M
    with np.errstate(divide="ignore", invalid="ignore"):
        suv = _project_rect(samples, calib.P2)
    visible = front & (suv[..., 0] >= 0) & (suv[..., 0] <= width) & (suv[..., 1] >= 0) & (suv[..., 1] <= height)
    trunc = np.round(1.0 - visible.mean(1), DECIMALS)
    trunc[~inside] = 1.0
    return bbox, trunc


def occlusion_level(hidden_share) -> np.ndarray:
    """KITTI occlusion levels ``(N,) int8`` of hidden shares in [0, 1] (NaN = unknown -> 3)."""
    share = np.asarray(hidden_share, np.float64)
    level = np.full(share.shape, 3, np.int8)
    for lvl in range(len(OCCLUSION_LEVELS) - 1, -1, -1):
        level[share < OCCLUSION_LEVELS[lvl]] = lvl
    return level


def covered_share(bbox_2d, distance) -> np.ndarray:
    """Share of each 2D box covered by the union of the 2D boxes of nearer objects ``(N,)``."""
    bbox = np.asarray(bbox_2d, np.float64).reshape(-1, 4)
    distance = np.asarray(distance, np.float64).reshape(-1)
    out = np.zeros(len(bbox))
    for i, (x1, y1, x2, y2) in enumerate(bbox):
        area = (x2 - x1) * (y2 - y1)
        nearer = bbox[(distance < distance[i]) & (np.arange(len(bbox)) != i)]
        if area <= 0 or len(nearer) == 0:
            continue
        clipped = np.stack([np.maximum(nearer[:, 0], x1), np.maximum(nearer[:, 1], y1),
                            np.minimum(nearer[:, 2], x2), np.minimum(nearer[:, 3], y2)], 1)
        clipped = clipped[(clipped[:, 2] > clipped[:, 0]) & (clipped[:, 3] > clipped[:, 1])]
        if len(clipped) == 0:
            continue
        # Union area on the grid of the rectangles' own edges (a few boxes: exact and cheap).
        xs = np.unique(np.concatenate([clipped[:, 0], clipped[:, 2]]))
        ys = np.unique(np.concatenate([clipped[:, 1], clipped[:, 3]]))
        cx, cy = (xs[:-1] + xs[1:]) / 2, (ys[:-1] + ys[1:]) / 2
        hit = ((clipped[:, None, None, 0] <= cx[None, :, None]) & (cx[None, :, None] <= clipped[:, None, None, 2])
               & (clipped[:, None, None, 1] <= cy[None, None, :]) & (cy[None, None, :] <= clipped[:, None, None, 3])).any(0)
        cells = np.diff(xs)[:, None] * np.diff(ys)[None, :]
        out[i] = float((cells * hit).sum()) / area
    return out


def difficulty_of(labels, bbox_2d, occlusion, truncation) -> np.ndarray:
    """KITTI difficulty ``(N,) int8`` of label fields; -1 for labels that are not one of the classes."""
    from ss3dctl.kitti.format import kitti_difficulty
    from ss3dctl.tables.common import CLASSES

    bbox = np.asarray(bbox_2d, np.float64).reshape(-1, 4)
    diff = np.asarray(kitti_difficulty(bbox[:, 3] - bbox[:, 1], occlusion, truncation), np.int8).reshape(-1)
    is_class = np.array([lbl in CLASSES for lbl in labels], dtype=bool)
    return np.where(is_class, diff, np.int8(-1)).astype(np.int8)


def computed_fields(labels, boxes, calib=None) -> KittiFields:
    """Label fields of one scene's LiDAR boxes ``(N, 7)`` without a camera (module docstring)."""
    from ss3dctl.kitti.format import lidar_to_rect

    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    bbox, trunc = image_extent(boxes, calib)
    distance = np.linalg.norm(lidar_to_rect(boxes[:, :3], _calib(calib)), axis=1) if len(boxes) else np.zeros(0)
    occ = occlusion_level(covered_share(bbox, distance))
    occ[trunc >= 1.0] = 3  # nothing in the image: its visibility is unknown
    return KittiFields(bbox, trunc, occ, difficulty_of(labels, bbox, occ, trunc))
