"""``check-run``: verify every artifact of a run (or of any dataset folder); what CI's smoke run asserts.

- every step folder (one holding ``_step.json``, ``manifest.json`` or table folders) has a
  ``manifest.json`` that parses, lists files that exist with the recorded row count and sha256, and
  leaves no part file unlisted;
- every Parquet file passes the schema check of the table its folder names;
- every JSON file parses (run.json, summary.json, d0.json, eval.json, thresholds.json, ...), and the
  ones the loop reads have the shape it reads; every ``train_log.jsonl`` line is a JSON object with a
  finite loss;
- every checkpoint loads with ss3dctl's checkpoint reader (torch is imported only if there is one);
  a model folder holds both student.pt and teacher.pt; an external detector's checkpoint folder
  holds the files its ``external.json`` records;
- the bank only grows: each round's bank holds every instance of the previous round's, unchanged;
- every round that has a model also has its eval.json.

Nothing here raises on a bad artifact: each problem is one line in ``problems``, and all are listed.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable

from ss3dctl.errors import InputError, SS3DError
from ss3dctl.run.layout import RunLayout, read_json
from ss3dctl.tables.common import CLASSES
from ss3dctl.tables.registry import TABLES

MANIFEST = "manifest.json"
STEP_STAMP = "_step.json"
REF_FILE = "_ref.json"
TRAIN_LOG = "train_log.jsonl"
CHECKPOINTS = ("student.pt", "teacher.pt")


class Problems:
    """The problems found so far; ``run`` calls a check and turns any failure into one line."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def add(self, line: str) -> None:
        if line not in self.lines:  # e.g. a garbled run.json, found by the JSON and by the bank checks
            self.lines.append(line)

    def run(self, where: Path, check: Callable[[], object]):
        try:
            return check()
        except SS3DError as exc:
            self.add(str(exc))
        except OSError as exc:
            self.add(f"{getattr(exc, 'filename', None) or where}: {exc.strerror or exc}")
        except Exception as exc:  # a check must never traceback; name the file and what went wrong
            self.add(f"{where}: {type(exc).__name__}: {_first_line(exc)}")
        return None


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0][:200] if lines else ""


def _walk(root: Path):
    """(folder, subfolder names, file names) under ``root``, skipping hidden entries (temp files of
    atomic writes and of an unfinished report)."""
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        yield Path(folder), dirs, sorted(f for f in files if not f.startswith("."))


def _is_step_folder(folder: Path, dirs: list[str], files: list[str]) -> bool:
    if MANIFEST in files or STEP_STAMP in files:
        return True
    for d in dirs:
        if d in TABLES and (any((folder / d).glob("part-*.parquet")) or (folder / d / REF_FILE).exists()):
            return True
    return False


def check_manifest(folder: Path) -> list[str]:
    """The problems of ``folder/manifest.json`` against the folder's part files (one line each);
    a manifest that does not parse, or is not one, is an InputError."""
    from ss3dctl.engine.shards import is_count, sha256_file

    path = folder / MANIFEST
    data = read_json(path)
    entries = data.get("files") if isinstance(data, dict) else None
    if not isinstance(entries, list):
        raise InputError(f"{path}: not a step manifest (needs a 'files' list)")
    listed = set()
    problems = []
    for i, entry in enumerate(entries):
        if not (isinstance(entry, dict) and isinstance(entry.get("path"), str) and isinstance(entry.get("sha256"), str)):
            problems.append(f"{path}: file entry {i} lacks path or sha256")
            continue
        listed.add(entry["path"])
        part = folder / entry["path"]
        if Path(entry["path"]).is_absolute() or ".." in Path(entry["path"]).parts:
            problems.append(f"{path}: lists {entry['path']}, which is outside its folder")
        elif not part.is_file():
            problems.append(f"{path}: lists {entry['path']}, which is missing")
        elif any(key in entry and not is_count(entry[key]) for key in ("bytes", "rows")):
            key = next(key for key in ("bytes", "rows") if key in entry and not is_count(entry[key]))
            problems.append(f"{path}: file entry {i} has {key} {entry[key]!r}, not a count")
        elif "bytes" in entry and part.stat().st_size != entry["bytes"]:
            problems.append(f"{part}: has {part.stat().st_size} bytes, {path} recorded {entry['bytes']}")
        elif sha256_file(part) != entry["sha256"]:
            problems.append(f"{part}: its sha256 differs from what {path} recorded")
        elif part.suffix == ".parquet":
            rows = _parquet_rows(part)
            if rows != entry.get("rows"):
                problems.append(f"{part}: holds {rows} rows, {path} recorded {entry.get('rows')}")
    for part in sorted(folder.glob("*/part-*.parquet")):
        if str(part.relative_to(folder)) not in listed:
            problems.append(f"{part}: not listed in {path} (left from another run, or the step did not finish)")
    return problems


