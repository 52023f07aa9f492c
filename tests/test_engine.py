"""The step engine: content keys, verified inputs, guarded outputs, executors (workers, Ray, ranks), kills."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from helpers import predictions_table, write_manifest, write_predictions
from ss3dctl.cli import main
from ss3dctl.tables.dataset import read_boxes, write_dataset
from ss3dctl.errors import InputError
from ss3dctl.engine.executor import ExecutorConfig, execute, threads_per_worker
from ss3dctl.engine.shards import read_table
from ss3dctl.steps.break_background import BackgroundConfig, break_background
from ss3dctl.steps.compose import ComposeConfig, compose
from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

REPO = Path(__file__).resolve().parents[1]


def part_bytes(folder: Path) -> dict[str, bytes]:
    """Every shard file of a step output, by path in it (what must be byte-identical)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(Path(folder).glob("*/part-*.parquet"))}


def write_toy(out: Path, scenes, boxes, per_shard: int = 2) -> Path:
    write_dataset(out, scenes, boxes, per_shard=per_shard)
    return out


def nonms_predictions(sparse: Path, tmp_path: Path) -> Path:
    """The hidden truth as a round-1 no-NMS pass (a perfect teacher)."""
    gt = read_boxes(sparse, "gt_boxes")
    keep = np.nonzero([lbl in ("Car", "Pedestrian", "Cyclist") for lbl in gt.label])[0]
    gt = gt.take(keep)
    return write_predictions(tmp_path / "nonms", [predictions_table(gt.scene_id, gt.label, gt.boxes, np.full(len(gt), 0.5, np.float32),
                                                                    round_=1, pass_id="nonms")])


def curate(toy_data_dir: Path, root: Path, executor: ExecutorConfig) -> list[Path]:
    """sparsify -> break-background -> compose with ``executor``; returns the three output folders."""
    sparse, broken, composed = root / "sparse", root / "broken", root / "composed"
    sparsify(toy_data_dir, sparse, SparsifyConfig(seed=3), executor=executor)
    pred = nonms_predictions(sparse, root)
    break_background(sparse, pred, sparse, broken, BackgroundConfig(round=1), executor=executor)
    compose(broken, sparse, composed, ComposeConfig(variants=2, round=1), executor=executor)
    return [sparse, broken, composed]


# ---------------------------------------------------------------- executors


@pytest.mark.slow
def test_workers_give_byte_identical_shards(tmp_path, toy_data_dir):
    one = curate(toy_data_dir, tmp_path / "w1", ExecutorConfig(workers=1))
    two = curate(toy_data_dir, tmp_path / "w2", ExecutorConfig(workers=2))
    for a, b in zip(one, two):
        assert part_bytes(a) and part_bytes(a) == part_bytes(b), a.name


def _thread_settings(_task) -> tuple:
    import torch

    return os.environ.get("OMP_NUM_THREADS"), os.environ.get("NUMBA_NUM_THREADS"), torch.get_num_threads()


def test_workers_bound_their_threads():
    want = str(threads_per_worker(2))
    got = list(execute(_thread_settings, [0, 1, 2], ExecutorConfig(workers=2)))
    assert got == [(want, want, int(want))] * 3


@pytest.mark.slow
def test_ray_executor_gives_the_local_bytes(tmp_path, toy_data_dir):
    ray = pytest.importorskip("ray")
    local = curate(toy_data_dir, tmp_path / "local", ExecutorConfig(workers=1))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        remote = curate(toy_data_dir, tmp_path / "ray", ExecutorConfig(kind="ray"))
    finally:
        ray.shutdown()
    for a, b in zip(local, remote):
        assert part_bytes(a) and part_bytes(a) == part_bytes(b), a.name


