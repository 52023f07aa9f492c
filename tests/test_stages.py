"""Multi-stage steps on the engine (pipeline.Stage): map -> reduce -> map, as mine and review declare it.

A toy step: stage 1 (a CandidatePhase) writes each shard's value to ``_candidates``, its reduce sums
them, stage 2 writes each value's share of the sum. run_step runs the stages in order, removes the
first stage's folder once finalized, skips it on a rerun of a finished step (resume), says which
shards other ranks owe, and rolls everything back when a stage fails.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import CANDIDATES, CandidatePhase, PipelineStep, Stage, Task, run_step, shard_record
from ss3dctl.engine.shards import read_shard, read_table, shard_name, write_parquet
from ss3dctl.tables.boxes import boxes_to_table, make_boxes


def _box_table(x: float, scene: int):
    return boxes_to_table(make_boxes([f"s{scene}"], ["Car"], np.array([[x, 0, -1, 4, 1.6, 1.5, 0.0]])))


class Shares(PipelineStep):
    name = "shares"
    calls = {"candidates": 0, "shares": 0}

    def __init__(self, out, values, fail_at=None):
        super().__init__([out])
        self.values, self.fail_at, self.total = list(values), fail_at, None

    def settings(self):
        return {"values": self.values}

    def candidate_tasks(self):
        return [Task(i, ((0, f"{CANDIDATES}/{shard_name(i)}"),)) for i in range(len(self.values))]

    def tasks(self):
        return [Task(i, ((0, f"boxes/{shard_name(i)}"),)) for i in range(len(self.values))]

    def run_candidates(self, task):
        Shares.calls["candidates"] += 1
        write_parquet(self.outs[0] / task.outputs[0][1], _box_table(self.values[task.index], task.index), "boxes", self.name)
        return {"value": self.values[task.index]}

    def reduce(self):
        files = sorted((self.outs[0] / CANDIDATES).glob("part-*.parquet"))
        self.total = sum(float(read_shard(p, "boxes").column("x")[0].as_py()) for p in files)

    def run_shard(self, task):
        Shares.calls["shares"] += 1
        if task.index == self.fail_at:
            raise RuntimeError("boom")
        write_parquet(self.outs[0] / task.outputs[0][1], _box_table(self.values[task.index] / self.total, task.index), "boxes", self.name)
        return {"total": self.total}

    def stages(self):
        return [Stage(CandidatePhase(self), self.candidate_tasks, "candidates", reduce=self.reduce), Stage(self, self.tasks, "shares")]

    def resume(self):
        tasks = self.tasks()
        if all(shard_record(self, t) is not None for t in tasks):
            self.total = float(json.loads((self.outs[0] / "total.json").read_text()))
            return tasks
        return None

    def finalize(self, counts):
        (self.outs[0] / "total.json").write_text(json.dumps(self.total))
        return {"step": self.name, "total": self.total, "shards_seen": len(counts)}


@pytest.fixture(autouse=True)
def _calls():
    Shares.calls.update(candidates=0, shares=0)


def test_stages_run_in_order_and_the_first_stage_goes_once_finalized(tmp_path):
    out = tmp_path / "out"
    summary = run_step(Shares(out, [1.0, 2.0, 5.0]))
    assert summary["finalized"] and summary["total"] == 8.0 and summary["shards_written"] == 3
    assert read_table(out, "boxes").column("x").to_pylist() == pytest.approx([1 / 8, 2 / 8, 5 / 8])
    assert not (out / CANDIDATES).exists()
    assert [e["path"] for e in json.loads((out / "manifest.json").read_text())["files"]] == [f"boxes/{shard_name(i)}" for i in range(3)]
    assert Shares.calls == {"candidates": 3, "shares": 3}


def test_a_rerun_of_a_finished_step_skips_the_first_stage(tmp_path):
    out = tmp_path / "out"
    run_step(Shares(out, [1.0, 3.0]))
    summary = run_step(Shares(out, [1.0, 3.0]))
    assert summary["shards_reused"] == 2 and summary["total"] == 4.0
    assert Shares.calls == {"candidates": 2, "shares": 2}  # nothing ran again
    run_step(Shares(out, [1.0, 5.0]))  # other settings: every stage again
    assert Shares.calls == {"candidates": 4, "shares": 4}


def test_a_failed_stage_rolls_back_and_a_rank_says_what_is_missing(tmp_path):
    with pytest.raises(RuntimeError, match="boom"):
        run_step(Shares(tmp_path / "out", [1.0, 2.0, 3.0], fail_at=1))
    assert not (tmp_path / "out").exists()
    Shares.calls.update(candidates=0, shares=0)
    pending = run_step(Shares(tmp_path / "r", [1.0, 2.0, 3.0]), ExecutorConfig(rank=0, world_size=2))
    assert pending["finalized"] is False and pending["missing"] == [shard_name(1)]
    assert Shares.calls == {"candidates": 2, "shares": 0}  # rank 0's candidates; the second stage waits for every one
