"""check-run and report on a small run folder built by hand, and on each corruption of it.

check-run lists every problem as one line and exits 2; report writes all of its outputs or none and
keeps stderr quiet. One slow test does the same on a real ``make smoke`` run.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from helpers import predictions_table, write_predictions
from ss3dctl.cli import main
from ss3dctl.run.layout import RunLayout, init_run

REPO = Path(__file__).resolve().parents[1]
AP = {c: {"3d": {"R40": {"moderate": v}}} for c, v in (("Car", 50.0), ("Pedestrian", 40.0), ("Cyclist", 30.0))}


def invoke(*args):
    return CliRunner().invoke(main, ["--quiet", *map(str, args)])


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def write_model(folder: Path, detector, losses=(2.0, 1.5)) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    detector.save(folder / "student.pt")
    detector.save(folder / "teacher.pt")
    write_json(folder / "train_config.json", {"kind": "pretrain"})
    lines = [json.dumps({"epoch": i + 1, "loss": v, "seconds": 2.5}) for i, v in enumerate(losses)]
    (folder / "train_log.jsonl").write_text("\n".join(lines) + "\n")
    write_json(folder / "train_summary.json", {"train_seconds": 5.0, "final_loss": losses[-1]})


@pytest.fixture(scope="module")
def built_run(tmp_path_factory) -> Path:
    """RUN/{run.json, data, sparse, round-00/{model, d0.json, eval.json}, round-01/{pred/plain, model, eval.json}}."""
    from conftest import toy_dataset
    from ss3dctl.tables.dataset import read_boxes, write_dataset
    from ss3dctl.detector.fit import TrainConfig

    root = tmp_path_factory.mktemp("built") / "run"
    scenes, boxes = toy_dataset(n_scenes=4)
    write_dataset(root / "data", scenes, boxes, per_shard=2)
    r = invoke("sparsify", root / "data", "--out", root / "sparse")
    assert r.exit_code == 0, r.output
    init_run(root, root / "sparse", root / "data", rounds=1, size="micro")
    layout = RunLayout(root)
    detector = TrainConfig(size="micro").build_detector()
    write_model(layout.round(0).model, detector)
    write_json(layout.d0, {"d0": {"Car": 100.0, "Pedestrian": 20.0, "Cyclist": 30.0}})
    write_json(layout.round(0).eval_json, AP)
    gt = read_boxes(root / "sparse", "gt_boxes")
    gt = gt.take(np.nonzero(np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"]))[0])
    write_predictions(layout.round(1).pred("plain"), [predictions_table(gt.scene_id, gt.label, gt.boxes, np.full(len(gt), 0.9))])
    write_model(layout.round(1).model, detector, losses=(1.4, 1.2))
    write_json(layout.round(1).eval_json, AP)
    return root


@pytest.fixture
def run(built_run, tmp_path) -> Path:
    """A fresh copy of the built run (its run.json pointing at the copy's sparse dataset)."""
    copy = tmp_path / "run"
    shutil.copytree(built_run, copy)
    meta = json.loads((copy / "run.json").read_text())
    write_json(copy / "run.json", {**meta, "sparse": str(copy / "sparse")})
    return copy


def problem_lines(result) -> list[str]:
    assert "Traceback" not in result.output
    lines = result.stderr.splitlines()
    assert all(line.startswith(("problem: ", "error: ")) for line in lines), result.stderr
    return [line for line in lines if line.startswith("problem: ")]


def test_a_sound_run_passes(run):
    r = invoke("check-run", run)
    assert r.exit_code == 0, r.output
    assert "is sound" in r.stdout and r.stderr == ""
    assert "4 checkpoints" in r.stdout


def first_part(folder: Path) -> Path:
    return sorted(folder.glob("*/part-*.parquet"))[0]


def truncate(path: Path, size: int) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:size])


def append(path: Path, text: str) -> None:
    with open(path, "a") as fh:
        fh.write(text)