def _parquet_rows(path: Path) -> int:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.ParquetFile(path).metadata.num_rows
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputError(f"{path}: not a readable Parquet file ({_first_line(exc)})") from None


def _check_reference(folder: Path, table: str, run: Path, problems: Problems, outside: set[Path]) -> None:
    """A table referenced by ``_ref.json`` exists and still has the content the reference recorded; a
    referenced dataset outside the run has a sound manifest."""
    from ss3dctl.engine.refs import follow_table_reference, stale_line
    from ss3dctl.engine.shards import table_dir

    target = table_dir(folder, table)
    if not target.is_dir():
        raise InputError(f"{folder / table / REF_FILE}: refers to {target}, which does not exist")
    _check_outside(target.parent, folder / table / REF_FILE, run, problems, outside)
    stale = stale_line(lambda: follow_table_reference(folder / table / REF_FILE, rehash=False))
    if stale is not None:
        problems.add(stale)


def _check_outside(dataset: Path, named_by: Path, run: Path, problems: Problems, outside: set[Path]) -> None:
    """The manifest of a dataset the run uses (``named_by`` names it), if it lies outside the run."""
    dataset = dataset.resolve()
    if dataset == run.resolve() or run.resolve() in dataset.parents or dataset in outside:
        return
    outside.add(dataset)
    if not (dataset / MANIFEST).is_file():
        raise InputError(f"{dataset}: used by {named_by}, but has no {MANIFEST}")
    for line in check_manifest(dataset):
        problems.add(line)


def check_json(path: Path) -> None:
    """Parse a JSON file; the files the loop reads back must also have the shape it reads."""
    data = read_json(path)
    if path.name in (MANIFEST, STEP_STAMP, REF_FILE, "run.json", "summary.json", "d0.json", "eval.json", "thresholds.json",
                     "train_config.json", "train_summary.json", "report.json") and not isinstance(data, dict):
        raise InputError(f"{path}: is not a JSON object")
    if path.name == "d0.json":
        from ss3dctl.mining.curriculum import d0_values

        if d0_values(data, CLASSES) is None:
            raise InputError(f"{path}: not an init-density file (needs a finite d0 >= 0 for {', '.join(CLASSES)})")
    elif path.name == "thresholds.json" and not isinstance(data.get("classes"), dict):
        raise InputError(f"{path}: not a thresholds file (needs 'classes')")
    elif path.name == "run.json" and path.parent.name != "report" and "sparse" in data and not isinstance(data["sparse"], str):
        raise InputError(f"{path}: 'sparse' is not a path")
    elif path.name == "external.json" and path.parent.name == "model":
        from ss3dctl.detector.external import read_model

        read_model(path)  # an external detector's checkpoint: its files are the ones recorded


def _finite_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def check_train_log(path: Path) -> list[float]:
    """The losses of a train_log.jsonl; a garbled line or a non-finite loss is an InputError."""
    import json

    losses = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except ValueError as exc:
            raise InputError(f"{path}: line {n} is not valid JSON ({exc})") from None
        if not isinstance(entry, dict):
            raise InputError(f"{path}: line {n} is not a JSON object")
        if "loss" in entry:
            if not _finite_number(entry["loss"]):
                raise InputError(f"{path}: line {n} has a non-finite training loss ({entry['loss']!r})")
            losses.append(float(entry["loss"]))
    return losses


def check_checkpoint(path: Path) -> None:
    from ss3dctl.detector.base import read_checkpoint, torch_load  # imports torch

    if path.name in CHECKPOINTS:
        read_checkpoint(path)
    else:  # e.g. checkpoint-last.pt (training state to resume from): it must load
        torch_load(path)


