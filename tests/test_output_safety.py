"""Outputs a second writer, a careless --force or a umask cannot damage.

- The output lock (ss3dctl.engine.lock): two real processes writing one --out (``synth``, ``export
  kitti``) started close together: exactly one runs, the other exits 2 with one line and touches
  nothing, and the output verifies and reads; a killed writer's lock is taken over; ranks do not
  exclude each other; single-file outputs and training run folders are locked too.
- ``--force`` removes only a folder ss3dctl made or an empty one, never the working directory or
  a folder holding it, nor a symbolic link or a file.
- Every file follows the umask (Parquet, JSON, checkpoints, KITTI files), under two umasks.

:func:`writer_pair` and :func:`force_cases` / :func:`run_force_case` are shared with
``bench/bench_faults.py`` (its concurrent-writer and --force kinds).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest
from click.testing import CliRunner

from ss3dctl.cli import main
from ss3dctl.engine.lock import OutputLock, lock_path
from ss3dctl.errors import OutputBusyError

REPO = Path(__file__).resolve().parents[1]
SLOW_SHARDS = 0.4  # seconds each shard of a pair's processes waits (the kill-rerun hook): the runs overlap
SYNTH = ("synth", "--scenes", "4", "--per-shard", "1", "--azimuth-fov", "60", "--frames-per-sequence", "2")


def _env(hook: Path | None = None) -> dict:
    paths = ([str(hook)] if hook else []) + [str(REPO)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(paths), SS3DCTL_QUIET="1")
    if hook:
        env["SS3DCTL_TEST_SHARD_DELAY"] = str(SLOW_SHARDS)
    return env


def shard_hook(root: Path) -> Path:
    """The kill-rerun test's sitecustomize (it slows every shard) in ``root/hook``."""
    from test_kill_rerun import SITECUSTOMIZE

    hook = Path(root) / "hook"
    hook.mkdir(parents=True, exist_ok=True)
    (hook / "sitecustomize.py").write_text(SITECUSTOMIZE)
    return hook


def ss3dctl(*args, cwd: Path | None = None, hook: Path | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ss3dctl", *map(str, args), "--quiet"], cwd=cwd, env=_env(hook),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def tree_digest(folder: Path) -> dict[str, str]:
    folder = Path(folder)
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(folder.rglob("*"))}


def output_reads(out: Path) -> str:
    """'' when ``out`` is a sound step output (manifest agrees with every file, every table reads),
    else the problem."""
    from ss3dctl.engine.shards import list_shards, read_shard, verify_folder
    from ss3dctl.errors import SS3DError

    try:
        folder = verify_folder(out)
        for table in sorted({Path(e["path"]).parts[0] for e in folder.manifest["files"]}):
            for shard in list_shards(out, table):
                read_shard(shard, table)
    except SS3DError as exc:
        return str(exc)
    return ""


# ---------------------------------------------------------------- two writers of one output


@dataclass
class PairOutcome:
    held: bool
    kind: str  # "one refused" or "in turn" (the second started after the first ended)
    problem: str = ""


def writer_pair(args: tuple, out: Path, offset: float, hook: Path, check: Callable[[Path], str] = output_reads,
                cwd: Path | None = None) -> PairOutcome:
    """Start ``ss3dctl ARGS --out OUT`` twice, ``offset`` seconds apart. It holds when each exits 0,
    or 2 with the one busy line, at least one exits 0, and the output is sound (``check``)."""
    first = ss3dctl(*args, "--out", out, hook=hook, cwd=cwd)
    time.sleep(offset)
    second = ss3dctl(*args, "--out", out, hook=hook, cwd=cwd)
    results = []
    for proc in (first, second):
        _, err = proc.communicate(timeout=300)
        results.append((proc.returncode, err.strip().splitlines()))
    problems = []
    for code, lines in results:
        if code == 2 and not (len(lines) == 1 and "another ss3dctl run is writing it" in lines[0]):
            problems.append(f"exit 2 with {lines[-3:]}")
        elif code not in (0, 2):
            problems.append(f"exit {code}: {lines[-2:]}")
    codes = sorted(code for code, _ in results)
    if codes[0] != 0:
        problems.append("no run finished")
    broken = check(out)
    if broken:
        problems.append(f"broken output: {broken}")
    if lock_path(out).exists():
        problems.append("the lock file outlived both runs")
    return PairOutcome(not problems, "one refused" if codes == [0, 2] else "in turn", "; ".join(problems))


