"""make rounds DETECTOR=external: the loop with TRAIN_CMD / PREDICT_CMD in place of the built-in detector.

- the smoke run through the built-in detector's wrapper (ss3dctl.adapters.builtin, which sees only
  the KITTI files) against the built-in path: round AP and bank size, and the wrapper's imported
  predictions against the built-in predict of the same checkpoint;
- a command that fails, writes no checkpoint or writes results that do not parse stops its round
  with one line naming the command and the file, leaves the earlier rounds untouched, and a rerun
  resumes."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def make(*args: str, env: dict | None = None, timeout: int = 2400) -> subprocess.CompletedProcess:
    if shutil.which("make") is None:
        pytest.skip("needs make")
    return subprocess.run(["make", "--no-print-directory", "-C", str(REPO), f"PYTHON={sys.executable}", *args], capture_output=True,
                          text=True, env={**os.environ, "SS3DCTL_QUIET": "1", **(env or {})}, timeout=timeout)


def moderate_ap(run: Path) -> dict[int, dict[str, float]]:
    report = json.loads((run / "report" / "report.json").read_text())
    return {r["round"]: {c: v["3d"]["R40"]["moderate"] for c, v in r["val_ap"].items()} for r in report["rounds"]}


def bank_sizes(run: Path) -> dict[int, int]:
    report = json.loads((run / "report" / "report.json").read_text())
    return {r["round"]: r["bank"]["all"]["instances"] for r in report["rounds"] if "bank" in r}


def assert_same_predictions(ours: Path, theirs: Path, frames=("original",)) -> None:
    """The wrapper's imported predictions equal the built-in predict's, up to the four decimals of a result file."""
    from ss3dctl.tables.predictions import load_predictions

    for frame in frames:
        a, b = load_predictions(ours, frame=frame), load_predictions(theirs, frame=frame)
        assert sorted(a) == sorted(b), frame
        for sid in a:
            order_a, order_b = np.argsort(-a[sid].scores, kind="stable"), np.argsort(-b[sid].scores, kind="stable")
            assert list(a[sid].labels[order_a]) == list(b[sid].labels[order_b])
            np.testing.assert_allclose(a[sid].scores[order_a], b[sid].scores[order_b], atol=1e-4)
            np.testing.assert_allclose(a[sid].boxes[order_a], b[sid].boxes[order_b], atol=2e-3)


@pytest.mark.slow
def test_smoke_through_the_builtin_wrapper_matches_the_builtin_path(tmp_path):
    builtin, external = tmp_path / "builtin", tmp_path / "external"
    for run, extra in ((builtin, []), (external, ["DETECTOR=external"])):
        proc = make("smoke", f"SMOKE_RUN={run}", *extra)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        assert "is sound" in proc.stdout
    assert "external train" in proc.stdout and "ss3dctl.adapters.builtin" in (external / "round-00" / "model" / "train.log").read_text()
    ap_b, ap_e = moderate_ap(builtin), moderate_ap(external)
    assert sorted(ap_b) == sorted(ap_e) == [0, 1, 2]
    for t in ap_b:
        for c in ap_b[t]:
            assert abs(ap_b[t][c] - ap_e[t][c]) <= 0.5, (t, c, ap_b[t][c], ap_e[t][c])
    sizes_b, sizes_e = bank_sizes(builtin), bank_sizes(external)
    assert sorted(sizes_b) == sorted(sizes_e) == [1, 2]
    for t in sizes_b:
        assert abs(sizes_b[t] - sizes_e[t]) <= 0.02 * sizes_b[t], (t, sizes_b[t], sizes_e[t])
    # Training differs run to run; prediction must not: the built-in predict with the wrapper's own
    # checkpoints gives what the wrapper handed back through the KITTI result files.
    for t, options, passes in ((1, ["--no-nms-out", "nonms", "--no-nms-score-thresh", "0.1"], ("plain", "nonms")),
                               (2, ["--augment-seed", "2"], ("aug",))):
        ckpt = external / f"round-{t - 1:02d}" / "model" / "checkpoint" / "teacher.pt"
        out = tmp_path / f"check-{t}"
        args = [sys.executable, "-m", "ss3dctl", "--quiet", "predict", str(external / "sparse"), "--model", str(ckpt), "--round", str(t),
                "--score-thresh", "0.1", "--out", str(out / passes[0])]
        args += [str(out / v) if v == "nonms" else v for v in options]
        proc = subprocess.run(args, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=600)
        assert proc.returncode == 0, proc.stderr[-2000:]
        for p in passes:
            assert_same_predictions(external / f"round-{t:02d}" / "pred" / p, out / p,
                                    frames=("original", "augmented") if p == "aug" else ("original",))
    print("moderate 3D AP R40 builtin", ap_b, "external", ap_e, "bank sizes", sizes_b, sizes_e)


# ---------------------------------------------------------------- bad commands inside the loop

# Fake commands: TRAIN_CMD writes a file; PREDICT_CMD writes no box (an empty file a scene). Each
# misbehaves in round FAIL_ROUND when the environment names how (FAIL).
FAKE_TRAIN = """import os, sys
root, init, out = sys.argv[1:4]
if os.environ.get("FAIL") == "train-exit" and os.environ["SS3DCTL_ROUND"] == os.environ["FAIL_ROUND"]:
    sys.exit(4)
