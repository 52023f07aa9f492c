"""review: the ranking rules on hand-made boxes, the offline page, the table, and bad inputs."""

from __future__ import annotations

import json
from html.parser import HTMLParser

import numpy as np
import pytest
from click.testing import CliRunner

from ss3dctl.cli import main
from ss3dctl.steps.review import Dets, Labels, ReviewConfig, items_table, review, review_scene

CAR, PED = (4.0, 1.7, 1.5), (0.8, 0.6, 1.7)
BOXES = np.array([[10, 0, -1, *CAR, 0.0], [20, 5, -1, *CAR, 0.3], [15, -5, -1, *PED, 0.0], [30, 0, -1, *CAR, 0.0], [25, -6, -1, *PED, 1.0]])
CLASSES = np.array(["Car", "Car", "Pedestrian", "Car", "Pedestrian"], object)
SCORES = np.array([0.9, 0.8, 0.7, 0.95, 0.75])


def labels(rows, boxes=BOXES, classes=CLASSES, reviewed=None, points=100) -> Labels:
    rows = list(rows)
    return Labels(np.asarray(boxes, float)[rows], np.asarray(classes, object)[rows],
                  np.ones(len(rows), bool) if reviewed is None else np.asarray(reviewed, bool), np.full(len(rows), points),
                  np.array(["ground_truth"] * len(rows), object), np.array([str(r) for r in rows], object))


def detections() -> Dets:
    return Dets(BOXES.copy(), CLASSES.copy(), SCORES.copy())


def ranked(scene_labels: Labels, dets: Dets, **kw) -> list[dict]:
    return items_table("s0", review_scene(scene_labels, dets, ReviewConfig(), **kw), scene_labels, dets, False).to_pylist()


def test_full_labels_give_no_item():
    assert ranked(labels(range(5)), detections()) == []


def test_deleted_label_is_the_top_missing_item():
    rows = ranked(labels([0, 1, 2, 4]), detections())  # label 3 (a confident car) deleted
    assert [(r["reason"], r["rank"]) for r in rows] == [("missing", 1)]
    assert rows[0]["det_x"] == pytest.approx(30.0) and rows[0]["score"] == pytest.approx(0.95) and rows[0]["label_x"] is None


def test_shifted_label_is_a_misplaced_item_and_its_detection_not_missing():
    shifted = BOXES.copy()
    shifted[2, :2] += [1.0, 0.5]  # a pedestrian moved by 1.1 m: no overlap with its detection
    rows = ranked(labels(range(5), boxes=shifted), detections())
    assert [(r["reason"], r["label_ref"]) for r in rows] == [("misplaced", "2")]
    assert rows[0]["det_x"] == pytest.approx(15.0) and rows[0]["shift_m"] == pytest.approx(np.hypot(1.0, 0.5), abs=1e-5)


def test_mis_sized_wrong_class_and_unsupported():
    boxes = BOXES.copy()
    boxes[0, 3:6] *= 1.5  # car 0 drawn 50% too large
    classes = CLASSES.copy()
    classes[3] = "Cyclist"  # car 3 labelled a cyclist
    dets = detections()
    dets = Dets(dets.boxes[[0, 1, 2, 3]], dets.label[[0, 1, 2, 3]], dets.score[[0, 1, 2, 3]])  # pedestrian 4 not detected
    rows = {r["label_ref"]: r for r in ranked(labels(range(5), boxes=boxes, classes=classes, points=30), dets)}
    assert rows["0"]["reason"] == "mis_sized"
    assert rows["3"]["reason"] == "wrong_class" and rows["3"]["det_label"] == "Car"
    assert rows["4"]["reason"] == "unsupported" and rows["4"]["det_x"] is None and rows["4"]["score"] == pytest.approx(0.25)
    assert set(rows) == {"0", "3", "4"}


