"""One step engine: every sharded step declares its tasks, runs them anywhere, and is resumable by content.

Modelled on datatrove's ``PipelineStep``. A step (a :class:`PipelineStep` subclass) declares

- ``prepare()``: verify its inputs (:func:`ss3dctl.engine.shards.verify_folder`) and read what planning needs;
- ``tasks()``: one :class:`Task` per output shard, from its sorted input shards;
- ``run_shard(task)``: a pure function of the task that reads its input shard(s), writes its own
  output files atomically (:func:`ss3dctl.engine.shards.write_parquet`) and returns counts by reason;
- ``finalize(counts)``: the summary (and any whole-step files) from every shard's counts.

:func:`run_step` does the rest. Each shard gets a sidecar ``OUT/_shards/part-NNNNN.json`` written
after its files: the shard's *fingerprint* (sha256 of the step, its settings and the sha256 of every
input file it reads, taken from the verified input manifests), its counts and its files' sha256. A
rerun reuses a shard only when its fingerprint matches and its files are intact, else recomputes it;
so a rerun after a kill, or on moved inputs of the same content, redoes only what is missing, and a
changed input is never silently reused. Finalize sums the counts of *all* shards, reused ones
included, and writes ``manifest.json`` (files, sha256, the step's wall ``seconds``) and
``summary.json`` (with the run's provenance, :mod:`ss3dctl.engine.provenance`). With ``--rank R
--world-size W`` only ``tasks[R::W]`` run here; finalize runs in whichever invocation finds every
shard present.

Stages: a step whose result needs a reduce between two maps (mine's thresholds over all
candidates, review's ranking over all items) declares ``stages()``: a first map (a
:class:`CandidatePhase`, its shards in ``OUT/_candidates``), its ``reduce``, then its own shards;
``resume()`` lets a rerun of a finished step skip straight to its final shards.

Output folders: the writer holds each output's lock for the step's whole life
(:mod:`ss3dctl.engine.lock`); ``--out`` may not lie inside (or contain) an input; a folder holding
files this step did not make is refused unless ``force`` may replace it (only an ss3dctl output or
an empty folder, never the working directory: :func:`ss3dctl.engine.outputs.check_replaceable`).
A failed run removes what it wrote (and the folder, if it made it); shards of earlier runs are kept.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from ss3dctl import __version__
from ss3dctl.errors import InputError
from ss3dctl.engine.executor import ExecutorConfig, execute, require_ray
from ss3dctl.engine.files import remove_dead_temps
from ss3dctl.engine.outputs import check_outputs, prepare_outputs, rollback, writing  # noqa: F401  (a step's output folders)
from ss3dctl.engine.provenance import merge_shard_provenance, provenance
from ss3dctl.engine.shards import (
    MANIFEST,
    SUMMARY,
    VerifiedFolder,
    atomic_write_json,
    sha256_file,
    shard_name,
)

SIDECARS = "_shards"


@dataclass(frozen=True)
class Task:
    """One output shard. ``inputs``: files whose content the shard depends on (their sha256 key it);
    ``params``: JSON-able values that also key it; ``outputs``: ``(output folder index, path in it)``
    of every file it writes; ``payload``: anything else ``run_shard`` needs (not part of the key)."""

    index: int
    outputs: tuple[tuple[int, str], ...]
    inputs: tuple[str, ...] = ()
    params: Any = None
    payload: Any = None

    @property
    def name(self) -> str:
        return shard_name(self.index)


def json_digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


class PipelineStep:
    """Base of every sharded step. Subclasses set ``name``, ``round`` and ``outs`` and implement the
    hooks; instances must be picklable (they travel to workers and Ray tasks)."""

    name: str = ""
    round: int = -1
    sidecar_dir: str = SIDECARS

    def __init__(self, outs: Sequence[Path]):
        self.outs = tuple(Path(o) for o in outs)
        self.inputs: list[VerifiedFolder] = []  # filled by prepare(); their files' sha256 key the shards
        self.input_files: dict[str, str] = {}  # extra non-folder inputs (checkpoints, d0.json): path -> sha256
        self.extra_roots: list[Path] = []  # input locations without a manifest (e.g. a KITTI root)

    # -- hooks
    def prepare(self) -> None:
        """Verify inputs and read what planning needs (raise InputError on bad input)."""

    def settings(self) -> dict:
        """What, besides input content, decides the result (never input paths)."""
        return {}

    def tasks(self) -> list[Task]:
        raise NotImplementedError

    def run_shard(self, task: Task) -> dict:
        raise NotImplementedError

    def finalize(self, counts: list[dict]) -> list[dict]:
        """One summary per output folder (a single dict for one folder is fine)."""
        raise NotImplementedError

    def stages(self) -> list["Stage"]:
        """The maps :func:`run_step` runs, in order; the last is this step's own shards. One by
        default; a map -> reduce -> map step (mine, review) declares its first map as a
        :class:`CandidatePhase` stage with a ``reduce``."""
        return [Stage(self, self.tasks)]

    def resume(self) -> list[Task] | None:
        """A multi-stage step's final tasks when an earlier run left every one of them complete (the
        earlier stages, whose shards are gone by then, are skipped); None: run every stage."""
        return None

    def manifest_extra(self) -> dict:
        return {}

    def run_provenance(self) -> dict:
        """What this process ran the shard with beyond the versions (a network step: its resolved
        precision and device); recorded in the shard's sidecar and the manifest, never in a key."""
        return {}

    # -- identity
    def sha256_of(self, path: str) -> str:
        resolved = str(Path(path).resolve())
        if resolved in self.input_files:
            return self.input_files[resolved]
        for folder in self.inputs:
            if resolved in folder.files:
                return folder.files[resolved]
        raise KeyError(f"{path}: not a verified input of step '{self.name}'")

    def fingerprint(self, task: Task) -> str:
        return json_digest({
            "step": self.name, "round": self.round, "settings": self.settings(), "params": task.params,
            "inputs": [self.sha256_of(p) for p in task.inputs],
        })

    def input_roots(self) -> list[Path]:
        roots = [f.path for f in self.inputs] + list(self.extra_roots)
        for folder in self.inputs:
            roots.extend({Path(p).parent.parent for p in folder.files})  # referenced datasets
        return roots


