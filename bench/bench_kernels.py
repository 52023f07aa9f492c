"""Benchmark ss3dctl.geometry kernels against plain numpy / shapely baselines.

Run: ``python bench/bench_kernels.py`` or ``python -m bench.bench_kernels``. Every kernel gets one
warm-up call first (so numba compile time is excluded) and is timed as the best of several repeats;
baselines run in the same process on the same inputs, and their results are checked against ours.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import shapely  # noqa: E402

from ss3dctl.geometry import bev_corners, bev_iou, iou3d, points_in_boxes  # noqa: E402

REPEATS = 5
BASELINE_REPEATS = 3
SHAPELY_ROWS = 100  # shapely runs on the first rows only; its time is scaled to the full matrix


def best_ms(fn, repeats):
    best = np.inf
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3, out


def scene_boxes(rng, n, x_range=(0.0, 70.0), y_range=(-40.0, 40.0)):
    """Car-sized boxes scattered over a KITTI-like field of view."""
    x = rng.uniform(*x_range, n)
    y = rng.uniform(*y_range, n)
    z = rng.uniform(-1.5, -0.5, n)
    size = np.stack([rng.uniform(3.2, 4.8, n), rng.uniform(1.5, 2.0, n), rng.uniform(1.4, 1.7, n)], 1)
    heading = rng.uniform(-np.pi, np.pi, n)
    return np.column_stack([x, y, z, size, heading])


def numpy_points_in_boxes(points, boxes):
    """Broadcast local-frame transform over all (point, box) pairs; first containing box or -1."""
    d = points[:, None, :3] - boxes[None, :, :3]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    lx = d[..., 0] * c + d[..., 1] * s
    ly = -d[..., 0] * s + d[..., 1] * c
    half = boxes[:, 3:6] / 2
    inside = (np.abs(lx) <= half[:, 0]) & (np.abs(ly) <= half[:, 1]) & (np.abs(d[..., 2]) <= half[:, 2])
    return np.where(inside.any(axis=1), inside.argmax(axis=1), -1).astype(np.int32)


def shapely_iou(a, b, three_d):
    """All-pairs IoU with shapely 2 vectorised intersection on polygon arrays."""
    pa = shapely.polygons(bev_corners(a))
    pb = shapely.polygons(bev_corners(b))
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    area_a = a[:, 3] * a[:, 4]
    area_b = b[:, 3] * b[:, 4]
    if three_d:
        lo = np.maximum(a[:, None, 2] - a[:, None, 5] / 2, b[None, :, 2] - b[None, :, 5] / 2)
        hi = np.minimum(a[:, None, 2] + a[:, None, 5] / 2, b[None, :, 2] + b[None, :, 5] / 2)
        inter = inter * np.clip(hi - lo, 0.0, None)
        area_a = area_a * a[:, 5]
        area_b = area_b * b[:, 5]
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def main() -> None:
    rng = np.random.default_rng(0)
    rows = []
    notes = []

    # points in boxes: 120k points x 40 boxes
    points = np.column_stack(
        [rng.uniform(0, 70, 120_000), rng.uniform(-40, 40, 120_000), rng.uniform(-3, 1, 120_000),
         rng.uniform(0, 1, 120_000)]
    ).astype(np.float32)
    boxes = scene_boxes(rng, 40)
    # a share of the points inside boxes, as in a real scan
    hit = rng.integers(0, 40, 20_000)
    local = rng.uniform(-0.5, 0.5, (20_000, 3)) * boxes[hit, 3:6]
    c, s = np.cos(boxes[hit, 6]), np.sin(boxes[hit, 6])
    points[:20_000, 0] = boxes[hit, 0] + local[:, 0] * c - local[:, 1] * s
    points[:20_000, 1] = boxes[hit, 1] + local[:, 0] * s + local[:, 1] * c
    points[:20_000, 2] = boxes[hit, 2] + local[:, 2]
    points_in_boxes(points, boxes)  # warm-up / compile
    ours_ms, ours = best_ms(lambda: points_in_boxes(points, boxes), REPEATS)
    pts64 = points.astype(np.float64)
    base_ms, base = best_ms(lambda: numpy_points_in_boxes(pts64, boxes), BASELINE_REPEATS)
    mismatches = int((ours != base).sum())
    rows.append(("points_in_boxes", "120000 pts x 40 boxes", ours_ms, base_ms, "numpy broadcast"))
    notes.append(f"points_in_boxes: {mismatches} mismatching points vs numpy, {int((ours >= 0).sum())} inside")

    # IoU matrices: scattered scene boxes (mostly disjoint) and one dense cluster (mostly overlapping)
    cases = {
        "scene": (scene_boxes(rng, 1000), scene_boxes(rng, 1000)),
        "cluster": (scene_boxes(rng, 1000, (0, 10), (-5, 5)), scene_boxes(rng, 1000, (0, 10), (-5, 5))),
    }
    for kernel, fn, three_d in (("bev_iou", bev_iou, False), ("iou3d", iou3d, True)):
        for case, (a, b) in cases.items():
            fn(a[:2], b[:2])  # warm-up / compile
            ours_ms, ours = best_ms(lambda: fn(a, b), REPEATS)
            sub_ms, ref = best_ms(lambda: shapely_iou(a[:SHAPELY_ROWS], b, three_d), BASELINE_REPEATS)
            base_ms = sub_ms * len(a) / SHAPELY_ROWS
            err = float(np.abs(ours[:SHAPELY_ROWS] - ref).max())
            overlapping = float((ours > 0).mean())
            rows.append((kernel, f"1000 x 1000 {case}", ours_ms, base_ms, f"shapely {SHAPELY_ROWS}x1000 x10"))
            notes.append(f"{kernel} {case}: max |diff| vs shapely {err:.1e}, {overlapping:.1%} pairs overlap")

    header = f"{'kernel':<16} {'size':<24} {'ss3dctl ms':>11} {'baseline ms':>12} {'speed-up':>9}  baseline"
    print(header)
    print("-" * len(header))
    for kernel, size, ours_ms, base_ms, how in rows:
        print(f"{kernel:<16} {size:<24} {ours_ms:>11.2f} {base_ms:>12.2f} {base_ms / ours_ms:>8.1f}x  {how}")
    print()
    print(f"ss3dctl: best of {REPEATS} after a warm-up call; baseline: best of {BASELINE_REPEATS}.")
    print(f"shapely baselines run on the first {SHAPELY_ROWS} rows x 1000 and are scaled x10 to 1000 x 1000.")
    for note in notes:
        print(note)


if __name__ == "__main__":
    main()
