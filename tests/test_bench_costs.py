"""bench/train_cost.py (a training step's FLOPs, the machine's peak, the step by layer type) and
bench/project.py (a whole run's time from per-scene costs)."""

from __future__ import annotations

import json

import pytest

from bench.project import GpuHost, Measured, RunShape, format_projection, measured_from_bench, project
from bench.train_cost import achieved, breakdown, gemm_peak, memory_bandwidth, occupancy, real_batch, run_cost, step_flops
from ss3dctl.detector.fit import pretrain
from tests.test_detector import TINY, tiny_train_config, write_toy_dataset


def test_projection_arithmetic():
    m = Measured(train_flops=10e9, train_scenes_per_s=2.0, data_s=0.01, step_s={"predict": 0.2, "mine": 0.1}, val_predict_s=0.2,
                 forward_flops=4e9, host_cores=2)
    shape = RunShape(scenes=100, val_scenes=50, rounds=2, pretrain_epochs=3, train_epochs=2, variants=2, batch=4)
    p = project(m, shape, GpuHost(flops=1e12, step_overhead_s=0.004, cores=16, data_workers=1))
    # CPU: the measured rates. 300 + 2 x 400 scene-steps at 2/s, curation 0.3 s x 100 + 0.2 s x 50 a round.
    assert p["cpu"] == pytest.approx({"pretrain": 150.0, "train per round": 200.0, "curation per round": 40.0, "round": 240.0, "total": 630.0})
    # GPU: 10 ms arithmetic + 1 ms of the step's overhead a scene (the data pipeline's 10 ms is not the bound);
    # predict's CPU part is what its forward at the CPU's achieved 20 GFLOP/s leaves (nothing), mine over 8x the cores.
    assert p["gpu_train_bound"] == "GPU arithmetic"
    assert p["gpu"]["pretrain"] == pytest.approx(300 * 0.011)
    assert p["gpu"]["curation per round"] == pytest.approx((0.004 + 0.1 / 8) * 100 + 0.004 * 50)
    assert p["gpu"]["total"] == pytest.approx(3.3 + 2 * (4.4 + 1.85))
    slow_data = project(m, shape, GpuHost(flops=1e13, step_overhead_s=0.0, cores=16, data_workers=1))
    assert slow_data["gpu_train_bound"] == "data pipeline (CPU)" and slow_data["gpu"]["pretrain"] == pytest.approx(300 * 0.01)
    assert any("total" in line for line in format_projection(p, m))


def test_flops_peak_and_breakdown_on_a_real_batch(tmp_path):
    toy = write_toy_dataset(tmp_path / "toy", 4)
    config = tiny_train_config(epochs=1)
    detector = config.build_detector()
    batch = real_batch(toy, detector, config)
    flops = step_flops(detector, batch)
    # The backward of a convolution is two of its forwards (input and weight gradients), less the first layer's input gradient.
    assert 0 < flops["forward"] < flops["backward"] <= 2 * flops["forward"] and flops["total_per_scene"] == flops["total"] / batch.batch_size
    sparse = config.__class__(**{**config.__dict__, "detector_options": {**TINY, "kernels": ("sparse-first-conv",)}})
    fewer = step_flops(sparse.build_detector(), batch)
    assert fewer["total"] < flops["total"]  # the first convolution only where the pillars are
    assert 0 < occupancy(detector, batch) < 1
    assert gemm_peak(n=128, repeats=2)["flops_per_s"] > 0 and memory_bandwidth(mib=4, repeats=2)["bytes_per_s"] > 0
    result = breakdown(detector, batch)
    groups = result["groups"]
    assert {"conv", "batchnorm", "relu", "pillar scatter"} <= set(groups)
    assert sum(g["seconds"] for g in groups.values()) == pytest.approx(result["step_seconds"], rel=1e-6)
    assert groups["conv"]["flops"] == pytest.approx(flops["total"] - groups["linear (point MLP)"]["flops"], rel=1e-9)
    assert achieved(1e9, 2.0, 4e9) == {"flops_per_s": 2e9, "share_of_peak": 0.5}


def test_run_cost_of_a_training_run_and_its_projection(tmp_path):
    toy = write_toy_dataset(tmp_path / "toy", 4)
    summary = pretrain(toy, tmp_path / "run", tiny_train_config(epochs=1))
    report = run_cost(tmp_path / "run", breakdown_step=False)
    assert report["scenes_per_s"] == summary["scenes_per_s"] and report["phase_seconds"] == summary["phase_seconds"]
    assert report["achieved"]["flops_per_s"] == pytest.approx(report["flops"]["total_per_scene"] * summary["scenes_per_s"])
    bench = {"settings": {"TRAIN_SCENES": "4", "VAL_SCENES": "2"}, "cost": report,
             "train": {"scenes": summary["scenes"], "epochs": 1},
             "round2_steps": [{"step": "predict plain + nonms", "seconds": 2.0}, {"step": "mine", "seconds": 1.0},
                              {"step": "train", "seconds": 9.0}, {"step": "predict val", "seconds": 1.0}, {"step": "eval", "seconds": None}]}
    (tmp_path / "bench.json").write_text(json.dumps(bench))
    m, _ = measured_from_bench(tmp_path / "bench.json")
    assert m.step_s == {"predict plain + nonms": 0.5, "mine": 0.25} and m.val_predict_s == 0.5
    assert m.data_s == pytest.approx(summary["data_cpu_seconds"] / summary["scenes"])
