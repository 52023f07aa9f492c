"""Parquet shard I/O: dataset layout, atomic writes, manifests, references and table readers.

A dataset is a folder of tables, ``DIR/TABLE/part-NNNNN.parquet``. A table folder may instead hold
``_ref.json`` (``{"dataset": "<path>"}``, relative to the folder holding the dataset) meaning "this
table is the one of that other dataset"; readers follow it. ``sparsify`` uses that for ``scenes``
so point clouds are not copied.

Writes go to a temp file in the same folder and are renamed into place, so a shard file that exists
is complete. A step writes through :class:`StepOutput`, which removes what *this run* wrote if the
step fails (files of an earlier complete run are never touched) and writes ``manifest.json``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ss3dctl import __version__
from ss3dctl.errors import InputError, SchemaError, SS3DError
from ss3dctl.schema import BOX_COLUMNS, check_file_schema, conform, with_metadata

REF_FILE = "_ref.json"
MANIFEST = "manifest.json"
STEP_STAMP = "_step.json"
SUMMARY = "summary.json"


def shard_name(index: int) -> str:
    return f"part-{index:05d}.parquet"


# ---------------------------------------------------------------- atomic file writes


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n").encode())


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_parquet(path: Path, table: pa.Table, name: str, step: str, round_: int = -1) -> Path:
    """Conform ``table`` to the schema of ``name``, stamp metadata and write it atomically."""
    path = Path(path)
    table = conform(table, name)
    table = table.replace_schema_metadata(with_metadata(table.schema, name, step, round_).metadata)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    options = {}
    if "points" in table.column_names:
        # Point clouds: byte-stream-split floats compress better and write ~2x faster than the
        # default dictionary encoding (measured on synthetic scenes: 16.8 -> 8.1 ms, 1.50 -> 1.22 MiB).
        others = [c for c in table.column_names if c != "points"]
        options = {"use_dictionary": others, "column_encoding": {"points.list.element.list.element": "BYTE_STREAM_SPLIT"}}
    try:
        pq.write_table(table, tmp, compression="zstd", **options)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


# ---------------------------------------------------------------- reading


def table_dir(dataset: Path, table: str) -> Path:
    """The folder holding ``table``'s shards, following a ``_ref.json`` reference."""
    folder = Path(dataset) / table
    seen = set()
    while (folder / REF_FILE).exists():
        ref_path = folder / REF_FILE
        if ref_path in seen:
            raise InputError(f"{ref_path}: reference cycle")
        seen.add(ref_path)
        try:
            ref = json.loads(ref_path.read_text())
            target = Path(ref["dataset"])
        except (ValueError, KeyError, TypeError):
            raise InputError(f"{ref_path}: unreadable table reference") from None
        if not target.is_absolute():
            target = (folder.parent / target).resolve()
        folder = target / table
    return folder


def list_shards(dataset: Path, table: str, required: bool = True) -> list[Path]:
    folder = table_dir(dataset, table)
    if not folder.is_dir():
        if required:
            raise InputError(f"{folder}: no '{table}' table in dataset {dataset}")
        return []
    shards = sorted(folder.glob("part-*.parquet"))
    if required and not shards:
        raise InputError(f"{folder}: '{table}' table has no shards")
    return shards


def has_table(dataset: Path, table: str) -> bool:
    return bool(list_shards(dataset, table, required=False))


def open_shard(path: Path, table: str):
    """Open and check one shard; returns (pq.ParquetFile, FileMeta)."""
    try:
        pf = pq.ParquetFile(path)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputError(f"{path}: not a readable Parquet file ({_first_line(exc)})") from None
    meta = check_file_schema(pf.schema_arrow, table, str(path))
    return pf, meta


def read_shard(path: Path, table: str, columns: Sequence[str] | None = None) -> pa.Table:
    pf, _ = open_shard(path, table)
    try:
        return pf.read(columns=list(columns) if columns is not None else None)
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputError(f"{path}: corrupt Parquet data ({_first_line(exc)})") from None


