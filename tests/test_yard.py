"""synth --world yard | yard-crowded: another world (clutter, class variants, a 32-beam sensor, crowds)."""

from __future__ import annotations

import collections
import json

import numpy as np
import pytest
from click.testing import CliRunner

from bench.world_profile import format_profile, profile, ring_elevations
from ss3dctl.cli import main
from ss3dctl.datasets.sensors import SENSORS, SensorPattern
from ss3dctl.datasets.shapes import LABEL_PAD
from ss3dctl.datasets.synth import SynthConfig, _generate, _render, _street, generate_scenes, synthesize
from ss3dctl.datasets.world import WORLDS, WorldConfig
from ss3dctl.datasets.yard import IGNORED_LABELS
from ss3dctl.datasets.yard_shapes import FURNITURE_KINDS, clutter_shape, object_shape, sitting_shape
from ss3dctl.errors import ConfigError
from ss3dctl.geometry.inside import count_points_in_boxes, points_in_boxes
from ss3dctl.geometry.iou import bev_iou
from ss3dctl.tables.common import CLASSES
from ss3dctl.tables.dataset import read_boxes, read_scenes, scene_shards
from tests.test_street import _quiet, digest  # noqa: F401 (_quiet: the autouse fixture, no progress bars)

YARD = SynthConfig(scenes=40, seed=4, world=WORLDS["yard"], azimuth_fov_deg=180.0, scenes_per_shard=5)
VLP = SENSORS["vlp32c"]


@pytest.fixture(scope="module")
def yard_scenes():
    """One frame of each of 8 yard sequences, with the world stats."""
    return _generate(YARD, range(0, 40, 5))


def test_yard_worlds_and_the_sensor_are_validated():
    assert WORLDS["yard"].layout == WORLDS["yard-crowded"].layout == "yard"
    assert WORLDS["yard-crowded"].crowded == 1.0 and WORLDS["yard"].crowded < 1.0
    with pytest.raises(ConfigError, match="the street layout has no sitting .use layout 'yard'"):
        WorldConfig(layout="street", sitting=(1, 2))
    with pytest.raises(ConfigError, match="the yard layout has no trucks .use layout 'street'"):
        WorldConfig(layout="yard", trucks=(0, 1))
    with pytest.raises(ConfigError, match="unknown sensor 'hdl128'"):
        WorldConfig(sensor="hdl128")
    with pytest.raises(ConfigError, match="world sensor vlp32c sets beams = 32, got 16"):
        SynthConfig(world=WORLDS["yard"], beams=16)
    with pytest.raises(ConfigError, match="distinct"):
        SensorPattern("x", (1.0, 1.0), 0.2, 1.8, 0.02, 0.05)
    cfg = SynthConfig(world=WORLDS["yard"], sensor_height=VLP.height)  # the pattern's own value is accepted
    assert (cfg.beams, cfg.sensor_height, cfg.dropout) == (32, VLP.height, VLP.dropout)
    np.testing.assert_allclose(np.degrees(cfg.elevations()), sorted(VLP.elevations_deg))
    assert cfg.to_dict()["world"]["sensor"] == "vlp32c" and cfg.to_dict()["beams"] == 32
    # The kind and street worlds' settings (what a shard's reuse is keyed on) have none of the new fields.
    for name in ("kind", "street"):
        d = SynthConfig(world=WORLDS[name]).to_dict()
        assert not {"sensor", "sitting", "pushers"} & set(d["world"]) and d["beams"] == 64


