"""bench/replay_smoke.py's comparison: what it calls the same output, and what it reports as differing."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from replay_smoke import compare, recorded_steps  # noqa: E402

from ss3dctl.engine.tables_step import write_tables
from ss3dctl.tables.boxes import boxes_to_table, make_boxes


def _boxes(x: float):
    return boxes_to_table(make_boxes(["s"], ["Car"], np.array([[x, 0, -1, 4, 1.6, 1.5, 0.0]])))


def test_identical_outputs_compare_the_same_and_changed_ones_do_not(tmp_path, monkeypatch):
    def made(name: str, x: float) -> Path:  # "o" in a folder of its own: the summaries name the same --out
        (tmp_path / name).mkdir()
        monkeypatch.chdir(tmp_path / name)
        write_tables(Path("o"), "unit", [{"boxes": _boxes(x)}])
        return tmp_path / name / "o"

    a = made("a", 10.0)
    shutil.copytree(a, tmp_path / "b")
    monkeypatch.chdir(tmp_path)
    assert compare(tmp_path / "b", a) == (1, 0, [])
    assert compare(made("c", 10.000001), a) == (0, 1, [])  # rounding only: equal by rows
    d = made("d", 11.0)
    _, _, problems = compare(d, a)
    assert any("column x differs" in p for p in problems), problems
    (d / "extra.json").write_text("{}")
    summary = json.loads((d / "summary.json").read_text())
    (d / "summary.json").write_text(json.dumps({**summary, "rows": {"boxes": 7}}))
    _, _, problems = compare(d, a)
    assert "extra.json: extra" in problems and any(p.startswith("summary.json: rows") for p in problems), problems


def test_recorded_steps_group_one_command_and_find_the_run_prefix(tmp_path):
    def manifest(rel, args, when):
        (tmp_path / rel).mkdir(parents=True)
        (tmp_path / rel / "manifest.json").write_text(json.dumps({"step": args[0], "finished_at": when, "files": [],
                                                                  "command": ["ss3dctl", *args]}))

    manifest("pred/plain", ["predict", "x", "--out", "runs/r/pred/plain", "--no-nms-out", "runs/r/pred/nonms"], "2")
    manifest("pred/nonms", ["predict", "x", "--out", "runs/r/pred/plain", "--no-nms-out", "runs/r/pred/nonms"], "2")
    manifest("sparse", ["sparsify", "d", "--out", "runs/r/sparse"], "1")
    prefix, steps = recorded_steps(tmp_path)
    assert prefix == "runs/r"
    assert [folders for _, folders in steps] == [["sparse"], ["pred/nonms", "pred/plain"]]
