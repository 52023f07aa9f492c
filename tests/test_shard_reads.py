"""Each shard of break-background, mine and compose reads only its own rows (what bench-scale needs):
prepare checks whole folders from their key columns, a shard reads its own bank and predictions
shards, and the outputs equal those made from a bank of another layout (read whole, filtered)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from helpers import predictions_table, write_manifest
from ss3dctl.tables.dataset import read_boxes
from ss3dctl.geometry.augment import GlobalAugment
from ss3dctl.engine.shards import list_shards, read_shard, read_table
from ss3dctl.engine.tables_step import write_tables
from ss3dctl.steps.break_background import BackgroundConfig, BreakBackgroundStep, break_background
from ss3dctl.steps.compose import ComposeConfig, ComposeStep, compose
from ss3dctl.steps.mine import MineConfig, MineStep, init_density, mine
from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

AUGMENT = {"flip_x": True, "flip_y": False, "scale": 1.1, "rotation": 0.3}


@pytest.fixture
def sparse_dir(tmp_path, toy_data_dir):
    out = tmp_path / "sparse"
    sparsify(toy_data_dir, out, SparsifyConfig(seed=0))
    assert len(list_shards(out, "bank")) == 2  # the toy data has two scenes shards, the bank follows them
    return out


def aligned_predictions(sparse_dir: Path, out: Path, round_: int, score: float) -> Path:
    """The truth's class boxes as predictions, plain and augmented, one shard per scenes shard."""
    gt = read_boxes(sparse_dir, "gt_boxes")
    keep = np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"])
    gt = gt.take(np.nonzero(keep)[0])
    aug = GlobalAugment(**AUGMENT)
    shards = []
    for path in list_shards(sparse_dir, "scenes"):
        ids = set(read_shard(path, "scenes", columns=["scene_id"]).column("scene_id").to_pylist())
        rows = np.nonzero(np.isin(gt.scene_id, list(ids)))[0]
        scores = np.full(len(rows), score, np.float32)
        shards.append({"predictions": pa.concat_tables([
            predictions_table(gt.scene_id[rows], gt.label[rows], gt.boxes[rows], scores, round_=round_),
            predictions_table(gt.scene_id[rows], gt.label[rows], aug.apply_boxes(gt.boxes[rows]), scores, frame="augmented",
                              augment=AUGMENT, round_=round_, pass_id="aug")])})
    write_tables(out, "predict", shards, round_=round_)
    return out


def one_shard_bank(sparse_dir: Path, out: Path) -> Path:
    """The same bank rows in one shard (a layout not aligned with the scenes)."""
    out.mkdir()
    first = list_shards(sparse_dir, "bank")[0]
    (out / "bank").mkdir()
    whole = read_table(sparse_dir, "bank")
    pq.write_table(whole.replace_schema_metadata(pq.ParquetFile(first).schema_arrow.metadata), out / "bank" / "part-00000.parquet")
    write_manifest(out, step="sparsify", round_=0)
    return out


class ReadLog:
    """Every ``read_shard`` call with the task running at the time (None: prepare or reduce)."""

    def __init__(self, monkeypatch, steps):
        import ss3dctl.tables.predictions
        import ss3dctl.engine.shards
        import ss3dctl.steps.break_background
        import ss3dctl.steps.compose

        self.calls: list[tuple[int | None, Path, tuple | None]] = []
        self.task: int | None = None
        real = ss3dctl.engine.shards.read_shard

        def logged(path, table, columns=None):
            self.calls.append((self.task, Path(path), None if columns is None else tuple(columns)))
            return real(path, table, columns)

        for module in (ss3dctl.engine.shards, ss3dctl.tables.predictions, ss3dctl.steps.break_background, ss3dctl.steps.compose):
            monkeypatch.setattr(module, "read_shard", logged)
        for cls, method in steps:
            original = getattr(cls, method)

            def run(step, task, _original=original):
                self.task = task.index
                try:
                    return _original(step, task)
                finally:
                    self.task = None

            monkeypatch.setattr(cls, method, run)

    def reads(self, folder: Path, table: str, task="any", with_points: bool | None = None) -> list[tuple]:
        folder = Path(folder) / table
        out = []
        for t, path, columns in self.calls:
            if path.parent != folder or (task != "any" and t != task):
                continue
            full = columns is None or "points" in columns
            if with_points is None or full == with_points:
                out.append((t, path.name, columns))
        return out