@dataclass(frozen=True)
class Stage:
    """One map of a step. ``step``: whose shards (its ``run_shard``, fingerprint and sidecar
    folder); ``plan``: its tasks, planned when the stage starts (after the earlier stages'
    reduce); ``reduce``: what runs once every shard of the stage is present (mine's thresholds);
    ``here``: run its shards in this process whatever the executor (review's one ranking task).
    An earlier stage's folder (``OUT/<its sidecar folder>``) is removed once the step is finalized."""

    step: "PipelineStep"
    plan: Callable[[], list["Task"]]
    desc: str = ""
    reduce: Callable[[], None] | None = None
    here: bool = False


@dataclass
class StepRun:
    """What one invocation did (the engine's view; the step's summary is separate)."""

    computed: list[int] = field(default_factory=list)
    reused: list[int] = field(default_factory=list)
    missing: list[int] = field(default_factory=list)


# ---------------------------------------------------------------- shards


def _sidecar_path(step: PipelineStep, out_index: int, task: Task) -> Path:
    return step.outs[out_index] / step.sidecar_dir / (Path(task.name).stem + ".json")


def _task_outs(task: Task) -> list[int]:
    return sorted({o for o, _ in task.outputs}) or [0]


def shard_record(step: PipelineStep, task: Task, fingerprint: str | None = None) -> dict | None:
    """The sidecar of a shard that is complete for this fingerprint (every file intact), else None."""
    records = []
    for o in _task_outs(task):
        try:
            record = json.loads(_sidecar_path(step, o, task).read_text())
        except (FileNotFoundError, ValueError, OSError):
            return None
        records.append(record)
    fingerprint = fingerprint or step.fingerprint(task)
    for o, record in zip(_task_outs(task), records):
        if not isinstance(record, dict) or record.get("fingerprint") != fingerprint:
            return None
        files = record.get("files", {})
        if sorted(files) != sorted(rel for oo, rel in task.outputs if oo == o):
            return None
        for rel, entry in files.items():
            path = step.outs[o] / rel
            try:
                if path.stat().st_size != entry["bytes"] or sha256_file(path) != entry["sha256"]:
                    return None
            except (OSError, KeyError, TypeError):
                return None
    return records[0]


def run_one(job: tuple[PipelineStep, Task]) -> dict:
    """Worker side: key the shard, run it, then record its sidecar(s) (after its files, atomically)."""
    import pyarrow.parquet as pq

    step, task = job
    fingerprint = step.fingerprint(task)  # before running: the key of what is read
    t0 = time.perf_counter()
    counts = step.run_shard(task)
    seconds = time.perf_counter() - t0
    record = None
    for o in _task_outs(task):
        files = {}
        for oo, rel in task.outputs:
            if oo != o:
                continue
            path = step.outs[o] / rel
            entry = {"bytes": path.stat().st_size, "sha256": sha256_file(path)}
            if path.suffix == ".parquet":
                entry["rows"] = pq.ParquetFile(path).metadata.num_rows
            files[rel] = entry
        out_record = {"fingerprint": fingerprint, "counts": counts, "files": files, "seconds": round(seconds, 4),
                      "provenance": {**provenance(), **step.run_provenance()}}
        atomic_write_json(_sidecar_path(step, o, task), out_record)
        record = record or out_record
    return record


