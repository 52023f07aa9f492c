"""Tests for ss3dctl.geometry against shapely, brute-force numpy and Monte-Carlo references."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from ss3dctl.geometry import (
    AugmentConfig,
    GlobalAugment,
    bev_corners,
    bev_iou,
    bev_iou_pairs,
    bev_overlap_any,
    box_corners,
    count_points_in_boxes,
    iou3d,
    iou3d_pairs,
    points_from_box_frame,
    points_in_boxes,
    points_in_boxes_mask,
    points_to_box_frame,
    rotated_nms,
    sample_augment,
    validate_boxes,
    wrap_angle,
)


# ----------------------------------------------------------------------------------------------
# references
# ----------------------------------------------------------------------------------------------
def random_boxes(rng, n, spread=10.0, z_spread=1.0):
    centre = rng.uniform(-spread, spread, (n, 2))
    z = rng.uniform(-z_spread, z_spread, (n, 1))
    size = rng.uniform(0.3, 5.0, (n, 3))
    heading = rng.uniform(-np.pi, np.pi, (n, 1))
    return np.concatenate([centre, z, size, heading], axis=1)


def shapely_polygon(box):
    return Polygon(bev_corners(box[None])[0])


def shapely_bev_iou(a, b):
    pa, pb = shapely_polygon(a), shapely_polygon(b)
    inter = pa.intersection(pb).area
    union = pa.area + pb.area - inter
    return inter / union if union > 0 else 0.0


def product_iou3d(a, b):
    """Exact 3D IoU: shapely BEV intersection area times z overlap."""
    inter_bev = shapely_polygon(a).intersection(shapely_polygon(b)).area
    lo = max(a[2] - a[5] / 2, b[2] - b[5] / 2)
    hi = min(a[2] + a[5] / 2, b[2] + b[5] / 2)
    inter = inter_bev * max(hi - lo, 0.0)
    union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    return inter / union


def brute_mask(points, boxes, margin=0.0):
    """(N, M) inside mask by an explicit numpy local-frame transform."""
    d = points[:, None, :3] - boxes[None, :, :3]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    lx = d[..., 0] * c + d[..., 1] * s
    ly = -d[..., 0] * s + d[..., 1] * c
    half = boxes[:, 3:6] / 2 + margin
    return (np.abs(lx) <= half[:, 0]) & (np.abs(ly) <= half[:, 1]) & (np.abs(d[..., 2]) <= half[:, 2])


def brute_nms(boxes, scores, thresh, pre_max=None, post_max=None):
    order = np.argsort(-scores, kind="stable")
    if pre_max is not None:
        order = order[:pre_max]
    keep = []
    for i in order:
        if post_max is not None and len(keep) >= post_max:
            break
        if all(shapely_bev_iou(boxes[k], boxes[i]) <= thresh for k in keep):
            keep.append(int(i))
    return np.array(keep, np.int64)


def iou_test_pairs(rng, n=200):
    """~200 box pairs mixing overlapping, rotated, identical, contained, disjoint and touching ones."""
    a = random_boxes(rng, n, spread=20.0)
    b = a.copy()
    k = n // 6
    # overlapping: small offsets, random rotations and sizes
    b[:k, :2] += rng.uniform(-2, 2, (k, 2))
    b[:k, 3:6] = rng.uniform(0.3, 5.0, (k, 3))
    b[:k, 6] = rng.uniform(-np.pi, np.pi, k)
    # same centre, rotated
    b[k : 2 * k, 6] = wrap_angle(b[k : 2 * k, 6] + rng.uniform(-np.pi, np.pi, k))
    # identical: rows 2k..3k left as copies
    # contained: shrunk copy
    b[3 * k : 4 * k, 3:5] *= 0.5
    # disjoint: far away
    b[4 * k : 5 * k, 0] += 50.0
    # touching axis-aligned neighbours: IoU exactly 0
    a[5 * k :, 6] = 0.0
    b[5 * k :, 6] = 0.0
    b[5 * k :, 0] = a[5 * k :, 0] + (a[5 * k :, 3] + b[5 * k :, 3]) / 2
    return a, b


# ----------------------------------------------------------------------------------------------
# boxes
# ----------------------------------------------------------------------------------------------
def test_wrap_angle():
    assert wrap_angle(np.pi) == pytest.approx(-np.pi)
    assert wrap_angle(-np.pi) == pytest.approx(-np.pi)
    assert wrap_angle(3 * np.pi) == pytest.approx(-np.pi)
    assert wrap_angle(-1e-20) == -1e-20
    assert isinstance(wrap_angle(0.5), float)
    a = np.linspace(-20, 20, 1001)
    w = wrap_angle(a)
    assert w.shape == a.shape and (w >= -np.pi).all() and (w < np.pi).all()
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)


def test_corners_axis_aligned_and_rotated():
    box = np.array([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, 0.0]])
    c = box_corners(box)
    assert c.shape == (1, 8, 3)
    expected_bottom = [[3, 3, 2.5], [-1, 3, 2.5], [-1, 1, 2.5], [3, 1, 2.5]]
    np.testing.assert_allclose(c[0, :4], expected_bottom)
    np.testing.assert_allclose(c[0, 4:, :2], c[0, :4, :2])
    np.testing.assert_allclose(c[0, 4:, 2], 3.5)
    # heading pi/2: the front (+x local) points to +y
    rot = box.copy()
    rot[0, 6] = np.pi / 2
    bev = bev_corners(rot)
    np.testing.assert_allclose(bev[0, 0], [1 - 1, 2 + 2], atol=1e-12)
    # box corners and bev corners agree; bev corners are CCW with area dx*dy
    boxes = random_boxes(np.random.default_rng(0), 20)
    bev = bev_corners(boxes)
    np.testing.assert_allclose(box_corners(boxes)[:, :4, :2], bev)
    x, y = bev[..., 0], bev[..., 1]
    signed = 0.5 * (x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y).sum(axis=1)
    np.testing.assert_allclose(signed, boxes[:, 3] * boxes[:, 4])
    assert box_corners(np.zeros((0, 7))).shape == (0, 8, 3)
    assert bev_corners(np.zeros((0, 7))).shape == (0, 4, 2)


def test_box_frame_round_trip():
    rng = np.random.default_rng(1)
    box = np.array([5.0, -3.0, 1.0, 4.0, 2.0, 1.5, 2.2])
    pts = np.concatenate([rng.uniform(-10, 10, (100, 3)), rng.uniform(0, 1, (100, 1))], axis=1)
    local = points_to_box_frame(pts, box)
    assert local.shape == pts.shape
    np.testing.assert_array_equal(local[:, 3], pts[:, 3])
    np.testing.assert_allclose(points_from_box_frame(local, box), pts, atol=1e-12)
    # a point ahead along the heading lands on +x
    ahead = np.array([[5.0 + 2 * math.cos(2.2), -3.0 + 2 * math.sin(2.2), 1.5]])
    np.testing.assert_allclose(points_to_box_frame(ahead, box), [[2.0, 0.0, 0.5]], atol=1e-12)
    # float32 stays float32, input untouched
    p32 = pts.astype(np.float32)
    before = p32.copy()
    out = points_to_box_frame(p32, box)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(p32, before)
    # local-frame points inside the box agree with points_in_boxes
    inside = (np.abs(local[:, :3]) <= box[3:6] / 2).all(axis=1)
    np.testing.assert_array_equal(points_in_boxes(pts, box[None]) == 0, inside)


def test_validate_boxes():
    good = random_boxes(np.random.default_rng(2), 5)
    assert validate_boxes(good) is None
    assert validate_boxes(np.zeros((0, 7))) is None
    bad = good.copy()
    bad[2, 0] = np.nan
    assert "NaN" in validate_boxes(bad)
    bad = good.copy()
    bad[3, 4] = np.inf
    assert validate_boxes(bad) is not None
    bad = good.copy()
    bad[1, 5] = 0.0
    assert "size" in validate_boxes(bad)
    bad[1, 5] = -1.0
    assert validate_boxes(bad) is not None
    assert validate_boxes(np.zeros((3, 6))) is not None


# ----------------------------------------------------------------------------------------------
# points in boxes
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("margin", [0.0, 0.3, -0.2])
def test_points_in_boxes_matches_brute_force(margin):
    rng = np.random.default_rng(3)
    boxes = random_boxes(rng, 25, spread=8.0)
    pts = np.concatenate([rng.uniform(-12, 12, (20000, 2)), rng.uniform(-3, 3, (20000, 1))], axis=1)
    pts = np.concatenate([pts, rng.uniform(0, 1, (20000, 1))], axis=1).astype(np.float32)
    ref = brute_mask(pts.astype(np.float64), boxes, margin)
    mask = points_in_boxes_mask(pts, boxes, margin=margin)
    assert mask.shape == (20000, 25) and mask.dtype == np.bool_
    np.testing.assert_array_equal(mask, ref)
    first = points_in_boxes(pts, boxes, margin=margin)
    assert first.dtype == np.int32
    ref_first = np.where(ref.any(axis=1), ref.argmax(axis=1), -1)
    np.testing.assert_array_equal(first, ref_first)
    counts = count_points_in_boxes(pts, boxes, margin=margin)
    assert counts.dtype == np.int32
    np.testing.assert_array_equal(counts, ref.sum(axis=0))
    assert ref.sum() > 500  # the test actually exercises insides
    assert (ref.sum(axis=1) > 1).any() or margin < 0  # and overlapping boxes


def test_points_in_boxes_boundary_and_edge_cases():
    box = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.0, 0.0]])
    on_boundary = np.array([[3.0, 3.0, 1.0], [-1.0, 1.0, 0.0], [1.0, 2.0, 0.5]])
    np.testing.assert_array_equal(points_in_boxes(on_boundary, box), [0, 0, 0])
    outside = np.array([[3.0 + 1e-9, 2.0, 0.5], [1.0, 2.0, 1.0 + 1e-9]])
    np.testing.assert_array_equal(points_in_boxes(outside, box), [-1, -1])
    np.testing.assert_array_equal(points_in_boxes(outside, box, margin=0.01), [0, 0])
    # first box wins; both are counted
    two = np.concatenate([box, box], axis=0)
    np.testing.assert_array_equal(points_in_boxes(on_boundary, two), [0, 0, 0])
    np.testing.assert_array_equal(count_points_in_boxes(on_boundary, two), [3, 3])
    # NaN boxes contain nothing, NaN points are inside nothing
    nan_box = np.concatenate([np.full((1, 7), np.nan), box], axis=0)
    np.testing.assert_array_equal(points_in_boxes(on_boundary, nan_box), [1, 1, 1])
    nan_pt = np.array([[np.nan, 2.0, 0.5]])
    assert points_in_boxes(nan_pt, box)[0] == -1
    # empties
    assert points_in_boxes(np.zeros((0, 4)), box).shape == (0,)
    np.testing.assert_array_equal(points_in_boxes(on_boundary, np.zeros((0, 7))), [-1, -1, -1])
    assert points_in_boxes_mask(on_boundary, np.zeros((0, 7))).shape == (3, 0)
    assert points_in_boxes_mask(np.zeros((0, 3)), box).shape == (0, 1)
    np.testing.assert_array_equal(count_points_in_boxes(np.zeros((0, 3)), box), [0])
    assert count_points_in_boxes(on_boundary, np.zeros((0, 7))).shape == (0,)


# ----------------------------------------------------------------------------------------------
# IoU
# ----------------------------------------------------------------------------------------------
def test_bev_iou_matches_shapely():
    a, b = iou_test_pairs(np.random.default_rng(4))
    ref = np.array([shapely_bev_iou(x, y) for x, y in zip(a, b)])
    got = bev_iou_pairs(a, b)
    assert got.shape == (len(a),) and np.isfinite(got).all()
    np.testing.assert_allclose(got, ref, atol=1e-6)
    assert (ref > 0.01).sum() > 80 and (ref == 0).sum() > 40
    k = len(a) // 6
    np.testing.assert_allclose(got[2 * k : 3 * k], 1.0, atol=1e-9)  # identical
    np.testing.assert_array_equal(got[5 * k :], 0.0)  # touching
    # matrix form agrees with the pair form and with shapely on every pair
    sub_a, sub_b = a[:40], b[:40]
    mat = bev_iou(sub_a, sub_b)
    assert mat.shape == (40, 40)
    np.testing.assert_allclose(np.diag(mat), got[:40], atol=1e-12)
    ref_mat = np.array([[shapely_bev_iou(x, y) for y in sub_b] for x in sub_a])
    np.testing.assert_allclose(mat, ref_mat, atol=1e-6)


def test_iou3d_matches_product_formula_and_monte_carlo():
    a, b = iou_test_pairs(np.random.default_rng(5))
    b[:, 2] += np.random.default_rng(6).uniform(-1, 1, len(b))
    ref = np.array([product_iou3d(x, y) for x, y in zip(a, b)])
    got = iou3d_pairs(a, b)
    np.testing.assert_allclose(got, ref, atol=1e-6)
    np.testing.assert_allclose(np.diag(iou3d(a[:30], b[:30])), got[:30], atol=1e-12)
    assert (got <= bev_iou_pairs(a, b) + 1e-12).all()

    # Monte-Carlo volume estimate on a few clearly overlapping pairs
    rng = np.random.default_rng(7)
    checked = 0
    for x, y, r in zip(a, b, got):
        if r < 0.1:
            continue
        both = np.stack([x, y])
        lo = box_corners(both).reshape(-1, 3).min(axis=0)
        hi = box_corners(both).reshape(-1, 3).max(axis=0)
        samples = rng.uniform(lo, hi, (200000, 3))
        inside = brute_mask(samples, both)
        mc = (inside[:, 0] & inside[:, 1]).sum() / (inside[:, 0] | inside[:, 1]).sum()
        assert mc == pytest.approx(r, abs=1e-2)
        checked += 1
        if checked == 8:
            break
    assert checked == 8


def test_iou_degenerate_and_empty():
    box = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.7]])
    zero = np.array([[0.0, 0.0, 0.0, 0.0, 2.0, 1.5, 0.7]])
    flat = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 0.0, 0.7]])
    nan = np.full((1, 7), np.nan)
    for other in (zero, nan):
        assert bev_iou(box, other)[0, 0] == 0.0 and iou3d(other, box)[0, 0] == 0.0
    assert bev_iou(zero, zero)[0, 0] == 0.0
    assert bev_iou(box, flat)[0, 0] == pytest.approx(1.0) and iou3d(box, flat)[0, 0] == 0.0
    assert iou3d(box, box)[0, 0] == pytest.approx(1.0)
    # stacked boxes touching in z
    above = box.copy()
    above[0, 2] = 1.5
    assert iou3d(box, above)[0, 0] == 0.0
    # huge coordinates keep precision
    far = box + np.array([1e5, -1e5, 0, 0, 0, 0, 0])
    assert bev_iou(far, far)[0, 0] == pytest.approx(1.0, abs=1e-9)
    assert bev_iou(np.zeros((0, 7)), box).shape == (0, 1)
    assert iou3d(box, np.zeros((0, 7))).shape == (1, 0)
    assert bev_iou_pairs(np.zeros((0, 7)), np.zeros((0, 7))).shape == (0,)
    assert iou3d_pairs(np.zeros((0, 7)), np.zeros((0, 7))).shape == (0,)
    with pytest.raises(ValueError):
        bev_iou_pairs(box, np.zeros((2, 7)))


def test_bev_overlap_any_matches_shapely():
    rng = np.random.default_rng(8)
    a = random_boxes(rng, 150, spread=15.0)
    b = random_boxes(rng, 12, spread=15.0)
    pa = shapely.polygons(bev_corners(a))
    pb = shapely.polygons(bev_corners(b))
    areas = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    ref = (areas > 1e-6).any(axis=1)
    got = bev_overlap_any(a, b)
    assert got.dtype == np.bool_
    np.testing.assert_array_equal(got, ref)
    assert ref.sum() > 10 and (~ref).sum() > 10
    # touching is not overlapping; identical is
    box = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    touching = box + np.array([4.0, 0, 0, 0, 0, 0, 0])
    assert not bev_overlap_any(box, touching)[0]
    assert bev_overlap_any(box, box)[0]
    assert bev_overlap_any(np.zeros((0, 7)), box).shape == (0,)
    np.testing.assert_array_equal(bev_overlap_any(box, np.zeros((0, 7))), [False])


# ----------------------------------------------------------------------------------------------
# NMS
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "thresh,pre_max,post_max", [(0.1, None, None), (0.5, None, None), (0.3, 50, 10), (0.01, None, 5)]
)
def test_rotated_nms_matches_brute_force(thresh, pre_max, post_max):
    rng = np.random.default_rng(9)
    # clusters of jittered proposals around a few objects
    objects = random_boxes(rng, 8, spread=12.0)
    boxes = np.repeat(objects, 10, axis=0)
    boxes[:, :2] += rng.normal(0, 0.6, (len(boxes), 2))
    boxes[:, 3:6] *= rng.uniform(0.8, 1.2, (len(boxes), 3))
    boxes[:, 6] = wrap_angle(boxes[:, 6] + rng.normal(0, 0.3, len(boxes)))
    scores = rng.uniform(0, 1, len(boxes))
    got = rotated_nms(boxes, scores, thresh, pre_max=pre_max, post_max=post_max)
    ref = brute_nms(boxes, scores, thresh, pre_max, post_max)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, ref)
    assert (np.diff(scores[got]) <= 0).all()


def test_rotated_nms_edge_cases():
    assert rotated_nms(np.zeros((0, 7)), np.zeros(0), 0.5).shape == (0,)
    box = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3]])
    boxes = np.repeat(box, 3, axis=0)
    # identical boxes: only the best survives; equal scores keep the lowest index
    np.testing.assert_array_equal(rotated_nms(boxes, [0.2, 0.9, 0.5], 0.5), [1])
    np.testing.assert_array_equal(rotated_nms(boxes, [0.5, 0.5, 0.5], 0.5), [0])
    np.testing.assert_array_equal(rotated_nms(boxes, [0.2, 0.9, 0.5], 1.0), [1, 2, 0])
    assert rotated_nms(boxes, [0.2, 0.9, 0.5], 0.5, post_max=0).shape == (0,)


# ----------------------------------------------------------------------------------------------
# augmentation
# ----------------------------------------------------------------------------------------------
ALL_FLIPS = [(fx, fy) for fx in (False, True) for fy in (False, True)]


@pytest.mark.parametrize("flip_x,flip_y", ALL_FLIPS)
def test_augment_round_trip_and_containment(flip_x, flip_y):
    rng = np.random.default_rng(10)
    aug = GlobalAugment(flip_x=flip_x, flip_y=flip_y, scale=1.13, rotation=-2.9)
    boxes = random_boxes(rng, 10)
    pts = np.concatenate([rng.uniform(-10, 10, (500, 3)), rng.uniform(0, 1, (500, 1))], axis=1)
    pts_before, boxes_before = pts.copy(), boxes.copy()

    aug_pts = aug.apply_points(pts)
    aug_boxes = aug.apply_boxes(boxes)
    np.testing.assert_array_equal(pts, pts_before)  # inputs untouched
    np.testing.assert_array_equal(boxes, boxes_before)
    np.testing.assert_array_equal(aug_pts[:, 3], pts[:, 3])
    assert (aug_boxes[:, 6] >= -np.pi).all() and (aug_boxes[:, 6] < np.pi).all()
    np.testing.assert_allclose(aug.invert_points(aug_pts), pts, atol=1e-9)
    back = aug.invert_boxes(aug_boxes)
    np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(back[:, 6] - boxes[:, 6] + 1.0), 1.0, atol=1e-9)

    # the augmented box is exactly the augmented corner set
    got = box_corners(aug_boxes)
    expected = aug.apply_points(box_corners(boxes).reshape(-1, 3)).reshape(-1, 8, 3)
    dist = np.linalg.norm(got[:, :, None, :] - expected[:, None, :, :], axis=-1)
    assert dist.min(axis=2).max() < 1e-9

    # points inside a box stay inside the augmented box
    local = rng.uniform(-0.49, 0.49, (300, 3)) * boxes[0, 3:6]
    inside = points_from_box_frame(local, boxes[0])
    assert (points_in_boxes(aug.apply_points(inside), aug_boxes[:1]) == 0).all()
    assert (points_in_boxes(aug.apply_points(pts), aug_boxes) == points_in_boxes(pts, boxes)).all()


def test_augment_heading_flips_dtype_and_serialisation():
    box = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.4]])
    fx = GlobalAugment(flip_x=True, flip_y=False, scale=1.0, rotation=0.0).apply_boxes(box)
    np.testing.assert_allclose(fx[0], [1.0, -2.0, 0.5, 4.0, 2.0, 1.5, -0.4])
    fy = GlobalAugment(flip_x=False, flip_y=True, scale=1.0, rotation=0.0).apply_boxes(box)
    np.testing.assert_allclose(fy[0], [-1.0, 2.0, 0.5, 4.0, 2.0, 1.5, np.pi - 0.4])
    sc = GlobalAugment(flip_x=False, flip_y=False, scale=2.0, rotation=0.0).apply_boxes(box)
    np.testing.assert_allclose(sc[0], [2.0, 4.0, 1.0, 8.0, 4.0, 3.0, 0.4])
    wrap = GlobalAugment(flip_x=False, flip_y=False, scale=1.0, rotation=3.0).apply_boxes(box)
    assert wrap[0, 6] == pytest.approx(3.4 - 2 * np.pi)

    p32 = np.random.default_rng(11).uniform(-50, 50, (100, 4)).astype(np.float32)
    aug = GlobalAugment(flip_x=True, flip_y=True, scale=0.85, rotation=0.6)
    out = aug.apply_points(p32)
    assert out.dtype == np.float32
    np.testing.assert_allclose(aug.invert_points(out), p32, atol=1e-4)
    assert aug.apply_points(np.zeros((0, 4))).shape == (0, 4)
    assert aug.apply_boxes(np.zeros((0, 7))).shape == (0, 7)

    d = aug.to_dict()
    assert GlobalAugment.from_dict(json.loads(json.dumps(d))) == aug
    with pytest.raises(ValueError):
        GlobalAugment(flip_x=False, flip_y=False, scale=0.0, rotation=0.0)


def test_sample_augment():
    cfg = AugmentConfig()
    assert cfg.flip_prob == 0.5 and cfg.scale_range == (0.8, 1.2)
    assert cfg.rotation_range == pytest.approx((-np.pi / 4, np.pi / 4))
    draws = [sample_augment(np.random.default_rng(12 + i)) for i in range(400)]
    scales = np.array([d.scale for d in draws])
    rots = np.array([d.rotation for d in draws])
    assert scales.min() >= 0.8 and scales.max() <= 1.2
    assert rots.min() >= -np.pi / 4 and rots.max() <= np.pi / 4
    assert 0.4 < np.mean([d.flip_x for d in draws]) < 0.6
    assert 0.4 < np.mean([d.flip_y for d in draws]) < 0.6
    assert sample_augment(np.random.default_rng(3)) == sample_augment(np.random.default_rng(3))
    never = AugmentConfig(flip_prob=0.0, scale_range=(1.0, 1.0), rotation_range=(0.0, 0.0))
    assert sample_augment(np.random.default_rng(0), never) == GlobalAugment.identity()
    with pytest.raises(ValueError):
        AugmentConfig(flip_prob=1.5)
