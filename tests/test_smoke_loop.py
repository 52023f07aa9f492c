"""The smoke run: the whole SS3D++ loop through make on 10 synthetic scenes, 2 rounds.

It checks that every step ran, every artifact passes its schema, the bank only grows, the report
holds one entry per round, and that the training loss falls.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_make_smoke_runs_the_loop(tmp_path):
    if shutil.which("make") is None:
        pytest.skip("needs make")
    run = tmp_path / "smoke"
    env = dict(os.environ, SS3DCTL_QUIET="1")
    # The loop runs `$(PYTHON) -m ss3dctl`: this interpreter, so no console script on PATH is needed.
    make = ["make", "--no-print-directory", "-C", str(REPO), f"PYTHON={sys.executable}", "smoke", f"SMOKE_RUN={run}"]
    proc = subprocess.run(make,
                          capture_output=True, text=True, env=env, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "is sound" in proc.stdout
    report = json.loads((run / "report" / "report.json").read_text())
    assert [r["round"] for r in report["rounds"]] == [0, 1, 2]
    for entry in report["rounds"][1:]:
        assert "val_ap" in entry and "bank" in entry and "removal" in entry
        assert set(entry["val_ap"]) == {"Car", "Pedestrian", "Cyclist"}
    assert [r["scored_model"] for r in report["rounds"]] == ["teacher"] * 3  # EVAL_MODEL's default
    assert "val AP scored by: 0 teacher  1 teacher  2 teacher" in proc.stdout
    sizes = [r["bank"]["all"]["instances"] for r in report["rounds"][1:]]
    assert sizes == sorted(sizes) and sizes[0] > 0
    for png in ("ap_rounds.png", "bank_quality.png", "stages.png"):
        assert (run / "report" / png).read_bytes()[:4] == b"\x89PNG"
    assert (run / "round-02" / "mined" / "histograms.png").exists()
    # the loss falls during pretraining
    log = [json.loads(line) for line in (run / "round-00" / "model" / "train_log.jsonl").read_text().splitlines()]
    assert log[-1]["loss"] < log[0]["loss"]
    # a rerun does nothing new: every step is complete
    again = subprocess.run(make,
                           capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    # make echoes each command it runs ("... -m ss3dctl --quiet pretrain ..."); the report's table of
    # seconds per step also names the steps, so look for commands, not for the words.
    step_commands = re.compile(r"ss3dctl (?:--quiet )?(pretrain|train|predict|mine|break-background|compose)\b")
    assert {"pretrain", "break-background"} <= set(step_commands.findall(proc.stdout))  # the pattern sees the first run's
    assert step_commands.findall(again.stdout) == []
