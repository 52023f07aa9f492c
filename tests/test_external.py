"""An external detector behind TRAIN_CMD / PREDICT_CMD (ss3dctl.detector.external): the contract as
the commands see it, the predictions it makes, and the one-line refusals of a bad command.

The commands here are small scripts that record what they were given; the built-in detector behind
the same contract (ss3dctl.adapters.builtin) runs the loop in tests/test_external_loop.py."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from ss3dctl.cli import main
from ss3dctl.detector.external import RECORD, external_predict, external_train, read_model
from ss3dctl.engine.progress import set_quiet
from ss3dctl.errors import InputError
from ss3dctl.tables.dataset import iter_scenes
from ss3dctl.tables.predictions import load_predictions

CAR = "Car -1 -1 0.0 100 100 200 200 1.50 1.60 3.90 1.00 1.70 10.00 0.10 {score}"


@pytest.fixture(autouse=True)
def _quiet():
    set_quiet(True)


def script(folder: Path, name: str, body: str) -> str:
    """A Python command that records its arguments and SS3DCTL_* environment to ``calls.jsonl`` first."""
    path = folder / f"{name}.py"
    path.write_text("import json, os, sys\n"
                    f"with open({str(folder / 'calls.jsonl')!r}, 'a') as fh:\n"
                    "    fh.write(json.dumps({'argv': sys.argv[1:], 'env': {k: v for k, v in os.environ.items() if k.startswith('SS3DCTL_')}}) + '\\n')\n"
                    + body)
    return f"{sys.executable} {path}"


def calls(folder: Path) -> list[dict]:
    path = folder / "calls.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


TRAIN = ("root, init, out = sys.argv[1:4]\n"
         "open(os.path.join(out, 'weights.bin'), 'w').write(open(os.path.join(root, 'ImageSets', 'train.txt')).read())\n")
# One Car a scene at 10 m (score 0.9) and one box below the 0.1 threshold.
PREDICT = ("ckpt, root, out = sys.argv[1:4]\n"
           "for i in open(os.path.join(root, 'ImageSets', 'test.txt')).read().split():\n"
           f"    open(os.path.join(out, i + '.txt'), 'w').write({CAR.format(score='0.90')!r} + '\\n' + {CAR.format(score='0.05')!r} + '\\n')\n")


@pytest.fixture
def trained(tmp_path, toy_data_dir):
    cmd = script(tmp_path, "train", TRAIN)
    external_train([toy_data_dir], tmp_path / "m0", cmd, tmp_path / "kitti")
    return tmp_path / "m0"


def test_train_gives_the_command_a_labelled_root_an_empty_out_and_records_the_checkpoint(tmp_path, toy_data_dir):
    cmd = script(tmp_path, "train", TRAIN)
    summary = external_train([toy_data_dir], tmp_path / "m0", cmd, tmp_path / "kitti")
    (call,) = calls(tmp_path)
    root, init, out = call["argv"]
    assert init == "" and call["env"]["SS3DCTL_ROUND"] == "0" and call["env"]["SS3DCTL_INIT"] == ""
    assert call["env"]["SS3DCTL_KITTI_ROOT"] == root and Path(call["env"]["SS3DCTL_WORK"]).is_absolute()
    assert len((Path(root) / "ImageSets" / "train.txt").read_text().split()) == 6
    assert (Path(root) / "ImageSets" / "val.txt").read_text() == ""
    assert any(line.startswith("Car ") for f in (Path(root) / "training" / "label_2").glob("*.txt") for line in f.read_text().splitlines())
    model = read_model(tmp_path / "m0")
    assert model.checkpoint == tmp_path / "m0" / "checkpoint" and (model.checkpoint / "weights.bin").is_file()
    assert list(model.record["files"]) == ["weights.bin"] and model.model_id == summary["model_id"]
    assert not (tmp_path / "m0" / "checkpoint.partial").exists() and not (tmp_path / "m0" / "scratch").exists()
    # A second call with the same inputs does nothing: the command is not run again.
    assert external_train([toy_data_dir], tmp_path / "m0", cmd, tmp_path / "kitti")["skipped"] is True
    assert len(calls(tmp_path)) == 1
    # A round continues from the previous checkpoint folder.
    external_train([toy_data_dir], tmp_path / "m1", cmd, tmp_path / "kitti", init=tmp_path / "m0", round_=1)
    assert calls(tmp_path)[-1]["argv"][1] == str(model.checkpoint.resolve()) and calls(tmp_path)[-1]["env"]["SS3DCTL_ROUND"] == "1"


def test_pretraining_leaves_the_unlabeled_scenes_of_a_sparse_split_out_of_train_txt(tmp_path, toy_data_dir):
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

    sparsify(toy_data_dir, tmp_path / "sparse", SparsifyConfig(labeled_fraction=0.5))
    split = json.loads((tmp_path / "sparse" / "split.json").read_text())
    external_train([tmp_path / "sparse"], tmp_path / "m0", script(tmp_path, "train", TRAIN), tmp_path / "kitti")
    root = Path(calls(tmp_path)[0]["argv"][0])
    names = dict(line.split() for line in (root / "scene_ids.txt").read_text().splitlines())
    assert sorted(names[i] for i in (root / "ImageSets" / "train.txt").read_text().split()) == sorted(split["labeled"])
    assert sorted(names[i] for i in (root / "ImageSets" / "test.txt").read_text().split()) == sorted(split["unlabeled"])


def test_predict_runs_each_pass_and_imports_what_predict_writes(tmp_path, toy_data_dir, trained):
    cmd = script(tmp_path, "predict", PREDICT)
    summary = external_predict(toy_data_dir, trained, tmp_path / "p" / "plain", cmd, tmp_path / "kitti", round_=1,
                               nonms_out=tmp_path / "p" / "nonms", nonms_score_thresh=0.01)
    plain_call, nonms_call = [c for c in calls(tmp_path) if c["env"].get("SS3DCTL_PASS")]
    assert (plain_call["env"]["SS3DCTL_NMS"], plain_call["env"]["SS3DCTL_SCORE_THRESH"]) == ("1", "0.1")
    assert (nonms_call["env"]["SS3DCTL_NMS"], nonms_call["env"]["SS3DCTL_SCORE_THRESH"]) == ("0", "0.01")
    ckpt, root, _ = plain_call["argv"]
    assert ckpt == str((trained / "checkpoint").resolve())
    assert all(line == "DontCare -1 -1 -10 0.00 0.00 0.00 0.00 -1 -1 -1 -1000 -1000 -1000 -10"
               for f in (Path(root) / "testing" / "label_2").glob("*.txt") for line in f.read_text().splitlines())  # no labels
    model_id = read_model(trained).model_id
    plain, nonms = load_predictions(tmp_path / "p" / "plain", round_=1, model_id=model_id), load_predictions(tmp_path / "p" / "nonms")
    assert len(plain) == 6 and all(len(p) == 1 and p.scores[0] == pytest.approx(0.9) for p in plain.values())  # 0.05 < 0.1 dropped
    assert all(len(p) == 2 for p in nonms.values())  # both boxes are above 0.01
    assert summary["passes"][0]["below_min_score"] == 6
    # Camera (x 1.0, y 1.7, z 10.0) -> LiDAR through the default calib: 10 m ahead, 1 m to the right.
    box = next(iter(plain.values())).boxes[0]
    assert box[0] == pytest.approx(10.0, abs=0.3) and box[1] == pytest.approx(-1.0, abs=0.3)
    # A rerun with the same model, root, settings and command reuses the results.
    again = external_predict(toy_data_dir, trained, tmp_path / "p" / "plain", cmd, tmp_path / "kitti", round_=1,
                             nonms_out=tmp_path / "p" / "nonms", nonms_score_thresh=0.01)
    assert [p["results_reused"] for p in again["passes"]] == [True, True]
    assert len([c for c in calls(tmp_path) if c["env"].get("SS3DCTL_PASS")]) == 2


def test_the_augmented_pass_is_ss3dctls_own_A_mapped_back(tmp_path, toy_data_dir, trained):
    from ss3dctl.geometry.augment import scene_augment

    cmd = script(tmp_path, "predict", PREDICT)
    external_predict(toy_data_dir, trained, tmp_path / "aug", cmd, tmp_path / "kitti", round_=2, augment_seed=2)
    (call,) = [c for c in calls(tmp_path) if c["env"].get("SS3DCTL_PASS")]
    assert call["env"]["SS3DCTL_PASS"] == "aug"
    root = Path(call["argv"][1])
    names = dict(line.split() for line in (root / "scene_ids.txt").read_text().splitlines())
    points = {s.scene_id: s.points for s in iter_scenes(toy_data_dir)}
    for kitti_id, sid in names.items():  # the root holds A(P), never P
        a = scene_augment(2, sid, forward_only=True)
        written = np.fromfile(root / "testing" / "velodyne" / f"{kitti_id}.bin", np.float32).reshape(-1, 4)
        np.testing.assert_allclose(written, a.apply_points(points[sid]), atol=1e-5)
    seen, back = load_predictions(tmp_path / "aug", frame="augmented"), load_predictions(tmp_path / "aug", frame="original")
    for sid in seen:
        a = scene_augment(2, sid, forward_only=True)
        np.testing.assert_allclose(back[sid].boxes, a.invert_boxes(seen[sid].boxes.astype(np.float64)), atol=1e-4)


# ---------------------------------------------------------------- bad commands: one line, nothing finished-looking


def cli(*args: str):
    result = CliRunner().invoke(main, ["--quiet", *args])
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    return result, errors


def train_cli(tmp_path, data, cmd, out="m0"):
    return cli("external", "train", str(data), "--out", str(tmp_path / out), "--kitti", str(tmp_path / "kitti"), "--train-cmd", cmd)


def test_a_train_cmd_that_fails_stops_with_one_line_naming_it_and_its_log(tmp_path, toy_data_dir):
    cmd = script(tmp_path, "train", "print('out of GPU memory'); sys.exit(3)\n")
    result, errors = train_cli(tmp_path, toy_data_dir, cmd)
    assert result.exit_code == 2 and len(errors) == 1 and "Traceback" not in result.output
    log = tmp_path / "m0" / "train.log"
    assert "TRAIN_CMD failed (exit status 3)" in errors[0] and cmd in errors[0] and str(log) in errors[0]
    assert "out of GPU memory" in log.read_text()
    assert not (tmp_path / "m0" / RECORD).exists() and not (tmp_path / "m0" / "checkpoint").exists()
    # A rerun with a command that works finishes the folder.
    result, errors = train_cli(tmp_path, toy_data_dir, script(tmp_path, "train", TRAIN))
    assert result.exit_code == 0 and not errors and read_model(tmp_path / "m0").record["files"]


def test_a_train_cmd_that_writes_no_checkpoint_is_refused(tmp_path, toy_data_dir):
    cmd = script(tmp_path, "train", "pass\n")
    result, errors = train_cli(tmp_path, toy_data_dir, cmd)
    assert result.exit_code == 2 and len(errors) == 1
    assert "TRAIN_CMD wrote no checkpoint" in errors[0] and cmd in errors[0] and str(tmp_path / "m0" / "checkpoint.partial") in errors[0]
    assert not (tmp_path / "m0" / RECORD).exists()


def test_a_train_cmd_that_changes_its_input_checkpoint_is_refused(tmp_path, toy_data_dir, trained):
    cmd = script(tmp_path, "train", TRAIN + "open(os.path.join(sys.argv[2], 'weights.bin'), 'a').write('x')\n")
    result, errors = cli("external", "train", str(toy_data_dir), "--out", str(tmp_path / "m1"), "--init", str(trained),
                         "--kitti", str(tmp_path / "kitti"), "--train-cmd", cmd, "--round", "1")
    assert result.exit_code == 2 and len(errors) == 1 and "changed its input checkpoint" in errors[0]
    assert not (tmp_path / "m1" / RECORD).exists()
    # ...and predicting with the changed checkpoint is refused too.
    with pytest.raises(InputError, match="changed since"):
        read_model(trained)


def predict_cli(tmp_path, data, model, cmd):
    return cli("external", "predict", str(data), "--model", str(model), "--out", str(tmp_path / "pred"), "--kitti",
               str(tmp_path / "kitti"), "--predict-cmd", cmd, "--round", "1")


@pytest.mark.parametrize("body, message, names_file", [
    ("sys.exit(1)\n", "PREDICT_CMD failed (exit status 1)", False),
    ("ckpt, root, out = sys.argv[1:4]\nopen(os.path.join(out, '000000.txt'), 'w').write('Car 0.9\\n')\n", "wrote no result file", True),
    ("ckpt, root, out = sys.argv[1:4]\n"
     "for i in open(os.path.join(root, 'ImageSets', 'test.txt')).read().split():\n"
     "    open(os.path.join(out, i + '.txt'), 'w').write('Car -1 -1 0 0 0 1 1 1.5 1.6 3.9 1 1.7 10\\n')\n", "expected 16 columns", True),
    ("ckpt, root, out = sys.argv[1:4]\n"
     "for i in open(os.path.join(root, 'ImageSets', 'test.txt')).read().split():\n"
     f"    open(os.path.join(out, i + '.txt'), 'w').write({CAR.format(score='7.5')!r})\n", "not a probability", True),
], ids=["exit-1", "missing-file", "15-columns", "score-7.5"])
def test_a_bad_predict_cmd_stops_with_one_line_and_writes_no_predictions(tmp_path, toy_data_dir, trained, body, message, names_file):
    cmd = script(tmp_path, "predict", body)
    result, errors = predict_cli(tmp_path, toy_data_dir, trained, cmd)
    assert result.exit_code == 2 and len(errors) == 1 and "Traceback" not in result.output, result.output
    assert message in errors[0] and cmd in errors[0]
    if names_file:  # the file that is missing or does not parse
        assert ".txt" in errors[0] and str(tmp_path / "pred-results") in errors[0]
    assert not (tmp_path / "pred" / "manifest.json").exists() and not (tmp_path / "pred-results.json").exists()
    # A rerun with a good command imports (the bad results are not reused).
    result, errors = predict_cli(tmp_path, toy_data_dir, trained, script(tmp_path, "predict", PREDICT))
    assert result.exit_code == 0 and not errors, result.output
    assert len(load_predictions(tmp_path / "pred")) == 6


def test_predict_refuses_a_model_folder_whose_training_did_not_finish(tmp_path, toy_data_dir):
    (tmp_path / "m0" / "checkpoint.partial").mkdir(parents=True)
    result, errors = predict_cli(tmp_path, toy_data_dir, tmp_path / "m0", "true")
    assert result.exit_code == 2 and len(errors) == 1 and "did not finish" in errors[0]


def test_commands_reach_ss3dctl_through_the_environment(tmp_path, toy_data_dir):
    cmd = script(tmp_path, "train", TRAIN)
    result = CliRunner().invoke(main, ["--quiet", "external", "train", str(toy_data_dir), "--out", str(tmp_path / "m0"), "--kitti",
                                       str(tmp_path / "kitti")], env={"SS3DCTL_TRAIN_CMD": cmd})
    assert result.exit_code == 0, result.output
    assert len(calls(tmp_path)) == 1
    assert os.environ.get("SS3DCTL_TRAIN_CMD") is None


def test_the_loop_settings_of_the_external_detector_default_to_the_library():
    from ss3dctl.detector.external import ExternalConfig
    from ss3dctl.run.settings import defaults

    found = defaults()
    assert found["detector"] == "builtin" and found["train_cmd"] == "" and found["predict_cmd"] == ""
    fov = next(p for p in main.commands["external"].commands["train"].params if p.name == "fov").default
    assert found["external_fov"] == ExternalConfig().fov == fov()


def test_check_run_finds_an_external_checkpoint_that_changed(tmp_path, toy_data_dir):
    from ss3dctl.run.checks import check_run

    model = tmp_path / "run" / "round-00" / "model"
    external_train([toy_data_dir], model, script(tmp_path, "train", TRAIN), tmp_path / "kitti")
    assert not [p for p in check_run(tmp_path / "run")["problems"] if "checkpoint" in p]
    (model / "checkpoint" / "weights.bin").write_text("other weights")
    assert [p for p in check_run(tmp_path / "run")["problems"] if "changed since" in p and str(model / "checkpoint") in p]


def test_the_no_nms_pass_is_imported_with_its_own_cap():
    """The no-NMS pass returns the boxes before NMS (hundreds a scene): the final-box cap of import-predictions
    would refuse it, so it gets a larger one; the other passes keep the final boxes' cap."""
    from ss3dctl.detector.external import NONMS_MAX_PER_SCENE, import_config
    from ss3dctl.steps.import_predictions import ImportConfig

    assert import_config("nonms").max_per_scene == NONMS_MAX_PER_SCENE > ImportConfig().max_per_scene
    assert import_config("plain").max_per_scene == import_config("aug").max_per_scene == ImportConfig().max_per_scene
