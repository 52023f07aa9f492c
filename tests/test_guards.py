"""mine's guards (ss3dctl.mining.guards): the clutter prior from annotated instances and the weak-teacher decision."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from helpers import assert_mine_option_refused, predictions_table, write_predictions
from ss3dctl.run.layout import init_run
from ss3dctl.mining.guards import FEATURES, GuardConfig, clutter_reject, fit_priors, reproduction_loss, shard_guard_data, teacher_decision
from ss3dctl.tables.scenes import Scene

GROUND = -1.73  # the ground's z in the LiDAR frame


def _cloud_scene(objects, rng, scene_id="s"):
    """A scene: a ground grid plus each object's points, ``objects`` = [(kind, (x, y), height, radius)];
    a kind "person" is a body of ``radius`` whose visible half-shell reaches ``height`` from the ground,
    "column" a thin vertical cylinder (a pole)."""
    gx, gy = np.meshgrid(np.arange(0, 60, 0.4), np.arange(-20, 20, 0.4))
    parts = [np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, GROUND)], 1)]
    for _kind, (x, y), height, radius in objects:
        rng_ = float(np.hypot(x, y))
        n = int(np.clip(4000 * height * radius / rng_ ** 2 * 4, 8, 400))
        a = rng.uniform(-np.pi / 2, np.pi / 2, n) + np.arctan2(-y, -x)  # the side facing the sensor
        r = radius * rng.uniform(0.85, 1.0, n)
        parts.append(np.stack([x + r * np.cos(a), y + r * np.sin(a), GROUND + 0.02 + rng.uniform(0, height - 0.04, n)], 1))
    xyz = np.concatenate(parts)
    pts = np.concatenate([xyz, np.zeros((len(xyz), 1))], 1).astype(np.float32)
    return Scene(scene_id=scene_id, points=pts, sequence_id="q", sensor="t", source="test")


def _box(x, y, dims, bottom=GROUND, heading=0.0):
    return np.array([x, y, bottom + dims[2] / 2, dims[0], dims[1], dims[2], heading])


def _features(scene, boxes, config=GuardConfig()):
    from ss3dctl.geometry.boxes import points_to_box_frame
    from ss3dctl.geometry.inside import points_in_boxes

    owner = points_in_boxes(scene.points[:, :3], boxes)
    local = [points_to_box_frame(scene.points[owner == j], boxes[j]) for j in range(len(boxes))]
    return shard_guard_data([scene], [scene.scene_id] * len(boxes), list(boxes), local, {}, {}, config)["cand_features"]


@pytest.fixture
def person_prior():
    """Priors fitted from 24 annotated pedestrians (varied size, range) and 12 annotated cyclists."""
    rng = np.random.default_rng(3)
    feats, labels = [], []
    for i in range(24):
        h, r = rng.uniform(1.55, 1.9), rng.uniform(0.25, 0.33)
        x, y = rng.uniform(6, 35), rng.uniform(-12, 12)
        scene = _cloud_scene([("person", (x, y), h, r)], rng)
        feats.append(_features(scene, _box(x, y, (0.8, 0.65, h + 0.05))[None])[0])
        labels.append("Pedestrian")
    for i in range(12):  # a rider on a bicycle: points from the wheels up to the rider's head
        h = rng.uniform(1.6, 1.85)
        x, y = rng.uniform(6, 35), rng.uniform(-12, 12)
        scene = _cloud_scene([("person", (x, y), h, 0.3)], rng)
        feats.append(_features(scene, _box(x, y, (1.75, 0.65, h + 0.05))[None])[0])
        labels.append("Cyclist")
    return fit_priors(np.stack(feats), labels, GuardConfig()), rng


def test_prior_rejects_clutter_and_passes_true_like_candidates(person_prior):
    priors, rng = person_prior
    config = GuardConfig()
    assert priors["Pedestrian"]["instances"] == 24 and priors["Cyclist"]["instances"] == 12
    objects = [("person", (14.0, 3.0), 1.72, 0.3),  # a true pedestrian
               ("column", (16.0, -4.0), 2.2, 0.06),  # a pole, boxed as a Pedestrian
               ("person", (20.0, 6.0), 1.0, 0.3),  # a parked bicycle (no rider), boxed as a Cyclist
               ("person", (24.0, -2.0), 1.75, 0.3)]  # a true cyclist
    scene = _cloud_scene(objects, rng)
    boxes = np.stack([_box(14.0, 3.0, (0.8, 0.65, 1.75)), _box(16.0, -4.0, (0.8, 0.65, 1.75)),
                      _box(20.0, 6.0, (1.75, 0.65, 1.72)), _box(24.0, -2.0, (1.75, 0.65, 1.78)),
                      _box(30.0, 8.0, (0.8, 0.65, 1.75), bottom=GROUND + 1.2)])  # a Pedestrian box floating 1.2 m up
    labels = ["Pedestrian", "Pedestrian", "Cyclist", "Cyclist", "Pedestrian"]
    feats = _features(scene, boxes, config)
    reject, reasons = clutter_reject(feats, labels, priors, config)
    assert reject.tolist() == [False, True, True, False, True], reasons
    k = FEATURES.index("bev_spread")  # the pole: a thin column in a person-sized box, on its spread alone
    ped = priors["Pedestrian"]
    assert abs(feats[1, k] - ped["median"]["bev_spread"]) / ped["scale"]["bev_spread"] > config.clutter_z
    assert abs(feats[0, k] - ped["median"]["bev_spread"]) / ped["scale"]["bev_spread"] < config.clutter_z
    assert reasons[2] == "points_top"  # no rider: the points stop at the bicycle's height
    assert reasons[4] == "ground_gap"
    # a pole-shaped box (tall, thin) labelled Pedestrian is rejected on its size alone
    tall = np.stack([_box(16.0, -4.0, (0.2, 0.2, 2.6))])
    assert clutter_reject(_features(scene, tall, config), ["Pedestrian"], priors, config)[0].tolist() == [True]
    # the switch turns the guard off
    off = GuardConfig(use_clutter_guard=False)
    assert not clutter_reject(feats, labels, priors, off)[0].any()


def test_prior_spread_has_a_floor_and_needs_enough_instances():
    config = GuardConfig()
    same = np.tile(np.log([0.8, 0.6, 1.75, 1.0, 1.0, 1.0, 1.0, 1.0]), (10, 1))  # identical annotated instances: MAD 0
    same[:, 3:] = [0.0, 0.05, 0.95, 0.15, 6.0]
    priors = fit_priors(same, ["Pedestrian"] * 10, config)
    assert priors["Pedestrian"]["scale"]["log_height"] == pytest.approx(dict(config.floors)["log_height"])
    near = same[:1].copy()
    near[0, 2] += 0.1  # 10 % taller: within the floor's z of 4
    far = same[:1].copy()
    far[0, 2] += 0.5
    assert clutter_reject(np.r_[near, far], ["Pedestrian"] * 2, priors, config)[0].tolist() == [False, True]
    # a feature the candidate lacks (NaN: too few points) is not scored
    blind = far.copy()
    blind[0, 2] = np.nan
    assert not clutter_reject(blind, ["Pedestrian"], priors, config)[0].any()
    # too few annotated instances: the class is not guarded
    few = fit_priors(same[:3], ["Pedestrian"] * 3, config)
    assert not clutter_reject(far, ["Pedestrian"], few, config)[0].any()
    # another class's prior does not judge a Pedestrian
    assert not clutter_reject(far, ["Pedestrian"], fit_priors(same, ["Car"] * 10, config), config)[0].any()


def test_point_features_are_scored_on_the_clutter_side_only():
    config = GuardConfig()
    base = np.array([np.log(0.8), np.log(0.6), np.log(1.75), 0.0, 0.05, 0.93, 0.17, 9.0])
    rng = np.random.default_rng(5)
    prior = fit_priors(base + rng.normal(0, 0.01, (20, len(FEATURES))), ["Pedestrian"] * 20, config)
    col = {n: k for k, n in enumerate(FEATURES)}

    def with_(**values):
        f = base.copy()
        for name, v in values.items():
            f[col[name]] = v
        return f

    cands = np.stack([with_(bev_spread=0.03), with_(bev_spread=0.40),  # thinner: a pole; wider: not clutter-like
                      with_(points_top=0.55), with_(points_bottom=0.6),  # shorter: a bin; occluded legs: a person
                      with_(ground_gap=-0.8), with_(ground_gap=0.8)])  # sunk or floating: both suspicious
    reject, reasons = clutter_reject(cands, ["Pedestrian"] * len(cands), prior, config)
    assert reject.tolist() == [True, False, True, False, True, True], reasons
    both = GuardConfig(sides=tuple((n, 0) for n in FEATURES))  # every feature scored on both sides
    assert clutter_reject(cands, ["Pedestrian"] * len(cands), prior, both)[0].tolist() == [True, True, True, True, True, True]


def test_features_measure_ground_and_point_spread():
    rng = np.random.default_rng(0)
    scene = _cloud_scene([("person", (10.0, 0.0), 1.7, 0.3)], rng)
    f = _features(scene, np.stack([_box(10.0, 0.0, (0.8, 0.65, 1.75)), _box(10.0, 0.0, (0.8, 0.65, 1.75), bottom=GROUND + 0.5)]))
    col = {n: k for k, n in enumerate(FEATURES)}
    assert f[0, col["ground_gap"]] == pytest.approx(0.0, abs=0.02)
    assert f[1, col["ground_gap"]] == pytest.approx(0.5, abs=0.02)
    assert f[0, col["points_bottom"]] < 0.05 and f[0, col["points_top"]] > 0.9
    assert f[0, col["log_length"]] == pytest.approx(np.log(0.8))
    empty = _features(scene, _box(40.0, 10.0, (0.8, 0.65, 1.75))[None])
    assert np.isnan(empty[0, col["points_top"]]) and np.isfinite(empty[0, col["ground_gap"]])


def test_reproduction_loss_matches_same_class_boxes_only():
    class P:
        def __init__(self, boxes, labels, losses):
            self.boxes, self.labels, self.cls_loss = np.asarray(boxes), np.asarray(labels, dtype=object), np.asarray(losses)

        def __len__(self):
            return len(self.boxes)

    ann = np.stack([_box(10, 0, (0.8, 0.6, 1.75)), _box(20, 0, (3.9, 1.6, 1.5)), _box(30, 5, (1.7, 0.6, 1.7))])
    pred = P([ann[0], ann[0] + [0.05, 0, 0, 0, 0, 0, 0], ann[1], ann[2] + [3, 0, 0, 0, 0, 0, 0]],
             ["Pedestrian", "Pedestrian", "Pedestrian", "Cyclist"], [0.4, 0.2, 0.1, 0.05])
    loss = reproduction_loss(ann, ["Pedestrian", "Car", "Cyclist"], pred, 0.5)
    assert loss[0] == pytest.approx(0.2)  # the best of the two matching pedestrians
    assert np.isinf(loss[1])  # only another class's box sits on the car
    assert np.isinf(loss[2])  # the cyclist prediction is 3 m off
    assert np.isinf(reproduction_loss(ann, ["Pedestrian"] * 3, None, 0.5)).all()


def test_teacher_decision_both_ways_and_switch():
    config = GuardConfig(min_teacher_recall=(("Car", 0.5), ("Pedestrian", 0.5), ("Cyclist", 0.5)))
    labels = ["Car"] * 10 + ["Pedestrian"] * 10 + ["Cyclist"] * 3
    losses = np.r_[np.full(8, 0.1), np.full(2, 2.0), np.full(2, 0.1), np.full(8, np.inf), np.full(3, 2.0)]
    lam = {"Car": 0.5, "Pedestrian": 0.5, "Cyclist": 0.5}
    d = teacher_decision(labels, losses, lam, config)
    assert d["Car"]["mine"] and d["Car"]["recall"] == pytest.approx(0.8)
    assert not d["Pedestrian"]["mine"] and d["Pedestrian"]["recall"] == pytest.approx(0.2) and "2/10" in d["Pedestrian"]["reason"]
    assert d["Cyclist"]["mine"] and "too few" in d["Cyclist"]["reason"]  # 3 annotated: not judged
    # the threshold is the round's: a looser lambda_u counts the 2.0-loss boxes as reproduced
    assert teacher_decision(labels, losses, {**lam, "Pedestrian": 3.0}, config)["Pedestrian"]["recall"] == pytest.approx(0.2)
    assert teacher_decision(labels, losses, {**lam, "Car": 3.0}, config)["Car"]["recall"] == pytest.approx(1.0)
    off = teacher_decision(labels, losses, lam, GuardConfig(use_teacher_guard=False))
    assert all(off[c]["mine"] for c in off) and off["Pedestrian"]["recall"] == pytest.approx(0.2)


def test_teacher_decision_at_a_fixed_score_ignores_the_rounds_threshold():
    labels = ["Car"] * 10 + ["Pedestrian"] * 10
    losses = np.r_[np.full(8, 0.1), np.full(2, 2.0), np.full(2, 0.1), np.full(8, np.inf)]
    tight = {"Car": 0.05, "Pedestrian": 0.05, "Cyclist": 0.05}  # a lambda_u that no box's loss is below
    assert teacher_decision(labels, losses, tight, GuardConfig())["Car"]["recall"] == 0.0
    fixed = teacher_decision(labels, losses, tight, GuardConfig(teacher_score=0.5))  # loss < ln 2
    assert fixed["Car"]["recall"] == pytest.approx(0.8) and fixed["Car"]["mine"]
    assert fixed["Car"]["loss_threshold"] == pytest.approx(np.log(2.0))
    assert not fixed["Pedestrian"]["mine"] and fixed["Pedestrian"]["recall"] == pytest.approx(0.2)
    low = teacher_decision(labels, losses, tight, GuardConfig(teacher_score=0.1))  # loss < ln 10 = 2.30: the 2.0s count
    assert low["Car"]["recall"] == pytest.approx(1.0)


# ---------------------------------------------------------------- through mine and its CLI


@pytest.fixture
def dense_sparse(tmp_path):
    """A toy dataset of 12 scenes sparsified to 3 boxes a scene: enough annotated boxes per class."""
    from conftest import toy_dataset
    from ss3dctl.tables.dataset import write_dataset
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

    scenes, boxes = toy_dataset(n_scenes=14, seed=2)
    write_dataset(tmp_path / "toy", scenes, boxes, per_shard=5)
    sparsify(tmp_path / "toy", tmp_path / "sparse", SparsifyConfig(per_scene=3, seed=0))
    return tmp_path / "sparse"


def _teacher(sparse, tmp_path, annotated_score, extra=()):
    """Plain predictions of round 2: every class truth box (the annotated ones at ``annotated_score``,
    the rest at 0.95), plus ``extra`` [(scene, label, box)] at 0.95; and d0."""
    from ss3dctl.tables.dataset import read_boxes
    from ss3dctl.steps.mine import init_density

    gt = read_boxes(sparse, "gt_boxes")
    ann = read_boxes(sparse, "boxes")
    rows = np.nonzero(np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"]))[0]
    annotated = {(s, tuple(np.round(b[:2], 3))) for s, b in zip(ann.scene_id, ann.boxes)}
    scores = np.array([annotated_score if (gt.scene_id[r], tuple(np.round(gt.boxes[r, :2], 3))) in annotated else 0.95 for r in rows])
    sids, labels, boxes = list(gt.scene_id[rows]), list(gt.label[rows]), list(gt.boxes[rows])
    for s, lbl, b in extra:
        sids.append(s), labels.append(lbl), boxes.append(b)
    scores = np.r_[scores, np.full(len(extra), 0.95)].astype(np.float32)
    plain = write_predictions(tmp_path / "plain", [predictions_table(sids, labels, np.stack(boxes), scores, round_=2)], round_=2)
    pred1 = write_predictions(tmp_path / "pred1", [predictions_table(sids, labels, np.stack(boxes), scores, round_=1)], round_=1)
    init_density(sparse, pred1, tmp_path / "d0.json", round_=1)
    return plain, int((scores[: len(rows)] == annotated_score).sum())


def test_mine_weak_teacher_mines_nothing_and_says_why(tmp_path, dense_sparse):
    from ss3dctl.tables.bank import read_bank_table
    from ss3dctl.steps.mine import MineConfig, mine

    plain, n_ann = _teacher(dense_sparse, tmp_path, annotated_score=0.3)  # it misses what it was trained on
    assert n_ann >= 15
    config = MineConfig(round=2, total_rounds=10, use_dcs=False, use_dcf=False)
    weak = mine(dense_sparse, dense_sparse, plain, plain, tmp_path / "d0.json", tmp_path / "weak", config)
    thresholds = json.loads((tmp_path / "weak" / "thresholds.json").read_text())
    judged = [c for c, e in thresholds["classes"].items() if e["teacher_guard"]["annotated"] >= 5]
    assert judged
    for c in judged:
        entry = thresholds["classes"][c]["teacher_guard"]
        assert entry["recall"] == 0.0 and entry["mine"] is False and "0/" in entry["reason"]
        assert weak["selected"][c] == 0 and weak["guards"]["teacher"][c]["mine"] is False
        assert weak["guards"]["teacher"][c]["withheld"] > 0
    # mine's bank resolved (its base chain followed): the sparse bank plus what the unjudged classes mined
    assert read_bank_table(tmp_path / "weak").num_rows == read_bank_table(dense_sparse).num_rows + sum(
        weak["selected"][c] for c in weak["selected"] if c not in judged)
    summary = json.loads((tmp_path / "weak" / "summary.json").read_text())
    assert summary["guards"]["teacher"] == weak["guards"]["teacher"]
    # switched off, the same teacher mines
    from dataclasses import replace

    free = mine(dense_sparse, dense_sparse, plain, plain, tmp_path / "d0.json", tmp_path / "free",
                replace(config, guards=GuardConfig(use_teacher_guard=False)))
    assert all(free["selected"][c] > 0 for c in judged)
    # a good teacher (scores the annotated boxes 0.95) passes the guard
    plain_ok, _ = _teacher(dense_sparse, tmp_path / "ok", annotated_score=0.95)
    ok = mine(dense_sparse, dense_sparse, plain_ok, plain_ok, tmp_path / "ok" / "d0.json", tmp_path / "okm", config)
    assert all(ok["guards"]["teacher"][c]["mine"] for c in judged) and ok["selected_total"] == free["selected_total"]
    # at a fixed score below the annotated boxes' 0.3 (the CLI's --teacher-guard-score), the weak teacher's recall is 1: it mines
    from ss3dctl.cli import main

    result = CliRunner().invoke(main, ["mine", str(dense_sparse), "--bank", str(dense_sparse), "--plain", str(plain), "--aug", str(plain),
                                       "--d0", str(tmp_path / "d0.json"), "--out", str(tmp_path / "fixed"), "--round", "2", "--rounds", "10",
                                       "--no-dcs", "--no-dcf", "--quiet", "--teacher-guard-score", "0.25"])
    assert result.exit_code == 0, result.output
    fixed = json.loads((tmp_path / "fixed" / "summary.json").read_text())
    assert all(fixed["guards"]["teacher"][c]["mine"] and fixed["guards"]["teacher"][c]["recall"] == 1.0 for c in judged)
    assert fixed["selected_total"] == free["selected_total"]


def test_mine_cli_clutter_guard_rejects_a_pole_box_and_switches_off(tmp_path, dense_sparse):
    from ss3dctl.cli import main
    from ss3dctl.tables.dataset import iter_scenes

    scene = next(iter_scenes(dense_sparse))
    pole = _box(60.0, -30.0, (0.2, 0.2, 2.8))  # a tall thin "Pedestrian" far from every object
    plain, _ = _teacher(dense_sparse, tmp_path, annotated_score=0.95, extra=[(scene.scene_id, "Pedestrian", pole)])
    args = ["mine", str(dense_sparse), "--bank", str(dense_sparse), "--plain", str(plain), "--aug", str(plain), "--d0", str(tmp_path / "d0.json"),
            "--round", "2", "--rounds", "10", "--no-dcs", "--no-dcf", "--quiet"]
    on = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "on")])
    assert on.exit_code == 0, on.output
    assert "clutter guard rejected" in on.output
    s_on = json.loads((tmp_path / "on" / "summary.json").read_text())
    assert sum(s_on["guards"]["clutter_rejected"]["Pedestrian"].values()) >= 1
    off = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "off"), "--no-clutter-guard", "--no-teacher-guard"])
    assert off.exit_code == 0, off.output
    s_off = json.loads((tmp_path / "off" / "summary.json").read_text())
    assert s_off["guards"]["clutter_rejected_total"] == 0
    assert s_off["selected"]["Pedestrian"] == s_on["selected"]["Pedestrian"] + sum(s_on["guards"]["clutter_rejected"]["Pedestrian"].values())
    cfg = json.loads((tmp_path / "off" / "thresholds.json").read_text())["guards"]["config"]
    assert cfg["use_clutter_guard"] is False and cfg["use_teacher_guard"] is False
    # the pole box is in the bank only without the guard
    from ss3dctl.tables.bank import read_bank_table

    def has_pole(folder):
        t = read_bank_table(folder, columns=["x", "y"]).to_pylist()
        return any(abs(r["x"] - 60.0) < 1e-3 and abs(r["y"] + 30.0) < 1e-3 for r in t)

    assert has_pole(tmp_path / "off") and not has_pole(tmp_path / "on")


def test_mine_cli_guard_defaults_come_from_the_config():
    from ss3dctl.cli import main

    params = {p.name: p for p in main.commands["mine"].params}
    default = GuardConfig()
    assert params["clutter_z"].default() == default.clutter_z
    for c, v in default.min_teacher_recall:
        assert params[f"min_teacher_recall_{c.lower()}"].default() == v
    assert params["no_clutter_guard"].is_flag and params["no_teacher_guard"].is_flag  # off only when asked
    assert default.use_clutter_guard and default.use_teacher_guard


def test_report_shows_the_guards_of_a_round():
    from ss3dctl.run.report import format_guards

    guards = {"clutter_rejected": {"Car": {}, "Pedestrian": {"bev_spread": 3, "points_top": 2}, "Cyclist": {"points_top": 7}},
              "teacher": {"Car": {"mine": True, "recall": 0.9, "withheld": 0}, "Pedestrian": {"mine": False, "recall": 0.2, "withheld": 11},
                          "Cyclist": {"mine": True, "recall": None, "withheld": 0}}}
    lines = format_guards({"rounds": [{"round": 1}, {"round": 2, "guards": guards}]})
    assert len(lines) == 3 and lines[2].startswith("    2 |")
    assert "Car 0 | 90% -> yes" in lines[2] and "Ped 5 | 20% -> NO (11)" in lines[2] and "Cyc 7 | - -> yes" in lines[2]
    assert format_guards({"rounds": [{"round": 1}]}) == []


@pytest.mark.parametrize("score", ["0", "1.5"])
def test_mine_cli_refuses_a_teacher_guard_score_outside_0_1_and_writes_nothing(tmp_path, score):
    assert_mine_option_refused(tmp_path, "--teacher-guard-score", score)


def test_bench_guards_replays_a_round_with_the_settings_its_mine_recorded(tmp_path, dense_sparse):
    """mine's summary.json records its config; bench_guards' replay reads it back (the step stamp holds
    only the step and round, so before this the replay of a real run raised a TypeError)."""
    from bench.bench_guards import mine_config
    from ss3dctl.steps.mine import MineConfig, mine

    plain, _ = _teacher(dense_sparse, tmp_path, annotated_score=0.95)
    config = MineConfig(round=2, total_rounds=7, use_dcs=False, down_fraction=0.5, d_min=(("Car", 12.0), ("Pedestrian", 4.0), ("Cyclist", 6.0)),
                        guards=GuardConfig(clutter_z=3.0, teacher_score=0.25, min_teacher_recall=(("Car", 0.4), ("Pedestrian", 0.6), ("Cyclist", 0.5))))
    run = tmp_path / "run"
    mine(dense_sparse, dense_sparse, plain, plain, tmp_path / "d0.json", run / "round-02" / "mined", config)
    assert mine_config(run, 2) == config
    # a round whose mine has not run: the defaults for the run's T (no teacher checkpoint: no teacher id)
    (run / "run.json").write_text(json.dumps({"rounds": 7}))
    assert mine_config(run, 3) == MineConfig(round=3, total_rounds=7)


def test_bench_guards_measure_scores_each_variant_of_a_round(tmp_path, dense_sparse):
    import shutil

    from bench.bench_guards import measure
    from ss3dctl.configs import config_to_dict
    from ss3dctl.steps.mine import MineConfig

    run = tmp_path / "run"
    pred = run / "round-02" / "pred"
    plain, _ = _teacher(dense_sparse, pred, annotated_score=0.3)  # a weak teacher: the guard at lambda_u withholds
    shutil.copytree(plain, pred / "aug")
    (run / "round-00").mkdir(parents=True)
    shutil.copy(pred / "d0.json", run / "round-00" / "d0.json")
    init_run(run, dense_sparse, rounds=10)
    # the settings the replay takes from the round's summary.json (the aug pass is the plain one: no DCS)
    (run / "round-02" / "mined").mkdir()
    (run / "round-02" / "mined" / "summary.json").write_text(json.dumps(
        {"config": config_to_dict(MineConfig(round=2, total_rounds=10, use_dcs=False, use_dcf=False))}))
    result = measure(run, 2, variants=("guards on", "no teacher guard"))
    on, off = result["guards on"], result["no teacher guard"]
    for r in (on, off):  # what the round added, scored against the truth, sums to what it selected
        assert all(sum(r["mined"][c].values()) == r["selected"][c] for c in r["selected"])
        assert "unlabeled" not in r  # every scene of this split is labeled
    withheld = [c for c, t in on["guards"]["teacher"].items() if not t["mine"]]
    assert withheld and all(on["selected"][c] == 0 for c in withheld) and sum(off["selected"][c] for c in withheld) > 0
    assert (run / "bench-guards" / "z4" / "round-02" / "no-teacher-guard" / "summary.json").exists()


def test_bank_accuracy_by_value_counts_the_rounds_instances_at_each_cut(tmp_path, dense_sparse):
    from bench.bank_breakdown import accuracy_by_value
    from ss3dctl.tables.dataset import iter_scenes
    from ss3dctl.steps.mine import MineConfig, mine

    scene = next(iter_scenes(dense_sparse))
    pole = _box(60.0, -30.0, (0.2, 0.2, 2.8))  # a "Pedestrian" on no object: background
    plain, _ = _teacher(dense_sparse, tmp_path, annotated_score=0.95, extra=[(scene.scene_id, "Pedestrian", pole)])
    config = MineConfig(round=2, total_rounds=10, use_dcs=False, use_dcf=False,
                        guards=GuardConfig(use_clutter_guard=False, use_teacher_guard=False))
    summary = mine(dense_sparse, dense_sparse, plain, plain, tmp_path / "d0.json", tmp_path / "mined", config)
    by = accuracy_by_value(tmp_path / "mined", dense_sparse, 2)
    n_ped, n_car = summary["selected"]["Pedestrian"], summary["selected"]["Car"]
    assert n_ped >= 2 and n_car >= 1
    cut, kept, share = by["Pedestrian"]["score"][0]  # score >= 0.5 keeps all (0.95 each): every truth box and the pole
    assert (cut, kept) == (0.5, n_ped) and share == pytest.approx((n_ped - 1) / n_ped)
    assert all(share == 1.0 and kept == n_car for _, kept, share in by["Car"]["score"])  # the teacher's cars are the truth
    assert accuracy_by_value(tmp_path / "mined", dense_sparse, 3)["Car"]["score"][0] == (0.5, 0, None)  # nothing gained in round 3
