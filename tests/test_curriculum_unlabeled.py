"""Pretraining on the labeled scenes only, the density curriculum
(settable T_down and d_min, floored d0, lambda_k never rising) and the uncapped no-NMS pass."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ss3dctl.mining.curriculum import DEFAULT_D_MIN, check_density_config, density_schedule, density_threshold, floor_d0
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.steps.sparsify import SparsifyConfig, sparsify
from tests.helpers import predictions_table, write_predictions

# ---------------------------------------------------------------- the density curriculum (item 5)


@pytest.mark.parametrize("d0, d_min", [(293.0, 10.0), (3.0, 10.0), (10.0, 10.0), (0.0, 5.0), (float("nan"), 5.0)])
@pytest.mark.parametrize("rounds", [2, 3, 10])
@pytest.mark.parametrize("fraction", [0.5, 0.8, 1.0])
def test_lambda_k_never_rises_and_stays_between_d_min_and_d0(d0, d_min, rounds, fraction):
    lam = [density_threshold(d0, d_min, t, rounds, fraction) for t in range(0, rounds + 3)]  # past T too
    assert all(b <= a + 1e-12 for a, b in zip(lam, lam[1:])), lam
    top = max(d0, d_min) if np.isfinite(d0) else d_min
    assert all(d_min - 1e-12 <= v <= top + 1e-12 for v in lam), lam
    assert lam[-1] == pytest.approx(d_min)


def test_d0_below_d_min_no_longer_climbs_after_t_down():
    # As written, max(d_min, d0 - (d0 - d_min) t / T_down) with d0 = 3 < d_min = 10 is 11.75 at t = 10, T = 10.
    assert density_threshold(3.0, 10.0, 10, 10) == 10.0
    assert density_threshold(3.0, 10.0, 2, 10) == 10.0


def test_t_down_is_the_settable_fraction_of_the_rounds():
    # T = 10, fraction 0.5: T_down = 5, so lambda_k reaches d_min at round 5 and not before.
    sched = density_schedule(110.0, 10.0, 10, 0.5)
    assert sched[3] == pytest.approx(110 - 100 * 4 / 5) and sched[3] > 10
    assert sched[4] == 10.0 and sched[9] == 10.0
    # the paper's 4/5: T_down = 8
    sched = density_schedule(110.0, 10.0, 10)
    assert sched[6] == pytest.approx(110 - 100 * 7 / 8) and sched[7] == 10.0
    # with T = 10 the first mining round (t = 2) is well above d_min: the DCF ablation row measures a filter
    assert sched[1] == pytest.approx(85.0)


def test_density_config_is_checked():
    check_density_config(DEFAULT_D_MIN, 0.8)
    with pytest.raises(ConfigError, match="Cyclist"):
        check_density_config((("Car", 10.0), ("Pedestrian", 5.0)), 0.8)
    with pytest.raises(ConfigError, match="Car"):
        check_density_config((("Car", -1.0), ("Pedestrian", 5.0), ("Cyclist", 5.0)), 0.8)
    for bad in (0.0, 1.5):
        with pytest.raises(ConfigError, match="down_fraction"):
            check_density_config(DEFAULT_D_MIN, bad)


def test_floor_d0():
    assert floor_d0(120.0, 50.0, 10.0) == (120.0, "detector")
    assert floor_d0(None, 50.0, 10.0) == (50.0, "annotated")
    assert floor_d0(None, None, 10.0) == (10.0, "d_min")
    assert floor_d0(4.0, 50.0, 10.0) == (10.0, "detector (floored at d_min)")
    assert floor_d0(None, 3.0, 10.0) == (10.0, "annotated (floored at d_min)")


def test_init_density_falls_back_to_the_annotated_boxes_then_d_min(tmp_path, toy_data_dir):
    from ss3dctl.tables.dataset import read_boxes
    from ss3dctl.steps.init_density import init_density

    sparse = tmp_path / "sparse"
    sparsify(toy_data_dir, sparse, SparsifyConfig(seed=0))
    gt = read_boxes(sparse, "gt_boxes")
    cars = np.nonzero(gt.label == "Car")[0]
    # A teacher that finds only cars.
    pred = write_predictions(tmp_path / "pred", [predictions_table(gt.scene_id[cars], gt.label[cars], gt.boxes[cars],
                                                                   np.full(len(cars), 0.9, np.float32), round_=1)])
    d_min = (("Car", 10.0), ("Pedestrian", 5.0), ("Cyclist", 1e6))
    out = init_density(sparse, pred, tmp_path / "d0.json", round_=1, d_min=d_min)
    annotated = read_boxes(sparse)
    ped = annotated.num_points[(annotated.label == "Pedestrian") & (annotated.num_points > 0)]
    assert out["d0_source"]["Car"] == "detector" and out["d0"]["Car"] > 10
    if len(ped):  # the teacher found no pedestrian: the annotated ones' mean density, not 0
        assert out["d0_source"]["Pedestrian"] == "annotated"
        assert out["d0"]["Pedestrian"] == pytest.approx(max(float(ped.mean()), 5.0))
    else:
        assert out["d0_source"]["Pedestrian"] == "d_min" and out["d0"]["Pedestrian"] == 5.0
    # Cyclist: annotated density far below a huge d_min -> floored there, never below it
    assert out["d0"]["Cyclist"] == 1e6
    assert json.loads((tmp_path / "d0.json").read_text())["d0"] == out["d0"]
    assert all(out["d0"][c] >= v for c, v in d_min)


def test_mine_uses_the_d_min_and_fraction_given(tmp_path, toy_data_dir):
    """--d-min-* and --down-fraction reach the thresholds mine writes (CLI path, so the options are wired)."""
    from click.testing import CliRunner

    from ss3dctl.cli import main

    sparse = tmp_path / "sparse"
    sparsify(toy_data_dir, sparse, SparsifyConfig(seed=0))
    (tmp_path / "d0.json").write_text(json.dumps({"d0": {"Car": 300.0, "Pedestrian": 2.0, "Cyclist": 40.0}}))
    from ss3dctl.tables.dataset import read_boxes

    gt = read_boxes(sparse, "gt_boxes")
    keep = np.array([l in ("Car", "Pedestrian", "Cyclist") for l in gt.label])
    plain = write_predictions(tmp_path / "plain", [predictions_table(gt.scene_id[keep], gt.label[keep], gt.boxes[keep],
                                                                     np.full(int(keep.sum()), 0.9, np.float32), round_=2)], round_=2)
    args = ["mine", str(sparse), "--bank", str(sparse), "--plain", str(plain), "--aug", str(plain), "--d0", str(tmp_path / "d0.json"),
            "--round", "2", "--rounds", "10", "--no-dcs", "--quiet"]
    r = CliRunner().invoke(main, args + ["--out", str(tmp_path / "m1"), "--d-min-car", "20", "--d-min-pedestrian", "7", "--down-fraction", "0.5"])
    assert r.exit_code == 0, r.output
    dcf = {c: v["dcf"] for c, v in json.loads((tmp_path / "m1" / "thresholds.json").read_text())["classes"].items()}
    assert dcf["Car"]["d_min"] == 20 and dcf["Car"]["lambda_k"] == pytest.approx(300 - 280 * 2 / 5)
    assert dcf["Pedestrian"]["lambda_k"] == 7  # d0 = 2 < d_min = 7: floored, never below d_min
    assert dcf["Cyclist"]["d_min"] == dict(DEFAULT_D_MIN)["Cyclist"]
    assert len(dcf["Car"]["schedule"]) == 10 and dcf["Car"]["schedule"][4:] == [20.0] * 6
    r = CliRunner().invoke(main, args + ["--out", str(tmp_path / "m2"), "--down-fraction", "1.5"])
    assert r.exit_code == 2


# ---------------------------------------------------------------- unlabeled scenes (item 1)


@pytest.fixture
def half_labeled(tmp_path, toy_data_dir):
    sparse = tmp_path / "half"
    sparsify(toy_data_dir, sparse, SparsifyConfig(seed=0, labeled_fraction=0.5))
    split = json.loads((sparse / "split.json").read_text())
    assert split["labeled"] and split["unlabeled"]
    return sparse, split


def test_pretraining_source_holds_no_unlabeled_scene(half_labeled):
    """The training data source pretrain builds yields every labeled scene and no unlabeled one, so
    an unlabeled scene's objects can never be a negative (background) target in pretraining."""
    from ss3dctl.detector.fit import SceneSource
    from ss3dctl.steps.pretrain import labeled_scenes

    sparse, split = half_labeled
    only = labeled_scenes(sparse)
    assert only == frozenset(split["labeled"])
    source = SceneSource([sparse], scene_ids=only)
    seen = [source.get(i)[1].scene_id for i in range(len(source))]
    assert sorted(seen) == sorted(split["labeled"])
    assert not set(seen) & set(split["unlabeled"])
    everything = SceneSource([sparse])  # without the split every scene would be trained on
    assert len(everything) == len(split["labeled"]) + len(split["unlabeled"])


