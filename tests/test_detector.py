"""Detector: registry, checkpoints, training (pretrain / EMA train / resume), inference, augmentation."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest
import torch

from ss3dctl.tables.dataset import write_dataset
from ss3dctl.detector import base as detbase
from ss3dctl.detector.base import (
    BaseDetector,
    Sample,
    available_detectors,
    build_detector,
    get_detector,
    load_detector,
    register_detector,
)
from ss3dctl.detector.fit import TrainConfig, ema_update, gt_sample, pretrain, read_bank, train, training_labels
from ss3dctl.detector.infer import scene_augment
from ss3dctl.steps.predict import PredictConfig, predict
from ss3dctl.detector.center_targets import gaussian_radius
from ss3dctl.detector.pillars import PillarConfig
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.geometry.augment import AugmentConfig, GlobalAugment
from ss3dctl.tables.boxes import make_boxes
from ss3dctl.tables.scenes import Scene
from ss3dctl.tables.common import SCHEMA_VERSION
from ss3dctl.engine.shards import read_table
from ss3dctl.tables.common import boxes_from_table

# A tiny range keeps the canvas at 64 x 64 pillars.
TINY = {"x_range": (0.0, 20.48), "y_range": (-10.24, 10.24), "z_range": (-3.0, 1.0), "point_bucket": 4096}
TINY_CFG = PillarConfig(size="micro", **TINY)
CAR = (3.9, 1.6, 1.5)
PED = (0.8, 0.6, 1.7)


def _box_points(rng, box, n):
    local = rng.uniform(-0.5, 0.5, (n, 3)) * np.asarray(box[3:6])
    # Points on the surface facing the sensor plus some volume: good enough for a test.
    local[: n // 2, 0] = -box[3] / 2
    c, s = math.cos(box[6]), math.sin(box[6])
    x = local[:, 0] * c - local[:, 1] * s + box[0]
    y = local[:, 0] * s + local[:, 1] * c + box[1]
    z = local[:, 2] + box[2]
    return np.stack([x, y, z, rng.uniform(0.3, 0.9, n)], 1).astype(np.float32)


def make_scene(i: int):
    rng = np.random.default_rng([42, i])
    g = rng.uniform([0.5, -10, -1.73, 0.0], [20, 10, -1.70, 0.2], (3000, 4)).astype(np.float32)
    boxes, labels = [], []
    slots = [(5.0, -5.0), (5.0, 4.0), (12.0, -4.0), (13.0, 5.0), (9.0, 0.0)]
    order = rng.permutation(len(slots))
    for k, j in enumerate(order[:3]):
        label = "Car" if k < 2 else "Pedestrian"
        dims = CAR if label == "Car" else PED
        x, y = slots[j]
        x += rng.uniform(-1, 1)
        y += rng.uniform(-1, 1)
        boxes.append([x, y, -1.73 + dims[2] / 2, *dims, rng.uniform(-math.pi, math.pi)])
        labels.append(label)
    boxes = np.array(boxes)
    pts = [g] + [_box_points(rng, b, 250 if lbl == "Car" else 80) for b, lbl in zip(boxes, labels)]
    # One "Van" (not a class): a don't-care box.
    van = np.array([17.0, 0.0, -1.0, 5.0, 2.0, 2.0, 0.0])
    pts.append(_box_points(rng, van, 200))
    boxes = np.vstack([boxes, van])
    labels.append("Van")
    scene = Scene(scene_id=f"s{i:03d}", points=np.concatenate(pts))
    return scene, boxes, labels


def write_toy_dataset(out: Path, n: int, empty: int | None = None) -> Path:
    scenes, all_boxes, sids, labels = [], [], [], []
    for i in range(n):
        s, b, lab = make_scene(i)
        if empty == i:
            s.points = np.zeros((0, 4), np.float32)
        scenes.append(s)
        all_boxes.append(b)
        sids += [s.scene_id] * len(b)
        labels += lab
    boxes = make_boxes(sids, labels, np.vstack(all_boxes), num_points=100, difficulty=0)
    write_dataset(out, scenes, boxes, per_shard=3, step="test-data")
    return out


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return write_toy_dataset(tmp_path_factory.mktemp("det") / "toy", 6)


def tiny_train_config(**kw) -> TrainConfig:
    base = dict(epochs=2, batch_size=2, lr=3e-3, size="micro", detector_options=TINY, gt_sampling={}, seed=0)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def pretrained(toy, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("det") / "pre"
    pretrain(toy, run, tiny_train_config(epochs=3))
    return run


# ---------------------------------------------------------------- registry / protocol


def assert_same_weights(path_a, path_b, atol):
    a = torch.load(path_a, weights_only=True)["state_dict"]
    b = torch.load(path_b, weights_only=True)["state_dict"]
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=atol), k


def test_registry_roundtrip():
    @dataclass(frozen=True)
    class DummyConfig:
        width: int = 3

    @register_detector("dummy-test")
    class Dummy(BaseDetector):
        config_class = DummyConfig

        def __init__(self, config=DummyConfig()):
            super().__init__(config)
            self.module = torch.nn.Linear(config.width, 1)

    assert get_detector("dummy-test") is Dummy
    assert "dummy-test" in available_detectors() and "pillars" in available_detectors()
    det = build_detector("dummy-test", {"width": 5})
    assert det.module.in_features == 5 and det.name == "dummy-test"
    assert isinstance(det, detbase.Detector)
    with pytest.raises(ConfigError, match="unknown detector 'nope'"):
        get_detector("nope")
    with pytest.raises(ConfigError, match="unknown DummyConfig key"):
        build_detector("dummy-test", {"depth": 1})


def test_checkpoint_roundtrip_and_refusals(tmp_path):
    det = build_detector("pillars", TINY_CFG)
    path = det.save(tmp_path / "m.pt", {"note": "x"})
    back = load_detector(path)
    assert back.config == det.config and back.extra == {"note": "x"}
    for (k, a), b in zip(det.module.state_dict().items(), back.module.state_dict().values()):
        assert torch.equal(a, b), k
    assert back.model_id.startswith("m:")
    # Loading into a detector of another config is refused, naming the differing field.
    other = build_detector("pillars", PillarConfig(size="tiny", **TINY))
    with pytest.raises(InputError, match=r"m\.pt: checkpoint config differs .* size"):
        other.load(path)
    # Runtime fields (precision) may differ.
    build_detector("pillars", TINY_CFG, precision="fp32").load(path)
    fp32 = load_detector(path, precision="fp32")
    assert fp32.precision == "fp32"
    # Another schema version / another detector name / not a checkpoint.
    data = torch.load(path, weights_only=True)
    torch.save({**data, "schema_version": SCHEMA_VERSION + 1}, tmp_path / "v.pt")
    with pytest.raises(InputError, match=r"v\.pt: checkpoint has schema version"):
        load_detector(tmp_path / "v.pt")
    torch.save({**data, "detector": "other"}, tmp_path / "o.pt")
    with pytest.raises(InputError, match=r"o\.pt: checkpoint is of detector 'other'"):
        det.load(tmp_path / "o.pt")
    with pytest.raises(InputError, match="unknown detector"):
        load_detector(tmp_path / "o.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match=r"junk\.pt: not a readable checkpoint"):
        load_detector(tmp_path / "junk.pt")
    with pytest.raises(InputError, match="no such checkpoint"):
        load_detector(tmp_path / "missing.pt")


def test_config_validation():
    with pytest.raises(ConfigError):
        PillarConfig(size="huge")
    with pytest.raises(ConfigError):
        PillarConfig(precision="fp16")
    with pytest.raises(ConfigError):
        TrainConfig(gt_sampling={"Truck": 3})
    cfg = TrainConfig(gt_sampling={"Car": 4}, detector_options={"x_range": [0, 10]})
    assert cfg.gt_sampling == (("Car", 4),) and dict(cfg.detector_options)["x_range"] == (0, 10)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert PillarConfig().grid == (250, 220) and PillarConfig().out_grid == (125, 110)


# ---------------------------------------------------------------- the model


def test_shapes_padding_and_empty_scene():
    det = build_detector("pillars", TINY_CFG, precision="fp32")
    s, b, lab = make_scene(0)
    batch = det.make_batch([Sample(s.points, b, training_labels(lab))])
    assert batch.feats.shape[0] % 4096 == 0 and batch.feats.shape[0] >= batch.n_points
    assert batch.heatmap.shape == (1, 3, 32, 32)
    assert batch.mask.sum() == 3  # 2 cars + 1 pedestrian; the Van is not a target
    assert (batch.neg_weight == 0).any()  # ... but its footprint is not a negative either
    loss, parts = det.loss(batch)
    assert torch.isfinite(loss) and set(parts) >= {"hm", "reg"}
    with pytest.raises(InputError, match="empty scene"):
        det.detect([np.zeros((0, 4), np.float32)], scene_ids=["s9"])
    with pytest.raises(InputError, match="more than the limit"):
        build_detector("pillars", TINY_CFG, hard_max_points=10, max_points=5).detect([s.points], scene_ids=["s0"])
    assert gaussian_radius(6, 2.5, 0.1) > 0


def test_ema_update_math():
    torch.manual_seed(0)
    student, teacher = torch.nn.BatchNorm1d(3), torch.nn.BatchNorm1d(3)
    with torch.no_grad():
        student.weight.fill_(2.0)
        teacher.weight.fill_(1.0)
        student.running_mean.fill_(5.0)
    ema_update(teacher, student, 0.9)
    assert torch.allclose(teacher.weight, torch.full((3,), 0.9 * 1.0 + 0.1 * 2.0))
    assert torch.equal(teacher.running_mean, student.running_mean)  # buffers are copied
    ema_update(teacher, student, 0.0)
    assert torch.equal(teacher.weight, student.weight)


def test_gt_sampling_pastes_and_clears(toy, tmp_path):
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

    sparse = tmp_path / "sparse"
    sparsify(toy, sparse, SparsifyConfig(per_scene=1, seed=0))
    pool = read_bank(sparse)
    assert pool is not None and len(pool) > 0
    scene, boxes, labels = make_scene(0)
    lab = training_labels(labels)
    pts, b2, l2 = gt_sample(scene.points, boxes, lab, pool, [("Car", 6), ("Pedestrian", 3)], np.random.default_rng(0), 5, "s000")
    assert len(b2) > len(boxes) and len(l2) == len(b2)
    from ss3dctl.geometry import bev_iou

    new = b2[len(boxes):]
    assert (bev_iou(new, boxes) == 0).all()
    iou = bev_iou(new, new)
    assert (iou[~np.eye(len(new), dtype=bool)] == 0).all()


# ---------------------------------------------------------------- training


def test_pretrain_loss_falls_and_outputs(pretrained):
    log = [json.loads(line) for line in (pretrained / "train_log.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in log] == [1, 2, 3]
    assert log[0]["loss"] > log[-1]["loss"]
    assert {"loss", "lr", "seconds", "scenes_per_s"} <= set(log[0])
    s = load_detector(pretrained / "student.pt")
    t = load_detector(pretrained / "teacher.pt")
    for a, b in zip(s.module.state_dict().values(), t.module.state_dict().values()):
        assert torch.equal(a, b)  # after pretrain the teacher is the student
    assert (pretrained / "checkpoint-last.pt").exists()


def test_rerun_skip_resume_and_config_clash(toy, pretrained, tmp_path):
    again = pretrain(toy, pretrained, tiny_train_config(epochs=3))
    assert again["skipped"] is True
    with pytest.raises(InputError, match="another configuration"):
        pretrain(toy, pretrained, tiny_train_config(epochs=4))
    # Seeds make runs repeatable.
    one, two = tmp_path / "one", tmp_path / "two"
    pretrain(toy, one, tiny_train_config())
    pretrain(toy, two, tiny_train_config())
    assert_same_weights(one / "student.pt", two / "student.pt", atol=1e-5)


def test_resume_after_interruption(toy, tmp_path, monkeypatch):
    import ss3dctl.detector.fit as fit

    run = tmp_path / "r"
    cfg = tiny_train_config()
    real = fit._Samples.__getitem__

    def crash_in_epoch_2(self, k):
        if self.epoch == 1:
            raise KeyboardInterrupt
        return real(self, k)

    monkeypatch.setattr(fit._Samples, "__getitem__", crash_in_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        pretrain(toy, run, cfg)
    assert not (run / "student.pt").exists()
    assert torch.load(run / "checkpoint-last.pt", weights_only=True)["epoch"] == 1
    monkeypatch.setattr(fit._Samples, "__getitem__", real)
    summary = pretrain(toy, run, cfg)
    assert summary["resumed_from_epoch"] == 1
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in log] == [1, 2]
    ref = tmp_path / "ref"
    pretrain(toy, ref, cfg)
    assert_same_weights(ref / "student.pt", run / "student.pt", atol=1e-4)


def test_train_ema_teacher(toy, pretrained, tmp_path):
    run = tmp_path / "round1"
    summary = train([toy], run, pretrained, tiny_train_config(epochs=1, ema_alpha=0.5))
    assert summary["kind"] == "train"
    init = torch.load(pretrained / "student.pt", weights_only=True)["state_dict"]
    s = torch.load(run / "student.pt", weights_only=True)["state_dict"]
    t = torch.load(run / "teacher.pt", weights_only=True)["state_dict"]
    w = "pfn.0.weight"
    assert not torch.equal(s[w], init[w]) and not torch.equal(t[w], init[w]) and not torch.equal(t[w], s[w])


# ---------------------------------------------------------------- inference


def test_predict_table_nms_and_augment(toy, pretrained, tmp_path):
    model = pretrained / "teacher.pt"
    plain = tmp_path / "plain"
    s = predict(toy, model, plain, PredictConfig(score_thresh=0.05, batch_size=4))
    table = read_table(plain, "predictions")  # schema checked on read
    assert s["scenes"] == 6 and table.num_rows == s["detections"] and table.num_rows > 0
    assert set(table.column("frame").to_pylist()) == {"original"}
    assert table.column("augment").null_count == table.num_rows
    assert sorted(p.name for p in (plain / "predictions").glob("part-*.parquet")) == ["part-00000.parquet", "part-00001.parquet"]
    probs = np.array(table.column("class_probs").to_pylist())
    score = table.column("score").to_numpy()
    assert np.allclose(probs.max(1), score, atol=1e-6) or (probs.max(1) >= score - 1e-6).all()
    assert np.allclose(table.column("cls_loss").to_numpy(), -np.log(score), atol=1e-5)
    assert predict(toy, model, plain, PredictConfig(score_thresh=0.05, batch_size=4))["skipped"] is True
    # other settings: every shard is recomputed (results are keyed by inputs and settings)
    higher = predict(toy, model, tmp_path / "higher", PredictConfig(score_thresh=0.2))
    assert predict(toy, model, plain, PredictConfig(score_thresh=0.2))["shards_written"] == 2
    assert read_table(plain, "predictions").equals(read_table(tmp_path / "higher", "predictions")) and higher["scenes"] == 6

    nonms = tmp_path / "nonms"
    predict(toy, model, nonms, PredictConfig(score_thresh=0.05, nms=False, pass_id="nonms"))
    t2 = read_table(nonms, "predictions")
    for sid in set(table.column("scene_id").to_pylist()):
        a = pc.sum(pc.equal(table.column("scene_id"), sid)).as_py()
        b = pc.sum(pc.equal(t2.column("scene_id"), sid)).as_py()
        assert b >= a

    aug = tmp_path / "aug"
    predict(toy, model, aug, PredictConfig(score_thresh=0.05, augment_seed=7, pass_id="aug"))
    t3 = read_table(aug, "predictions")
    orig = t3.filter(pc.equal(t3.column("frame"), "original"))
    augd = t3.filter(pc.equal(t3.column("frame"), "augmented"))
    assert orig.num_rows == augd.num_rows > 0
    assert orig.column("scene_id").to_pylist() == augd.column("scene_id").to_pylist()
    ob, ab = boxes_from_table(orig), boxes_from_table(augd)
    for i, a_json in enumerate(augd.column("augment").to_pylist()):
        g = GlobalAugment.from_dict(json.loads(a_json))
        back = g.invert_boxes(ab[i : i + 1])
        assert np.allclose(back[:, :6], ob[i, :6], atol=1e-3)
        assert abs(math.remainder(back[0, 6] - ob[i, 6], 2 * math.pi)) < 1e-3


def test_augment_plumbing_on_gt_boxes():
    cfg = build_detector("pillars", TINY_CFG)
    scene, boxes, _ = make_scene(1)
    for sid in ("a", "b", "c", "d"):
        g = scene_augment(3, sid, AugmentConfig(), cfg.point_range)
        assert g == scene_augment(3, sid, AugmentConfig(), cfg.point_range)  # deterministic per scene
        assert not g.flip_y  # the forward-only range never flips x
        moved = g.apply_boxes(boxes)
        back = g.invert_boxes(moved)
        assert np.allclose(back[:, :6], boxes[:, :6], atol=1e-6)
        assert np.allclose(np.cos(back[:, 6] - boxes[:, 6]), 1.0)
        # Points inside a box stay inside the augmented box.
        from ss3dctl.geometry import points_in_boxes

        before = points_in_boxes(scene.points, boxes, margin=-0.05)  # well inside
        after = points_in_boxes(g.apply_points(scene.points), moved)
        deep = before >= 0
        assert deep.sum() > 100 and (after[deep] == before[deep]).all()


def test_predict_empty_scene_and_rollback(tmp_path, pretrained):
    ds = write_toy_dataset(tmp_path / "bad", 4, empty=3)
    out = tmp_path / "pred"
    with pytest.raises(InputError, match="s003.*empty"):
        predict(ds, pretrained / "teacher.pt", out, PredictConfig())
    assert not out.exists()  # nothing left behind
    with pytest.raises(InputError, match="empty"):
        pretrain(ds, tmp_path / "run", tiny_train_config(epochs=1))


# ---------------------------------------------------------------- speed paths that must not change results


def _reference_pillar_max(src, point_pillar, pillar_rows, rows):
    """Per-point loop: the canvas and the gradient rule (every point equal to its pillar's max)."""
    n_pillars = len(pillar_rows)
    canvas = torch.zeros(rows, src.shape[1], dtype=src.dtype)
    for i, p in enumerate(point_pillar.tolist()):
        if p < n_pillars:
            r = int(pillar_rows[p])
            canvas[r] = torch.maximum(canvas[r], src[i])
    return canvas


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_pillar_max_kernels_agree(dtype):
    from ss3dctl.detector.pillar_ops import _PillarMaxTorch, pillar_max

    gen = torch.Generator().manual_seed(0)
    n, c, n_pillars, rows = 300, 5, 40, 64
    point_pillar = torch.randint(0, n_pillars + 1, (n,), generator=gen)  # value n_pillars = padding
    pillar_rows = torch.randperm(rows, generator=gen)[:n_pillars].sort().values
    src = torch.relu(torch.randn(n, c, generator=gen)).to(dtype)
    src[5] = src[7]  # a tie in one pillar, whatever the draw
    point_pillar[5] = point_pillar[7] = 3
    grad = torch.randn(rows, c, generator=gen).to(dtype)
    outs = []
    for op in (pillar_max, _PillarMaxTorch.apply):
        x = src.clone().requires_grad_(True)
        canvas = op(x, point_pillar, pillar_rows, rows)
        canvas.backward(grad)
        outs.append((canvas.detach(), x.grad))
    ref = _reference_pillar_max(src, point_pillar, pillar_rows, rows)
    assert torch.equal(outs[0][0], ref) and torch.equal(outs[1][0], ref)
    assert torch.equal(outs[0][1], outs[1][1])
    pad = point_pillar == n_pillars
    assert (outs[0][1][pad] == 0).all() and (outs[0][1][~pad] != 0).any()
    # Both tied points receive their pillar's gradient where they hold the maximum.
    r = int(pillar_rows[3])
    at_max = src[5] == ref[r]
    assert torch.equal(outs[0][1][5][at_max], grad[r][at_max]) and torch.equal(outs[0][1][7], outs[0][1][5])


def test_prefetch_and_fp32_give_the_same_training(toy, tmp_path):
    # The background batch thread changes when batches are made, not what they are.
    inline, ahead = tmp_path / "inline", tmp_path / "ahead"
    pretrain(toy, inline, tiny_train_config(epochs=1, prefetch=0))
    pretrain(toy, ahead, tiny_train_config(epochs=1, prefetch=2))
    assert_same_weights(inline / "student.pt", ahead / "student.pt", atol=0)
    # Execution settings are not part of the run's identity: a rerun with others is the same run.
    assert pretrain(toy, ahead, tiny_train_config(epochs=1, prefetch=0, device="cpu"))["skipped"] is True
    fp32 = pretrain(toy, tmp_path / "fp32", tiny_train_config(epochs=1, precision="fp32"))
    assert fp32["precision"] == "fp32" and math.isfinite(fp32["final_loss"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_device_cuda_without_gpu_is_one_line(toy, tmp_path):
    from click.testing import CliRunner

    from ss3dctl.cli import main

    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["--quiet", "pretrain", str(toy), "--out", str(out), "--epochs", "1", "--device", "cuda"])
    assert result.exit_code == 2, result.output
    assert result.output.count("\n") == 1 and "no CUDA device" in result.output
    assert not out.exists()
    with pytest.raises(ConfigError, match="--device must be one of"):
        pretrain(toy, out, tiny_train_config(device="tpu"))


def _numpy_point_features(clouds, cfg: PillarConfig):
    """The numpy formulation pillar_features replaced (np.unique + bincount), as the oracle."""
    ny, nx = cfg.grid
    ps, per = cfg.pillar_size, ny * nx
    (x0, x1), (y0, y1), (z0, z1) = cfg.x_range, cfg.y_range, cfg.z_range
    pts = np.concatenate([c[:, :4] for c in clouds])
    idx = np.concatenate([b * per + np.clip(((c[:, 1] - y0) / ps).astype(np.int64), 0, ny - 1) * nx
                          + np.clip(((c[:, 0] - x0) / ps).astype(np.int64), 0, nx - 1) for b, c in enumerate(clouds)])
    uniq, inv, counts = np.unique(idx, return_inverse=True, return_counts=True)
    means = np.stack([np.bincount(inv, weights=pts[:, k], minlength=len(uniq)) for k in range(3)], 1) / counts[:, None]
    hx, hy, hz = 0.5 * (x1 - x0), 0.5 * (y1 - y0), 0.5 * (z1 - z0)
    feats = np.empty((len(pts), 9), np.float32)
    feats[:, 0] = (pts[:, 0] - (x0 + hx)) / hx
    feats[:, 1] = (pts[:, 1] - (y0 + hy)) / hy
    feats[:, 2] = (pts[:, 2] - (z0 + hz)) / hz
    feats[:, 3] = pts[:, 3]
    feats[:, 4:7] = (pts[:, :3] - means[inv]) / ps
    feats[:, 7] = (pts[:, 0] - (x0 + ((idx % per) % nx + 0.5) * ps)) / ps
    feats[:, 8] = (pts[:, 1] - (y0 + ((idx % per) // nx + 0.5) * ps)) / ps
    return feats, inv, uniq


def test_pillar_features_match_the_numpy_formulation():
    det = build_detector("pillars", TINY_CFG)
    clouds = [det._crop(make_scene(i)[0].points, "s") for i in range(3)]
    feats, point_pillar, pillar_rows, n = det._point_tensors(clouds)
    ref_feats, ref_inv, ref_rows = _numpy_point_features(clouds, TINY_CFG)
    assert n == len(ref_feats) and feats.shape[0] % TINY_CFG.point_bucket == 0
    assert np.array_equal(feats[:n].numpy(), ref_feats)  # bit for bit: training is unchanged
    assert np.array_equal(point_pillar[:n].numpy(), ref_inv) and np.array_equal(pillar_rows.numpy(), ref_rows)
    assert (point_pillar[n:] == len(pillar_rows)).all() and (feats[n:] == 0).all()
