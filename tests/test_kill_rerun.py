"""Every sharded step, killed with SIGKILL at a random shard and rerun, gives the files of an uninterrupted run.

For each step, ``python -m ss3dctl STEP ... --out KILLED`` runs as a subprocess over several shards
and is SIGKILLed once a seeded random number of its shard sidecars (``OUT/_shards/*.json``, and
``OUT/_candidates/*.json`` for the two-phase steps mine and review) exist, plus a random part of the
next shard's time; the same command is then rerun in this process. Every file of the rerun's
output (Parquet shards, KITTI files, thresholds, pages; not the manifest, summary and sidecars,
which hold timings) must be byte-identical to the uninterrupted run's, no temp file of the killed
write may be left, and the summary's counts must be the uninterrupted run's.

To kill between and inside shards rather than after the last one, the killed run's shards are
slowed down: a ``sitecustomize`` on its PYTHONPATH (only there) sleeps half of ``SHARD_DELAY``
before each shard (wrapping :func:`ss3dctl.engine.pipeline.run_one`) and half between a shard's files and
its sidecar, so a kill lands before a shard, inside its writes, or after its files but before its
sidecar (``KillOutcome.unfinished_files`` counts what such a kill left). ``init-density``'s
per-shard map writes no shard files: its case checks that the killed run left no d0.json and the
rerun's equals the uninterrupted one. The steps' own code runs unchanged.

The stream's two steps (stream-input, stream-memory), which have no command of their own, run as
``tests/stream_steps.py`` processes.

The inputs (a small synthetic dataset of 6 shards, its sparse split, a micro detector pretrained
one epoch, predictions, the KITTI and Argoverse 2 sample frames) are made once for the module. :func:`build_world`
and :func:`run_kill_case` are shared with ``bench/bench_faults.py``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
KITTI_SAMPLES = REPO.parent / "shared" / "data" / "kitti-object-samples"
AV2_SAMPLES = REPO.parent / "shared" / "data" / "argoverse2-sensor-native" / "val"  # the logs as downloaded
SHARD_DELAY = 0.3  # seconds the killed run waits before each shard
VOLATILE = {"manifest.json", "summary.json"}  # timings and the command line
VOLATILE_KEYS = {"seconds", "shards_written", "shards_reused", "shards_skipped", "output", "out", "page", "input"}

SITECUSTOMIZE = '''
import os
if os.environ.get("SS3DCTL_TEST_SHARD_DELAY"):
    import time
    from pathlib import Path
    _half = float(os.environ["SS3DCTL_TEST_SHARD_DELAY"]) / 2
    _progress = os.environ.get("SS3DCTL_TEST_PROGRESS")
    import ss3dctl.engine.pipeline as _pipeline
    import ss3dctl.steps.init_density as _density

    def _slowed(fn, mark):
        def slow(job):
            time.sleep(_half)  # before the shard: a kill here finds nothing of it written
            result = fn(job)
            if mark and _progress:
                time.sleep(_half)  # as long as a shard of the other steps
                with open(_progress, "a") as fh:
                    fh.write("shard\\n")
            return result
        return slow

    _write_json = _pipeline.atomic_write_json

    def _sidecar_later(path, obj):
        if Path(path).parent.name in ("_shards", "_candidates"):
            time.sleep(_half)  # the shard's files are written, its sidecar not yet
        return _write_json(path, obj)

    _pipeline.run_one = _slowed(_pipeline.run_one, False)
    _pipeline.atomic_write_json = _sidecar_later
    _density.shard_density = _slowed(_density.shard_density, True)  # writes no sidecar: it marks its progress
'''


@dataclass(frozen=True)
class KillCase:
    name: str  # the command, e.g. "break-background"
    args: tuple[str, ...]  # its arguments (without --out)
    reference: Path  # the uninterrupted run's output
    sidecars: tuple[str, ...] = ("_shards",)  # folders (in OUT) whose *.json count finished shards
    shards: int = 0  # sidecars a complete run writes
    single_file: bool = False  # OUT is one file (init-density)
    group: str = "ss3dctl"  # whose command: ss3dctl's, or "stream" (tests/stream_steps.py: the stream's own steps)


@dataclass
class World:
    root: Path
    cases: dict


def cli(*args: str, group: str = "ss3dctl") -> None:
    """Run one ss3dctl command (or, with ``group="stream"``, one of tests/stream_steps.py) in this
    process (the uninterrupted runs and the reruns)."""
    from click.testing import CliRunner

    if group == "stream":
        from stream_steps import steps as main
    else:
        from ss3dctl.cli import main

    result = CliRunner().invoke(main, [*map(str, args), "--quiet"])
    if result.exit_code != 0:
        raise AssertionError(f"{group} {' '.join(map(str, args))} exited {result.exit_code}: {result.output.strip()[-400:]}")


def command_argv(case: "KillCase") -> list[str]:
    """How a process runs ``case``'s command."""
    if case.group == "stream":
        return [sys.executable, str(REPO / "tests" / "stream_steps.py"), *case.args]
    return [sys.executable, "-m", "ss3dctl", *case.args]


