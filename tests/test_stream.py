"""stream: its data steps (S_t u M, the memory), its plan and settings, and a tiny seeded stream run twice."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from ss3dctl.cli import main
from ss3dctl.tables.dataset import read_boxes, scene_ids
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.engine.shards import read_table
from ss3dctl.steps.sparsify import SparsifyConfig, sparsify
from ss3dctl.steps.stream import choose_memory, stream_input, stream_memory
from ss3dctl.run.stream import StreamConfig, parse_settings, plan

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def split(tmp_path, toy_data_dir):
    """The toy dataset's sparse split: 2 labeled scenes, 4 unlabeled (toy-0000 .. toy-0005)."""
    sparsify(toy_data_dir, tmp_path / "sparse", SparsifyConfig(labeled_fraction=2 / 6, seed=3))
    return tmp_path / "sparse"


def labeled_of(sparse: Path) -> list[str]:
    return json.loads((sparse / "split.json").read_text())["labeled"]


def test_choose_memory_is_seeded_bounded_and_in_order():
    ids = [f"s{i:03d}" for i in range(50)]
    a, b = choose_memory(ids, 10, seed=1, batch=2), choose_memory(ids, 10, seed=1, batch=2)
    assert a == b and len(a) == 10 and len(set(a)) == 10 and set(a) <= set(ids)
    assert a == sorted(a, key=ids.index)  # the candidates' order
    assert choose_memory(ids, 10, seed=2, batch=2) != a and choose_memory(ids, 10, seed=1, batch=3) != a
    assert choose_memory(ids[:4], 10, seed=1, batch=2) == ids[:4]  # fewer candidates than room: all


def test_plan_takes_the_labeled_scenes_then_unlabeled_batches(split):
    initial, batches = plan(split, StreamConfig(initial=2, batch_size=3))
    assert initial == labeled_of(split)
    rest = [s for s in scene_ids(split) if s not in initial]
    assert batches == [rest[:3], rest[3:]]
    assert plan(split, StreamConfig(initial=2, batch_size=1, max_batches=2))[1] == [rest[:1], rest[1:2]]
    with pytest.raises(ConfigError, match="2 labeled scenes, but the stream starts from --initial 5"):
        plan(split, StreamConfig(initial=5))


def test_parse_settings():
    """Loop settings for the rounds, by make name or config key, kept where they differ from the default."""
    assert parse_settings(["TRAIN_EPOCHS=3", "MINE_FLAGS=--no-dcf"]) == {"TRAIN_EPOCHS": "3", "MINE_FLAGS": "--no-dcf"}
    assert parse_settings(["train_epochs=3", "SIZE=small", "revise=false"]) == {"TRAIN_EPOCHS": "3", "REVISE": "0"}
    for bad in ("RUN=x", "T=3", "rounds=3", "STREAM_MEMORY=4", "NOT_A_SETTING=1", "TRAIN_EPOCHS=three", "NOEQUALS"):
        with pytest.raises(ConfigError):
            parse_settings([bad])