def test_the_beam_pattern_differs_from_the_street_world(yard_scenes):
    scenes, _, _ = yard_scenes
    street, _ = generate_scenes(SynthConfig(scenes=5, seed=4, world=WORLDS["street"], azimuth_fov_deg=180.0), [0])
    yard_rings = ring_elevations(scenes[0].points)
    street_rings = ring_elevations(street[0].points)
    # Every yard ring is one of the pattern's beams (range noise is along the ray), most beams are seen.
    table = np.asarray(VLP.elevations_deg)
    assert np.abs(yard_rings[:, None] - table[None]).min(1).max() < 0.02
    assert 24 <= len(yard_rings) <= 32 and len(street_rings) > 45
    # Mounted higher: the ground lies at -1.95 m, not -1.73 m.
    low = scenes[0].points[scenes[0].points[:, 2] < -1.7, 2]
    assert abs(float(np.median(low)) + VLP.height) < 0.02
    assert all(s.sensor == "synthetic-vlp32c" for s in scenes) and street[0].sensor == "synthetic-64"
    # Retro-reflective plates: Car points near saturation, which the street world's paint never reaches.
    def car_intensity(scene, boxes):
        b = boxes.boxes[(boxes.scene_id == scene.scene_id) & (boxes.label == "Car")]
        inside = points_in_boxes(scene.points, b) >= 0 if len(b) else np.zeros(len(scene.points), bool)
        return scene.points[inside, 3]
    _, yard_boxes, _ = yard_scenes
    street_scenes, street_boxes = generate_scenes(SynthConfig(scenes=20, seed=4, world=WORLDS["street"], azimuth_fov_deg=180.0), range(0, 20, 5))
    yard_hi = np.concatenate([car_intensity(s, yard_boxes) for s in scenes])
    street_hi = np.concatenate([car_intensity(s, street_boxes) for s in street_scenes])
    assert (yard_hi > 0.9).mean() > 0.005 and (street_hi > 0.9).mean() < 0.001


def test_yard_is_deterministic_and_seeded():
    assert digest(YARD, [0, 6]) == digest(YARD, [0, 6])
    alone = digest(YARD, [6])
    _generate(YARD, range(5, 10))
    assert alone == digest(YARD, [6])
    assert digest(SynthConfig(scenes=10, seed=5, world=WORLDS["yard"], azimuth_fov_deg=180.0), [0]) != digest(YARD, [0])
    assert digest(SynthConfig(scenes=10, seed=4, world=WORLDS["street"], azimuth_fov_deg=180.0), [0]) != digest(YARD, [0])


def test_yard_boxes_follow_the_convention_and_hold_their_points(yard_scenes):
    scenes, boxes, _ = yard_scenes
    assert set(boxes.label) <= set(CLASSES) | set(IGNORED_LABELS) and set(CLASSES) <= set(boxes.label)
    np.testing.assert_allclose(boxes.boxes[:, 2] - boxes.boxes[:, 5] / 2, -VLP.height, atol=1e-6)  # z = centre, bottom on the ground
    assert ((boxes.boxes[:, 6] >= -np.pi) & (boxes.boxes[:, 6] < np.pi)).all()
    assert (boxes.difficulty[np.isin(boxes.label, IGNORED_LABELS)] == -1).all()
    valid = boxes.difficulty >= 0
    assert (boxes.num_points[valid] > 0).all() and (boxes.difficulty[boxes.num_points == 0] == -1).all()
    for s in scenes:
        m = boxes.scene_id == s.scene_id
        np.testing.assert_array_equal(count_points_in_boxes(s.points, boxes.boxes[m]), boxes.num_points[m])
        cls = boxes.boxes[m & np.isin(boxes.label, CLASSES)]
        iou = bev_iou(cls, cls)
        np.fill_diagonal(iou, 0.0)
        assert iou.max(initial=0.0) == 0.0
    # KITTI's difficulty from the same rule: every level occurs for each class, not mostly ignored.
    for c in CLASSES:
        d = collections.Counter(boxes.difficulty[boxes.label == c].tolist())
        assert all(d[level] > 0 for level in (0, 1, 2)), (c, d)
        assert d[-1] < 0.6 * sum(d.values()), (c, d)


def test_class_variants_fill_their_boxes_and_have_other_proportions():
    rng = np.random.default_rng(0)
    dims = collections.defaultdict(list)
    for label in CLASSES + ("Van",):
        for _ in range(60):
            shape, d, variant = object_shape(label, rng)
            b = shape.bounds()
            np.testing.assert_allclose(b, [-d[0] / 2 + LABEL_PAD, -d[1] / 2 + LABEL_PAD, -d[2] / 2,
                                           d[0] / 2 - LABEL_PAD, d[1] / 2 - LABEL_PAD, d[2] / 2 - LABEL_PAD], atol=1e-9)
            dims[(label, variant)].append(d)
    shape, d, centre = sitting_shape(rng)
    assert 1.1 < d[2] < 1.5 and abs(shape.bounds()[2] + d[2] / 2) < 1e-9
    h = lambda key, i: np.asarray(dims[key])[:, i]  # noqa: E731
    # The street world's sizes: mean +- 2.5 std of shapes.SIZE_MEAN / SIZE_STD.
    assert h(("Pedestrian", "child"), 2).max() < 1.45  # street: >= 1.5 m
    assert h(("Pedestrian", "umbrella"), 1).min() > 0.85  # street: <= 0.85 m wide
    assert h(("Cyclist", "cargo"), 0).min() > 2.2  # street: <= 2.25 m long
    assert h(("Car", "suv"), 1).mean() > 1.85 and h(("Car", "hatchback"), 0).mean() < 4.2