def gt_predictions(sparse: Path, out: Path, round_: int, pass_id: str = "plain", augment: dict | None = None) -> Path:
    """The hidden truth of the detection classes as predictions (a perfect teacher; scores spread in [0.6, 0.99])."""
    from helpers import predictions_table, write_predictions
    from ss3dctl.tables.dataset import read_boxes
    from ss3dctl.geometry.augment import GlobalAugment

    gt = read_boxes(sparse, "gt_boxes")
    gt = gt.take(np.nonzero([lbl in ("Car", "Pedestrian", "Cyclist") for lbl in gt.label])[0])
    scores = np.linspace(0.6, 0.99, len(gt)).astype(np.float32)
    tables = [predictions_table(gt.scene_id, gt.label, gt.boxes, scores, round_=round_, pass_id=pass_id)]
    if augment is not None:
        tables.append(predictions_table(gt.scene_id, gt.label, GlobalAugment(**augment).apply_boxes(gt.boxes), scores,
                                        frame="augmented", augment=augment, round_=round_, pass_id=pass_id))
    return write_predictions(out, tables, round_=round_)


def kitti_results(dataset: Path, folder: Path) -> Path:
    """An external detector's result files for every scene of ``dataset`` (its boxes, KITTI ids
    000000...) and the id map; returns the id map."""
    from ss3dctl.tables.dataset import read_boxes, scene_ids
    from ss3dctl.kitti.interop import DEFAULT_CALIB, kitti_lines

    b = read_boxes(dataset)
    folder.mkdir(parents=True)
    ids = scene_ids(dataset)
    for i, sid in enumerate(ids):
        rows = np.nonzero((b.scene_id == sid) & np.isin(b.label, ["Car", "Pedestrian", "Cyclist", "Van"]))[0]
        lines = kitti_lines(b.label[rows], b.boxes[rows], DEFAULT_CALIB, scores=np.linspace(0.9, 0.5, len(rows)))
        (folder / f"{i:06d}.txt").write_text("".join(f"{line}\n" for line in lines))
    id_map = folder.parent / "id_map.txt"
    id_map.write_text("".join(f"{i:06d} {sid}\n" for i, sid in enumerate(ids)))
    return id_map


