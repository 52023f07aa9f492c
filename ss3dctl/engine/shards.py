"""Parquet shard I/O: dataset layout, atomic writes, manifests, references and table readers.

A dataset is a folder of tables, ``DIR/TABLE/part-NNNNN.parquet``. A table folder may instead hold
``_ref.json`` (``{"dataset": "<path>", "digest": ...}``, the path relative to the folder holding the
dataset) meaning "this table is the one of that other dataset, with this content"
(:mod:`ss3dctl.engine.refs`); readers follow it. ``sparsify`` uses that for ``scenes`` so point
clouds are not copied.

Writes go to a temp file in the same folder and are renamed into place (:mod:`ss3dctl.engine.files`),
so a shard file that exists is complete. Every step output folder is written by the one step engine
(:mod:`ss3dctl.engine.pipeline`: the output lock, the stamp, per-shard sidecars, rollback of what a
failed run wrote, ``manifest.json``); tables made in memory go through it too
(:mod:`ss3dctl.engine.tables_step`). A step reads an input folder only after :func:`verify_folder`
found its manifest complete and in agreement with its files (sizes, sha256, no unlisted part file;
references followed).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import pyarrow as pa
import pyarrow.parquet as pq

from ss3dctl.engine.files import atomic_path, atomic_write_bytes, atomic_write_json  # noqa: F401  (the writers' one import)
from ss3dctl.errors import InputError
from ss3dctl.tables.common import (
    check_file_schema,
    columns_added_after,
    conform,
    fill_added_columns,
    validate_values,
    with_metadata,
)

REF_FILE = "_ref.json"
MANIFEST = "manifest.json"
STEP_STAMP = "_step.json"
SUMMARY = "summary.json"


def shard_name(index: int) -> str:
    return f"part-{index:05d}.parquet"


# ---------------------------------------------------------------- writing (atomic: ss3dctl.engine.files)


def write_parquet(path: Path, table: pa.Table, name: str, step: str, round_: int = -1) -> Path:
    """Conform ``table`` to the schema of ``name``, stamp metadata and write it atomically."""
    path = Path(path)
    table = conform(table, name)
    table = table.replace_schema_metadata(with_metadata(table.schema, name, step, round_).metadata)
    options = {}
    if "points" in table.column_names:
        # Point clouds: byte-stream-split floats compress better and write faster than the default
        # dictionary encoding, which finds almost no repeated values in float coordinates.
        others = [c for c in table.column_names if c != "points"]
        options = {"use_dictionary": others, "column_encoding": {"points.list.element.list.element": "BYTE_STREAM_SPLIT"}}
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", **options)
    return path


# ---------------------------------------------------------------- reading


def table_dir(dataset: Path, table: str) -> Path:
    """The folder holding ``table``'s shards, following a ``_ref.json`` reference."""
    folder = Path(dataset) / table
    seen = set()
    while (folder / REF_FILE).exists():
        ref_path = folder / REF_FILE
        if ref_path.resolve() in seen:
            raise InputError(f"{ref_path}: reference cycle")
        seen.add(ref_path.resolve())
        from ss3dctl.engine.refs import read_reference

        target, _ = read_reference(ref_path, base=folder.parent)  # its digest: verify_folder checks it
        folder = target / table
    return folder


def write_reference(out: Path, table: str, dataset: Path, digest: str | None = None) -> Path:
    """Make ``OUT/table`` a reference to ``dataset``'s table (no copy): ``OUT/table/_ref.json``, its
    path relative to ``out`` and the table's content digest (:mod:`ss3dctl.engine.refs`; ``digest``:
    already known from the caller's verified input, else taken here)."""
    from ss3dctl.engine.refs import reference

    if digest is None:
        digest = verify_folder(dataset).table_digest(table)
    path = Path(out) / table / REF_FILE
    atomic_write_json(path, reference(dataset, out, digest))
    return path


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
    pf, meta = open_shard(path, table)
    predates = set(columns_added_after(table, meta.schema_version)) - set(pf.schema_arrow.names)
    present = None if columns is None else [c for c in columns if c not in predates]
    try:
        data = pf.read(columns=present)
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputError(f"{path}: corrupt Parquet data ({_first_line(exc)})") from None
    data = fill_added_columns(data, table, meta.schema_version, columns)  # an older file: its missing columns as nulls
    validate_values(data, table, str(path))  # the value rules of tables.registry.VALUE_RULES, on the columns read
    return data


def shard_meta(path: Path, table: str):
    return open_shard(path, table)[1]


def read_table(dataset: Path, table: str, columns: Sequence[str] | None = None, required: bool = True) -> pa.Table:
    """All shards of ``table`` in ``dataset`` concatenated (checked against the contract)."""
    from ss3dctl.tables.registry import TABLES

    shards = list_shards(dataset, table, required=required)
    if not shards:
        schema = TABLES[table]
        if columns is not None:
            schema = pa.schema([schema.field(c) for c in columns])
        return schema.empty_table()
    from ss3dctl.tables.common import check_unique_across

    parts = [read_shard(p, table, columns) for p in shards]
    check_unique_across(zip(map(str, shards), parts), table)  # each shard checked its own keys on read
    return pa.concat_tables(parts)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


