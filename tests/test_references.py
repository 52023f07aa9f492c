"""References between folders carry the referenced content's digest (ss3dctl.engine.refs): a sparse split's
``scenes/_ref.json``, a bank's ``_base.json`` and a run's run.json are refused once it no longer matches."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from helpers import assert_refused as refused, invoke, tree
from ss3dctl.engine.refs import dataset_digest
from ss3dctl.errors import StaleReferenceError
from ss3dctl.run.layout import RunLayout, init_run


def write_toy(out: Path, seed: int, n_scenes: int = 6) -> Path:
    from conftest import toy_dataset
    from ss3dctl.tables.dataset import write_dataset

    scenes, boxes = toy_dataset(n_scenes=n_scenes, seed=seed)
    write_dataset(out, scenes, boxes, per_shard=3)
    return out


@pytest.fixture
def split(tmp_path) -> Path:
    """``data`` (toy scenes) and ``sparse`` (its sparse split, scenes by reference)."""
    write_toy(tmp_path / "data", seed=0)
    r = invoke("sparsify", tmp_path / "data", "--out", tmp_path / "sparse")
    assert r.exit_code == 0, r.output
    return tmp_path / "sparse"


def assert_refused(r, *words, out: Path | None = None) -> str:
    line = refused(r, *words)
    assert out is None or not out.exists()
    return line


def test_the_reference_records_the_scenes_digest(split):
    ref = json.loads((split / "scenes" / "_ref.json").read_text())
    assert ref["dataset"] == "../data" and len(ref["digest"]) == 64


def test_export_refuses_a_split_whose_scenes_were_regenerated(split, tmp_path):
    """The scenes folder regenerated with other settings: export must not write the old labels next to the new points."""
    shutil.rmtree(tmp_path / "data")
    write_toy(tmp_path / "data", seed=5)
    before = tree(tmp_path)
    line = assert_refused(invoke("export", "kitti", split, "--out", tmp_path / "kitti"),
                          f"{split}/scenes/_ref.json", "changed since", f"rerun the step that made {split}", out=tmp_path / "kitti")
    assert "\n" not in line
    for command in (["view", split, "--out", tmp_path / "v.png"], ["pretrain", split, "--out", tmp_path / "m", "--epochs", "1", "--detector-size", "micro"]):
        assert_refused(invoke(*command), "_ref.json", "changed since")
    assert tree(tmp_path) == before
    r = invoke("sparsify", tmp_path / "data", "--out", split)  # the fix the line names
    assert r.exit_code == 0, r.output
    assert invoke("export", "kitti", split, "--out", tmp_path / "kitti").exit_code == 0


def test_a_reference_pointed_at_another_dataset_is_refused(split, tmp_path):
    write_toy(tmp_path / "other", seed=3)
    ref = split / "scenes" / "_ref.json"
    ref.write_text(json.dumps({**json.loads(ref.read_text()), "dataset": "../other"}))
    assert_refused(invoke("export", "kitti", split, "--out", tmp_path / "kitti"), str(ref), "other/scenes changed since", out=tmp_path / "kitti")


def test_a_moved_dataset_of_the_same_content_is_accepted(split, tmp_path):
    shutil.move(tmp_path / "data", tmp_path / "moved")
    ref = split / "scenes" / "_ref.json"
    ref.write_text(json.dumps({**json.loads(ref.read_text()), "dataset": str(tmp_path / "moved")}))
    assert invoke("export", "kitti", split, "--out", tmp_path / "kitti").exit_code == 0


def test_a_reference_without_a_digest_is_refused_naming_the_rerun(split, tmp_path):
    ref = split / "scenes" / "_ref.json"
    ref.write_text(json.dumps({"dataset": "../data"}))  # as written before references carried digests
    assert_refused(invoke("export", "kitti", split, "--out", tmp_path / "kitti"), str(ref), "records no content digest",
                   f"rerun the step that made {split}")


def test_a_bank_base_without_a_digest_is_refused_by_the_same_check(split, tmp_path):
    from ss3dctl.engine.refs import reference
    from ss3dctl.engine.shards import read_table
    from ss3dctl.engine.tables_step import write_tables
    from ss3dctl.tables.bank import resolve_bank

    grown = tmp_path / "grown"
    write_tables(grown, "mine", [{"bank": read_table(split, "bank").slice(0, 0)}], round_=2)
    base = grown / "bank" / "_base.json"
    base.write_text(json.dumps(reference(split, grown, resolve_bank(split).digest)))
    assert resolve_bank(grown).instances == resolve_bank(split).instances
    base.write_text(json.dumps({"dataset": "../sparse"}))
    with pytest.raises(StaleReferenceError, match=f"{base}: records no content digest"):
        resolve_bank(grown)


# ---------------------------------------------------------------- run.json (ss3dctl run-init)


@pytest.fixture
def run(split, tmp_path) -> Path:
    r = invoke("run-init", tmp_path / "run", "--sparse", split, "--val", tmp_path / "data", "--rounds", 2, "--size", "micro")
    assert r.exit_code == 0, r.output
    (tmp_path / "run" / "round-01").mkdir()  # a started run
    return tmp_path / "run"


def test_run_init_records_the_datasets_digests(run, split, tmp_path):
    meta = json.loads((run / "run.json").read_text())
    assert meta == {"sparse": str(split.resolve()), "val": str((tmp_path / "data").resolve()), "rounds": 2, "size": "micro",
                    "digests": {"sparse": dataset_digest(split), "val": dataset_digest(tmp_path / "data")}}
    assert RunLayout(run).sparse() == split.resolve() and RunLayout(run).val() == (tmp_path / "data").resolve()


def test_report_and_check_run_refuse_a_sparse_split_remade_since(run, split, tmp_path):
    r = invoke("sparsify", tmp_path / "data", "--out", split, "--seed", 3, "--per-scene", 2, "--force")
    assert r.exit_code == 0, r.output
    assert_refused(invoke("report", run), f"{run}/run.json", f"{split.resolve()} changed since", "run-init", out=run / "report")
    r = invoke("check-run", run)
    assert r.exit_code == 2 and any(f"{run}/run.json: {split.resolve()} changed since" in line for line in r.stderr.splitlines()), r.stderr
    # run-init does not re-record new content under rounds made from the old, unless --force
    before = (run / "run.json").read_bytes()
    assert_refused(invoke("run-init", run, "--sparse", split, "--val", tmp_path / "data"), f"{run}/run.json", "other content", "--force")
    assert (run / "run.json").read_bytes() == before
    assert invoke("run-init", run, "--sparse", split, "--val", tmp_path / "data", "--force").exit_code == 0
    assert RunLayout(run).sparse() == split.resolve()


def test_a_changed_val_is_refused(run, tmp_path):
    shutil.rmtree(tmp_path / "data")
    write_toy(tmp_path / "data", seed=0, n_scenes=5)  # the sparse split's scenes change with it
    with pytest.raises(StaleReferenceError, match="run.json: .*data changed since"):
        RunLayout(run).val()


def test_a_run_json_without_digests_names_the_run_init_command(run, split, tmp_path):
    (run / "run.json").write_text(json.dumps({"sparse": str(split), "val": str(tmp_path / "data"), "rounds": 2, "size": "micro"}))
    line = assert_refused(invoke("report", run), "records no content digest",
                          f"ss3dctl run-init {run} --sparse {split} --val {tmp_path / 'data'} --rounds 2 --size micro")
    assert "\n" not in line
    init_run(run, split, tmp_path / "data", rounds=2, size="micro")  # what the line says to run
    assert RunLayout(run).sparse() == split.resolve()


def test_run_init_refuses_a_folder_that_is_no_dataset(tmp_path):
    assert_refused(invoke("run-init", tmp_path / "run", "--sparse", tmp_path / "nowhere"), "nowhere: no such folder", out=tmp_path / "run")