def build_world(root: Path) -> World:
    """The inputs of every case and the uninterrupted run of each (through the CLI, in this process)."""
    from ss3dctl.engine.progress import set_quiet

    set_quiet(True)
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    (root / "hook").mkdir(exist_ok=True)
    (root / "hook" / "sitecustomize.py").write_text(SITECUSTOMIZE)
    ref = root / "ref"
    cases: dict[str, KillCase] = {}

    def case(name, args, out, **kw):
        cli(*args, "--out", out, group=kw.get("group", "ss3dctl"))
        if not kw.get("shards"):
            kw["shards"] = sum(len(list((out / f).glob("*.json"))) for f in kw.get("sidecars", ("_shards",)))
        cases[name] = KillCase(name, tuple(map(str, args)), out, **kw)

    if (KITTI_SAMPLES / "training").is_dir():
        case("ingest kitti", ["ingest", "kitti", KITTI_SAMPLES, "--per-shard", 2], ref / "kitti-ds", shards=8)
    if AV2_SAMPLES.is_dir():
        case("ingest av2", ["ingest", "av2", AV2_SAMPLES, "--per-shard", 1], ref / "av2-ds")
    case("synth", ["synth", "--scenes", 12, "--per-shard", 2, "--azimuth-fov", 90, "--frames-per-sequence", 4, "--seed", 4],
         ref / "ds", shards=6)
    ds = ref / "ds"
    case("sparsify", ["sparsify", ds, "--seed", 3], ref / "sparse", shards=6)
    sparse = ref / "sparse"
    cli("pretrain", sparse, "--out", ref / "model", "--epochs", 1, "--detector-size", "micro", "--device", "cpu")
    model = ref / "model" / "teacher.pt"
    case("predict", ["predict", sparse, "--model", model, "--round", 1, "--device", "cpu"], ref / "pred", shards=6)
    pred1 = gt_predictions(sparse, ref / "gt-pred1", round_=1)
    nonms1 = gt_predictions(sparse, ref / "gt-nonms1", round_=1, pass_id="nonms")
    plain2 = gt_predictions(sparse, ref / "gt-plain2", round_=2)
    aug2 = gt_predictions(sparse, ref / "gt-aug2", round_=2, pass_id="aug",
                          augment={"flip_x": True, "flip_y": False, "scale": 1.05, "rotation": 0.2})
    case("init-density", ["init-density", pred1, "--dataset", sparse, "--round", 1], ref / "d0.json", sidecars=(), shards=6,
         single_file=True)
    d0 = ref / "d0.json"
    case("mine", ["mine", sparse, "--bank", sparse, "--plain", plain2, "--aug", aug2, "--d0", d0, "--round", 2, "--rounds", 4],
         ref / "mined", sidecars=("_candidates", "_shards"), shards=12)
    case("break-background", ["break-background", sparse, "--pred", nonms1, "--bank", sparse, "--round", 1], ref / "broken", shards=6)
    case("compose", ["compose", ref / "broken", "--bank", sparse, "--round", 1, "--variants", 2], ref / "composed", shards=6)
    case("export kitti", ["export", "kitti", ref / "composed", "--val-fraction", 0.25], ref / "kitti", shards=6)
    id_map = kitti_results(ds, root / "results" / "data")
    case("import-predictions kitti", ["import-predictions", "kitti", root / "results" / "data", "--dataset", ds, "--round", 1,
                                      "--id-map", id_map], ref / "imported", shards=6)
    case("refine-temporal", ["refine-temporal", sparse, "--bank", ref / "mined", "--round", 2], ref / "refined", shards=6)
    case("review", ["review", sparse, "--model", model, "--top", 3, "--device", "cpu"], ref / "review",
         sidecars=("_candidates", "_shards"), shards=7)
    from ss3dctl.tables.dataset import scene_ids

    ids = scene_ids(sparse)
    memory = first_memory(sparse, ids[:4], ref / "memory-00")  # the stream's batch 1: S_1 (the other scenes) u M_0
    case("stream-input", ["stream-input", sparse, "--scenes", ",".join(ids[4:]), "--memory", memory, "--per-shard", 2],
         ref / "stream-input", group="stream")
    case("stream-memory", ["stream-memory", ref / "stream-input", "--bank", ref / "stream-input", "--size", 9, "--per-shard", 2],
         ref / "stream-memory", group="stream")
    return World(root, cases)


def first_memory(sparse: Path, ids: list[str], out: Path) -> Path:
    """The stream's memory after its initial stage on ``ids`` (their stream-input, then its memory)."""
    first = out.with_name(f"{out.name}-input")
    cli("stream-input", sparse, "--scenes", ",".join(ids), "--out", first, group="stream")
    cli("stream-memory", first, "--bank", first, "--size", len(ids), "--out", out, group="stream")
    return out


# ---------------------------------------------------------------- one case


def output_files(out: Path) -> dict[str, bytes]:
    """What must be byte-identical: every file of the output but its manifest, summary and sidecars."""
    out = Path(out)
    if out.is_file():
        return {"OUT": out.read_bytes()}
    files = {}
    for path in sorted(out.rglob("*")):
        rel = path.relative_to(out)
        if path.is_file() and str(rel) not in VOLATILE and rel.parts[0] not in ("_shards", "_candidates"):
            files[str(rel)] = path.read_bytes()
    return files


def stable_summary(out: Path) -> dict:
    out = Path(out)
    path = out if out.is_file() else out / "summary.json"
    summary = json.loads(path.read_text())
    return {k: v for k, v in summary.items() if k not in VOLATILE_KEYS}


def sidecar_count(out: Path, folders) -> int:
    return sum(len(list((Path(out) / f).glob("*.json"))) for f in folders)


@dataclass
class KillOutcome:
    held: bool
    problem: str = ""
    done_at_kill: int = 0
    target: int = 0
    unfinished_files: int = 0  # files (temp files included) the kill left without a sidecar: it struck inside a shard