def test_pretrain_trains_on_the_labeled_scenes_only(tmp_path, half_labeled):
    from ss3dctl.steps.pretrain import TrainConfig, pretrain

    sparse, split = half_labeled
    cfg = TrainConfig(epochs=1, batch_size=2, size="micro", gt_sampling={}, seed=0, device="cpu",
                      detector_options={"x_range": (0.0, 20.48), "y_range": (-10.24, 10.24), "point_bucket": 4096})
    summary = pretrain(sparse, tmp_path / "run", cfg)
    assert summary["scenes"] == len(split["labeled"]) and summary["labeled_only"] is True
    ident = json.loads((tmp_path / "run" / "train_config.json").read_text())
    assert ident["train_config"]["scenes_only"]["count"] == len(split["labeled"])


def test_a_fully_labeled_split_trains_on_every_scene(tmp_path, toy_data_dir):
    from ss3dctl.steps.pretrain import labeled_scenes

    sparse = tmp_path / "all"
    sparsify(toy_data_dir, sparse, SparsifyConfig(seed=0))
    assert labeled_scenes(sparse) is None
    assert labeled_scenes(toy_data_dir) is None  # a dataset without split.json: every scene


@pytest.mark.parametrize("content, match", [
    ("[1,", "not a sparsify split"),
    (json.dumps({"labeled": ["toy-0000"]}), "not a sparsify split"),
    (json.dumps({"labeled": ["nope"], "unlabeled": ["toy-0001"]}), "labeled scene 'nope' is not in"),
    (json.dumps({"labeled": [], "unlabeled": ["toy-0001"]}), "labels no scene"),
])
def test_a_bad_split_is_one_clear_error(tmp_path, half_labeled, content, match):
    import shutil

    from ss3dctl.steps.pretrain import labeled_scenes

    sparse, _ = half_labeled
    copy = tmp_path / "copy"
    shutil.copytree(sparse, copy)
    (copy / "split.json").write_text(content)
    with pytest.raises(InputError, match=match):
        labeled_scenes(copy)


