"""``ss3dctl loop``: the settings in one place (ss3dctl/run/settings.py), one config file, the packaged
make rules, the paper preset, data synthesised only for synth:N, the run's record of its settings."""

from __future__ import annotations

import math
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from ss3dctl.cli import main
from ss3dctl.errors import ConfigError
from ss3dctl.run.loop import (EXAMPLES, FORMATS, check_record, example_path, make_command, pipelines_dir, resolve, write_record)
from ss3dctl.run.settings import PRESETS, SETTINGS, defaults, make_text

REPO = Path(__file__).resolve().parents[1]
needs_make = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


def env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}


def cli(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ss3dctl", *map(str, args)], capture_output=True, text=True, env=env(), cwd=cwd, timeout=300)


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def one_error_line(proc_or_result) -> str:
    text = getattr(proc_or_result, "stderr", None) or proc_or_result.output
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, text
    return lines[0]


# ------------------------------------------------------------------ the settings and a config file


def test_every_default_is_of_its_settings_type_and_the_presets_name_settings():
    from ss3dctl.run.settings import BY_KEY, InRun, coerce

    for s in SETTINGS:
        value = s.default_value()
        assert isinstance(value, InRun) or coerce(s, value, "default") == value, s.key
    for name, values in PRESETS.items():
        for key, value in values.items():
            assert coerce(BY_KEY[key], value, name) == value


def test_config_file_then_set_then_aliases(tmp_path):
    cfg = write(tmp_path / "c.toml", 'run = "runs/x"\nrounds = 3\ntau_low = 0.05\nREVISE = false\nmine_flags = "--no-dlf --no-dcs"\n')
    r = resolve(cfg, ["T=4", "size=micro", "max_cls_loss=inf"])
    assert r.values["rounds"] == 4 and r.values["size"] == "micro" and r.values["tau_low"] == 0.05 and r.values["revise"] is False
    assert math.isinf(r.values["max_cls_loss"]) and r.values["mine_flags"] == "--no-dlf --no-dcs"
    assert r.explicit == {"run": str(cfg), "rounds": "--set", "tau_low": str(cfg), "revise": str(cfg), "mine_flags": str(cfg),
                          "size": "--set", "max_cls_loss": "--set"}
    made = r.make_vars()
    assert made["T"] == "4" and made["REVISE"] == "0" and made["MAX_CLS_LOSS"] == "inf" and made["RUN"] == os.path.abspath("runs/x")
    assert made["SPARSE"] == os.path.abspath("runs/x/sparse") and made["SYNTH_DIR"] == os.path.abspath("runs/x/data")
    assert made["DATA"] == "synth:200"  # a synth:N dataset stays what it is; a folder becomes absolute


def test_yaml_config(tmp_path):
    pytest.importorskip("yaml")
    cfg = write(tmp_path / "c.yaml", "rounds: 3\nworld: street\ntemporal: true\n")
    r = resolve(cfg)
    assert (r.values["rounds"], r.values["world"], r.values["temporal"]) == (3, "street", True)
    with pytest.raises(ConfigError, match="rounds is given twice"):
        resolve(write(tmp_path / "d.yaml", "rounds: 3\nrounds: 4\n"))


def test_print_config_round_trips_and_shows_defaults(tmp_path):
    r = CliRunner().invoke(main, ["loop", "--print-config", "--set", "rounds=3", "--set", "preset=paper"])
    assert r.exit_code == 0, r.output
    assert "rounds = 3" in r.output and "[make T; default 10; from --set]" in r.output
    assert "tau_low = 0.01" in r.output and "from the paper preset" in r.output and "max_cls_loss = inf" in r.output
    again = resolve(write(tmp_path / "printed.toml", r.output))
    assert again.absolute() == resolve(sets=["rounds=3", "preset=paper"]).absolute()
    assert {s.key for s in SETTINGS} == set(again.values)


def test_examples_ship_with_the_package_and_resolve():
    assert (pipelines_dir() / "loop.mk").is_file() and (pipelines_dir() / "stream.mk").is_file()
    for name in EXAMPLES:
        r = resolve(example_path(name))
        assert r.explicit and "run" in r.explicit
    smoke = resolve(example_path("smoke")).values
    assert (smoke["data"], smoke["val"], smoke["rounds"], smoke["size"]) == ("synth:10", "synth:10", 2, "micro")
    args = FORMATS["make-args"](resolve(example_path("smoke")))
    assert shlex.split(args)[:3] == ["RUN=runs/smoke", "DATA=synth:10", "VAL=synth:10"]


def test_the_paper_preset_is_the_papers_algorithms():
    paper, default = defaults("paper"), defaults()
    assert math.isinf(paper["max_cls_loss"]) and math.isinf(paper["max_reg_loss"])
    assert (paper["revise"], paper["clutter_guard"], paper["teacher_guard"], paper["fuse_twin"]) == (False, False, False, False)
    assert (paper["tau_low"], paper["margin"], paper["train_source"], paper["motion"], paper["d0_min_score"]) == (0.01, 0.0, "broken+bank", "none", 0.0)
    changed = {k for k in default if paper[k] != default[k]}
    assert changed == set(PRESETS["paper"]) - {"fuse_twin"}  # everything else the default (fuse_twin is off in both)
    # a setting given explicitly still wins over the preset
    assert resolve(sets=["preset=paper", "tau_low=0.1"]).values["tau_low"] == 0.1


# ------------------------------------------------------------------ bad input: one line, exit 2, nothing run


@pytest.mark.parametrize("content, sets, needle", [
    ('rounds = 3\nroundz = 4\n', [], "unknown setting 'roundz' (did you mean 'rounds'?)"),
    ('rounds = "three"\n', [], "rounds must be an integer, got 'three'"),
    ('tau_low = true\n', [], "tau_low must be a number, got True"),
    ('size = "huge"\n', [], "size must be one of micro, tiny, small, got 'huge'"),
    ('workers = 0\n', [], "workers must be >= 1, got 0"),
    ('data = "synth:0"\n', [], "data: 'synth:0' is not synth:N with N >= 1"),
    ('rounds = 3\nrounds = 4\n', [], "rounds is given twice"),
    ('rounds = 3\nT = 4\n', [], "rounds is given twice, as 'rounds' and 'T'"),
    ('[detector]\nsize = "micro"\n', [], "detector: settings are plain values at the top of the file"),
    ('', ["rounds=3", "T=5"], "--set: rounds is given twice"),
    ('', ["revise=maybe"], "revise must be true or false"),
    ('', ["NOEQUALS"], "expected KEY=VALUE"),
])
def test_bad_input_is_one_line_naming_the_key(tmp_path, content, sets, needle):
    cfg = write(tmp_path / "c.toml", content + f'run = "{tmp_path / "run"}"\n' if "run" not in content else content)
    r = CliRunner().invoke(main, ["loop", str(cfg), *[a for s in sets for a in ("--set", s)]])
    assert r.exit_code == 2, r.output
    line = one_error_line(r)
    assert line.startswith("error: ") and needle in line, line
    assert not (tmp_path / "run").exists()


def test_a_dataset_folder_that_is_not_there_is_refused(tmp_path):
    cfg = write(tmp_path / "c.toml", f'run = "{tmp_path / "run"}"\ndata = "{tmp_path / "typo"}"\n')
    r = CliRunner().invoke(main, ["loop", str(cfg)])
    assert r.exit_code == 2 and f"data: {tmp_path / 'typo'}: no dataset there" in one_error_line(r)
    assert not (tmp_path / "typo").exists() and not (tmp_path / "run").exists()
    r = CliRunner().invoke(main, ["loop", str(cfg), "--set", "data=synth:3", "--set", f"val={tmp_path / 'nope'}"])
    assert r.exit_code == 2 and "val: " in one_error_line(r)
    assert not (tmp_path / "run").exists()
    r = CliRunner().invoke(main, ["loop", str(tmp_path / "missing.toml")])
    assert r.exit_code == 2 and "no such config file" in one_error_line(r)


# ------------------------------------------------------------------ the run's record


def test_a_rerun_with_other_settings_is_refused_and_where_it_runs_may_change(tmp_path):
    run = tmp_path / "run"
    first = resolve(sets=[f"run={run}", "rounds=3", "data=synth:5"])
    write_record(first, "rounds")
    assert resolve(run / "config.toml").absolute() == first.absolute()  # the record is a config that continues the run
    check_record(resolve(sets=[f"run={run}", "rounds=3", "data=synth:5", "workers=2", "device=cpu"]), "rounds")  # where, not what
    check_record(resolve(sets=[f"run={run}", "rounds=3", "data=synth:5", "stream_memory=7"]), "rounds")  # the stream's own
    r = CliRunner().invoke(main, ["loop", "--set", f"run={run}", "--set", "rounds=4", "--set", "data=synth:5", "--set", "tau_low=0.2", "--dry-run"])
    assert r.exit_code == 2
    assert "made with other settings" in one_error_line(r) and "rounds, tau_low differ" in one_error_line(r)
    r = CliRunner().invoke(main, ["loop", "--set", f"run={run}", "--set", "preset=paper", "--set", "data=synth:5", "--set", "rounds=3"])
    assert r.exit_code == 2 and "preset, d0_min_score, max_cls_loss" in one_error_line(r)
    # a folder made some other way: its settings are unknown
    other = tmp_path / "other"
    other.mkdir()
    (other / "x").write_text("")
    r = CliRunner().invoke(main, ["loop", "--set", f"run={other}", "--dry-run"])
    assert r.exit_code == 2 and "no config.toml" in one_error_line(r)


# ------------------------------------------------------------------ make reads the same settings


def step_commands(text: str) -> list[list[str]]:
    """The ss3dctl commands in make's output (argv after `python -m ss3dctl [--quiet]`)."""
    out = []
    for line in text.replace("\\\n", " ").splitlines():
        if " -m ss3dctl " in line:
            argv = shlex.split(line)
            argv = argv[argv.index("ss3dctl") + 1:]
            out.append(argv[1:] if argv[:1] == ["--quiet"] else argv)
    return out


def dry_run_commands(*args, cwd) -> list[list[str]]:
    proc = cli("loop", *args, "--dry-run", cwd=cwd)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return step_commands(proc.stdout)


def step(commands, name, round_=None) -> list[str]:
    """The first ``name`` command (of round ``round_``: its --round, or its --out's round folder)."""
    for argv in commands:
        if argv and argv[0] == name and (round_ is None or (value(argv, "--round") if "--round" in argv else None) == str(round_)
                                         or f"round-{round_:02d}" in value(argv, "--out")):
            return argv
    raise AssertionError(f"no {name} command in {commands}")


def value(argv, option) -> str:
    return argv[argv.index(option) + 1]


@needs_make
def test_dry_run_runs_the_packaged_rules_with_every_setting_and_writes_nothing(tmp_path):
    cmds = dry_run_commands("smoke", "--set", f"run={tmp_path / 'run'}", "--set", "rounds=2", cwd=tmp_path)
    assert not (tmp_path / "run").exists()
    synth = step(cmds, "synth")
    assert value(synth, "--scenes") == "10" and value(synth, "--out") == str(tmp_path / "run" / "data" / "train")
    pretrain = step(cmds, "pretrain")
    assert (value(pretrain, "--epochs"), value(pretrain, "--detector-size"), value(pretrain, "--batch-size")) == ("3", "micro", "2")
    assert value(pretrain, "--lr") == make_text(defaults()["pretrain_lr"]) and value(pretrain, "--device") == "auto"


@needs_make
def test_the_paper_preset_reaches_every_step(tmp_path):
    run = tmp_path / "run"
    cmd = make_command(resolve(sets=[f"run={run}", "preset=paper", "rounds=2", "temporal=true"]), str(run / "round-02" / "model" / "student.pt"))
    proc = subprocess.run(cmd[:1] + ["-n", "-B"] + cmd[1:], capture_output=True, text=True, env=env(), cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    cmds = step_commands(proc.stdout)
    mine = step(cmds, "mine", 2)
    assert (value(mine, "--max-cls-loss"), value(mine, "--max-reg-loss")) == ("inf", "inf")
    assert {"--no-revise", "--no-fuse-twin", "--no-clutter-guard", "--no-teacher-guard"} <= set(mine)
    assert value(step(cmds, "init-density"), "--min-score") == "0.0"
    for t in (1, 2):
        broken = step(cmds, "break-background", t)
        assert (value(broken, "--score-thresh"), value(broken, "--margin")) == ("0.01", "0.0")
        assert value(step(cmds, "predict", t), "--no-nms-score-thresh") == "0.01"
        train = step(cmds, "train", t)
        assert value(train, "--source") == "broken+bank" and "--bank" in train
    assert value(step(cmds, "refine-temporal", 2), "--motion") == "none"
    assert not any(a[0] == "compose" for a in cmds)  # a fresh GT-sampling draw at every step instead


@needs_make
def test_the_checkout_makefile_reads_the_settings_module(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.run(["make", "-n", "-B", "--no-print-directory", "-C", str(REPO), f"RUN={run}", "DATA=synth:7", f"PYTHON={sys.executable}",
                           "PRESET=paper", "MARGIN=0.3", str(run / "round-01" / "model" / "student.pt")],
                          capture_output=True, text=True, env=env(), timeout=300)
    assert proc.returncode == 0, proc.stderr
    cmds = step_commands(proc.stdout)
    assert value(step(cmds, "synth"), "--scenes") == "7" and value(step(cmds, "synth"), "--out") == str(run / "data" / "train")
    broken = step(cmds, "break-background", 1)
    assert (value(broken, "--score-thresh"), value(broken, "--margin")) == ("0.01", "0.3")  # the preset, and the command line over it
    pretrain = step(cmds, "pretrain")
    assert value(pretrain, "--epochs") == make_text(defaults()["pretrain_epochs"]) and value(pretrain, "--lr") == make_text(defaults()["pretrain_lr"])


@needs_make
def test_make_with_a_dataset_folder_that_is_not_there_is_one_line(tmp_path):
    for goal in ("rounds", str(tmp_path / "run" / "round-00" / "eval.json")):
        proc = subprocess.run(["make", "--no-print-directory", "-C", str(REPO), goal, f"RUN={tmp_path / 'run'}", f"DATA={tmp_path / 'typo'}",
                               f"PYTHON={sys.executable}"], capture_output=True, text=True, env=env(), timeout=300)
        assert proc.returncode == 2 and f"DATA={tmp_path / 'typo'}: no dataset there" in proc.stderr, proc.stderr
        assert not (tmp_path / "typo").exists() and not (tmp_path / "run").exists()
    assert len(proc.stderr.strip().splitlines()) <= 2  # a file goal: the line, and make's own "Error 2"
    proc = subprocess.run(["make", "--no-print-directory", "-C", str(REPO), "rounds", f"RUN={tmp_path / 'run'}", "TRAIN_SCENES=5",
                           f"PYTHON={sys.executable}"], capture_output=True, text=True, env=env(), timeout=300)
    assert proc.returncode == 2 and "TRAIN_SCENES and VAL_SCENES are gone" in one_error_line(proc)


@needs_make
def test_without_a_venv_install_still_runs_and_the_loop_says_why_not(tmp_path):
    """A fresh clone: the settings cannot be made before `make install` has made the venv."""
    args = ["make", "--no-print-directory", "-C", str(REPO), f"LOOP_SETTINGS_MK={tmp_path / 'settings.mk'}", f"PYTHON={tmp_path / 'no-venv' / 'python'}"]
    proc = subprocess.run(args + ["-n", "install"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "pip install -q torch==2.13.0" in proc.stdout, proc.stderr
    proc = subprocess.run(args + ["rounds"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "the loop's settings could not be read" in proc.stderr, proc.stderr


@needs_make
def test_one_pattern_rule_runs_every_bench():
    def dry(*args):
        proc = subprocess.run(["make", "-n", "--no-print-directory", "-C", str(REPO), f"PYTHON={sys.executable}", *args],
                              capture_output=True, text=True, env=env(), timeout=300)
        return proc.returncode, proc.stdout + proc.stderr

    for name in ("kernels", "scale", "unlabeled", "world"):
        rc, out = dry(f"bench-{name}", "ARGS=--out runs/x")
        assert rc == 0 and f"bench/bench_{name}.py --out runs/x" in out
    rc, out = dry("bench", "ARGS=--rounds 3")
    assert rc == 0 and "bench/bench_loop.py --preset default --rounds 3" in out
    rc, out = dry("bench", "PRESET=paper")
    assert rc == 0 and "bench/bench_loop.py --preset paper" in out
    rc, out = dry("bench-ablation")
    assert rc == 0 and "bench/bench_loop.py --ablation --ablation-rounds 3" in out
    rc, out = dry("bench-world", "BENCH_WORLD_ARGS=--world kind")  # the old per-bench variables would be ignored: refused
    assert rc == 2 and "BENCH_WORLD_ARGS is gone" in out
    proc = subprocess.run(["make", "--no-print-directory", "-C", str(REPO), f"PYTHON={sys.executable}", "bench-nothing"],
                          capture_output=True, text=True, env=env(), timeout=300)
    assert proc.returncode == 2 and "no benchmark bench/bench_nothing.py" in proc.stderr


# ------------------------------------------------------------------ from an installed package


@pytest.mark.slow
@needs_make
def test_the_smoke_config_runs_from_a_fresh_install_outside_the_checkout(tmp_path):
    """A fresh venv outside the checkout, `pip install <checkout>` (not editable), then `ss3dctl loop smoke`
    in an empty folder runs the loop to its report; a rerun with other settings is refused."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q"]
    clean = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    for what in (["torch==2.13.0"], [str(REPO)]):
        proc = subprocess.run(pip + what, capture_output=True, text=True, env=clean, timeout=1800)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    work = tmp_path / "work"
    work.mkdir()
    ss3dctl = str(venv / "bin" / "ss3dctl")
    proc = subprocess.run([ss3dctl, "loop", "smoke"], capture_output=True, text=True, env=clean, cwd=work, timeout=3000)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    run = work / "runs" / "smoke"
    assert (run / "report" / "report.json").is_file() and (run / "round-02" / "eval.json").is_file()
    assert "rounds = 2" in (run / "config.toml").read_text()  # the run keeps its resolved settings
    import_path = subprocess.run([str(venv / "bin" / "python"), "-c", "import ss3dctl; print(ss3dctl.__file__)"], capture_output=True,
                                 text=True, env=clean, cwd=work).stdout
    assert str(REPO) not in import_path  # the installed copy ran, not the checkout
    proc = subprocess.run([ss3dctl, "loop", "smoke", "--set", "train_epochs=3"], capture_output=True, text=True, env=clean, cwd=work, timeout=600)
    assert proc.returncode == 2 and "train_epochs differ" in proc.stderr
