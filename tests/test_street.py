"""synth --world: the kind world is unchanged byte for byte, the street world holds its confusers."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from click.testing import CliRunner

from ss3dctl.cli import main
from ss3dctl.tables.dataset import read_boxes, read_scenes, scene_shards
from ss3dctl.datasets.street import CONFUSER_KINDS, IGNORED_LABELS, SMALL_CLUTTER_KINDS, bicycle_shape, small_clutter_shape, vehicle_shape, vehicle_size
from ss3dctl.datasets.synth import LABEL_PAD, SynthConfig, _generate, _render, _street, generate_scenes, synthesize
from ss3dctl.datasets.world import WORLDS, WorldConfig, world_named
from ss3dctl.errors import ConfigError
from ss3dctl.geometry.inside import count_points_in_boxes
from ss3dctl.geometry.iou import bev_iou
from ss3dctl.engine.progress import set_quiet
from ss3dctl.tables.common import CLASSES

STREET = SynthConfig(scenes=10, seed=4, world=WORLDS["street"], azimuth_fov_deg=180.0, scenes_per_shard=5)


@pytest.fixture(autouse=True)
def _quiet():
    set_quiet(True)
    yield
    set_quiet(False)


def digest(config: SynthConfig, indices) -> str:
    """sha256 of everything synth writes of these scenes (points, poses, ids, every box column)."""
    scenes, boxes = generate_scenes(config, indices)
    h = hashlib.sha256()
    for s in scenes:
        h.update(s.scene_id.encode())
        h.update(str(s.sequence_id).encode())
        h.update(str(s.timestamp_ns).encode())
        h.update(np.ascontiguousarray(s.points).tobytes())
        h.update(np.ascontiguousarray(s.ego_pose, np.float64).tobytes())
    for name in ("scene_id", "label", "track_id"):
        h.update("|".join(map(str, getattr(boxes, name))).encode())
    for name in ("boxes", "difficulty", "num_points", "truncation", "occlusion", "bbox_2d"):
        h.update(np.ascontiguousarray(getattr(boxes, name)).tobytes())
    return h.hexdigest()


def test_kind_world_is_byte_identical_to_before_the_street_world():
    # Hashes of the same runs made with synth.py as it was before --world existed.
    assert SynthConfig().world == WORLDS["kind"] == world_named("kind")
    assert digest(SynthConfig(scenes=6, seed=7, frames_per_sequence=3), range(6)) == \
        "0077e91c660393737f4d59178888165d915e5a15a93322aa4f4c684aab22a65e"
    assert digest(SynthConfig(scenes=40, seed=3, frames_per_sequence=5, azimuth_fov_deg=180.0), [0, 1, 17, 39]) == \
        "16919fa9802c21f43f2972e08b14c8740922bd3b66e8908920f1f396e007810e"


def test_world_config_is_validated():
    with pytest.raises(ConfigError, match="unknown world"):
        world_named("city")
    with pytest.raises(ConfigError, match="layout"):
        WorldConfig(layout="town")
    with pytest.raises(ConfigError, match="kind layout has no vans"):
        WorldConfig(vans=(0, 2))
    with pytest.raises(ConfigError, match="far"):
        WorldConfig(layout="street", far=1.5)
    with pytest.raises(ConfigError, match="parked_bicycles"):
        WorldConfig(layout="street", parked_bicycles=(3, 1))
    with pytest.raises(ConfigError, match="world must be a WorldConfig"):
        SynthConfig(world="street")


def test_street_shapes_fill_their_boxes():
    rng = np.random.default_rng(0)
    for label in IGNORED_LABELS:
        for _ in range(5):
            dims = vehicle_size(label, rng)
            b = vehicle_shape(label, dims, rng).bounds()
            l, w, h = dims
            assert (b[:3] >= [-l / 2 + LABEL_PAD - 1e-9, -w / 2 + LABEL_PAD - 1e-9, -h / 2 - 1e-9]).all()
            assert (b[3:] <= [l / 2 - LABEL_PAD + 1e-9, w / 2 - LABEL_PAD + 1e-9, h / 2 - LABEL_PAD + 1e-9]).all()
            assert b[3] - b[0] > l - 2 * LABEL_PAD - 0.05 and b[5] - b[2] > h - LABEL_PAD - 0.05
    for shape, dims in [bicycle_shape(rng) for _ in range(5)] + [small_clutter_shape(k, rng) for k in SMALL_CLUTTER_KINDS * 3]:
        b = shape.bounds()
        np.testing.assert_allclose([b[2], b[5]], [-dims[2] / 2, dims[2] / 2], atol=1e-9)  # stands on the ground
    bike = bicycle_shape(rng)[1]
    assert 1.5 < bike[0] < 1.9 and 0.9 < bike[2] < 1.2  # cyclist-sized, without the rider


def test_street_scenes_hold_confusers_ignored_users_and_crowds(tmp_path):
    summary = synthesize(tmp_path / "street", STREET)
    world = summary["world"]
    assert world["layout"] == "street"
    assert set(world["confusers"]) == set(CONFUSER_KINDS) and min(world["confusers"].values()) > 0
    assert world["crowded_scenes"] > 0 and world["objects_per_scene_max"] >= 25
    assert json.loads((tmp_path / "street" / "summary.json").read_text())["world"] == world
    boxes = read_boxes(tmp_path / "street")
    ignored = np.isin(boxes.label, IGNORED_LABELS)
    assert ignored.any() and set(boxes.label) <= set(CLASSES) | set(IGNORED_LABELS)
    assert (boxes.difficulty[ignored] == -1).all()
    assert (boxes.num_points[ignored] > 0).any()  # scanned, not just listed
    assert (boxes.difficulty[~ignored] >= 0).any()
    # The kind world has none of it.
    kind = synthesize(tmp_path / "kind", SynthConfig(scenes=5, seed=4, azimuth_fov_deg=180.0))
    assert kind["world"]["confusers"] == {} and kind["world"]["crowded_scenes"] == 0
    assert set(read_boxes(tmp_path / "kind").label) <= set(CLASSES)


def test_confusers_are_scanned_but_unlabeled():
    street = _street(STREET, 0)
    scene, boxes, stats = _render(STREET, street, 0, 0, 0)
    assert sum(stats["confusers"].values()) > 0
    seen = 0
    for obj in street.unlabeled:
        x, y, heading = obj.track[0]  # frame 0: the ego is at the road origin, no yaw
        if not (3.0 < x < 30.0):
            continue
        footprint = np.array([[x, y, obj.dims[2] / 2 - STREET.sensor_height, obj.dims[0], obj.dims[1], obj.dims[2], heading]])
        seen += int(count_points_in_boxes(scene.points, footprint)[0] > 0)
        # Not labelled: no ground-truth box covers it (a walked bicycle's person is a separate box).
        assert bev_iou(footprint, boxes.boxes).max(initial=0.0) < 0.05, obj.label
    assert seen > 0
    walkers = [o for o in street.unlabeled if o.label == "walked_bicycle"]
    people = [o for o in street.objects if o.label == "Pedestrian"]
    for bike in walkers:  # each walked bicycle has its pedestrian beside it, moving with it
        gaps = [np.linalg.norm(p.track[:, :2] - bike.track[:, :2], axis=1) for p in people]
        assert min(g.max() for g in gaps) < 1.5


def test_street_world_is_deterministic_and_seeded():
    assert digest(STREET, [0, 6]) == digest(STREET, [0, 6])
    # Sharding does not change a scene.
    alone = digest(STREET, [6])
    _, _, _ = _generate(STREET, range(5, 10))
    assert alone == digest(STREET, [6])
    other = SynthConfig(scenes=10, seed=5, world=WORLDS["street"], azimuth_fov_deg=180.0)
    assert digest(other, [0]) != digest(STREET, [0])
    assert digest(STREET, [0]) != digest(SynthConfig(scenes=10, seed=4, azimuth_fov_deg=180.0), [0])


def test_street_world_with_two_workers_is_identical(tmp_path):
    cfg = SynthConfig(scenes=4, seed=9, world=WORLDS["street"], azimuth_fov_deg=180.0, scenes_per_shard=2)
    s1 = synthesize(tmp_path / "w1", cfg, workers=1)
    s2 = synthesize(tmp_path / "w2", cfg, workers=2)
    assert s1["world"] == s2["world"]
    a, b = read_boxes(tmp_path / "w1"), read_boxes(tmp_path / "w2")
    np.testing.assert_array_equal(a.boxes, b.boxes)
    assert list(a.label) == list(b.label)
    np.testing.assert_array_equal(a.difficulty, b.difficulty)
    for pa, pb in zip(scene_shards(tmp_path / "w1"), scene_shards(tmp_path / "w2")):
        for sa, sb in zip(read_scenes(pa), read_scenes(pb)):
            assert np.array_equal(sa.points, sb.points)


def test_cli_world_option(tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["synth", "--scenes", "2", "--seed", "1", "--out", str(tmp_path / "s"), "--world", "street",
                               "--azimuth-fov", "90", "--quiet"])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "s" / "summary.json").read_text())["world"]["layout"] == "street"
    bad = runner.invoke(main, ["synth", "--scenes", "2", "--out", str(tmp_path / "t"), "--world", "city"])
    assert bad.exit_code == 2 and not (tmp_path / "t").exists()