def test_stream_input_and_memory_round_trip(tmp_path, split):
    labeled = labeled_of(split)
    unlabeled = [s for s in scene_ids(split) if s not in labeled]
    # the initial stage's input: the labeled scenes with their sparse boxes and bank, scenes copied
    first = tmp_path / "input0"
    summary = stream_input(split, labeled, None, first)
    assert summary["scenes"] == 2 and summary["labeled_scenes"] == 2
    assert scene_ids(first) == labeled and not (first / "scenes" / "_ref.json").exists()
    assert sorted(read_boxes(first).scene_id) == sorted(read_boxes(split).scene_id)
    assert read_table(first, "bank").num_rows == read_table(split, "bank").num_rows
    assert set(read_boxes(first, "gt_boxes").scene_id) == set(labeled)
    # the memory of one scene, drawn from the scenes its bank annotates
    memory = tmp_path / "memory0"
    msum = stream_memory(first, first, memory, size=1, seed=0, batch=0)
    kept = scene_ids(memory)
    assert len(kept) == 1 and kept[0] in labeled and msum["scenes_dropped"] == 1
    bank = read_table(memory, "bank")
    boxes = read_boxes(memory)
    assert bank.column("instance_id").to_pylist() == [f"{kept[0]}/m{k}" for k in range(bank.num_rows)]
    assert set(bank.column("round_added").to_pylist()) == {0}
    assert list(boxes.instance_id) == bank.column("instance_id").to_pylist()  # one box per carried instance
    src = read_table(first, "bank").to_pydict()
    row = src["scene_id"].index(kept[0])
    np.testing.assert_allclose(boxes.boxes[0], [src[c][row] for c in ("x", "y", "z", "dx", "dy", "dz", "heading")], atol=1e-6)
    assert boxes.num_points[0] > 0
    # the next batch: the memory first (with its boxes and bank), then the unlabeled scenes (none)
    nxt = tmp_path / "input1"
    stream_input(split, unlabeled[:3], memory, nxt)
    assert scene_ids(nxt) == kept + unlabeled[:3]
    assert set(read_boxes(nxt).scene_id) == set(kept)
    assert read_table(nxt, "bank").column("instance_id").to_pylist() == bank.column("instance_id").to_pylist()
    assert json.loads((nxt / "split.json").read_text()) == {"labeled": kept, "unlabeled": sorted(unlabeled[:3])}
    # a scene the memory already holds cannot arrive again
    with pytest.raises(InputError, match="memory already holds scene"):
        stream_input(split, kept, memory, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_cli_refuses_a_split_with_other_labeled_scenes(tmp_path, split, toy_data_dir):
    result = CliRunner().invoke(main, ["--quiet", "stream", str(split), "--val", str(toy_data_dir), "--out", str(tmp_path / "s"), "--initial", "3"])
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [result.output.strip()] and "--initial 3" in result.output
    assert not (tmp_path / "s").exists()


def _bytes(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
            and (p.suffix == ".parquet" or p.parent.name == "evals")}


def _weights(path: Path) -> dict:
    from ss3dctl.detector.base import torch_load

    return torch_load(path)["state_dict"]


TINY = ["--initial", 4, "--batch-size", 3, "--memory", 2, "--rounds", 2, "--initial-rounds", 0, "--seed", 5]
TINY_LOOP = ["SIZE=micro", "PRETRAIN_EPOCHS=1", "TRAIN_EPOCHS=1", "VARIANTS=1", "BATCH=2"]


@pytest.mark.slow
def test_tiny_stream_is_seeded_bounded_and_reruns_identically(tmp_path):
    """Two seeded runs of a 2-batch stream (micro detector, 4 labeled + 2 x 3 unlabeled scenes): the
    same memory, AP and weights after every batch; only the last memory and detector stay on disk."""
    if shutil.which("make") is None:
        pytest.skip("needs make")
    runner = CliRunner()
    data, val, sparse = tmp_path / "data", tmp_path / "val", tmp_path / "sparse"
    for args in (["synth", "--scenes", 10, "--seed", 1, "--out", data, "--azimuth-fov", 180, "--per-shard", 4],
                 ["synth", "--scenes", 3, "--seed", 2, "--out", val, "--azimuth-fov", 180],
                 ["sparsify", data, "--out", sparse, "--labeled-fraction", 0.4, "--seed", 0]):
        r = runner.invoke(main, ["--quiet", *map(str, args)])
        assert r.exit_code == 0, r.output

    def stream(out: Path, *extra):
        args = ["--quiet", "stream", sparse, "--val", val, "--out", out, *TINY, *extra] + [a for s in TINY_LOOP for a in ("--set", s)]
        r = runner.invoke(main, list(map(str, args)))
        assert r.exit_code == 0, r.output
        return r.output

    a, b = tmp_path / "a", tmp_path / "b"
    assert "batch 2: 10 scenes seen" in stream(a)
    stream(b)
    state = json.loads((a / "stream.json").read_text())
    assert [e["batch"] for e in state["batches"]] == [0, 1, 2]
    assert [e["scenes_seen"] for e in state["batches"]] == [4, 7, 10]
    assert [e["memory_scenes"] for e in state["batches"]] == [2, 2, 2]
    assert (a / "stream.png").read_bytes()[:4] == b"\x89PNG"
    # only the last memory and detector are left: every work folder and earlier memory is deleted
    assert sorted(p.name for p in a.iterdir() if p.is_dir()) == ["evals", "memory-02", "model-02"]
    assert len(scene_ids(a / "memory-02")) == 2
    # seeded reruns: the same memory (scenes, boxes, bank), AP and detector after every batch
    assert _bytes(a) and _bytes(a) == _bytes(b)
    assert [e["ap"] for e in state["batches"]] == [e["ap"] for e in json.loads((b / "stream.json").read_text())["batches"]]
    wa, wb = _weights(a / "model-02" / "student.pt"), _weights(b / "model-02" / "student.pt")
    assert wa.keys() == wb.keys() and all((wa[k] == wb[k]).all() for k in wa)
    # the offline result as the dashed line: a finished stream only redraws with it
    offline = a / "evals" / "batch-00.json"
    stream(a, "--offline", offline)
    again = json.loads((a / "stream.json").read_text())
    assert again["batches"] == state["batches"]  # nothing rerun
    car0, car2 = state["batches"][0]["ap"]["Car"], state["batches"][2]["ap"]["Car"]
    assert again["offline"]["share_of_offline"]["Car"] == (pytest.approx(car2 / car0) if car0 else None)