if os.environ.get("FAIL") == "no-checkpoint" and os.environ["SS3DCTL_ROUND"] == os.environ["FAIL_ROUND"]:
    sys.exit(0)
open(os.path.join(out, "weights"), "w").write(os.environ["SS3DCTL_ROUND"])
"""
FAKE_PREDICT = """import os, sys
ckpt, root, out = sys.argv[1:4]
bad = os.environ.get("FAIL") == "bad-results" and os.environ["SS3DCTL_ROUND"] == os.environ["FAIL_ROUND"]
for i in open(os.path.join(root, "ImageSets", "test.txt")).read().split():
    open(os.path.join(out, i + ".txt"), "w").write("Car 0.9 garbage\\n" if bad else "")
"""


def snapshot(folders: list[Path]) -> dict[str, tuple[str, int]]:
    """{file: (sha256, mtime_ns)} of every file under ``folders``."""
    out = {}
    for folder in folders:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                out[str(p)] = (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
    return out


@pytest.mark.slow
def test_a_bad_command_stops_its_round_with_one_line_leaves_earlier_rounds_and_a_rerun_resumes(tmp_path):
    run = tmp_path / "run"
    (tmp_path / "train.py").write_text(FAKE_TRAIN)
    (tmp_path / "predict.py").write_text(FAKE_PREDICT)
    settings = [f"RUN={run}", "DATA=synth:4", "VAL=synth:2", f"SYNTH_DIR={tmp_path}/data", "T=2",
                "DETECTOR=external", f"TRAIN_CMD={sys.executable} {tmp_path / 'train.py'}",
                f"PREDICT_CMD={sys.executable} {tmp_path / 'predict.py'}"]
    proc = make("rounds", *settings)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    earlier = [run / "round-00", run / "round-01", run / "sparse"]
    before = snapshot(earlier)
    assert (run / "round-02" / "eval.json").exists()
    cases = [("train-exit", "TRAIN_CMD failed (exit status 4)", run / "round-02" / "model" / "train.log"),
             ("no-checkpoint", "TRAIN_CMD wrote no checkpoint", run / "round-02" / "model" / "checkpoint.partial"),
             ("bad-results", "wrote results that cannot be imported", run / "round-02" / "pred" / "plain-results")]
    for how, message, named in cases:
        shutil.rmtree(run / "round-02")
        proc = make("rounds", *settings, env={"FAIL": how, "FAIL_ROUND": "2"})
        errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
        assert proc.returncode != 0 and len(errors) == 1, (how, proc.stderr[-3000:])
        command = "train.py" if how != "bad-results" else "predict.py"
        assert message in errors[0] and command in errors[0] and str(named) in errors[0], (how, errors[0])
        assert "Traceback" not in proc.stderr
        assert not (run / "round-02" / "eval.json").exists() and not (run / "round-02" / "model" / "external.json").exists()
        assert snapshot(earlier) == before, how  # nothing of rounds 0 and 1 (or the sparse split) was touched
        proc = make("rounds", *settings)  # the rerun resumes: round 2 finishes, rounds 0 and 1 are not redone
        assert proc.returncode == 0, (how, proc.stdout[-3000:] + proc.stderr[-3000:])
        assert (run / "round-02" / "eval.json").exists() and snapshot(earlier) == before, how
    proc = make("report", f"RUN={run}")
    assert proc.returncode == 0
    assert [r["round"] for r in json.loads((run / "report" / "report.json").read_text())["rounds"]] == [0, 1, 2]


# ---------------------------------------------------------------- the make rules (make -n)


def test_external_loop_runs_external_commands_at_the_builtin_layout(tmp_path):
    from test_layout import loop_commands, option

    from ss3dctl.run.layout import RunLayout

    layout = RunLayout(tmp_path / "run")
    commands = loop_commands(layout.root, [layout.round(t).eval_json for t in (0, 1, 2)], DETECTOR="external")
    assert not [a for a in commands if a[0] in ("pretrain", "train", "predict")]  # no built-in detector command
    trains = [a for a in commands if a[:2] == ["external", "train"]]
    assert [(a[2], option(a, "--init"), option(a, "--out"), option(a, "--round")) for a in trains] == [
        (str(layout.default_sparse), None, str(layout.round(0).model), "0"),
        (str(layout.round(1).composed), str(layout.round(0).model), str(layout.round(1).model), "1"),
        (str(layout.round(2).composed), str(layout.round(1).model), str(layout.round(2).model), "2")]
    written = {}
    for a in commands:
        if a[:2] == ["external", "predict"]:
            assert option(a, "--kitti") == str(layout.root / "kitti")
            t = int(option(a, "--round") or 0)
            model = option(a, "--model")
            dataset = [v for i, v in enumerate(a[2:], 2) if not v.startswith("--") and not a[i - 1].startswith("--")][0]
            if dataset == str(tmp_path / "val"):
                assert model == str(layout.round(t).external)
                written[(t, "val")] = option(a, "--out")
                continue
            assert model == str(layout.round(t - 1).external)
            kind = "nonms" if "--no-nms" in a else "aug" if "--augment-seed" in a else "plain"
            written[(t, kind)] = option(a, "--out")
            if "--no-nms-out" in a:
                written[(t, "nonms")] = option(a, "--no-nms-out")
        elif a[0] in ("mine", "break-background"):
            assert option(a, "--teacher") == str(layout.round(int(option(a, "--round")) - 1).external)
    want = {(t, p): str(layout.round(t).pred(p)) for t in (1, 2) for p in layout.round(t).passes}
    want.update({(t, "val"): str(layout.round(t).val_pred) for t in (0, 1, 2)})
    assert written == want


@pytest.mark.parametrize("settings, message", [
    ({"DETECTOR": "openpcdet"}, "DETECTOR must be one of builtin, external, not 'openpcdet'"),
    ({"DETECTOR": "external", "TRAIN_SOURCE": "both"}, "TRAIN_SOURCE must be composed or broken+bank, not both"),
])
def test_the_loop_refuses_a_detector_setting_it_cannot_run(tmp_path, settings, message):
    if shutil.which("make") is None:
        pytest.skip("needs make")
    proc = subprocess.run(["make", "-n", "--no-print-directory", "-C", str(REPO), f"RUN={tmp_path / 'run'}",
                           *(f"{k}={v}" for k, v in settings.items()), "rounds"], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and message in proc.stderr