def test_ignored_and_dont_care_labels():
    boxes = BOXES.copy()
    boxes[1, :2] += [3.0, 0]  # far off, but the label is ignored (difficulty -1): not reviewed
    rows = ranked(labels(range(5), boxes=boxes, reviewed=[1, 0, 1, 1, 1]), detections())
    assert [r["reason"] for r in rows] == ["missing"]  # its detection matches no label
    # a DontCare-like ignored box over the detection keeps it from being 'missing'
    over = np.vstack([boxes, BOXES[1]])
    rows = ranked(labels(range(6), boxes=over, classes=np.append(CLASSES, "Van"), reviewed=[1, 0, 1, 1, 1, 0]), detections())
    assert rows == []


def test_bank_mode_lists_no_missing_items():
    assert ranked(labels([0, 1, 2, 4]), detections(), missing=False) == []


# ---------------------------------------------------------------- the evidence ranking


def _cloud(boxes, per_box):
    """Points: ``per_box[k]`` inside box k (uniform in its inner 90%), none elsewhere."""
    rng = np.random.default_rng(0)
    parts = []
    for box, n in zip(boxes, per_box):
        local = rng.uniform(-0.45, 0.45, (n, 3)) * box[3:6]
        c, s = np.cos(box[6]), np.sin(box[6])
        parts.append(np.stack([c * local[:, 0] - s * local[:, 1] + box[0], s * local[:, 0] + c * local[:, 1] + box[1], local[:, 2] + box[2]], 1))
    xyz = np.concatenate(parts) if parts else np.zeros((0, 3))
    return np.concatenate([xyz, np.zeros((len(xyz), 1))], 1).astype(np.float32)


def _augmented(boxes, classes, scores=None):
    """The augmented pass's predictions: ``boxes`` of P seen through one global augmentation."""
    from ss3dctl.geometry.augment import GlobalAugment
    from ss3dctl.tables.predictions import ScenePredictions

    aug = GlobalAugment(flip_x=True, flip_y=False, scale=1.1, rotation=0.3)
    n = len(boxes)
    return ScenePredictions(aug.apply_boxes(np.asarray(boxes, float).reshape(-1, 7)), np.asarray(classes, object),
                            np.full(n, 0.8) if scores is None else np.asarray(scores), np.zeros(n), augment=aug.to_dict())


def weighed(scene_labels, dets, points, aug, **kw):
    from ss3dctl.mining.evidence import weigh_items

    config = ReviewConfig(**kw)
    listed, left = weigh_items(review_scene(scene_labels, dets, config), scene_labels, dets, points, aug, config)
    return items_table("s0", listed, scene_labels, dets, False).to_pylist(), left


def test_a_confident_detection_on_a_handful_of_points_ranks_below_one_on_an_object():
    dets = detections()  # labels 0, 1 kept; 3 (score 0.95) and 4 (0.75) deleted; 3 lies over 2 points, 4 over 200
    points = _cloud(BOXES, [150, 150, 150, 2, 200])
    both_seen = _augmented(BOXES, CLASSES)
    rows, left = weighed(labels([0, 1, 2]), dets, points, both_seen, min_score=0.0)
    assert [(r["reason"], r["det_x"], r["points"]) for r in rows] == [("missing", 25.0, 200), ("missing", 30.0, 2)]
    assert rows[0]["score"] > rows[1]["score"] and rows[1]["rule_score"] == pytest.approx(0.95) and rows[0]["rule_score"] == pytest.approx(0.75)
    assert all(r["det_points"] == r["points"] and r["twin_iou"] == pytest.approx(1.0, abs=1e-4) for r in rows)
    assert rows[1]["score"] == pytest.approx(0.95 * (1 - np.exp(-2 / 3)), abs=1e-5)
    rows, left = weighed(labels([0, 1, 2]), dets, points, both_seen)  # the default cut (0.6): 0.95 x 0.49 is not listed
    assert [r["det_x"] for r in rows] == [25.0] and [it.reason for it in left] == ["missing"]