def test_break_background_shards_read_their_own_bank_and_predictions(tmp_path, sparse_dir, monkeypatch):
    pred = aligned_predictions(sparse_dir, tmp_path / "nonms", round_=1, score=0.05)
    log = ReadLog(monkeypatch, [(BreakBackgroundStep, "run_shard")])
    break_background(sparse_dir, pred, sparse_dir, tmp_path / "broken", BackgroundConfig(round=1))
    assert log.reads(sparse_dir, "bank", task=None, with_points=True) == []  # prepare: no points
    assert log.reads(sparse_dir, "bank", task=None, with_points=False)  # ... but the whole bank is checked
    assert {c for _, _, c in log.reads(pred, "predictions", task=None)} == {("scene_id", "pass_id", "frame", "model_id", "score")}
    for i in (0, 1):
        name = f"part-{i:05d}.parquet"
        assert [n for _, n, _ in log.reads(sparse_dir, "bank", task=i)] == [name]
        assert [n for _, n, _ in log.reads(pred, "predictions", task=i)] == [name]


def test_break_background_equals_a_whole_bank_read(tmp_path, sparse_dir):
    pred = aligned_predictions(sparse_dir, tmp_path / "nonms", round_=1, score=0.05)
    other = one_shard_bank(sparse_dir, tmp_path / "bank1")
    break_background(sparse_dir, pred, sparse_dir, tmp_path / "a", BackgroundConfig(round=1))
    break_background(sparse_dir, pred, other, tmp_path / "b", BackgroundConfig(round=1))
    for table in ("scenes", "boxes"):
        for pa_, pb in zip(list_shards(tmp_path / "a", table), list_shards(tmp_path / "b", table), strict=True):
            assert pq.read_table(pa_).equals(pq.read_table(pb))
    assert read_table(tmp_path / "a", "boxes").num_rows == read_table(sparse_dir, "bank").num_rows > 0


def test_mine_shards_read_their_own_bank_and_predictions(tmp_path, sparse_dir, monkeypatch):
    plain = aligned_predictions(sparse_dir, tmp_path / "plain", round_=2, score=0.95)
    pred1 = aligned_predictions(sparse_dir, tmp_path / "pred1", round_=1, score=0.95)
    init_density(sparse_dir, pred1, tmp_path / "d0.json", round_=1)
    log = ReadLog(monkeypatch, [(MineStep, "run_candidates"), (MineStep, "run_shard")])
    summary = mine(sparse_dir, sparse_dir, plain, plain, tmp_path / "d0.json", tmp_path / "mined",
                   MineConfig(round=2, total_rounds=10, use_dlf=False))
    assert summary["selected_total"] > 0
    assert log.reads(sparse_dir, "bank", task=None, with_points=True) == []
    assert {c for _, _, c in log.reads(plain, "predictions", task=None)} == {("scene_id", "pass_id", "frame", "model_id", "score")}
    for i in (0, 1):
        name = f"part-{i:05d}.parquet"
        assert {n for _, n, _ in log.reads(sparse_dir, "bank", task=i)} == {name}  # both phases, own shard only
        assert {n for _, n, _ in log.reads(plain, "predictions", task=i)} == {name}