def shard_meta(path: Path, table: str):
    return open_shard(path, table)[1]


def read_table(dataset: Path, table: str, columns: Sequence[str] | None = None, required: bool = True) -> pa.Table:
    """All shards of ``table`` in ``dataset`` concatenated (checked against the contract)."""
    from ss3dctl.schema import TABLES

    shards = list_shards(dataset, table, required=required)
    if not shards:
        schema = TABLES[table]
        if columns is not None:
            schema = pa.schema([schema.field(c) for c in columns])
        return schema.empty_table()
    parts = [read_shard(p, table, columns) for p in shards]
    return pa.concat_tables(parts)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


# ---------------------------------------------------------------- array helpers


def points_to_arrow(clouds: Sequence[np.ndarray]) -> pa.Array:
    """List of ``(N_i, 4)`` float32 clouds -> a ``list<fixed_size_list<float32, 4>>`` array."""
    counts = np.array([len(c) for c in clouds], dtype=np.int64)
    offsets = np.zeros(len(clouds) + 1, dtype=np.int32)
    np.cumsum(counts, out=offsets[1:])
    if len(clouds):
        flat = np.concatenate([np.ascontiguousarray(c, dtype=np.float32).reshape(-1, 4) for c in clouds])
    else:
        flat = np.zeros((0, 4), np.float32)
    values = pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1), type=pa.float32()), 4)
    return pa.ListArray.from_arrays(pa.array(offsets, type=pa.int32()), values)


def points_from_arrow(column: pa.ChunkedArray | pa.Array) -> list[np.ndarray]:
    """Inverse of :func:`points_to_arrow`: a list of ``(N_i, 4)`` float32 arrays (zero-copy views)."""
    if isinstance(column, pa.ChunkedArray):
        chunks = column.chunks
    else:
        chunks = [column]
    out: list[np.ndarray] = []
    for chunk in chunks:
        # ListArray.offsets index into ListArray.values (the unsliced child), so use both together.
        offsets = chunk.offsets.to_numpy()
        flat = chunk.values.flatten().to_numpy(zero_copy_only=False).reshape(-1, 4)
        for i in range(len(chunk)):
            out.append(flat[offsets[i] : offsets[i + 1]])
    return out


def boxes_from_table(table: pa.Table) -> np.ndarray:
    """``(N, 7)`` float64 box array from a table with the box columns."""
    if table.num_rows == 0:
        return np.zeros((0, 7), np.float64)
    return np.stack([table.column(c).to_numpy().astype(np.float64) for c in BOX_COLUMNS], axis=1)


def box_columns(boxes: np.ndarray) -> dict[str, np.ndarray]:
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 7)
    return {c: boxes[:, i] for i, c in enumerate(BOX_COLUMNS)}


def group_rows(table: pa.Table, key: str = "scene_id") -> dict[str, np.ndarray]:
    """Row indices of ``table`` grouped by the value of ``key`` (insertion order of first appearance)."""
    values = table.column(key).to_pylist()
    groups: dict[str, list[int]] = {}
    for i, v in enumerate(values):
        groups.setdefault(v, []).append(i)
    return {k: np.asarray(v, dtype=np.int64) for k, v in groups.items()}