def run_kill_case(case: KillCase, root: Path, seed: int = 0) -> KillOutcome:
    """Kill ``case`` at a random shard, rerun it, compare with the uninterrupted run (module docstring)."""
    import shutil

    rng = np.random.default_rng([seed, zlib.crc32(case.name.encode())])
    # Beside the uninterrupted run's output, so relative references (sparsify's scenes) read the same.
    out = case.reference.parent / f"{case.reference.stem}-killed{case.reference.suffix}"
    if out.is_dir():
        shutil.rmtree(out)
    out.unlink(missing_ok=True)
    for temp in out.parent.glob(f".{out.name}.*.tmp"):  # an earlier case's (a kill inside the final write)
        temp.unlink()
    progress = Path(root) / f"progress-{zlib.crc32(case.name.encode())}.txt"
    progress.unlink(missing_ok=True)
    target = int(rng.integers(1, max(2, case.shards - 1)))  # at least one shard done, at least one left after the next
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(root) / "hook"), str(REPO)]),
               SS3DCTL_TEST_SHARD_DELAY=str(SHARD_DELAY), SS3DCTL_TEST_PROGRESS=str(progress))
    argv = [*command_argv(case), "--out", str(out), "--quiet"]
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300

    def done() -> int:
        if case.single_file:
            return len(progress.read_text().splitlines()) if progress.exists() else 0
        return sidecar_count(out, case.sidecars)

    while time.time() < deadline and proc.poll() is None and done() < target:
        time.sleep(0.005)
    time.sleep(float(rng.uniform(0.0, 1.5 * SHARD_DELAY)))  # into the next shard: before, inside or after its writes
    if proc.poll() is not None:
        stderr = proc.stderr.read().decode().strip()[-300:]
        return KillOutcome(False, f"finished (exit {proc.returncode}) before the kill: {stderr}", target=target)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    at_kill = done()
    finished_at_kill = 0 if case.single_file else sidecar_count(out, ("_shards",))
    unfinished = 0 if case.single_file else unfinished_files(out, case.sidecars)
    if case.single_file and out.exists():
        return KillOutcome(False, f"{out.name} exists after a kill inside the map", at_kill, target)
    if not case.single_file and (out / "manifest.json").exists():
        return KillOutcome(False, "the killed run had finished (manifest.json): kill earlier", at_kill, target)
    try:
        cli(*case.args, "--out", out, group=case.group)
    except AssertionError as exc:
        return KillOutcome(False, f"rerun failed: {exc}", at_kill, target)
    want, got = output_files(case.reference), output_files(out)
    if not want:
        return KillOutcome(False, "the uninterrupted run wrote nothing to compare", at_kill, target)
    if sorted(want) != sorted(got):
        extra, missing = sorted(set(got) - set(want)), sorted(set(want) - set(got))
        return KillOutcome(False, f"files differ: extra {extra[:3]}, missing {missing[:3]}", at_kill, target)
    differ = [rel for rel in want if want[rel] != got[rel]]
    if differ:
        return KillOutcome(False, f"{len(differ)} file(s) not byte-identical, e.g. {differ[0]}", at_kill, target)
    if stable_summary(out) != stable_summary(case.reference):
        return KillOutcome(False, f"summary differs: {stable_summary(out)} vs {stable_summary(case.reference)}", at_kill, target)
    temp = list(out.parent.glob(f".{out.name}.*.tmp")) if case.single_file else list(out.rglob(".*.tmp"))
    if temp:
        return KillOutcome(False, f"a killed write's temp file outlived the rerun: {temp[0]}", at_kill, target)
    if not case.single_file:
        summary = json.loads((out / "summary.json").read_text())
        if summary.get("shards_reused", 0) < finished_at_kill:  # a sidecar is written last: its shard is complete
            return KillOutcome(False, f"the rerun reused {summary.get('shards_reused')} of the {finished_at_kill} finished shards",
                               at_kill, target)
    return KillOutcome(True, "", at_kill, target, unfinished)


def unfinished_files(out: Path, sidecar_folders) -> int:
    """Files in ``out`` that no sidecar lists (a shard's files written before its sidecar, temp files)."""
    listed = set()
    for folder in sidecar_folders:
        for sidecar in (out / folder).glob("*.json"):
            listed.update(json.loads(sidecar.read_text()).get("files", {}))
    ignore = {"_step.json"}
    return sum(1 for p in out.rglob("*") if p.is_file() and str(p.relative_to(out)) not in listed | ignore
               and not (p.parent.name in sidecar_folders and p.suffix == ".json"))


# ---------------------------------------------------------------- the tests


CASE_NAMES = ["ingest kitti", "ingest av2", "synth", "sparsify", "predict", "init-density", "mine", "break-background", "compose",
              "export kitti", "import-predictions kitti", "refine-temporal", "review", "stream-input", "stream-memory"]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    return build_world(tmp_path_factory.mktemp("kill-rerun"))


@pytest.mark.slow
@pytest.mark.parametrize("name", CASE_NAMES)
def test_sigkill_at_a_random_shard_then_rerun_is_byte_identical(world, name):
    if name not in world.cases:
        pytest.skip(f"{name}: input data absent ({KITTI_SAMPLES}, {AV2_SAMPLES})")
    outcome = run_kill_case(world.cases[name], world.root)
    assert outcome.held, f"{name}: {outcome.problem} (killed at {outcome.done_at_kill} sidecars, target {outcome.target})"