@pytest.fixture(scope="module")
def hook(tmp_path_factory) -> Path:
    return shard_hook(tmp_path_factory.mktemp("hook"))


@pytest.mark.slow
def test_two_synth_runs_on_one_out_one_is_refused_and_the_output_reads(tmp_path, hook):
    outcome = writer_pair(SYNTH, tmp_path / "s", 0.3, hook)
    assert outcome.held, outcome.problem
    assert outcome.kind == "one refused"
    result = CliRunner().invoke(main, ["sparsify", str(tmp_path / "s"), "--out", str(tmp_path / "sp"), "--quiet"])
    assert result.exit_code == 0, result.output


@pytest.mark.slow
def test_two_exports_to_one_root_one_is_refused_and_the_export_is_complete(tmp_path, hook, toy_data_dir):
    outcome = writer_pair(("export", "kitti", toy_data_dir), tmp_path / "k", 0.3, hook, check=kitti_export_sound)
    assert outcome.held, outcome.problem
    assert outcome.kind == "one refused"


def kitti_export_sound(root: Path) -> str:
    """'' when every file export's manifest lists is there with its sha256, and every scene has its four files."""
    from ss3dctl.engine.shards import verify_folder
    from ss3dctl.errors import SS3DError

    try:
        verify_folder(root)
        for sidecar in sorted((root / "_shards").glob("*.json")):
            for rel, entry in json.loads(sidecar.read_text())["files"].items():
                if hashlib.sha256((root / rel).read_bytes()).hexdigest() != entry["sha256"]:
                    return f"{rel} differs from its shard record"
        names = [line.split()[0] for line in (root / "scene_ids.txt").read_text().splitlines()]
        for name in names:
            for folder, ext in (("velodyne", "bin"), ("calib", "txt"), ("label_2", "txt"), ("image_2", "png")):
                if not (root / "training" / folder / f"{name}.{ext}").is_file():
                    return f"training/{folder}/{name}.{ext} is missing"
    except (SS3DError, OSError, ValueError, KeyError) as exc:
        return str(exc)
    return ""


def _holder(target: Path) -> subprocess.Popen:
    """Another process holding ``target``'s lock until its stdin closes."""
    code = ("import sys; from ss3dctl.engine.lock import OutputLock\n"
            f"with OutputLock({str(target)!r}):\n    print('held', flush=True); sys.stdin.read()")
    proc = subprocess.Popen([sys.executable, "-c", code], env=_env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_refused_writer_touches_nothing_of_the_running_ones(tmp_path, toy_data_dir):
    """While another process holds --out (its half-written files, temp files and all), a second
    writer (even with --force) exits 2 with one line and leaves every file as it was."""
    out = tmp_path / "out"
    (out / "scenes").mkdir(parents=True)
    (out / "_step.json").write_text('{"step": "sparsify", "round": -1}\n')
    (out / "scenes" / "part-00000.parquet").write_bytes(b"half")
    (out / "scenes" / ".part-00001.parquet.abcdef01-1.x.tmp").write_bytes(b"writing")
    before = tree_digest(out)
    holder = _holder(out)
    try:
        for argv in (["sparsify", str(toy_data_dir), "--out", str(out)], ["synth", "--scenes", "1", "--out", str(out), "--force"]):
            result = CliRunner().invoke(main, [*argv, "--quiet"])
            lines = result.output.strip().splitlines()
            assert result.exit_code == 2 and len(lines) == 1 and "another ss3dctl run is writing it" in lines[0], result.output
            assert f"pid {holder.pid}" in lines[0]
            assert tree_digest(out) == before
    finally:
        holder.communicate("")
    assert not lock_path(out).exists()
    result = CliRunner().invoke(main, ["synth", "--scenes", "1", "--out", str(out), "--force", "--quiet"])  # then it may
    assert result.exit_code == 0, result.output


def test_a_killed_writers_lock_is_taken_over(tmp_path):
    out = tmp_path / "s"
    holder = _holder(out)
    holder.kill()
    holder.wait()
    assert lock_path(out).exists()  # left behind, its flock gone with the process
    result = CliRunner().invoke(main, ["synth", "--scenes", "1", "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    assert not lock_path(out).exists()


def test_stale_lock_by_pid_where_there_is_no_flock(tmp_path):
    """Without flock the recorded pid decides: a dead pid of this host is taken over, a live one refused."""
    import socket

    out = tmp_path / "o"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock_path(out).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname()}))
    lock = OutputLock(out)
    lock._acquire_by_pid()
    assert json.loads(lock_path(out).read_text())["pid"] == os.getpid()
    lock.release()
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        for host in (socket.gethostname(), "another-host"):
            lock_path(out).write_text(json.dumps({"pid": alive.pid if host != "another-host" else 1, "host": host}))
            with pytest.raises(OutputBusyError, match="another ss3dctl run is writing it"):
                OutputLock(out)._acquire_by_pid()
    finally:
        alive.kill()
        alive.wait()