def test_a_detection_the_augmented_pass_does_not_find_again_ranks_lower():
    dets = detections()
    points = _cloud(BOXES, [150] * 5)
    only_four = _augmented(BOXES[[0, 1, 2, 4]], CLASSES[[0, 1, 2, 4]])  # label 3's detection has no twin
    rows, _ = weighed(labels([0, 1, 2]), dets, points, only_four, min_score=0.0)
    assert [r["det_x"] for r in rows] == [25.0, 30.0]  # 0.75 with a twin above 0.95 without
    assert rows[1]["twin_iou"] == 0.0 and rows[1]["score"] == pytest.approx(0.95 * ReviewConfig().twin_floor, abs=1e-5)
    rows, _ = weighed(labels([0, 1, 2]), dets, points, None, min_score=0.0)  # the pass found nothing at all
    assert all(r["twin_iou"] == 0.0 for r in rows)


def test_an_unsupported_label_that_the_augmented_pass_supports_is_weak():
    dets = Dets(BOXES[:4], CLASSES[:4], SCORES[:4])  # pedestrian 4 not detected by the plain pass
    points = _cloud(BOXES, [150] * 5)
    rows, _ = weighed(labels(range(5), points=150), dets, points, _augmented(BOXES[:4], CLASSES[:4]), min_score=0.0)
    assert [(r["reason"], r["twin_iou"]) for r in rows] == [("unsupported", 0.0)]
    assert rows[0]["score"] == pytest.approx(rows[0]["rule_score"]) and rows[0]["points"] == 150
    rows, _ = weighed(labels(range(5), points=150), dets, points, _augmented(BOXES, CLASSES), min_score=0.0)
    assert rows[0]["twin_iou"] == pytest.approx(1.0, abs=1e-4)
    assert rows[0]["score"] == pytest.approx(rows[0]["rule_score"] * ReviewConfig().twin_floor)
    # listed by default only while the augmented pass misses it too: the cut is 0.6 of the most 'unsupported' scores (0.5)
    rows, _ = weighed(labels(range(5), points=150), dets, points, _augmented(BOXES[:4], CLASSES[:4]))
    assert [r["reason"] for r in rows] == ["unsupported"] and rows[0]["score"] == pytest.approx(0.5 * 150 / 180)
    rows, left = weighed(labels(range(5), points=150), dets, points, _augmented(BOXES, CLASSES))
    assert rows == [] and [it.reason for it in left] == ["unsupported"]


def test_a_label_off_its_points_outranks_one_the_detection_only_jitters_around():
    from ss3dctl.mining.evidence import points_apart

    points = _cloud(BOXES, [150] * 5)
    seen = _augmented(BOXES, CLASSES)
    scored = {}
    for shift in (1.1, 0.3):
        drawn = BOXES.copy()
        drawn[2, 0] += shift  # pedestrian 2 drawn off its object
        (row,), _ = weighed(labels(range(5), boxes=drawn), detections(), points, seen, min_score=0.0)
        assert row["reason"] == "misplaced" and row["det_points"] == 150 and row["shift_m"] == pytest.approx(shift, abs=1e-5)
        apart = points_apart(row["points"], row["det_points"], row["shared_points"])
        assert row["score"] == pytest.approx(row["rule_score"] * apart ** 0.5, abs=1e-5)
        scored[shift] = row
    off, jitter = scored[1.1], scored[0.3]
    assert off["points"] == off["shared_points"] == 0 and jitter["shared_points"] > 0.3 * 150  # 0.3 m: most points shared
    assert off["score"] > 3 * jitter["score"] and jitter["score"] < 0.7 * jitter["rule_score"]


def test_score_ranking_is_the_rule_score_alone():
    points = _cloud(BOXES, [150, 150, 150, 2, 200])
    rows, left = weighed(labels([0, 1, 2]), detections(), points, None, ranking="score")
    assert [(r["det_x"], r["points"], r["twin_iou"]) for r in rows] == [(30.0, 2, None), (25.0, 200, None)] and left == []
    assert all(r["score"] == r["rule_score"] for r in rows)
    assert not ReviewConfig(ranking="score").augmented and ReviewConfig().augmented
    assert ReviewConfig(ranking="score").listed_from == 0.0 and ReviewConfig().listed_from == 0.6