def test_clutter_is_scanned_and_unlabeled(yard_scenes):
    _, _, stats = yard_scenes
    seen = collections.Counter()
    for st in stats:
        seen.update(st["confusers"])
    assert {"bollard", "trolley", "bench", "cone", "shrub", "tree"} <= set(seen)
    assert sum(seen.values()) / len(stats) > 15  # a scene's worth of clutter in the evaluated view
    street = _street(YARD, 1)
    scene, boxes, _ = _render(YARD, street, 1, 0, 5)
    cls = boxes.boxes[np.isin(boxes.label, CLASSES)]
    hit = 0
    for obj in street.unlabeled:
        x, y, heading = obj.track[0]
        if obj.label == "tree" or not 3.0 < x < 30.0:  # a canopy overhangs what stands below it
            continue
        fp = np.array([[x, y, obj.dims[2] / 2 - YARD.sensor_height, obj.dims[0], obj.dims[1], obj.dims[2], heading]])
        hit += int(count_points_in_boxes(scene.points, fp)[0] > 0)
        assert bev_iou(fp, cls).max(initial=0.0) < 0.05, obj.label
    assert hit > 0
    for kind in FURNITURE_KINDS + ("shrub",):  # at most a few metres tall, nothing below the ground
        shape, d = clutter_shape(kind, np.random.default_rng(1))
        b = shape.bounds()
        assert b[2] >= -d[2] / 2 - 1e-9 and abs(b[5] - d[2] / 2) < 1e-9 and d[2] < 4.5


def test_crowded_scenes_hold_20_to_40_objects():
    cfg = SynthConfig(scenes=60, seed=2, world=WORLDS["yard-crowded"], azimuth_fov_deg=180.0)
    scenes, boxes, stats = _generate(cfg, range(0, 60, 5))
    per_scene = collections.Counter(boxes.scene_id[np.isin(boxes.label, CLASSES)])
    assert all(20 <= per_scene[s.scene_id] <= 40 for s in scenes), sorted(per_scene.values())
    assert all(st["crowded_scenes"] == 1 for st in stats)
    plain_scenes, plain, plain_stats = _generate(YARD, range(0, 40, 5))
    counts = collections.Counter(plain.scene_id[np.isin(plain.label, CLASSES)])
    ordinary = [counts[s.scene_id] for s, st in zip(plain_scenes, plain_stats) if not st["crowded_scenes"]]
    assert ordinary and max(ordinary) <= sum(WORLDS["yard"].cars[1:] + WORLDS["yard"].pedestrians[1:] + WORLDS["yard"].cyclists[1:])


def test_cli_and_the_profile(tmp_path):
    res = CliRunner().invoke(main, ["synth", "--scenes", "3", "--seed", "1", "--out", str(tmp_path / "y"), "--world", "yard-crowded",
                                    "--azimuth-fov", "180", "--quiet"])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "y" / "summary.json").read_text())
    assert summary["world"]["layout"] == "yard" and summary["sensor"] == "synthetic-vlp32c"
    assert read_scenes(scene_shards(tmp_path / "y")[0])[0].sensor == "synthetic-vlp32c"
    p = profile(tmp_path / "y")
    assert 24 <= p["rings"] <= 32 and p["objects_per_scene"]["min"] >= 20 and p["crowded_scenes"] == 3
    assert p["clutter_per_scene"] and set(p["ignored_labels_per_scene"]) <= set(IGNORED_LABELS)
    boxes = read_boxes(tmp_path / "y")
    assert p["classes"]["Car"]["per_scene"] == round((boxes.label == "Car").sum() / 3, 2)
    text = format_profile("yard-crowded", p)
    assert "Pedestrian" in text and "rings" in text and "bollard" in text
    synthesize(tmp_path / "s", SynthConfig(scenes=2, seed=1, world=WORLDS["street"], azimuth_fov_deg=180.0))
    assert profile(tmp_path / "s")["rings"] > 45