def copy_part(source: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(source, target)


# name: (what is done to the run, the file named in the one problem line, what the line says)
CORRUPTIONS = {
    "garbled manifest": (lambda run: (run / "sparse/manifest.json").write_text('{"files": ['), "sparse/manifest.json", "not valid JSON"),
    "garbled run.json": (lambda run: (run / "run.json").write_text("{sparse"), "run.json", "not valid JSON"),
    "garbled train log": (lambda run: append(run / "round-00/model/train_log.jsonl", '{"epoch": 3, "lo'), "round-00/model/train_log.jsonl",
                          "line 3 is not valid JSON"),
    "step folder without manifest": (lambda run: (run / "round-01/pred/plain/manifest.json").unlink(), "round-01/pred/plain",
                                     "without manifest.json"),
    "teacher.pt cut to 1000 bytes": (lambda run: truncate(run / "round-00/model/teacher.pt", 1000), "round-00/model/teacher.pt",
                                     "not a readable checkpoint"),
    "d0.json is [1,": (lambda run: (run / "round-00/d0.json").write_text("[1,"), "round-00/d0.json", "not valid JSON"),
    "d0.json without d0": (lambda run: write_json(run / "round-00/d0.json", {"d0": {"Car": -1}}), "round-00/d0.json",
                           "not an init-density file"),
    "listed part missing": (lambda run: first_part(run / "round-01/pred/plain").unlink(), "round-01/pred/plain/manifest.json",
                            "which is missing"),
    "unlisted part": (lambda run: copy_part(first_part(run / "data"), run / "round-01/pred/plain/boxes/part-00000.parquet"),
                      "round-01/pred/plain/boxes/part-00000.parquet", "not listed in"),
    "non-finite loss": (lambda run: (run / "round-01/model/train_log.jsonl").write_text('{"epoch": 1, "loss": NaN}\n'),
                        "round-01/model/train_log.jsonl", "non-finite training loss"),
    "model without teacher": (lambda run: (run / "round-01/model/teacher.pt").unlink(), "round-01/model", "without teacher.pt"),
    "summary not an object": (lambda run: (run / "sparse/summary.json").write_text("[]"), "sparse/summary.json", "not a JSON object"),
    "trained round without eval": (lambda run: (run / "round-01/eval.json").unlink(), "round-01", "has a model but no eval.json"),
}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_each_corruption_is_one_line_and_exit_2(run, name):
    corrupt, where, says = CORRUPTIONS[name]
    corrupt(run)
    r = invoke("check-run", run)
    assert r.exit_code == 2, r.output
    lines = problem_lines(r)
    assert len(lines) == 1, lines
    assert f"{run}/{where}" in lines[0] and says in lines[0], lines[0]
    assert r.stderr.splitlines()[-1] == f"error: {run}: 1 problem(s) found"


def test_a_changed_part_file_is_caught_by_its_checksum(run):
    part = first_part(run / "sparse")
    data = bytearray(part.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte inside the data pages
    part.write_bytes(bytes(data))
    r = invoke("check-run", run)
    assert r.exit_code == 2
    assert any(f"{part}: its sha256 differs" in line for line in problem_lines(r))


def test_every_problem_is_listed(run):
    for name in ("garbled run.json", "teacher.pt cut to 1000 bytes", "d0.json is [1,", "step folder without manifest"):
        CORRUPTIONS[name][0](run)
    r = invoke("check-run", run)
    assert r.exit_code == 2
    lines = problem_lines(r)
    assert len(lines) == 4, lines
    assert r.stderr.splitlines()[-1].endswith("4 problem(s) found")


def test_check_run_of_a_missing_folder(tmp_path):
    r = invoke("check-run", tmp_path / "nope")
    assert r.exit_code == 2 and r.stderr.strip() == f"error: {tmp_path / 'nope'}: no such run folder"


# ---------------------------------------------------------------- report


def report_files(run: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((run / "report").iterdir())} if (run / "report").exists() else {}


def hidden_leftovers(run: Path) -> list[Path]:
    return [p for p in run.rglob(".*") if p.is_dir() or p.name.startswith(".report")]


def test_report_writes_everything_with_a_quiet_stderr(run):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a matplotlib warning would fail the command
        r = invoke("report", run)
    assert r.exit_code == 0, r.output
    assert r.stderr == ""
    files = report_files(run)
    assert set(files) == {"report.json", "ap_rounds.png", "bank_quality.png"}
    report = json.loads(files["report.json"])
    assert report["pictures"] == [str(run / "report" / n) for n in ("ap_rounds.png", "bank_quality.png")]
    assert [r["round"] for r in report["rounds"]] == [0, 1]
    assert not hidden_leftovers(run)


def test_report_of_round_0_only_draws_no_empty_legend(run):
    """The bank panel has nothing to plot before round 1: legend() on it warned on stderr."""
    shutil.rmtree(run / "round-01")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = invoke("report", run)
    assert r.exit_code == 0, r.output
    assert r.stderr == ""


def test_report_on_a_garbled_run_json_is_one_line_and_writes_nothing(run):
    (run / "run.json").write_text("{sparse")
    r = invoke("report", run)
    assert r.exit_code == 2
    assert r.stderr.strip() == f"error: {run}/run.json: not valid JSON (Expecting property name enclosed in double quotes: line 1 column 2 (char 1))"
    assert not (run / "report").exists() and not hidden_leftovers(run)


def test_a_failed_report_leaves_the_previous_one_untouched(run, monkeypatch):
    assert invoke("report", run).exit_code == 0
    before = report_files(run)

    def fails(*args, **kwargs):
        raise RuntimeError("drawing failed")

    # the AP plot is drawn (into the temp folder) before the stages picture fails
    monkeypatch.setattr("ss3dctl.run.report.plot_stages", fails)
    (run / "round-01" / "eval.json").write_text(json.dumps({**AP, "Car": {"3d": {"R40": {"moderate": 99.0}}}}))
    r = invoke("report", run)
    assert r.exit_code == 2 and len(r.stderr.splitlines()) == 1 and "drawing failed" in r.stderr
    assert report_files(run) == before
    assert not hidden_leftovers(run)


def test_a_failed_first_report_writes_nothing(run, monkeypatch):
    def fails(*args, **kwargs):
        raise RuntimeError("drawing failed")

    monkeypatch.setattr("ss3dctl.run.report.plot_stages", fails)
    assert invoke("report", run).exit_code == 2
    assert not (run / "report").exists() and not hidden_leftovers(run)


def test_report_shows_the_seconds_of_each_step(run):
    layout = RunLayout(run)
    manifest = layout.round(1).pred("plain") / "manifest.json"
    write_json(manifest, {**json.loads(manifest.read_text()), "seconds": 7.25})
    # eval.json records no seconds: its time is the gap to the artifact finished before it (training)
    t0 = layout.round(1).model.joinpath("train_summary.json").stat().st_mtime
    os.utime(manifest, (t0 - 10.0, t0 - 10.0))
    os.utime(layout.round(1).eval_json, (t0 + 4.0, t0 + 4.0))
    r = invoke("report", run)
    assert r.exit_code == 0, r.output
    report = json.loads((run / "report" / "report.json").read_text())
    r0, r1 = (entry["seconds"] for entry in report["rounds"])
    assert r0["steps"]["pretrain"] == 5.0  # train_summary.json's train_seconds
    assert r1["steps"]["predict-plain"] == 7.25 and r1["steps"]["train"] == 5.0
    assert r1["steps"]["eval"] == pytest.approx(4.0, abs=0.01) and "eval" in r1["estimated"]
    assert "predict-plain" not in r1["estimated"]
    table = r.stdout[r.stdout.index("seconds per step"):]
    assert "predict-plain" in table and "7.2" in table and "~4.0" in table


def test_train_seconds_fall_back_to_the_log(run):
    from ss3dctl.run.report import step_seconds

    layout = RunLayout(run)
    (layout.round(1).model / "train_summary.json").unlink()
    assert step_seconds(layout)[1]["steps"].get("train") is None  # no summary: training did not finish
    write_json(layout.round(1).model / "train_summary.json", {"final_loss": 1.2})
    assert step_seconds(layout)[1]["steps"]["train"] == 5.0  # 2 epochs x 2.5 s from train_log.jsonl


# ---------------------------------------------------------------- a real run


@pytest.mark.slow
def test_check_run_and_report_on_a_smoke_run(tmp_path):
    """make smoke, then: sound; report with a quiet stderr; the reported corruptions each caught."""
    if shutil.which("make") is None:
        pytest.skip("needs make")
    run = tmp_path / "smoke"
    env = dict(os.environ, SS3DCTL_QUIET="1")
    proc = subprocess.run(["make", "--no-print-directory", "-C", str(REPO), "smoke", f"SMOKE_RUN={run}", f"PYTHON={sys.executable}"],
                          capture_output=True, text=True, env=env, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "is sound" in proc.stdout
    report = subprocess.run([sys.executable, "-m", "ss3dctl", "report", str(run)], capture_output=True, text=True, timeout=600)
    assert report.returncode == 0 and report.stderr == "", report.stderr
    assert "seconds per step" in report.stdout
    layout = RunLayout(run)
    truncate(layout.round(1).teacher, 1000)
    layout.d0.write_text("[1,")
    (layout.round(2).broken / "manifest.json").unlink()
    (layout.round(2).mined / "manifest.json").write_text("{")
    r = invoke("check-run", run)
    assert r.exit_code == 2
    lines = problem_lines(r)
    assert len(lines) == 4, lines
    for where in (layout.round(1).teacher, layout.d0, layout.round(2).broken, layout.round(2).mined / "manifest.json"):
        assert any(str(where) in line for line in lines), where


def test_a_referenced_dataset_outside_the_run_is_checked(run, tmp_path):
    """sparse/scenes refers to the dataset it was made from; moved out of the run, it is still verified."""
    from ss3dctl.engine.shards import REF_FILE

    shutil.move(run / "data", tmp_path / "elsewhere")
    ref = run / "sparse" / "scenes" / REF_FILE
    write_json(ref, {**json.loads(ref.read_text()), "dataset": str(tmp_path / "elsewhere")})
    assert invoke("check-run", run).exit_code == 0
    (tmp_path / "elsewhere" / "manifest.json").write_text("{")
    r = invoke("check-run", run)
    assert r.exit_code == 2
    assert problem_lines(r) == [f"problem: {tmp_path}/elsewhere/manifest.json: not valid JSON (Expecting property name enclosed in "
                                "double quotes: line 1 column 2 (char 1))"]
    write_json(ref, {**json.loads(ref.read_text()), "dataset": str(tmp_path / "gone")})
    r = invoke("check-run", run)
    assert r.exit_code == 2 and f"refers to {tmp_path}/gone/scenes, which does not exist" in problem_lines(r)[0]


def test_a_sparse_dataset_outside_the_run_is_checked(run, tmp_path):
    shutil.move(run / "sparse", tmp_path / "sparse")
    shutil.move(run / "data", tmp_path / "data")  # sparse/scenes refers to it by a relative path
    write_json(run / "run.json", {**json.loads((run / "run.json").read_text()), "sparse": str(tmp_path / "sparse")})
    assert invoke("check-run", run).exit_code == 0
    first_part(tmp_path / "sparse").unlink()
    r = invoke("check-run", run)
    assert r.exit_code == 2 and "which is missing" in problem_lines(r)[0]
    write_json(run / "run.json", {"sparse": str(tmp_path / "nowhere")})
    r = invoke("check-run", run)
    assert problem_lines(r) == [f"problem: {run}/run.json: its sparse dataset {tmp_path}/nowhere does not exist"]
