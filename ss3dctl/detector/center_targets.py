"""Training targets of the CenterPoint-style head (pillars.py): Gaussian heatmaps and centre-cell regression.

Per class, one Gaussian heatmap on the output grid (CenterNet / CenterPoint radius rule); at each
object's centre cell, regression targets ``[dx, dy offset in the cell, z, log l, log w, log h,
sin 2h, cos 2h]`` and a 2-bin heading direction (SECOND's, bins split at pi/4 and 5pi/4). A box of an
ignored label (-1, or a class the detector does not learn) gets weight 0 in the heatmap loss over its
BEV footprint: a don't-care region, neither object nor background.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the config only; importing pillars here would be circular
    from ss3dctl.detector.pillars import PillarConfig

N_REG = 8  # dx, dy (offset in cell), z, log l, log w, log h, sin 2h, cos 2h
N_DIR = 2  # heading direction bins (logits follow the regression channels)
DIR_OFFSET = math.pi / 4


def direction_bin(heading):
    """0/1: which half-turn (starting at DIR_OFFSET) a heading lies in."""
    return np.floor(np.mod(np.asarray(heading) - DIR_OFFSET, 2 * np.pi) / np.pi).astype(np.int64).clip(0, 1)


def gaussian_radius(length: float, width: float, min_overlap: float) -> float:
    """CenterNet / CenterPoint radius (in cells) for a box of ``length x width`` cells."""
    a1, b1 = 1.0, length + width
    c1 = width * length * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(max(b1 * b1 - 4 * a1 * c1, 0.0))) / 2
    a2, b2 = 4.0, 2 * (length + width)
    c2 = (1 - min_overlap) * width * length
    r2 = (b2 + math.sqrt(max(b2 * b2 - 4 * a2 * c2, 0.0))) / 2
    a3, b3 = 4 * min_overlap, -2 * min_overlap * (length + width)
    c3 = (min_overlap - 1) * width * length
    r3 = (b3 + math.sqrt(max(b3 * b3 - 4 * a3 * c3, 0.0))) / 2
    return min(r1, r2, r3)


def draw_gaussian(heat: np.ndarray, cx: int, cy: int, radius: int) -> None:
    h, w = heat.shape
    sigma = (2 * radius + 1) / 6.0
    ys = np.arange(-radius, radius + 1)
    g = np.exp(-(ys[:, None] ** 2 + ys[None, :] ** 2) / (2 * sigma * sigma))
    g[g < np.finfo(np.float32).eps * g.max()] = 0
    left, right = min(cx, radius), min(w - cx, radius + 1)
    top, bottom = min(cy, radius), min(h - cy, radius + 1)
    if left + right <= 0 or top + bottom <= 0:
        return
    region = heat[cy - top : cy + bottom, cx - left : cx + right]
    patch = g[radius - top : radius + bottom, radius - left : radius + right]
    np.maximum(region, patch, out=region)


def cells_in_box(box: np.ndarray, x0: float, y0: float, cell: float, shape: tuple[int, int]):
    """(rows, cols) of output cells whose centres lie inside the BEV footprint of ``box``."""
    h, w = shape
    c, s = math.cos(box[6]), math.sin(box[6])
    ex = 0.5 * (abs(box[3] * c) + abs(box[4] * s))
    ey = 0.5 * (abs(box[3] * s) + abs(box[4] * c))
    c0 = max(int(math.floor((box[0] - ex - x0) / cell)), 0)
    c1 = min(int(math.ceil((box[0] + ex - x0) / cell)), w - 1)
    r0 = max(int(math.floor((box[1] - ey - y0) / cell)), 0)
    r1 = min(int(math.ceil((box[1] + ey - y0) / cell)), h - 1)
    if c1 < c0 or r1 < r0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rr, cc = np.meshgrid(np.arange(r0, r1 + 1), np.arange(c0, c1 + 1), indexing="ij")
    px = x0 + (cc + 0.5) * cell - box[0]
    py = y0 + (rr + 0.5) * cell - box[1]
    lx = px * c + py * s
    ly = -px * s + py * c
    inside = (np.abs(lx) <= box[3] / 2 + cell / 2) & (np.abs(ly) <= box[4] / 2 + cell / 2)
    return rr[inside], cc[inside]


@dataclass(frozen=True)
class CenterTargets:
    """Targets of a batch of B samples on an (h, w) output grid, K = max objects per sample."""

    heatmap: np.ndarray  # (B, C, h, w) float32
    neg_weight: np.ndarray  # (B, 1, h, w) float32, 0 on don't-care footprints
    ind: np.ndarray  # (B, K) int64 flat cell index
    mask: np.ndarray  # (B, K) float32
    reg: np.ndarray  # (B, K, N_REG) float32
    dir: np.ndarray  # (B, K) int64 direction bin


def encode_targets(boxes_per_sample, labels_per_sample, c: "PillarConfig") -> CenterTargets:
    """Targets for each sample's ``boxes`` (N, 7) and ``labels`` (N,) under a PillarConfig ``c``."""
    b_size = len(boxes_per_sample)
    oy, ox = c.out_grid
    cell = c.pillar_size * c.head_stride
    n_cls = len(c.classes)
    heat = np.zeros((b_size, n_cls, oy, ox), np.float32)
    negw = np.ones((b_size, 1, oy, ox), np.float32)
    ind = np.zeros((b_size, c.max_objects), np.int64)
    mask = np.zeros((b_size, c.max_objects), np.float32)
    reg = np.zeros((b_size, c.max_objects, N_REG), np.float32)
    dirs = np.zeros((b_size, c.max_objects), np.int64)
    x0, y0 = c.x_range[0], c.y_range[0]
    for b, (boxes, labels) in enumerate(zip(boxes_per_sample, labels_per_sample)):
        boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
        labels = np.asarray(labels, np.int64).reshape(-1)
        k = 0
        for box, label in zip(boxes, labels):
            u = (box[0] - x0) / cell
            v = (box[1] - y0) / cell
            if label < 0 or label >= n_cls:
                if not (np.isfinite(box).all() and box[3] > 0 and box[4] > 0):
                    continue
                rr, cc = cells_in_box(box, x0, y0, cell, (oy, ox))
                negw[b, 0, rr, cc] = 0.0
                continue
            if not (0 <= u < ox and 0 <= v < oy) or not (c.z_range[0] - 1 <= box[2] <= c.z_range[1] + 1):
                continue
            if k >= c.max_objects or box[3] <= 0 or box[4] <= 0 or box[5] <= 0:
                continue
            ci, ri = int(u), int(v)
            # drawn peaks are exactly 1 at their centre cell
            radius = gaussian_radius(box[3] / cell, box[4] / cell, c.gaussian_overlap)
            draw_gaussian(heat[b, label], ci, ri, max(c.min_radius, int(radius)))
            ind[b, k] = ri * ox + ci
            mask[b, k] = 1.0
            reg[b, k] = (u - ci, v - ri, box[2], math.log(box[3]), math.log(box[4]), math.log(box[5]), math.sin(2 * box[6]), math.cos(2 * box[6]))
            dirs[b, k] = int(direction_bin(box[6]))
            k += 1
    return CenterTargets(heat, negw, ind, mask, reg, dirs)