def test_mine_equals_a_whole_bank_read(tmp_path, sparse_dir):
    plain = aligned_predictions(sparse_dir, tmp_path / "plain", round_=2, score=0.95)
    pred1 = aligned_predictions(sparse_dir, tmp_path / "pred1", round_=1, score=0.95)
    init_density(sparse_dir, pred1, tmp_path / "d0.json", round_=1)
    other = one_shard_bank(sparse_dir, tmp_path / "bank1")
    config = MineConfig(round=2, total_rounds=10, use_dlf=False)
    a = mine(sparse_dir, sparse_dir, plain, plain, tmp_path / "d0.json", tmp_path / "a", config)
    b = mine(sparse_dir, other, plain, plain, tmp_path / "d0.json", tmp_path / "b", config)
    assert a["selected_total"] == b["selected_total"] > 0 and a["bank_after"] == b["bank_after"]
    for pa_, pb in zip(list_shards(tmp_path / "a", "bank"), list_shards(tmp_path / "b", "bank"), strict=True):
        assert pq.read_table(pa_).equals(pq.read_table(pb))


def test_compose_loads_the_pool_once_and_prepare_reads_no_points(tmp_path, sparse_dir, monkeypatch):
    pred = aligned_predictions(sparse_dir, tmp_path / "nonms", round_=1, score=0.05)
    break_background(sparse_dir, pred, sparse_dir, tmp_path / "broken", BackgroundConfig(round=1))
    log = ReadLog(monkeypatch, [(ComposeStep, "run_shard")])
    compose(tmp_path / "broken", sparse_dir, tmp_path / "composed", ComposeConfig(round=1))
    assert log.reads(sparse_dir, "bank", task=None, with_points=True) == []
    full = log.reads(sparse_dir, "bank", with_points=True)
    assert sorted(n for _, n, _ in full) == ["part-00000.parquet", "part-00001.parquet"]  # one pool for both shards


def test_sampling_reads_no_point_count_per_scene():
    """The pool's point counts are computed once; a draw touches only the pasted instances' points."""
    from ss3dctl.mining.gt_sampling import InstancePool, SamplingConfig, sample_into_scene

    class Watched(list):
        touched = 0

        def __iter__(self):
            Watched.touched += 10**6  # a pass over every instance
            return super().__iter__()

        def __getitem__(self, i):
            Watched.touched += 1
            return super().__getitem__(i)

    rng = np.random.default_rng(0)
    n = 40
    labels = np.array(["Car", "Pedestrian"] * (n // 2), dtype=object)
    scenes = np.array([f"s{i % 4}" for i in range(n)], dtype=object)
    boxes = np.c_[np.arange(n) * 6.0, np.zeros((n, 2)), np.full((n, 3), 1.0), np.zeros(n)]
    points = [rng.uniform(-0.4, 0.4, (3 + i % 7, 4)).astype(np.float32) for i in range(n)]
    pool = InstancePool(np.array([f"i{i}" for i in range(n)], dtype=object), scenes, labels, boxes, points,
                        np.full(n, "sparse_annotation", dtype=object))
    assert list(pool.num_points) == [len(p) for p in points]
    watched = InstancePool(pool.instance_id, scenes, labels, boxes, Watched(points), pool.source, num_points=pool.num_points)
    config = SamplingConfig(targets=(("Car", 3), ("Pedestrian", 2)), min_points=5)
    a = sample_into_scene(np.zeros((10, 4), np.float32), np.zeros((0, 7)), [], pool, np.random.default_rng(1), config, exclude_scene="s1")
    Watched.touched = 0
    b = sample_into_scene(np.zeros((10, 4), np.float32), np.zeros((0, 7)), [], watched, np.random.default_rng(1), config, exclude_scene="s1")
    assert Watched.touched == len(b.pool_index) > 0
    assert np.array_equal(a.pool_index, b.pool_index) and np.array_equal(a.points, b.points)
    assert not set(scenes[a.pool_index]) & {"s1"} and (pool.num_points[a.pool_index] >= 5).all()
    # the cached eligibility is the plain mask
    expected = np.nonzero((labels == "Car") & (pool.num_points >= 5) & (scenes != "s1"))[0]
    assert np.array_equal(pool.eligible("Car", 5, "s1"), expected)
    assert np.array_equal(pool.eligible("Car", 5, "not-a-scene"), np.nonzero((labels == "Car") & (pool.num_points >= 5))[0])
