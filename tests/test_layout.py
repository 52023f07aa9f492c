"""The run layout of ss3dctl.run.layout is the one pipelines/loop.mk writes (make -n prints the loop's commands)."""

from __future__ import annotations

import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from ss3dctl.run.layout import PRED_PASSES, RunLayout

REPO = Path(__file__).resolve().parents[1]


def loop_commands(run: Path, targets: list[Path], **settings) -> list[list[str]]:
    """The ss3dctl commands ``make -n -B`` would run to make ``targets`` (argv lists, 'ss3dctl' dropped)."""
    if shutil.which("make") is None:
        pytest.skip("needs make")
    args = {"RUN": run, "DATA": run.parent / "data", "VAL": run.parent / "val", "T": 2, "SS3DCTL": "ss3dctl", "QUIET": "", **settings}
    for name in ("DATA", "VAL"):  # the loop refuses a dataset folder without a manifest; make -n reads nothing in it
        if not str(args[name]).startswith("synth:"):
            Path(args[name]).mkdir(parents=True, exist_ok=True)
            (Path(args[name]) / "manifest.json").touch()
    proc = subprocess.run(["make", "-n", "-B", "--no-print-directory", "-C", str(REPO), *(f"{k}={v}" for k, v in args.items()),
                           *map(str, targets)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.replace("\\\n", " ").splitlines()
    return [shlex.split(line)[1:] for line in lines if line.startswith("ss3dctl ")]


def option(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def outputs(commands: list[list[str]], val: Path) -> dict[tuple, str]:
    """{(step, round, pass): the path it writes} for every command of the loop."""
    out = {}
    for argv in commands:
        step, round_ = argv[0], int(option(argv, "--round") or 0)
        if step == "predict":
            kind = "val" if argv[1] == str(val) else ("nonms" if "--no-nms" in argv else "aug" if "--augment-seed" in argv else "plain")
            out[(step, round_, kind)] = option(argv, "--out")
            if "--no-nms-out" in argv:  # one forward pass writes the plain and the no-NMS predictions
                out[(step, round_, "nonms")] = option(argv, "--no-nms-out")
        elif step == "eval":
            out[(step, round_ if round_ else _round_of(option(argv, "--json")), "")] = option(argv, "--json")
        elif step not in ("synth", "report", "run-init"):  # run-init writes run.json (test_run_json_is_written_by_run_init)
            round_ = round_ if step != "train" else _round_of(option(argv, "--out"))
            out[(step, round_, "")] = option(argv, "--out")
            if "--bank" in argv:
                out[(step, round_, "bank")] = option(argv, "--bank")
            if "--init" in argv:
                out[(step, round_, "init")] = option(argv, "--init")
    return out


def _round_of(path: str) -> int:
    return int(next(p for p in Path(path).parts if p.startswith("round-"))[len("round-"):])


def expected(layout: RunLayout, mine: bool = True) -> dict[tuple, str]:
    sparse = layout.default_sparse
    r0 = layout.round(0)
    want = {("sparsify", 0, ""): sparse, ("pretrain", 0, ""): r0.model, ("predict", 0, "val"): r0.val_pred, ("eval", 0, ""): r0.eval_json,
            ("init-density", 1, ""): layout.d0}
    for t in (1, 2):
        r, before = layout.round(t), layout.round(t - 1)
        # Without mining (MINE=0) a round after the first needs only the no-NMS pass.
        for p in (r.passes if mine or t == 1 else ("nonms",)):
            want[("predict", t, p)] = r.pred(p)
        if t >= 2 and mine:
            want[("mine", t, "")] = r.mined
            want[("mine", t, "bank")] = layout.bank_dir(t - 1, sparse, mine)
        for step, folder in (("break-background", r.broken), ("compose", r.composed)):
            want[(step, t, "")] = folder
            want[(step, t, "bank")] = layout.bank_dir(t, sparse, mine)
        want[("train", t, "")] = r.model
        want[("train", t, "init")] = before.model
        want[("predict", t, "val")] = r.val_pred
        want[("eval", t, "")] = r.eval_json
    return {k: str(v) for k, v in want.items()}


def targets(layout: RunLayout) -> list[Path]:
    return [layout.round(t).eval_json for t in (0, 1, 2)] + [layout.round(2).teacher]


@pytest.mark.parametrize("mine", [True, False])
def test_loop_mk_writes_the_layout(tmp_path, mine):
    layout = RunLayout(tmp_path / "run")
    commands = loop_commands(layout.root, targets(layout), **({} if mine else {"MINE": 0}))
    assert outputs(commands, tmp_path / "val") == expected(layout, mine)


def test_loop_mk_targets_are_the_layout_markers(tmp_path):
    """Each step folder's manifest.json and each model's checkpoints are make targets."""
    layout = RunLayout(tmp_path / "run")
    markers = [layout.run_json, layout.default_sparse / "manifest.json", layout.d0, layout.round(0).student, layout.round(0).teacher]
    for t in (1, 2):
        r = layout.round(t)
        markers += [r.pred(p) / "manifest.json" for p in r.passes]
        markers += [r.mined / "manifest.json"] if t >= 2 else []
        markers += [r.broken / "manifest.json", r.composed / "manifest.json", r.student, r.teacher, r.eval_json]
    for marker in markers:  # make -n fails on a target it has no rule for
        loop_commands(layout.root, [marker])


def test_layout_paths():
    layout = RunLayout(Path("/r"))
    assert layout.round(3).folder == Path("/r/round-03")
    assert layout.round(3).teacher == Path("/r/round-03/model/teacher.pt")
    assert layout.round(1).passes == ("plain", "nonms") and layout.round(2).passes == PRED_PASSES
    assert layout.bank_dir(1, Path("/s")) == Path("/s") and layout.bank_dir(2, Path("/s")) == Path("/r/round-02/mined")
    assert layout.bank_dir(2, Path("/s"), mine=False) == Path("/s")
    assert list(layout.round(2).step_folders()) == ["pred/plain", "pred/aug", "pred/nonms", "mined", "broken", "composed", "val-pred"]


@pytest.mark.parametrize("setting", [None, "student", "teacher"])
def test_loop_scores_the_eval_model(tmp_path, setting):
    """Each round's val predictions come from EVAL_MODEL's checkpoint (the loop's default: the EMA teacher)."""
    from ss3dctl.run.settings import defaults

    layout = RunLayout(tmp_path / "run")
    chosen = setting or defaults()["eval_model"]
    commands = loop_commands(layout.root, [layout.round(0).eval_json, layout.round(2).eval_json], **({"EVAL_MODEL": setting} if setting else {}))
    val_models = {int(option(a, "--round") or 0): option(a, "--model") for a in commands if a[0] == "predict" and a[1] == str(tmp_path / "val")}
    assert val_models == {t: str(layout.round(t).model / f"{chosen}.pt") for t in (0, 2)}
    assert chosen == "teacher" or setting == "student"


def test_loop_refuses_an_unknown_eval_model(tmp_path):
    if shutil.which("make") is None:
        pytest.skip("needs make")
    proc = subprocess.run(["make", "-n", "--no-print-directory", "-C", str(REPO), f"RUN={tmp_path / 'run'}", "EVAL_MODEL=best", "rounds"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "EVAL_MODEL must be one of teacher, student, not 'best'" in proc.stderr


@pytest.mark.parametrize("mine,temporal", [(True, False), (False, False), (True, True)])
def test_the_bank_rule_read_from_a_finished_run_is_the_settings_rule(tmp_path, mine, temporal):
    """bank_dir with the loop's settings (what make uses) and with them read from the run folder
    (report, check-run, the stream) name the same bank in every round of a finished run."""
    layout, sparse = RunLayout(tmp_path / "run"), tmp_path / "run" / "sparse"
    for t in (1, 2, 3):
        r = layout.round(t)
        folders = ([r.mined] if mine and t >= 2 else []) + ([r.refined] if mine and temporal and t >= 2 else [])
        for folder in folders:
            folder.mkdir(parents=True)
            (folder / "manifest.json").write_text('{"step": "mine", "files": []}')
        r.folder.mkdir(parents=True, exist_ok=True)
        r.eval_json.write_text("{}")
    for t in (1, 2, 3):
        assert layout.bank_dir(t, sparse, mine=None, temporal=None) == layout.bank_dir(t, sparse, mine, temporal)
    layout.round(3).eval_json.unlink()
    if mine:  # round 3 unfinished: its bank is what it holds; a mine killed before its manifest holds none yet
        (layout.round(3).mined / "manifest.json").unlink()
        (layout.round(3).refined / "manifest.json").unlink(missing_ok=True)
        assert layout.bank_dir(3, sparse, mine=None, temporal=None) is None
    assert layout.bank_dir(0, sparse, mine=None, temporal=None) is None


def test_layout_banks_prints_the_rule_as_make_spells_it(tmp_path):
    """`ss3dctl layout banks` (loop.mk's one call) prints bank_dir of every round, RUN and SPARSE spelled as given."""
    from click.testing import CliRunner

    from ss3dctl.cli import main

    for mine, temporal in (("1", "0"), ("0", "0"), ("1", "1")):
        result = CliRunner().invoke(main, ["layout", "banks", "--run", "runs/x/", "--sparse", "./data//sp", "--rounds", "3",
                                           "--mine", mine, "--temporal", temporal])
        assert result.exit_code == 0, result.output
        layout = RunLayout(Path("runs/x"))
        want = [layout.bank_dir(t, Path("./data//sp"), mine == "1", temporal == "1") for t in (1, 2, 3)]
        got = result.output.split()
        assert [Path(g) for g in got] == want
        assert got[0] == "./data//sp" and all(g.startswith("runs/x//round-") for g in got[1:] if g != "./data//sp")


def test_run_json_is_written_by_run_init(tmp_path):
    """loop.mk's run.json rule is `ss3dctl run-init` with the run's datasets, T and SIZE (it records their digests)."""
    layout = RunLayout(tmp_path / "run")
    commands = [a for a in loop_commands(layout.root, [layout.run_json], T=3, SIZE="micro") if a[0] == "run-init"]
    assert commands == [["run-init", str(layout.root), "--sparse", str(layout.default_sparse), "--val", str(tmp_path / "val"),
                         "--rounds", "3", "--size", "micro"]]