def test_ranks_have_their_own_locks(tmp_path):
    out = tmp_path / "o"
    with OutputLock(out, 0, 2), OutputLock(out, 1, 2):
        with pytest.raises(OutputBusyError):
            OutputLock(out, 1, 2).acquire()
    with OutputLock(out):
        with pytest.raises(OutputBusyError):
            OutputLock(tmp_path / "x" / ".." / "o").acquire()  # another spelling of the same output


def test_a_refused_lock_leaves_no_folder_behind(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    holder = OutputLock(tmp_path / "a" / "b" / "out")
    with holder:
        assert (tmp_path / "a" / "b").is_dir()
    assert not (tmp_path / "a").exists()  # the parents the lock made go with it when nothing stayed there


def test_single_file_outputs_and_run_folders_are_locked(tmp_path, toy_data_dir):
    from ss3dctl.detector.fit import TrainConfig

    d0 = tmp_path / "d0.json"
    model = tmp_path / "model"
    TrainConfig(size="micro").build_detector().save(tmp_path / "m.pt")
    commands = {
        d0: ["init-density", str(toy_data_dir), "--dataset", str(toy_data_dir), "--out", str(d0)],
        tmp_path / "ap.json": ["eval", "--gt", str(toy_data_dir), "--pred", str(toy_data_dir), "--json", str(tmp_path / "ap.json")],
        model: ["pretrain", str(toy_data_dir), "--out", str(model), "--epochs", "1", "--detector-size", "micro"],
        tmp_path / "round": ["train", str(toy_data_dir), "--init", str(tmp_path / "m.pt"), "--out", str(tmp_path / "round")],
    }
    for target, argv in commands.items():
        with OutputLock(target):
            result = CliRunner().invoke(main, [*argv, "--quiet"])
        lines = result.output.strip().splitlines()
        assert result.exit_code == 2 and len(lines) == 1 and "another ss3dctl run is writing it" in lines[0], (argv[0], result.output)
        assert not target.exists()


# ---------------------------------------------------------------- --force


@dataclass(frozen=True)
class ForceCase:
    name: str
    setup: Callable[[Path], tuple[list[str], Path]]  # sandbox -> (argv, cwd)
    refused: bool = True  # else: --force replaces it (an ss3dctl output of another step)


def _parent_of_cwd(box: Path):
    (box / "p" / "a").mkdir(parents=True)
    (box / "p" / "keep.txt").write_text("keep")
    return ["synth", "--scenes", "1", "--out", "..", "--force"], box / "p" / "a"


def _cwd_itself(box: Path):
    (box / "p").mkdir()
    (box / "p" / "_step.json").write_text('{"step": "sparsify", "round": -1}\n')  # even an ss3dctl output
    (box / "p" / "keep.txt").write_text("keep")
    return ["synth", "--scenes", "1", "--out", ".", "--force"], box / "p"


def _cwd_via_symlink(box: Path):
    (box / "real" / "a").mkdir(parents=True)
    (box / "real" / "keep.txt").write_text("keep")
    (box / "link").symlink_to(box / "real")
    return ["synth", "--scenes", "1", "--out", str(box / "link" / "a" / ".."), "--force"], box / "real" / "a"


def _symlink(box: Path):
    (box / "real").mkdir()
    (box / "real" / "_step.json").write_text('{"step": "sparsify", "round": -1}\n')
    (box / "alias").symlink_to(box / "real")
    return ["synth", "--scenes", "1", "--out", "alias", "--force"], box


def _user_folder(box: Path):
    (box / "mine").mkdir()
    (box / "mine" / "thesis.tex").write_text("years of work")
    return ["synth", "--scenes", "1", "--out", "mine", "--force"], box


def _a_file(box: Path):
    (box / "notes.txt").write_text("notes")
    return ["synth", "--scenes", "1", "--out", "notes.txt", "--force"], box


def _other_step(box: Path):
    CliRunner().invoke(main, ["synth", "--scenes", "1", "--out", str(box / "old"), "--quiet"])
    return ["synth", "--scenes", "2", "--out", "old", "--force"], box


def force_cases() -> list[ForceCase]:
    return [ForceCase("--out .. (the parent of the working directory)", _parent_of_cwd),
            ForceCase("--out . (the working directory, an ss3dctl output)", _cwd_itself),
            ForceCase("--out through a symbolic link to the working directory's parent", _cwd_via_symlink),
            ForceCase("--out a symbolic link to an ss3dctl output", _symlink),
            ForceCase("--out a folder of the user's files", _user_folder),
            ForceCase("--out a file", _a_file),
            ForceCase("--out another step's output (replaced)", _other_step, refused=False)]


def run_force_case(case: ForceCase, box: Path) -> tuple[bool, str]:
    """Run ``case`` in the empty folder ``box``: a refusal holds when it exits 2 with one line and every
    file under ``box`` is unchanged; a replacement when it exits 0 and the folder is the new output."""
    argv, cwd = case.setup(box)
    before = tree_digest(box)
    proc = subprocess.run([sys.executable, "-m", "ss3dctl", *argv, "--quiet"], cwd=cwd, env=_env(), capture_output=True, text=True)
    lines = proc.stderr.strip().splitlines()
    if case.refused:
        if proc.returncode != 2 or len(lines) != 1:
            return False, f"exit {proc.returncode}, {len(lines)} stderr lines: {lines[-2:]}"
        if tree_digest(box) != before:
            return False, "files changed"
        return True, lines[0]
    if proc.returncode != 0:
        return False, f"exit {proc.returncode}: {lines[-1:]}"
    out = cwd / argv[argv.index("--out") + 1]
    summary = json.loads((out / "summary.json").read_text())
    return summary.get("scenes") == 2, f"replaced: {summary.get('scenes')} scenes"


@pytest.mark.parametrize("case", force_cases(), ids=lambda c: c.name)
def test_force_removes_only_what_ss3dctl_made(case, tmp_path):
    held, message = run_force_case(case, tmp_path)
    assert held, message


# ---------------------------------------------------------------- file modes


@pytest.mark.parametrize("umask", [0o002, 0o027])
def test_every_file_follows_the_umask(umask, tmp_path, toy_data_dir):
    """Parquet, JSON (manifests, sidecars, summaries), a checkpoint and KITTI files all get
    0o666 & ~umask (the atomic writes' temp files start at 0600), folders 0o777 & ~umask."""
    code = f"""
import os, sys
os.umask({umask})
from click.testing import CliRunner
from ss3dctl.cli import main
from ss3dctl.detector.fit import TrainConfig
TrainConfig(size="micro").build_detector().save("m/model.pt")
for argv in (["synth", "--scenes", "2", "--per-shard", "1", "--azimuth-fov", "60", "--out", "s"],
             ["sparsify", "s", "--out", "sp"], ["export", "kitti", {str(toy_data_dir)!r}, "--out", "k"],
             ["predict", "sp", "--model", "m/model.pt", "--out", "pred", "--device", "cpu"],
             ["eval", "--gt", "sp", "--pred", "pred", "--json", "ap.json"]):
    r = CliRunner().invoke(main, [*argv, "--quiet"])
    assert r.exit_code == 0, r.output
"""
    work = tmp_path / "w"
    work.mkdir()
    subprocess.run([sys.executable, "-c", code], cwd=work, env=_env(), check=True)
    files = [p for p in work.rglob("*") if p.is_file()]
    kinds = {p.suffix for p in files}
    assert {".parquet", ".json", ".pt", ".bin", ".txt", ".png"} <= kinds
    wrong = {str(p.relative_to(work)): oct(p.stat().st_mode & 0o777) for p in files if p.stat().st_mode & 0o777 != 0o666 & ~umask}
    assert not wrong, wrong
    dirs = {str(p.relative_to(work)): oct(p.stat().st_mode & 0o777) for p in work.rglob("*") if p.is_dir()
            and p.stat().st_mode & 0o777 != 0o777 & ~umask}
    assert not dirs, dirs
