"""Synthetic LiDAR: ray caster, class shapes, scene sampler, the synth step and the 3D export."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ss3dctl.tables.dataset import read_boxes, read_scenes, scene_shards
from ss3dctl.datasets import raycast as rc
from ss3dctl.datasets.synth import (
    LABEL_PAD,
    SIZE_MEAN,
    SIZE_MIN,
    SIZE_STD,
    STEP,
    SynthConfig,
    class_shape,
    difficulty_from,
    generate_scenes,
    generate_shard,
    scan,
    synthesize,
    truncation_of,
)
from ss3dctl.datasets.world import WorldConfig
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.geometry.boxes import points_to_box_frame
from ss3dctl.geometry.inside import count_points_in_boxes
from ss3dctl.engine.progress import set_quiet
from ss3dctl.tables.common import CLASSES

H = 1.73
QUIET = SynthConfig(scenes=1)


@pytest.fixture(autouse=True)
def _quiet():
    set_quiet(True)
    yield
    set_quiet(False)


def car_box(x, y, heading=0.0, dims=SIZE_MEAN["Car"]):
    l, w, h = dims
    return np.array([x, y, -H + h / 2, l, w, h, heading])


# ---------------------------------------------------------------- ray caster


def _one_ray_cast(kind, params, elevation_deg=0.0, az_deg=0.0):
    """Cast a single ray (one beam, one column) against one primitive without noise."""
    pts, hit, visible, expected = rc.cast(
        np.asarray([params], np.float64),
        np.array([kind]),
        np.array([0]),
        np.array([0.5]),
        1,
        np.deg2rad([elevation_deg]),
        np.deg2rad(az_deg),
        np.deg2rad(0.1),
        1,
        100.0,
        -H,
    )
    return pts, hit, visible, expected


@pytest.mark.parametrize(
    "kind, params, dist",
    [
        (rc.BOX, (10.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0), 9.0),
        (rc.BOX, (10.0, 0.0, 0.0, 1.0, 1.0, 1.0, np.pi / 4), 10.0 - np.sqrt(2.0)),
        (rc.VCYL, (10.0, 0.0, 0.0, 0.5, 0.5, 1.0, 0.0), 9.5),
        (rc.HCYL, (10.0, 0.0, 0.0, 0.3, 1.0, 0.0, 0.0), 9.7),
        (rc.ELLIPSOID, (10.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0), 8.0),
        (rc.ELLIPSOID, (10.0, 0.0, 0.0, 2.0, 1.0, 1.0, np.pi / 2), 9.0),
    ],
)
def test_ray_hits_primitive_at_analytic_distance(kind, params, dist):
    pts, hit, visible, expected = _one_ray_cast(kind, params)
    assert len(pts) == 1 and hit[0] == 0
    assert pts[0, 0] == pytest.approx(dist, abs=1e-4)
    assert abs(pts[0, 1]) < 1e-4 and abs(pts[0, 2]) < 1e-4
    assert visible[0] == expected[0] == 1


def test_ray_misses_and_hits_ground():
    # Passes above the box: no return at all for a horizontal ray.
    pts, hit, _, expected = _one_ray_cast(rc.BOX, (10.0, 0.0, -1.5, 1.0, 1.0, 0.2, 0.0))
    assert len(pts) == 0 and expected[0] == 0
    # Downward ray: the ground at z = -H.
    pts, hit, _, _ = _one_ray_cast(rc.BOX, (50.0, 30.0, 0.0, 1.0, 1.0, 1.0, 0.0), elevation_deg=-10.0)
    assert hit[0] == rc.GROUND
    assert pts[0, 2] == pytest.approx(-H, abs=1e-4)
    assert pts[0, 0] == pytest.approx(H / np.tan(np.deg2rad(10.0)), rel=1e-4)


def test_columns_cover_the_wrap_around():
    # A box straight behind the sensor straddles the azimuth wrap (+-pi): it must still be hit.
    cfg = SynthConfig(scenes=1, range_noise=0.0, dropout=0.0)
    res = scan(["Car"], [car_box(-10.0, 0.0)], cfg)
    assert res.expected[0] > 100 and res.visible[0] == res.expected[0]


# ---------------------------------------------------------------- shapes and hand-built scenes


@pytest.mark.parametrize("label", CLASSES)
def test_class_shape_fills_its_box_less_the_pad(label):
    mean, std = np.array(SIZE_MEAN[label]), np.array(SIZE_STD[label])
    for dims in (mean, mean - 2.5 * std, mean + 2.5 * std, np.array(SIZE_MIN[label])):
        for rng in (None, np.random.default_rng(3)):
            shape = class_shape(label, dims, rng)
            b = shape.bounds()
            np.testing.assert_allclose(b[:3], [-dims[0] / 2 + LABEL_PAD, -dims[1] / 2 + LABEL_PAD, -dims[2] / 2], atol=1e-9)
            np.testing.assert_allclose(b[3:], [dims[0] / 2 - LABEL_PAD, dims[1] / 2 - LABEL_PAD, dims[2] / 2 - LABEL_PAD], atol=1e-9)
            sizes = shape.params[:, 3:6].copy()
            sizes[shape.kinds == rc.HCYL, 2] = 1.0  # unused
            assert (sizes > 0).all()
    assert len(class_shape(label, mean).kinds) >= 4  # not a plain box
    with pytest.raises(ConfigError):
        class_shape(label, np.array(SIZE_MIN[label]) * 0.9)


def test_empty_scene_is_ground_at_sensor_height():
    cfg = SynthConfig(scenes=1)
    res = scan([], np.zeros((0, 7)), cfg)
    assert (res.hit == rc.GROUND).all()
    assert np.abs(res.points[:, 2] + H).max() < 0.1
    assert abs(float(np.median(res.points[:, 2])) + H) < 0.005
    r = np.hypot(res.points[:, 0], res.points[:, 1])
    assert r.max() < cfg.max_range and r.min() > 3.0  # the lowest beam (-24.9 deg) lands at ~3.7 m
    assert 0.0 <= res.points[:, 3].min() and res.points[:, 3].max() <= 1.0


def test_car_points_lie_in_its_box():
    cfg = SynthConfig(scenes=1)
    for heading in (0.0, 0.7, -2.0):
        box = car_box(12.0, 4.0, heading)
        res = scan(["Car"], [box], cfg)
        on_car = res.points[res.hit == 0]
        assert len(on_car) > 300
        inside = count_points_in_boxes(on_car, box[None])[0]
        assert inside >= 0.99 * len(on_car)
        local = points_to_box_frame(on_car[:, :3], box)
        assert (np.abs(local) <= box[3:6] / 2 + 0.08).all()
        # The shape is not a box: the cabin is narrower than the body, so no point is up at the
        # top corners of the box.
        top = local[:, 2] > box[5] / 2 - 0.2
        assert top.any() and (np.abs(local[top, 1]) < box[4] / 2 - 0.05).all()
        assert res.difficulty[0] == 0


def test_occlusion_is_real():
    cfg = SynthConfig(scenes=1)
    target = car_box(25.0, 0.0)
    alone = scan(["Car"], [target], cfg)
    behind = scan(["Car", "Car"], [car_box(12.0, 0.0), target], cfg)
    assert alone.occlusion[0] < 0.05
    assert behind.num_points[1] < 0.5 * alone.num_points[0]
    assert behind.occlusion[1] > 0.5
    # What the target would show alone does not depend on the occluder.
    assert behind.expected[1] == pytest.approx(alone.expected[0], rel=0.02)
    # A pedestrian fully behind a car.
    ped = np.array([14.0, 0.0, -H + 0.875, 0.6, 0.6, 1.75, 0.0])
    hidden = scan(["Car", "Pedestrian"], [car_box(8.0, 0.0, np.pi / 2), ped], cfg)
    assert hidden.occlusion[1] > 0.6 and hidden.difficulty[1] != 0


def test_far_objects_get_fewer_points():
    cfg = SynthConfig(scenes=1)
    counts = [scan(["Car"], [car_box(x, 3.0)], cfg).num_points[0] for x in (10.0, 25.0, 45.0, 65.0)]
    assert all(a > b for a, b in zip(counts, counts[1:])), counts
    diffs = [scan(["Car"], [car_box(x, 3.0)], cfg).difficulty[0] for x in (10.0, 40.0, 60.0)]
    assert diffs == [0, 1, -1]  # KITTI's rule: > 40 px easy, > 25 px moderate; a 60 m car is ~20 px


def test_difficulty_rule_and_truncation():
    # KITTI's rule on label fields: height > 40 / 25 / 25 px, occlusion level <= 0 / 1 / 2,
    # truncation <= 0.15 / 0.30 / 0.50.
    image_boxes = [[0, 100, 50, 150]] * 6 + [[0, 100, 50, 130], [0, 100, 50, 125]]
    d = difficulty_from(image_boxes, occlusion_level=[0, 1, 2, 3, 0, 0, 0, 0], truncation=[0, 0, 0, 0, 0.2, 0.4, 0, 0])
    assert d.tolist() == [0, 1, 2, -1, 1, 2, 1, -1]
    # Ahead, at the sensor (half behind the camera), behind, beside (50 degrees left of the camera).
    t = truncation_of([car_box(20.0, 0.0), car_box(0.0, 0.0), car_box(-10.0, 0.0), car_box(20.0, 25.0)])
    assert t[0] == 0.0 and 0.5 <= t[1] < 1.0 and t[2] == 1.0 and t[3] == 1.0


# ---------------------------------------------------------------- scene sampler

SMALL = SynthConfig(scenes=12, seed=7, scenes_per_shard=5)


def test_deterministic_per_seed_and_index():
    s1, b1 = generate_scenes(SMALL, [0, 6])
    s2, b2 = generate_scenes(SMALL, [0, 6])
    for a, b in zip(s1, s2):
        assert a.scene_id == b.scene_id and np.array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.ego_pose, b.ego_pose)
    np.testing.assert_array_equal(b1.boxes, b2.boxes)
    assert list(b1.track_id) == list(b2.track_id)
    # Sharding does not change a scene: scene 6 alone, inside its shard, in a different shard size.
    (alone,), b_alone = generate_scenes(SMALL, [6])
    shard_scenes, _ = generate_shard((1, SMALL))
    assert shard_scenes[1].scene_id == alone.scene_id == "synth-7-000006"
    assert np.array_equal(shard_scenes[1].points, alone.points)
    np.testing.assert_array_equal(b_alone.boxes, b1.boxes[b1.scene_id == alone.scene_id])
    # Another seed gives another street.
    s3, b3 = generate_scenes(SynthConfig(scenes=12, seed=8), [0])
    assert len(s3[0].points) != len(s1[0].points) or not np.array_equal(s3[0].points, s1[0].points)
    assert b3.boxes.shape != b1.boxes[b1.scene_id == s1[0].scene_id].shape or not np.allclose(
        b3.boxes, b1.boxes[b1.scene_id == s1[0].scene_id]
    )


def test_generated_scenes_are_plausible():
    cfg = SynthConfig(scenes=10, seed=3)
    scenes, boxes = generate_scenes(cfg, range(10))
    for s in scenes:
        assert 80_000 < len(s.points) < 130_000
        assert s.points.dtype == np.float32 and s.points.shape[1] == 4
        low = s.points[s.points[:, 2] < -1.5, 2]
        assert abs(float(np.median(low)) + H) < 0.01
        assert s.sequence_id == f"synth-3-seq{int(s.scene_id[-6:]) // 5:04d}"
    assert set(boxes.label) <= set(CLASSES) and "Car" in set(boxes.label)
    assert (boxes.source == "ground_truth").all()
    # Boxes sit on the ground, sizes are class-like, difficulty-labelled boxes have points.
    np.testing.assert_allclose(boxes.boxes[:, 2] - boxes.boxes[:, 5] / 2, -H, atol=1e-6)
    cars = boxes.boxes[boxes.label == "Car"]
    assert 3.0 < cars[:, 3].mean() < 4.8 and 1.3 < cars[:, 4].mean() < 1.9
    assert np.isin(boxes.difficulty, [-1, 0, 1, 2]).all()
    labelled = boxes.difficulty >= 0
    assert labelled.sum() > 0.5 * len(boxes)
    assert (boxes.num_points[labelled] >= 5).all()
    assert (boxes.difficulty[boxes.num_points == 0] == -1).all()
    by_scene = {s.scene_id: s for s in scenes}
    for sid in by_scene:
        m = boxes.scene_id == sid
        recount = count_points_in_boxes(by_scene[sid].points, boxes.boxes[m])
        np.testing.assert_array_equal(recount, boxes.num_points[m])
    # No two boxes of a scene overlap in BEV.
    from ss3dctl.geometry.iou import bev_iou

    for sid in by_scene:
        b = boxes.boxes[boxes.scene_id == sid]
        iou = bev_iou(b, b)
        np.fill_diagonal(iou, 0.0)
        assert iou.max() == 0.0


def test_tracks_persist_and_static_objects_stay_put_in_the_world():
    cfg = SynthConfig(scenes=5, seed=11)
    scenes, boxes = generate_scenes(cfg, range(5))
    pose = {s.scene_id: s.ego_pose for s in scenes}
    # Ego drives forward about 1 m a frame.
    step = np.linalg.norm(np.diff([pose[s.scene_id][:3, 3] for s in scenes], axis=0), axis=1)
    assert ((step > 0.5) & (step < 1.5)).all()
    world: dict[str, list[np.ndarray]] = {}
    for sid, tid, b in zip(boxes.scene_id, boxes.track_id, boxes.boxes):
        world.setdefault(tid, []).append((pose[sid] @ np.array([b[0], b[1], b[2], 1.0]))[:3])
    persistent = [np.asarray(v) for v in world.values() if len(v) == 5]
    assert len(persistent) >= 3
    moves = [np.linalg.norm(np.diff(v, axis=0), axis=1).max() for v in persistent]
    assert sum(m < 1e-3 for m in moves) >= 2  # parked cars, standing pedestrians
    assert max(moves) < 1.6  # nothing moves faster than ~1.5 m a frame
    assert all(t.startswith("synth-11-seq0000-") for t in world)


def test_config_is_validated_and_immutable():
    with pytest.raises(ConfigError):
        SynthConfig(scenes=-1)
    with pytest.raises(ConfigError):
        SynthConfig(dropout=1.0)
    with pytest.raises(ConfigError):
        SynthConfig(world=WorldConfig(cars=(5, 2)))
    with pytest.raises(ConfigError):
        SynthConfig(azimuth_fov_deg=0.0)
    with pytest.raises(Exception):
        SynthConfig().scenes = 3  # frozen


def test_front_field_of_view_option():
    cfg = SynthConfig(scenes=1, seed=2, azimuth_fov_deg=180.0)
    (s,), _ = generate_scenes(cfg, [0])
    assert (s.points[:, 0] > -0.5).all()
    assert 40_000 < len(s.points) < 70_000


# ---------------------------------------------------------------- the step


def test_synthesize_writes_an_aligned_readable_dataset(tmp_path):
    out = tmp_path / "synth"
    summary = synthesize(out, SMALL, workers=1)
    assert summary["scenes"] == 12 and summary["shards"] == 3 and not summary["skipped"]
    assert sum(summary["boxes_per_class"].values()) == summary["boxes"]
    assert sum(summary["boxes_per_difficulty"].values()) == summary["boxes"]
    assert summary["points_per_scene"]["mean"] > 50_000
    assert json.loads((out / "summary.json").read_text())["scenes"] == 12
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["step"] == STEP and len(manifest["files"]) == 6

    shards = scene_shards(out)
    assert [p.name for p in shards] == ["part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    all_ids = []
    for path in shards:
        scenes = read_scenes(path)
        all_ids += [s.scene_id for s in scenes]
        from ss3dctl.tables.boxes import boxes_from_arrow
        from ss3dctl.engine.shards import read_shard

        shard_boxes = boxes_from_arrow(read_shard(out / "boxes" / path.name, "boxes"))
        assert set(shard_boxes.scene_id) <= {s.scene_id for s in scenes}  # aligned shards
    assert all_ids == [f"synth-7-{i:06d}" for i in range(12)]
    boxes = read_boxes(out)
    assert len(boxes) == summary["boxes"]
    assert boxes.track_id is not None and boxes.truncation is not None and boxes.occlusion is not None
    # Same data as generating in memory.
    mem_scenes, mem_boxes = generate_scenes(SMALL, range(12))
    np.testing.assert_allclose(boxes.boxes, mem_boxes.boxes.astype(np.float32), atol=1e-6)
    assert np.array_equal(read_scenes(shards[2])[-1].points, mem_scenes[-1].points)


def test_rerun_skips_complete_shards(tmp_path):
    out = tmp_path / "synth"
    first = synthesize(out, SMALL)
    mtimes = {p: p.stat().st_mtime_ns for p in out.glob("*/part-*.parquet")}
    again = synthesize(out, SMALL)
    assert again["skipped"] and again["shards_reused"] == 3
    assert again["boxes_per_difficulty"] == first["boxes_per_difficulty"]
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/part-*.parquet")} == mtimes
    # An interrupted run (no manifest, one shard missing) resumes: only that shard is rewritten.
    (out / "manifest.json").unlink()
    (out / "boxes" / "part-00001.parquet").unlink()
    resumed = synthesize(out, SMALL)
    assert resumed["shards_reused"] == 2 and not resumed["skipped"]
    assert resumed["boxes_per_difficulty"] == first["boxes_per_difficulty"]
    assert (out / "scenes" / "part-00000.parquet").stat().st_mtime_ns == mtimes[out / "scenes" / "part-00000.parquet"]
    # Another config in the same folder recomputes every shard (results are keyed by content and
    # settings), and the shards the new config does not make are dropped.
    other = synthesize(out, SynthConfig(scenes=12, seed=8, scenes_per_shard=6))
    assert other["shards_written"] == 2 and other["shards_reused"] == 0
    assert sorted(p.name for p in out.glob("scenes/part-*.parquet")) == ["part-00000.parquet", "part-00001.parquet"]


def test_workers_do_not_change_results(tmp_path):
    cfg = SynthConfig(scenes=4, seed=5, scenes_per_shard=2)
    synthesize(tmp_path / "w1", cfg, workers=1)
    synthesize(tmp_path / "w2", cfg, workers=2)
    a, b = read_boxes(tmp_path / "w1"), read_boxes(tmp_path / "w2")
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.difficulty, b.difficulty)
    for pa, pb in zip(scene_shards(tmp_path / "w1"), scene_shards(tmp_path / "w2")):
        for sa, sb in zip(read_scenes(pa), read_scenes(pb)):
            assert np.array_equal(sa.points, sb.points)


# ---------------------------------------------------------------- 3D export


def test_glb_and_ply_export(tmp_path):
    import trimesh

    from ss3dctl.viz.mesh import class_meshes, export_scene_mesh

    (scene,), boxes = generate_scenes(SynthConfig(scenes=1, seed=1), [0])
    glb = export_scene_mesh(scene.points, boxes.boxes, boxes.label, tmp_path / "scene.glb")
    loaded = trimesh.load(glb)
    assert isinstance(loaded, trimesh.Scene)
    clouds = [g for g in loaded.geometry.values() if isinstance(g, trimesh.PointCloud)]
    assert len(clouds) == 1 and len(clouds[0].vertices) == len(scene.points)
    assert len(loaded.geometry) == 1 + 2 * len(boxes)  # points + (wireframe, translucent box) per box
    ply = export_scene_mesh(scene.points, boxes.boxes, boxes.label, tmp_path / "scene.ply", color_by="intensity")
    cloud = trimesh.load(ply)
    assert len(cloud.vertices) > len(scene.points)  # box edges are sampled into the cloud
    with pytest.raises(InputError):
        export_scene_mesh(scene.points, boxes.boxes, boxes.label, tmp_path / "scene.obj")
    # From a written dataset, by scene id (what `ss3dctl view` does).
    from ss3dctl.viz.mesh import export_dataset_scene

    synthesize(tmp_path / "ds", SynthConfig(scenes=3, seed=1, scenes_per_shard=2))
    out = export_dataset_scene(tmp_path / "ds", "synth-1-000002", tmp_path / "view.glb")
    assert isinstance(trimesh.load(out), trimesh.Scene)
    with pytest.raises(InputError):
        export_dataset_scene(tmp_path / "ds", "nope", tmp_path / "view2.glb")
    meshes = class_meshes()
    assert set(meshes) == set(CLASSES)
    for label, mesh in meshes.items():
        size = np.array(SIZE_MEAN[label])
        np.testing.assert_allclose(mesh.extents, size - [2 * LABEL_PAD, 2 * LABEL_PAD, LABEL_PAD], atol=0.02)