def test_bad_review_settings():
    from ss3dctl.errors import ConfigError

    for bad in ({"ranking": "votes"}, {"min_score": 1.5}, {"twin_floor": -0.1}, {"evidence_points_scale": 0}, {"twin_full_iou": 0}):
        with pytest.raises(ConfigError, match="review: "):
            ReviewConfig(**bad)


def _simulated_queue(seed: int, n_scenes: int = 100, per_scene: int = 8):
    """Labels with 5% deleted and 2% shifted by 1-2 m, and a simulated detector (finds 90% of the
    true objects with 0.1 m jitter and scores 0.4-0.95; 0.3 false positives a scene, scores 0.1-0.6).
    Returns the ranked items, the damaged labels and their true boxes."""
    from ss3dctl.steps.review import rank_rows

    rng = np.random.default_rng(seed)
    sizes = {"Car": CAR, "Pedestrian": PED, "Cyclist": (1.8, 0.6, 1.7)}
    rows, damaged, truth = [], {}, {}
    for s in range(n_scenes):
        sid = f"s{s:03d}"
        cls = rng.choice(list(sizes), per_scene, p=[0.6, 0.25, 0.15]).astype(object)
        slots = rng.permutation(40)[:per_scene]
        boxes = np.array([[5 + 6 * (k % 8) + rng.uniform(-1, 1), -20 + 10 * (k // 8) + rng.uniform(-1, 1), -1, *sizes[c],
                           rng.uniform(-np.pi, np.pi)] for k, c in zip(slots, cls)])
        found = rng.random(per_scene) < 0.9
        det = boxes[found].copy()
        det[:, :2] += rng.normal(0, 0.1, (len(det), 2))
        det[:, 3:6] *= 1 + rng.normal(0, 0.03, (len(det), 3))
        det_cls, det_score = list(cls[found]), list(rng.uniform(0.4, 0.95, len(det)))
        if rng.random() < 0.3:
            c = str(rng.choice(list(sizes)))
            det = np.vstack([det, [rng.uniform(5, 50), rng.uniform(-20, 20), -1, *sizes[c], 0.0]])
            det_cls.append(c)
            det_score.append(rng.uniform(0.1, 0.6))
        drawn, keep = boxes.copy(), np.ones(per_scene, bool)
        for i, u in enumerate(rng.random(per_scene)):
            if u < 0.07:
                damaged[f"{sid}/{i}"], truth[f"{sid}/{i}"] = ("deleted" if u < 0.05 else "shifted"), boxes[i]
            if u < 0.05:
                keep[i] = False
            elif u < 0.07:
                angle, metres = rng.uniform(-np.pi, np.pi), rng.uniform(1, 2)
                drawn[i, :2] += [metres * np.cos(angle), metres * np.sin(angle)]
        scene_labels = labels(np.flatnonzero(keep), boxes=drawn, classes=cls, points=0)
        scene_labels.num_points = rng.integers(10, 300, len(scene_labels.label))
        dets = Dets(det, np.array(det_cls, object), np.array(det_score))
        rows += items_table(sid, review_scene(scene_labels, dets, ReviewConfig()), scene_labels, dets, False).to_pylist()
    return rank_rows(rows).to_pylist(), damaged, truth


def test_simulated_detector_ranks_the_damage_first():
    from ss3dctl.geometry.iou import bev_iou

    ranked_rows, damaged, truth = _simulated_queue(seed=0)

    def damage_of(row):
        if row["label_ref"] is not None:
            key = f"{row['scene_id']}/{row['label_ref']}"
            return key if damaged.get(key) == "shifted" else None
        keys = [k for k in truth if k.startswith(row["scene_id"] + "/")]
        det = np.array([[row[f"det_{c}"] for c in ("x", "y", "z", "dx", "dy", "dz", "heading")]])
        ious = bev_iou(det, np.array([truth[k] for k in keys]))[0] if keys else np.zeros(1)
        return keys[int(np.argmax(ious))] if ious.max() >= 0.3 else None

    hits = [damage_of(r) for r in ranked_rows[:200]]
    assert sum(h is not None for h in hits[:50]) >= 40  # precision among the top 50 >= 80%
    assert len({h for h in hits if h}) >= 0.8 * len(damaged)
    assert any(damaged[h] == "shifted" for h in hits[:50] if h) and any(damaged[h] == "deleted" for h in hits[:50] if h)


# ---------------------------------------------------------------- the step, on a micro detector


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from test_detector import pretrain, tiny_train_config, write_toy_dataset

    root = tmp_path_factory.mktemp("review")
    data = write_toy_dataset(root / "toy", 6)
    pretrain(data, root / "pre", tiny_train_config(epochs=3))
    return data, root / "pre" / "teacher.pt"


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.rows, self.links = [], []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "tr" and "id" in attrs:
            self.rows.append({"id": attrs["id"], "img": []})
        if tag == "img" and self.rows:
            self.rows[-1]["img"].append(attrs["src"])
        for key in ("href", "src"):
            if key in attrs:
                self.links.append(attrs[key])


@pytest.mark.slow
def test_review_page_table_and_rerun(trained, tmp_path):
    import pyarrow.parquet as pq

    from ss3dctl.engine.shards import read_table, verify_folder

    data, model = trained
    out = tmp_path / "rev"
    summary = review(data, model, out, ReviewConfig(top=5, min_missing_score=0.1, min_score=0.1), device="cpu")
    table = read_table(out, "review")
    assert table.num_rows == summary["items"] and table.num_rows > 0
    assert table.column("rank").to_pylist() == list(range(1, table.num_rows + 1))
    scores = table.column("score").to_pylist()
    assert scores == sorted(scores, reverse=True)
    assert sum(summary["by_reason"].values()) == summary["items"]
    assert summary["ranking"] == "evidence" and summary["min_score"] == 0.1
    assert all(r["points"] is not None and r["twin_iou"] is not None for r in table.to_pylist())  # 'missing' ones included
    assert all(r["score"] <= r["rule_score"] + 1e-6 and r["score"] >= 0.1 * (0.5 if r["reason"] == "unsupported" else 1) for r in table.to_pylist())
    assert json.loads((out / "summary.json").read_text())["items"] == summary["items"]
    page = _Page()
    page.feed((out / "index.html").read_text())
    top = table.column("item_id").to_pylist()[:5]
    assert [r["id"] for r in page.rows] == top
    assert all(r["img"] == [f"items/{r['id']}.png"] for r in page.rows)
    assert page.links and all(not link.startswith(("http:", "https:", "//")) and (out / link).is_file() for link in page.links)
    assert sorted(p.name for p in (out / "items").iterdir()) == sorted(f"{i}.png" for i in top)
    assert not (out / "_candidates").exists() and b"ss3dctl.table" in pq.ParquetFile(out / "review" / "part-00000.parquet").schema_arrow.metadata
    verify_folder(out)  # manifest lists every file and agrees with it
    again = review(data, model, out, ReviewConfig(top=5, min_missing_score=0.1, min_score=0.1), device="cpu")
    assert again["shards_written"] == 0 and again["items"] == summary["items"]
    fewer = review(data, model, out, ReviewConfig(top=2, min_missing_score=0.1, min_score=0.1), device="cpu")
    assert fewer["shown"] == 2 and len(list((out / "items").iterdir())) == 2
    plain = review(data, model, out, ReviewConfig(top=2, min_missing_score=0.1, ranking="score"), device="cpu")  # other settings: recomputed
    rows = read_table(out, "review").to_pylist()
    assert plain["shards_written"] > 0 and plain["items"] >= summary["items"] and all(r["twin_iou"] is None for r in rows)
    assert all(r["score"] == r["rule_score"] and r["points"] is not None for r in rows)


@pytest.mark.slow
def test_review_of_a_bank(trained, tmp_path):
    from ss3dctl.engine.shards import read_table
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

    data, model = trained
    sparse = tmp_path / "sparse"
    sparsify(data, sparse, SparsifyConfig(per_scene=2))
    summary = review(sparse, model, tmp_path / "rev", ReviewConfig(top=3), bank=sparse, device="cpu")
    table = read_table(tmp_path / "rev", "review")
    bank_ids = set(read_table(sparse, "bank", columns=["instance_id"]).column("instance_id").to_pylist())
    assert summary["by_reason"]["missing"] == 0 and summary["labels_reviewed"] == len(bank_ids)
    assert set(table.column("label_ref").to_pylist()) <= bank_ids and table.num_rows == summary["items"]


# ---------------------------------------------------------------- bad input


def _cli(*args):
    return CliRunner().invoke(main, ["review", *map(str, args), "--quiet"])


def test_missing_or_unreadable_checkpoint(toy_data_dir, tmp_path):
    out = tmp_path / "rev"
    result = _cli(toy_data_dir, "--model", tmp_path / "none.pt", "--out", out)
    assert result.exit_code == 2 and "none.pt: no such checkpoint" in result.output and not out.exists()
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    result = _cli(toy_data_dir, "--model", junk, "--out", out)
    assert result.exit_code == 2 and "junk.pt" in result.output and len(result.output.strip().splitlines()) == 1 and not out.exists()


def test_unknown_ranking_or_min_score_out_of_range(toy_data_dir, tmp_path):
    out = tmp_path / "rev"
    for bad, name in ((["--ranking", "votes"], "--ranking"), (["--min-score", "1.5"], "--min-score")):
        result = _cli(toy_data_dir, "--model", tmp_path / "m.pt", "--out", out, *bad)
        assert result.exit_code == 2 and name in result.output and not out.exists()


def test_checkpoint_whose_weights_do_not_fit_its_config(toy_data_dir, tmp_path):
    from ss3dctl.detector.base import build_detector, save_checkpoint

    small = build_detector("pillars", size="small", point_bucket=4096)
    bad = tmp_path / "bad.pt"
    save_checkpoint(bad, "pillars", build_detector("pillars", size="micro", point_bucket=4096).config, small.module.state_dict())
    out = tmp_path / "rev"
    result = _cli(toy_data_dir, "--model", bad, "--out", out)
    assert result.exit_code == 2 and "bad.pt: weights do not fit" in result.output and not out.exists()


def test_checkpoint_for_other_data(toy_data_dir, tmp_path):
    from ss3dctl.detector.base import build_detector

    far = tmp_path / "far.pt"
    build_detector("pillars", size="micro", x_range=(100.0, 120.48), y_range=(-10.24, 10.24), point_bucket=4096).save(far)
    out = tmp_path / "rev"
    result = _cli(toy_data_dir, "--model", far, "--out", out)
    assert result.exit_code == 2 and "far.pt" in result.output and "range" in result.output and not out.exists()
    one_class = tmp_path / "cars.pt"
    build_detector("pillars", size="micro", classes=("Car",), point_bucket=4096).save(one_class)
    result = _cli(toy_data_dir, "--model", one_class, "--out", out)
    assert result.exit_code == 2 and "cars.pt" in result.output and "knows Car, not" in result.output and not out.exists()


def test_bank_of_other_scenes(toy_data_dir, tmp_path):
    from ss3dctl.detector.base import build_detector
    from ss3dctl.tables.bank import bank_to_table
    from ss3dctl.engine.tables_step import write_tables

    model = tmp_path / "m.pt"
    build_detector("pillars", size="micro", point_bucket=4096).save(model)
    bank = tmp_path / "bank"
    write_tables(bank, "sparsify", [{"bank": bank_to_table("x/0", "elsewhere", "Car", np.array([[10, 0, -1, *CAR, 0.0]]), "sparse_annotation",
                                                           0, 1.0, 1, 0, [np.zeros((1, 4), np.float32)])}])
    out = tmp_path / "rev"
    result = _cli(toy_data_dir, "--model", model, "--out", out, "--bank", bank)
    assert result.exit_code == 2 and str(bank) in result.output and "elsewhere" in result.output and not out.exists()