def map_shards(step: PipelineStep, tasks: Sequence[Task], config: ExecutorConfig, written: list[Path], desc: str | None = None) -> tuple[StepRun, dict[int, dict]]:
    """Run this rank's shards that are not complete; returns what ran and the records of every
    complete shard (all ranks') by index."""
    tasks = sorted(tasks, key=lambda t: t.index)
    mine = {t.index for t in tasks[config.rank::config.world_size]}
    run = StepRun()
    records: dict[int, dict] = {}
    todo = []
    for task in tasks:
        record = shard_record(step, task)
        if record is not None:
            records[task.index] = record
            if task.index in mine:
                run.reused.append(task.index)
        elif task.index in mine:
            todo.append(task)
    for task in todo:  # what a failure rolls back: files this run creates (never an earlier run's)
        paths = [step.outs[o] / rel for o, rel in task.outputs] + [_sidecar_path(step, o, task) for o in _task_outs(task)]
        written.extend(p for p in paths if not p.exists())
    jobs = [(task.index, (step, task)) for task in todo]
    for index, record in execute(run_one, jobs, config, desc=desc or step.name, keyed=True):
        records[index] = record
        run.computed.append(index)
    run.missing = [t.index for t in tasks if t.index not in records]
    return run, records


# ---------------------------------------------------------------- the step


def run_step(step: PipelineStep, config: ExecutorConfig = ExecutorConfig(), force: bool = False) -> dict:
    """Prepare, run this rank's missing shards of each stage (:meth:`PipelineStep.stages`), and
    finalize once every shard of the last one is present.

    Returns the summary of the first output folder; if shards of other ranks are still missing,
    ``{"finalized": False, "missing": [...], ...}`` instead (nothing is finalized)."""
    t0 = time.perf_counter()
    if config.kind == "ray":
        require_ray()
    step.prepare()
    stages = step.stages()
    if stages[-1].step is not step:
        raise RuntimeError(f"step '{step.name}': its last stage must be its own shards")  # a bug, not bad input
    first = _planned(stages[0])  # before anything is written: planning checks inputs too
    with writing(step, config, force) as written:
        tasks = step.resume() if len(stages) > 1 else None
        earlier: list[dict] = []
        if tasks is not None:
            run, records = map_shards(step, tasks, config, written)  # every shard complete: all reused
        for k, stage in enumerate(stages if tasks is None else []):
            tasks = first if k == 0 else _planned(stage)
            here = ExecutorConfig(rank=config.rank, world_size=config.world_size)
            run, records = map_shards(stage.step, tasks, here if stage.here else config, written, desc=stage.desc or None)
            if run.missing:
                return pending_summary(step, run, len(tasks), config)
            if stage.reduce is not None:
                stage.reduce()
            if k < len(stages) - 1:
                earlier.extend(records.values())
        summary = finish(step, tasks, records, run, t0, written, earlier)
        for stage in stages[:-1]:  # an earlier stage's shards served this run only
            shutil.rmtree(stage.step.outs[0] / stage.step.sidecar_dir, ignore_errors=True)
        return summary


def _planned(stage: Stage) -> list[Task]:
    tasks = stage.plan()
    if len({t.index for t in tasks}) != len(tasks):
        raise RuntimeError(f"step '{stage.step.name}' declared two tasks with one index")  # a bug, not bad input
    return tasks


def pending_summary(step: PipelineStep, run: StepRun, n_tasks: int, config: ExecutorConfig) -> dict:
    return {"step": step.name, "finalized": False, "rank": config.rank, "world_size": config.world_size,
            "shards": n_tasks, "shards_written": len(run.computed), "shards_reused": len(run.reused),
            "missing": [shard_name(i) for i in run.missing]}