def check_run(run: Path) -> dict:
    """Check every artifact under ``run``; returns counts and ``problems`` (one line each, all of them)."""
    from ss3dctl.engine.shards import read_shard

    run = Path(run)
    if not run.is_dir():
        raise InputError(f"{run}: no such run folder")
    problems = Problems()
    counts = {"parquet_files": 0, "manifests": 0, "json_files": 0, "checkpoints": 0}
    losses: list[float] = []
    outside: set[Path] = set()  # referenced datasets outside the run, checked once each
    for folder, dirs, files in _walk(run):
        if _is_step_folder(folder, dirs, files):
            if MANIFEST not in files:
                problems.add(f"{folder}: a step folder without {MANIFEST} (the step did not finish)")
            else:
                found = problems.run(folder / MANIFEST, lambda: check_manifest(folder))
                for line in found or []:
                    problems.add(line)
                counts["manifests"] += found is not None
            for d in dirs:
                if (folder / d / REF_FILE).is_file():
                    problems.run(folder / d / REF_FILE, lambda: _check_reference(folder, d, run, problems, outside))
        if any(f.endswith(".pt") for f in files) or "train_config.json" in files:
            missing = [c for c in CHECKPOINTS if c not in files]
            if missing:
                problems.add(f"{folder}: a model folder without {' or '.join(missing)} (the training did not finish)")
        for name in files:
            path = folder / name
            if name.startswith("part-") and name.endswith(".parquet"):
                table = folder.name
                if table not in TABLES:
                    problems.add(f"{path}: in a folder named '{table}', which is not a table")
                elif problems.run(path, lambda: read_shard(path, table)) is not None:
                    counts["parquet_files"] += 1
            elif name.endswith(".json"):
                problems.run(path, lambda: check_json(path))
                counts["json_files"] += 1
            elif name == TRAIN_LOG:
                losses += problems.run(path, lambda: check_train_log(path)) or []
            elif name.endswith(".pt"):
                problems.run(path, lambda: check_checkpoint(path))
                counts["checkpoints"] += 1
    bank_sizes = problems.run(run, lambda: _check_rounds(RunLayout(run), problems, outside)) or []
    return {"run": str(run), **counts, "bank_sizes": bank_sizes, "epochs_logged": len(losses), "problems": problems.lines}


def _check_rounds(layout: RunLayout, problems: Problems, outside: set[Path]) -> list[tuple[int, int]]:
    """The datasets of run.json are sound and unchanged, the bank's history only grows (retired instances
    stay in it) and has unique ids, and every trained round was evaluated."""
    from ss3dctl.engine.shards import has_table
    from ss3dctl.tables.bank import changed_base, resolve_bank

    from ss3dctl.engine.refs import stale_line
    from ss3dctl.run.layout import RUN_INPUTS

    for name in RUN_INPUTS:  # each dataset still has the content run.json recorded
        stale = stale_line(lambda: layout.check_input(name))
        if stale is not None:
            problems.add(stale)
    sparse = layout.input_path("sparse")
    if sparse is not None and not sparse.is_dir():
        problems.add(f"{layout.run_json}: its sparse dataset {sparse} does not exist")
        sparse = None
    if sparse is not None:
        problems.run(sparse, lambda: _check_outside(sparse, layout.run_json, layout.root, problems, outside))
    previous_ids: list[str] | None = None
    bank_sizes = []
    for t, r in layout.rounds().items():
        if r.trained and not r.eval_json.exists():
            problems.add(f"{r.folder}: has a model but no eval.json")
        if t == 0:
            continue
        # With MINE=0 (the "RBMM only" ablation) no round mines: the bank stays the sparse one; with
        # TEMPORAL=1 the round's bank is the refined one (layout.bank_dir, the settings read from the run folder).
        bank_dir = layout.bank_dir(t, sparse, mine=None, temporal=None)
        if bank_dir is None or not has_table(bank_dir, "bank"):
            continue
        # The resolved bank (tables.bank: base chain verified and followed); its history keeps every
        # instance ever added, the retired ones included.
        resolved = problems.run(bank_dir, lambda: resolve_bank(bank_dir, verify=False))  # the manifests are checked above
        stale = changed_base(bank_dir)  # a base bank remade after this round's bank was made from it
        if stale is not None:
            problems.add(stale)
        bank = problems.run(bank_dir, lambda: resolved.table(columns=["instance_id"], history=True)) if resolved is not None else None
        if bank is None:
            previous_ids = None
            continue
        ids = bank.column("instance_id").to_pylist()
        if previous_ids is not None and not set(previous_ids) <= set(ids):
            problems.add(f"{bank_dir}: the bank of round {t} does not keep every instance of round {t - 1}")
        if len(set(ids)) != len(ids):
            problems.add(f"{bank_dir}: duplicate instance ids in the bank")
        previous_ids = [i for i in ids if i not in resolved.retired_ids]  # a refined bank holds the active ones
        bank_sizes.append((t, resolved.instances))
    return bank_sizes