def test_missing_ray_is_one_line(tmp_path, toy_data_dir, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    result = CliRunner().invoke(main, ["sparsify", str(toy_data_dir), "--out", str(tmp_path / "o"), "--executor", "ray"])
    assert result.exit_code == 2 and "needs the 'ray' package" in result.output and len(result.output.strip().splitlines()) == 1


def test_ranks_then_finalize_equal_one_run(tmp_path, toy_data_dir):
    whole = tmp_path / "whole"
    sparsify(toy_data_dir, whole, SparsifyConfig(seed=1))
    split = tmp_path / "split"
    first = sparsify(toy_data_dir, split, SparsifyConfig(seed=1), executor=ExecutorConfig(rank=1, world_size=2))
    assert first["finalized"] is False and first["missing"] == ["part-00000.parquet"] and first["shards_written"] == 1
    assert not (split / "manifest.json").exists()
    result = CliRunner().invoke(main, ["sparsify", str(toy_data_dir), "--out", str(split), "--seed", "1", "--rank", "0", "--world-size", "2"])
    assert result.exit_code == 0 and "kept" in result.output, result.output
    assert part_bytes(split) == part_bytes(whole)
    a, b = (json.loads((d / "summary.json").read_text()) for d in (whole, split))
    for key in ("scenes", "kept", "kept_total", "class_boxes_total", "annotation_cost"):
        assert a[key] == b[key]
    assert sorted(f["path"] for f in json.loads((split / "manifest.json").read_text())["files"]) == sorted(part_bytes(whole))


def test_rank_out_of_range_is_refused(tmp_path, toy_data_dir):
    result = CliRunner().invoke(main, ["sparsify", str(toy_data_dir), "--out", str(tmp_path / "o"), "--rank", "2", "--world-size", "2"])
    assert result.exit_code == 2 and "--rank 2" in result.output and not (tmp_path / "o").exists()


@pytest.mark.slow
def test_sigkill_then_rerun_is_byte_identical(tmp_path):
    args = ["synth", "--scenes", "40", "--per-shard", "1", "--azimuth-fov", "60", "--seed", "4", "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "ss3dctl", *args, "--out", str(killed)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((killed / "_shards").glob("*.json"))) < 5 and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(list((killed / "_shards").glob("*.json")))
    assert 5 <= done < 40 and not (killed / "manifest.json").exists()
    rerun = subprocess.run([sys.executable, "-m", "ss3dctl", *args, "--out", str(killed)], env=env, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    summary = json.loads((killed / "summary.json").read_text())
    assert summary["scenes"] == 40 and summary["shards_reused"] >= done - 1  # a shard being renamed at the kill is redone
    whole = tmp_path / "whole"
    subprocess.run([sys.executable, "-m", "ss3dctl", *args, "--out", str(whole)], env=env, check=True, capture_output=True)
    assert part_bytes(killed) == part_bytes(whole) and len(part_bytes(whole)) == 80
    assert not list(killed.glob("*/.*.tmp"))  # a killed write's temp file does not outlive the rerun


# ---------------------------------------------------------------- content keys


def test_changed_input_recomputes_never_reuses(tmp_path):
    """The reported repro: same folder names, new content (the Car labels gone) -> recomputed shards."""
    from conftest import toy_dataset

    scenes, boxes = toy_dataset(n_scenes=4)
    data, sparse = tmp_path / "k", tmp_path / "ksp"
    write_toy(data, scenes, boxes)
    first = sparsify(data, sparse, SparsifyConfig())
    no_cars = boxes.take(np.nonzero(boxes.label != "Car")[0])
    shutil.rmtree(data)
    write_toy(data, scenes, no_cars)
    again = sparsify(data, sparse, SparsifyConfig())
    assert again["shards_written"] == 2 and again["shards_reused"] == 0
    assert again["kept_total"] <= again["class_boxes_total"] < first["class_boxes_total"]
    assert "Car" not in set(read_boxes(sparse, "gt_boxes").label) and "Car" not in set(read_table(sparse, "bank").column("label").to_pylist())


def test_moved_input_of_same_content_is_reused(tmp_path, toy_data_dir):
    out = tmp_path / "sp"
    sparsify(toy_data_dir, out, SparsifyConfig())
    moved = tmp_path / "moved"
    shutil.copytree(toy_data_dir, moved)
    again = sparsify(moved, out, SparsifyConfig())
    assert again["shards_reused"] == 2 and again["shards_written"] == 0
    assert (out / "scenes" / "_ref.json").exists() and read_table(out, "scenes", columns=["scene_id"]).num_rows == 6


def test_rerun_counts_every_shard(tmp_path, toy_data_dir):
    folders = curate(toy_data_dir, tmp_path / "a", ExecutorConfig())
    before = [json.loads((f / "summary.json").read_text()) for f in folders]
    manifests = [(f / "manifest.json").stat().st_mtime_ns for f in folders]
    curate(toy_data_dir, tmp_path / "a", ExecutorConfig())
    after = [json.loads((f / "summary.json").read_text()) for f in folders]
    assert after == before  # every shard counted, the reused ones included
    assert (after[0]["scenes"], after[1]["scenes"], after[2]["scenes_in"], after[2]["scenes_out"]) == (6, 6, 6, 12)
    rerun = compose(folders[1], folders[0], folders[2], ComposeConfig(variants=2, round=1))
    assert rerun["shards_reused"] == 2 and rerun["shards_written"] == 0 and rerun["scenes_in"] == 6  # not `scenes: 0`
    assert [(f / "manifest.json").stat().st_mtime_ns for f in folders] == manifests  # nothing new: make sees nothing new
    assert all(isinstance(json.loads((f / "manifest.json").read_text())["seconds"], float) for f in folders)


def test_a_damaged_output_shard_is_recomputed(tmp_path, toy_data_dir):
    out = tmp_path / "sp"
    sparsify(toy_data_dir, out, SparsifyConfig())
    good = part_bytes(out)
    (out / "bank" / "part-00001.parquet").write_bytes(b"garbage")
    again = sparsify(toy_data_dir, out, SparsifyConfig())
    assert again["shards_written"] == 1 and part_bytes(out) == good


# ---------------------------------------------------------------- verified inputs


def _no_manifest(d: Path) -> None:
    (d / "manifest.json").unlink()


def _garbled_manifest(d: Path) -> None:
    (d / "manifest.json").write_text('{"step": "synth", "files": [')


def _absent_shard(d: Path) -> None:
    (d / "scenes" / "part-00001.parquet").unlink()
    (d / "boxes" / "part-00001.parquet").unlink()


def _changed_shard(d: Path) -> None:
    p = d / "boxes" / "part-00000.parquet"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))


def _extra_shard(d: Path) -> None:
    shutil.copy(d / "scenes" / "part-00001.parquet", d / "scenes" / "part-00002.parquet")


BAD_FOLDERS = {
    "no-manifest": (_no_manifest, "no manifest.json"),
    "garbled-manifest": (_garbled_manifest, "unreadable or malformed manifest"),
    "absent-shard": (_absent_shard, "listed in manifest.json is missing"),
    "changed-shard": (_changed_shard, "does not match manifest.json"),
    "extra-shard": (_extra_shard, "is not listed in manifest.json"),
}


@pytest.mark.parametrize("case", sorted(BAD_FOLDERS))
def test_bad_input_folder_is_refused(tmp_path, toy_data_dir, case):
    corrupt, problem = BAD_FOLDERS[case]
    bad = tmp_path / "bad"
    shutil.copytree(toy_data_dir, bad)
    corrupt(bad)
    result = CliRunner().invoke(main, ["sparsify", str(bad), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and problem in lines[0], result.output
    assert not (tmp_path / "out").exists()


def test_a_referenced_table_is_verified_too(tmp_path, toy_data_dir):
    data = tmp_path / "data"
    shutil.copytree(toy_data_dir, data)
    sparse = tmp_path / "sparse"
    sparsify(data, sparse, SparsifyConfig())
    _changed_shard_scenes = data / "scenes" / "part-00000.parquet"
    raw = bytearray(_changed_shard_scenes.read_bytes())
    raw[100] ^= 0xFF
    _changed_shard_scenes.write_bytes(bytes(raw))
    pred = nonms_predictions(sparse, tmp_path)
    with pytest.raises(InputError, match=r"data: scenes/part-00000.parquet does not match"):
        break_background(sparse, pred, sparse, tmp_path / "broken", BackgroundConfig(round=1))
    assert not (tmp_path / "broken").exists()


def test_hand_built_dataset_with_a_proper_manifest_is_accepted(tmp_path, toy_data_dir):
    copy = tmp_path / "copy"
    shutil.copytree(toy_data_dir, copy)
    from ss3dctl.engine.shards import read_shard, write_parquet

    shard = copy / "boxes" / "part-00001.parquet"
    write_parquet(shard, read_shard(shard, "boxes").slice(1), "boxes", "synth")  # one box fewer, by hand
    with pytest.raises(InputError, match=r"boxes/part-00001.parquet has \d+ bytes, manifest.json says"):
        sparsify(copy, tmp_path / "refused", SparsifyConfig())
    write_manifest(copy)
    assert sparsify(copy, tmp_path / "sp", SparsifyConfig())["scenes"] == 6


# ---------------------------------------------------------------- guarded outputs


def test_out_inside_an_input_is_refused(tmp_path, toy_data_dir):
    for out in (toy_data_dir / "sparse", toy_data_dir):
        result = CliRunner().invoke(main, ["sparsify", str(toy_data_dir), "--out", str(out)])
        assert result.exit_code == 2 and "lies inside the input" in result.output, result.output
    assert not (toy_data_dir / "sparse").exists()
    assert sorted(p.name for p in toy_data_dir.iterdir()) == ["_shards", "_step.json", "boxes", "manifest.json", "scenes", "summary.json"]


def test_foreign_out_needs_force(tmp_path, toy_data_dir):
    """Another step's output is replaced only with --force; a folder ss3dctl did not make never is."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("x")
    for force in ([], ["--force"]):
        result = CliRunner().invoke(main, ["sparsify", str(toy_data_dir), "--out", str(out), *force])
        assert result.exit_code == 2 and "did not make" in result.output and (out / "precious.txt").exists(), result.output
        assert len(result.output.strip().splitlines()) == 1 and sorted(p.name for p in out.iterdir()) == ["precious.txt"]
    other = tmp_path / "other"
    sparsify(toy_data_dir, other, SparsifyConfig())
    result = CliRunner().invoke(main, ["synth", "--scenes", "1", "--out", str(other)])
    assert result.exit_code == 2 and "output of step 'sparsify'" in result.output and "--force" in result.output
    result = CliRunner().invoke(main, ["synth", "--scenes", "1", "--out", str(other), "--force"])
    assert result.exit_code == 0, result.output
    assert json.loads((other / "manifest.json").read_text())["step"] == "synth" and not (other / "split.json").exists()


def test_failed_run_leaves_nothing(tmp_path, toy_data_dir):
    sparse = tmp_path / "sparse"
    sparsify(toy_data_dir, sparse, SparsifyConfig())
    pred = nonms_predictions(sparse, tmp_path)
    with pytest.raises(InputError, match="round 1, expected round 2"):
        break_background(sparse, pred, sparse, tmp_path / "broken", BackgroundConfig(round=2))
    assert not (tmp_path / "broken").exists()


# ---------------------------------------------------------------- predict: one pass, two outputs


@pytest.mark.slow
def test_one_forward_pass_serves_plain_and_nonms(tmp_path, toy_data_dir):
    from ss3dctl.detector import build_detector
    from ss3dctl.steps.predict import PredictConfig, predict
    from ss3dctl.detector.pillars import PillarConfig

    model = tmp_path / "m.pt"
    cfg = PillarConfig(size="micro")
    build_detector("pillars", cfg).save(model)
    config = PredictConfig(score_thresh=0.1, round=1)
    both = predict(toy_data_dir, model, tmp_path / "plain", config, nonms_out=tmp_path / "nonms", nonms_score_thresh=0.2, device="cpu")
    predict(toy_data_dir, model, tmp_path / "plain1", config, device="cpu")
    predict(toy_data_dir, model, tmp_path / "nonms1", PredictConfig(score_thresh=0.2, nms=False, pass_id="nonms", round=1), device="cpu")
    assert part_bytes(tmp_path / "plain") == part_bytes(tmp_path / "plain1")
    assert part_bytes(tmp_path / "nonms") == part_bytes(tmp_path / "nonms1")
    assert both["scenes"] == 6 and json.loads((tmp_path / "nonms" / "summary.json").read_text())["pass_id"] == "nonms"
    two = predict(toy_data_dir, model, tmp_path / "plain2", config, executor=ExecutorConfig(workers=2), device="cpu")
    assert two["shards_written"] == 2
    # Two workers run torch with one thread each. An fp32 convolution's sums may then be taken in another
    # order (seen on an AVX2 CPU; with bf16 on AVX512-BF16 the bytes matched), so the same boxes and
    # labels, with values equal to float rounding.
    assert_same_predictions(tmp_path / "plain2", tmp_path / "plain1")


def assert_same_predictions(folder: Path, reference: Path) -> None:
    """Shard by shard, the same rows and non-float values as ``reference``, floats within rounding."""
    import pyarrow.types as pat

    from ss3dctl.engine.shards import read_shard

    files, ref_files = sorted(Path(folder).glob("*/part-*.parquet")), sorted(Path(reference).glob("*/part-*.parquet"))
    assert [p.relative_to(folder) for p in files] == [p.relative_to(reference) for p in ref_files]
    for path, ref_path in zip(files, ref_files):
        table, ref = read_shard(path, "predictions"), read_shard(ref_path, "predictions")
        assert table.schema == ref.schema and table.num_rows == ref.num_rows, path
        for name in table.column_names:
            col, ref_col = table.column(name).combine_chunks(), ref.column(name).combine_chunks()
            nested = hasattr(col.type, "value_type")  # list and fixed-size list columns (class_probs)
            if pat.is_floating(col.type.value_type if nested else col.type):
                if pat.is_list(col.type):
                    assert col.offsets.equals(ref_col.offsets), f"{path}: {name}"
                a = np.asarray(col.flatten() if nested else col, np.float64)
                b = np.asarray(ref_col.flatten() if nested else ref_col, np.float64)
                np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5, err_msg=f"{path}: {name}")
            else:
                assert col.equals(ref_col), f"{path}: {name}"


KITTI_SAMPLES = REPO.parent / "shared" / "data" / "kitti-object-samples"


@pytest.mark.skipif(not (KITTI_SAMPLES / "training").is_dir(), reason="KITTI samples absent")
def test_kitti_relabelled_and_reingested_is_recomputed(tmp_path):
    """The reported repro through the CLI: ingest, sparsify, delete the Car labels, rm -rf, ingest, sparsify."""
    root = tmp_path / "kitti"
    for sub, ext in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt")):
        (root / "training" / sub).mkdir(parents=True)
        for frame in ("000002", "000003", "000009"):
            shutil.copy(KITTI_SAMPLES / "training" / sub / f"{frame}.{ext}", root / "training" / sub / f"{frame}.{ext}")
    k, ksp = tmp_path / "k", tmp_path / "ksp"
    run = CliRunner()
    assert run.invoke(main, ["ingest", "kitti", str(root), "--out", str(k), "--quiet"]).exit_code == 0
    assert run.invoke(main, ["sparsify", str(k), "--out", str(ksp), "--quiet"]).exit_code == 0
    assert "Car" in set(read_boxes(ksp, "gt_boxes").label)
    for label in (root / "training" / "label_2").glob("*.txt"):
        label.write_text("".join(line for line in label.read_text().splitlines(True) if not line.startswith("Car ")))
    shutil.rmtree(k)
    assert run.invoke(main, ["ingest", "kitti", str(root), "--out", str(k), "--quiet"]).exit_code == 0
    result = run.invoke(main, ["sparsify", str(k), "--out", str(ksp), "--quiet"])
    assert result.exit_code == 0, result.output
    summary = json.loads((ksp / "summary.json").read_text())
    assert summary["shards_written"] == 1 and summary["shards_reused"] == 0
    assert summary["kept_total"] <= summary["class_boxes_total"] and "Car" not in set(read_boxes(ksp, "gt_boxes").label)
    assert "Car" not in set(read_table(ksp, "bank").column("label").to_pylist())


def test_device_names_resolve(tmp_path, toy_data_dir):
    import torch

    from ss3dctl.detector.base import resolve_device
    from ss3dctl.errors import ConfigError

    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ConfigError, match="--device must be one of"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        model = tmp_path / "m.pt"
        model.write_bytes(b"")  # never read: the device is resolved first
        result = CliRunner().invoke(main, ["predict", str(toy_data_dir), "--model", str(model), "--out", str(tmp_path / "p"), "--device", "cuda"])
        assert result.exit_code == 2 and "torch sees no CUDA device" in result.output and not (tmp_path / "p").exists()


def _mine_inputs(toy_data_dir: Path, tmp_path: Path):
    from ss3dctl.geometry.augment import GlobalAugment
    from ss3dctl.steps.init_density import init_density

    sparse = tmp_path / "sparse"
    sparsify(toy_data_dir, sparse, SparsifyConfig())
    gt = read_boxes(sparse, "gt_boxes")
    gt = gt.take(np.nonzero([lbl in ("Car", "Pedestrian", "Cyclist") for lbl in gt.label])[0])
    augment = {"flip_x": True, "flip_y": False, "scale": 1.05, "rotation": 0.2}
    scores = np.linspace(0.6, 0.99, len(gt)).astype(np.float32)
    tables = [predictions_table(gt.scene_id, gt.label, gt.boxes, scores, round_=2),
              predictions_table(gt.scene_id, gt.label, GlobalAugment(**augment).apply_boxes(gt.boxes), scores, frame="augmented",
                                augment=augment, round_=2, pass_id="aug")]
    pred = write_predictions(tmp_path / "pred", tables, round_=2)
    pred1 = write_predictions(tmp_path / "pred1", [predictions_table(gt.scene_id, gt.label, gt.boxes, scores, round_=1)], round_=1)
    init_density(sparse, pred1, tmp_path / "d0.json", round_=1)
    return sparse, pred


def test_mine_map_reduce_map_is_the_same_on_workers_and_ranks(tmp_path, toy_data_dir):
    from ss3dctl.steps.mine import MineConfig, mine

    sparse, pred = _mine_inputs(toy_data_dir, tmp_path)
    config = MineConfig(round=2, total_rounds=4, use_dcf=False)
    one = mine(sparse, sparse, pred, pred, tmp_path / "d0.json", tmp_path / "m1", config)
    assert one["selected_total"] > 0 and one["bank_after"] == one["bank_before"] + one["selected_total"]
    assert not (tmp_path / "m1" / "_candidates").exists()
    two = mine(sparse, sparse, pred, pred, tmp_path / "d0.json", tmp_path / "m2", config, executor=ExecutorConfig(workers=2))
    assert part_bytes(tmp_path / "m1") == part_bytes(tmp_path / "m2") and two["selected"] == one["selected"]
    ranked = tmp_path / "m3"
    assert mine(sparse, sparse, pred, pred, tmp_path / "d0.json", ranked, config, executor=ExecutorConfig(rank=0, world_size=2))["finalized"] is False
    assert mine(sparse, sparse, pred, pred, tmp_path / "d0.json", ranked, config, executor=ExecutorConfig(rank=1, world_size=2))["finalized"] is False
    last = mine(sparse, sparse, pred, pred, tmp_path / "d0.json", ranked, config, executor=ExecutorConfig(rank=0, world_size=2))
    assert last["finalized"] and part_bytes(ranked) == part_bytes(tmp_path / "m1") and last["candidates"] == one["candidates"]
    again = mine(sparse, sparse, pred, pred, tmp_path / "d0.json", tmp_path / "m1", config)
    assert again["shards_reused"] == 2 and again["selected_total"] == one["selected_total"] and again["dropped"] == one["dropped"]


def test_loop_mk_passes_workers_and_executor_to_every_sharded_step(tmp_path):
    from test_layout import loop_commands

    run = tmp_path / "run"
    # synth:N, so the data is synthesised too (a dataset folder is only read)
    commands = loop_commands(run, [run / "round-02" / "eval.json"], DATA="synth:4", VAL="synth:4", SYNTH_DIR=tmp_path / "data",
                             WORKERS=3, EXECUTOR="ray", RAY_ADDRESS="10.0.0.1:6379")
    sharded = [argv for argv in commands if argv[0] in ("synth", "sparsify", "predict", "mine", "break-background", "compose", "init-density")]
    assert {argv[0] for argv in sharded} == {"synth", "sparsify", "predict", "mine", "break-background", "compose", "init-density"}
    for argv in sharded:
        assert argv[argv.index("--workers") + 1] == "3" and argv[argv.index("--executor") + 1] == "ray", argv
        assert argv[argv.index("--ray-address") + 1] == "10.0.0.1:6379", argv
    plain = [argv for argv in commands if argv[0] == "predict" and "--no-nms-out" in argv]
    assert plain and all(argv[argv.index("--no-nms-score-thresh") + 1] == "0.1" for argv in plain)