# ---------------------------------------------------------------- the no-NMS pass is not capped (item 8)


def test_no_nms_pass_keeps_every_box_above_tau_low(tmp_path, toy_data_dir):
    """An untrained detector scores every heatmap cell ~0.1 (the CenterPoint prior): at tau_low = 0.01
    the no-NMS pass must return every (class, cell) above it, thousands per scene, where the old
    caps (500 boxes a scene, top-1000 cells) cut it."""
    import torch

    from ss3dctl.tables.dataset import iter_scenes
    from ss3dctl.detector.fit import TrainConfig
    from ss3dctl.steps.predict import PredictConfig, predict
    from ss3dctl.tables.predictions import load_predictions

    detector = TrainConfig(size="micro", detector_options={"x_range": (0.0, 20.48), "y_range": (-10.24, 10.24),
                                                              "point_bucket": 4096}).build_detector()
    model = detector.save(tmp_path / "model.pt")
    tau = 0.01
    out = tmp_path / "nonms"
    predict(toy_data_dir, model, out, PredictConfig(nms=False, score_thresh=tau, pass_id="nonms", round=1, batch_size=1), device="cpu")
    preds = load_predictions(out, frame="original", round_=1)
    detector.module.eval()
    counted = 0
    for scene in iter_scenes(toy_data_dir):
        clouds = [detector._crop(np.asarray(scene.points, np.float32), scene.scene_id)]
        feats, point_pillar, pillar_rows, _ = detector._point_tensors(clouds)
        with torch.no_grad():
            hm, _ = detector._net(feats, point_pillar, pillar_rows, 1)
        above = int((torch.sigmoid(hm.float()) > tau).sum())
        assert above > 1000  # more than either old cap
        assert len(preds[scene.scene_id]) == above
        counted += 1
    assert counted == 6