# ---------------------------------------------------------------- step output


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ---------------------------------------------------------------- verified inputs


@dataclass(frozen=True)
class VerifiedFolder:
    """A step output whose ``manifest.json`` agrees with its files (and those it references).

    ``files`` maps every table file a reader of this folder sees (references followed) to its
    sha256, so a consumer can key its results by content rather than by path.
    """

    path: Path
    manifest: dict
    files: dict  # str(resolved file path) -> sha256

    @property
    def step(self) -> str:
        return str(self.manifest.get("step", ""))

    @property
    def round(self) -> int:
        return int(self.manifest.get("round", -1))

    def sha256(self, path: Path) -> str:
        return self.files[str(Path(path).resolve())]

    def table_digest(self, *tables: str) -> str:
        """sha256 over the (table, file name, sha256) of the given tables' files: their content identity."""
        h = hashlib.sha256()
        for table in tables:
            for shard in list_shards(self.path, table, required=False):
                h.update(f"{table}/{shard.name}:{self.sha256(shard)}\n".encode())
        return h.hexdigest()


_VERIFIED: dict = {}


def verify_folder(folder: Path, step: str | tuple[str, ...] | None = None, rehash: bool = True) -> VerifiedFolder:
    """Refuse (one-line InputError naming the folder) a step output whose manifest is missing,
    unreadable, lists an absent file, disagrees with a file's size or sha256, or leaves a part
    file unlisted (a half-written or foreign shard); tables referenced by ``_ref.json`` are
    verified against their own folder's manifest. ``step``: the step(s) that must have made it.
    ``rehash=False`` trusts the manifest's sha256s (for a caller that compares them itself)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    path = folder / MANIFEST
    if not path.is_file():
        raise InputError(f"{folder}: no manifest.json, so not a finished ss3dctl step output (rerun the step that makes it)")
    try:
        manifest = json.loads(path.read_text())
        entries = manifest["files"]
        listed = {str(e["path"]): e for e in entries}
        if not isinstance(manifest.get("step", ""), str) or any(not isinstance(e.get("sha256"), str) for e in entries):
            raise TypeError
        for e in entries:
            for key in ("bytes", "rows"):  # counts, when given ("abc" or true would fail below with no file named)
                if key in e and not is_count(e[key]):
                    raise InputError(f"{path}: entry {e['path']} has {key} {e[key]!r}, not a count")
    except (ValueError, KeyError, TypeError, AttributeError, UnicodeDecodeError, OSError):
        raise InputError(f"{path}: unreadable or malformed manifest") from None
    steps = (step,) if isinstance(step, str) else step
    if steps and manifest.get("step") not in steps:
        raise InputError(f"{folder}: made by step '{manifest.get('step')}', expected {' or '.join(repr(s) for s in steps)}")
    for rel in sorted(str(p.relative_to(folder)) for p in folder.glob("*/part-*.parquet")):
        if rel not in listed:
            raise InputError(f"{folder}: {rel} is not listed in manifest.json (a half-written or foreign shard)")
    stats = []
    for rel, entry in listed.items():
        file = folder / rel
        if Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise InputError(f"{path}: file path '{rel}' leaves the folder")
        try:
            st = file.stat()
        except FileNotFoundError:
            raise InputError(f"{folder}: {rel} listed in manifest.json is missing") from None
        if "bytes" in entry and int(entry["bytes"]) != st.st_size:
            raise InputError(f"{folder}: {rel} has {st.st_size} bytes, manifest.json says {entry['bytes']}")
        stats.append((str(file.resolve()), st.st_size, st.st_mtime_ns, entry["sha256"]))
    key = (str(path.resolve()), path.stat().st_mtime_ns, tuple(stats))
    if rehash and key not in _VERIFIED:
        digests = _sha256_many([Path(s[0]) for s in stats])
        for (resolved, _, _, want), got in zip(stats, digests):
            if got != want:
                raise InputError(f"{folder}: {Path(resolved).relative_to(folder.resolve())} does not match manifest.json (sha256 differs)")
        _VERIFIED[key] = True
    files = {s[0]: s[3] for s in stats}
    from ss3dctl.engine.refs import follow_table_reference

    for ref in sorted(folder.glob(f"*/{REF_FILE}")):  # the referenced table, checked against the digest the reference recorded
        files.update(follow_table_reference(ref, rehash=rehash).files)
    return VerifiedFolder(folder, manifest, files)


def is_count(value) -> bool:
    """A manifest's ``bytes`` or ``rows``: an int >= 0 (not a bool, a string or a float)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _sha256_many(paths: Sequence[Path]) -> list[str]:
    """sha256 of each file, on a few threads (hashlib releases the GIL on large reads)."""
    if len(paths) <= 1:
        return [sha256_file(p) for p in paths]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=min(8, len(paths), os.cpu_count() or 1)) as pool:
        return list(pool.map(sha256_file, paths))


def path_within(inner: Path, outer: Path) -> bool:
    """True if ``inner`` is ``outer`` or lies inside it (symlinks resolved)."""
    inner, outer = Path(inner).resolve(), Path(outer).resolve()
    return inner == outer or outer in inner.parents