def finish(step: PipelineStep, tasks: Sequence[Task], records: dict[int, dict], run: StepRun, t0: float, written: list[Path],
           earlier: Sequence[dict] = ()) -> dict:
    """Finalize: drop stale shards, sum every shard's counts, write summaries and manifests.
    ``earlier``: the records of a multi-stage step's earlier stages (their provenance counts too)."""
    ordered = sorted(tasks, key=lambda t: t.index)
    made_by = merge_shard_provenance([provenance(), *(r.get("provenance", {}) for r in [*earlier, *records.values()])])
    remove_stale(step, ordered)
    counts = [records[t.index]["counts"] for t in ordered]
    summaries = step.finalize(counts)
    if isinstance(summaries, dict):
        summaries = [summaries]
    seconds = time.perf_counter() - t0
    shard_seconds = sum(float(records[t.index].get("seconds", 0.0)) for t in ordered)
    for o, out in enumerate(step.outs):
        files = []
        for task in ordered:
            if o not in _task_outs(task):
                continue
            record = records[task.index] if o == _task_outs(task)[0] else json.loads(_sidecar_path(step, o, task).read_text())
            for rel, entry in sorted(record["files"].items()):
                files.append({"path": rel, "rows": entry.get("rows", 0), "bytes": entry["bytes"], "sha256": entry["sha256"]})
        files.sort(key=lambda e: e["path"])
        summary = dict(summaries[o] if o < len(summaries) else summaries[0])
        summary.update({"shards": len(ordered), "shards_written": len(run.computed), "shards_reused": len(run.reused),
                        "finalized": True})
        previous = _read_json(out / MANIFEST)
        if not run.computed and previous is not None and previous.get("files") == files and (out / SUMMARY).exists():
            continue  # nothing changed: keep the manifest (and its time) so make sees nothing new
        summary["seconds"] = round(seconds, 3)
        atomic_write_json(out / SUMMARY, summary)
        manifest = {
            "step": step.name,
            "round": step.round,
            "ss3dctl_version": __version__,
            "provenance": made_by,
            "command": sys.argv,
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "seconds": round(seconds, 3),
            "shard_seconds": round(shard_seconds, 3),
            "inputs": {str(f.path): f.manifest.get("step") for f in step.inputs},
            "files": files,
            **step.manifest_extra(),
        }
        atomic_write_json(out / MANIFEST, manifest)
    first = dict(summaries[0])
    first.update({"shards": len(ordered), "shards_written": len(run.computed), "shards_reused": len(run.reused), "finalized": True,
                  "seconds": round(time.perf_counter() - t0, 3)})
    return first


def remove_stale(step: PipelineStep, tasks: Sequence[Task]) -> None:
    """Part files and sidecars of an earlier run with more shards (or other tables) go, and so do
    a killed run's temp files (runs only once every shard is present, so no rank is still writing)."""
    for o, out in enumerate(step.outs):
        keep = {rel for t in tasks for oo, rel in t.outputs if oo == o}
        keep_sidecars = {Path(t.name).stem + ".json" for t in tasks if o in _task_outs(t)}
        for path in out.glob("*/part-*.parquet"):
            if str(path.relative_to(out)) not in keep:
                path.unlink()
        for path in (out / step.sidecar_dir).glob("*.json"):
            if path.name not in keep_sidecars:
                path.unlink()
        remove_dead_temps([*out.glob(".*.tmp"), *out.glob("*/.*.tmp")])  # a killed run's (never renamed into place)


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (FileNotFoundError, ValueError, OSError):
        return None


def file_sha256(path: Path, what: str) -> tuple[str, str]:
    """``(resolved path, sha256)`` of an input file that has no manifest (a checkpoint, d0.json)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such {what}")
    return str(path.resolve()), sha256_file(path)


def aligned_shards(folder: Path, table: str, scene_files: Sequence[Path]) -> list[list[Path]]:
    """For each scenes shard, the ``table`` shards of ``folder`` that can hold its rows: the shard
    of the same name when ``folder``'s shards are named like the scenes' (what ``predict`` writes),
    else all of them (e.g. an imported folder of another layout); readers filter by scene."""
    from ss3dctl.engine.shards import list_shards

    files = list_shards(Path(folder), table)
    if [p.name for p in files] == [p.name for p in scene_files]:
        return [[p] for p in files]
    return [list(files) for _ in scene_files]


_CACHE: dict = {}


def cached(key, make):
    """One value per process for ``key`` (e.g. the instance bank each shard of a step needs): a
    worker loads it once for all the shards it runs. Keys carry content digests, never just paths."""
    if key not in _CACHE:
        _CACHE.clear()  # one step's value at a time
        _CACHE[key] = make()
    return _CACHE[key]


CANDIDATES = "_candidates"  # a two-stage step's first-map shards and their sidecars


class CandidatePhase(PipelineStep):
    """The first map of a map -> reduce -> map step (mine, review) as a step of its own, for its
    first :class:`Stage`: its shards and sidecars live in ``OUT/_candidates``, keyed by the main
    step's inputs and settings, and each shard is the main step's ``run_candidates(task)``."""

    sidecar_dir = CANDIDATES

    def __init__(self, main: PipelineStep):
        super().__init__(main.outs)
        self.main, self.name, self.round = main, main.name, main.round
        self.inputs, self.input_files = main.inputs, main.input_files

    def settings(self) -> dict:
        return {"phase": "candidates", **self.main.settings()}

    def run_shard(self, task: Task) -> dict:
        return self.main.run_candidates(task)

    def run_provenance(self) -> dict:
        return self.main.run_provenance()