# ---------------------------------------------------------------- step output


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class StepOutput:
    """The output folder of one step run.

    Use as a context manager. Files written through it are remembered; if the body raises, those
    files (and the folder, if this run created it) are removed, so a failed step leaves no partial
    output and an earlier complete output is kept. ``finish()`` writes ``manifest.json`` with every
    table file (rows, sha256) and the command line; ``write_summary`` writes ``summary.json``.
    ``_step.json`` (written first) records the step and its settings: a rerun with the same settings
    resumes (complete shards are skipped), a folder of another step or other settings is refused.
    """

    def __init__(self, out: Path, step: str, round_: int = -1, config: dict | None = None):
        self.out = Path(out)
        self.step = step
        self.round = round_
        self.config = json.loads(json.dumps(config or {}, default=_json_default))
        self.created_dir = not self.out.exists()
        self.written: list[Path] = []
        stamp = self.out / STEP_STAMP
        if stamp.exists():
            try:
                previous = json.loads(stamp.read_text())
            except ValueError:
                raise InputError(f"{stamp}: unreadable step stamp") from None
            if previous.get("step") != step:
                raise InputError(
                    f"{self.out}: holds the output of step '{previous.get('step')}', not '{step}'; choose another --out"
                )
            if previous.get("config", {}) != self.config or previous.get("round", -1) != round_:
                raise InputError(
                    f"{self.out}: was made by '{step}' with other settings; choose another --out or delete it"
                )
        elif self.out.exists() and any(not p.name.startswith(".") for p in self.out.iterdir()):
            raise InputError(f"{self.out}: exists and is not an ss3dctl '{step}' output; choose another --out")

    def __enter__(self) -> "StepOutput":
        self.out.mkdir(parents=True, exist_ok=True)
        stamp = self.out / STEP_STAMP
        if not stamp.exists():
            atomic_write_json(stamp, {"step": self.step, "round": self.round, "config": self.config})
            self.written.append(stamp)
        return self

    @property
    def finished(self) -> bool:
        """True if an earlier run of this step with the same settings completed."""
        return (self.out / MANIFEST).exists()

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            self.rollback()
        return False

    def rollback(self) -> None:
        for path in self.written:
            try:
                path.unlink()
            except FileNotFoundError:
                pass
        if self.created_dir and self.out.exists():
            shutil.rmtree(self.out, ignore_errors=True)

    def path(self, table: str, index: int) -> Path:
        return self.out / table / shard_name(index)

    def complete(self, table: str, index: int) -> bool:
        """True if the shard exists and is a valid, complete file of this step (rerun skips it)."""
        path = self.path(table, index)
        if not path.exists():
            return False
        try:
            meta = shard_meta(path, table)
        except SS3DError:
            return False
        return meta.step == self.step

    def write(self, table_name: str, index: int, table: pa.Table) -> Path:
        path = write_parquet(self.path(table_name, index), table, table_name, self.step, self.round)
        self.written.append(path)
        return path

    def write_file(self, relpath: str, data: bytes) -> Path:
        path = self.out / relpath
        atomic_write_bytes(path, data)
        self.written.append(path)
        return path

    def write_json(self, relpath: str, obj) -> Path:
        path = self.out / relpath
        atomic_write_json(path, obj)
        self.written.append(path)
        return path

    def reference(self, table: str, dataset: Path) -> None:
        """Make ``OUT/table`` a reference to ``dataset``'s table (no copy)."""
        target = Path(os.path.relpath(Path(dataset).resolve(), self.out.resolve()))
        self.write_json(f"{table}/{REF_FILE}", {"dataset": str(target)})

    def write_summary(self, summary: dict) -> Path:
        return self.write_json(SUMMARY, summary)

    def finish(self, extra: dict | None = None) -> Path:
        files = []
        for path in sorted(self.out.glob("*/part-*.parquet")):
            files.append(
                {
                    "path": str(path.relative_to(self.out)),
                    "rows": pq.ParquetFile(path).metadata.num_rows,
                    "sha256": sha256_file(path),
                }
            )
        manifest = {
            "step": self.step,
            "round": self.round,
            "ss3dctl_version": __version__,
            "command": sys.argv,
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "files": files,
        }
        if extra:
            manifest.update(extra)
        path = self.out / MANIFEST
        atomic_write_json(path, manifest)
        return path


def read_manifest(out: Path) -> dict | None:
    path = Path(out) / MANIFEST
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError:
        raise InputError(f"{path}: unreadable manifest") from None


def chunked(items: Sequence, size: int) -> Iterable[Sequence]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


def raise_schema(path: Path, problem: str) -> None:
    raise SchemaError(f"{path}: {problem}")
