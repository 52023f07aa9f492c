"""A step whose shards are tables already in memory, on the one step engine (:mod:`ss3dctl.engine.pipeline`).

For data made in this process rather than read from an input folder: a test's toy dataset, a
benchmark's damaged labels or replayed predictions, :func:`ss3dctl.tables.dataset.write_dataset`.
Shard ``i`` writes the tables of ``shards[i]`` (``{table name: pa.Table}``, each conformed to its
contract) as ``OUT/TABLE/part-i.parquet``. Everything else is the engine's, as for every step: the
output lock, the stamp and the --force rules, a sidecar per shard keyed by the sha256 of the tables'
content, the manifest, and on failure the removal of what the run wrote. ``references`` make
``OUT/TABLE`` a ``_ref.json`` reference to another dataset's table (no copy); those datasets are
verified inputs, so an --out inside one is refused.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Mapping, Sequence

import pyarrow as pa

from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import PipelineStep, Task, run_step
from ss3dctl.engine.shards import shard_name, verify_folder, write_parquet, write_reference


def table_sha256(table: pa.Table) -> str:
    """sha256 of a table's Arrow IPC stream (schema, metadata and values)."""
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return hashlib.sha256(sink.getvalue().to_pybytes()).hexdigest()


class TablesStep(PipelineStep):
    """Shard ``i`` writes ``shards[i]`` (module docstring); ``name`` and ``round`` stamp the files as
    that step's, ``settings`` (JSON-able) key every shard besides the tables' content."""

    def __init__(self, out: Path, name: str, shards: Sequence[Mapping[str, pa.Table]], round_: int = -1,
                 references: Mapping[str, Path] | None = None, settings: dict | None = None):
        super().__init__([Path(out)])
        self.name, self.round = name, round_
        self.shards = [dict(s) for s in shards]
        self.references = {t: Path(d) for t, d in (references or {}).items()}
        self.extra = dict(settings or {})

    def prepare(self) -> None:
        self.inputs = [verify_folder(d) for d in self.references.values()]

    def settings(self) -> dict:
        return {"settings": self.extra, "references": sorted(self.references)}

    def tasks(self) -> list[Task]:
        return [Task(i, tuple((0, f"{t}/{shard_name(i)}") for t in sorted(tables)),
                     params={t: table_sha256(tables[t]) for t in sorted(tables)}, payload=i)
                for i, tables in enumerate(self.shards)]

    def run_shard(self, task: Task) -> dict:
        rows = {}
        for t, table in sorted(self.shards[task.payload].items()):
            write_parquet(self.outs[0] / f"{t}/{shard_name(task.index)}", table, t, self.name, self.round)
            rows[t] = table.num_rows
        return {"rows": rows}

    def finalize(self, counts: list[dict]) -> dict:
        out = self.outs[0]
        for (table, dataset), folder in zip(self.references.items(), self.inputs):
            write_reference(out, table, dataset, folder.table_digest(table))
        totals: dict[str, int] = {}
        for c in counts:
            for t, n in c["rows"].items():
                totals[t] = totals.get(t, 0) + n
        return {"step": self.name, "out": str(out), "rows": totals, "references": {t: str(d) for t, d in self.references.items()}}


def write_tables(out: Path, step: str, shards: Sequence[Mapping[str, pa.Table]], round_: int = -1,
                 references: Mapping[str, Path] | None = None, settings: dict | None = None, force: bool = False,
                 executor: ExecutorConfig = ExecutorConfig()) -> dict:
    """Write ``shards`` into ``out`` as the output of step ``step`` (module docstring); returns the summary."""
    return run_step(TablesStep(out, step, shards, round_, references, settings), executor, force=force)
