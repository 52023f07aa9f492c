"""The two data steps of the stream (appendix Algorithm "stream_input"): what a batch trains on, and
what the memory keeps of it.

- :class:`StreamInputStep` (``stream-input``): a sparse dataset of the memory's scenes and the
  batch's new scenes, ``S_t u M``, in that order. The memory's scenes come with their
  fully-annotated boxes and bank; the new scenes are unlabeled scenes of the stream's sparse
  split (no boxes, nothing in the bank) or, for the initial stage, its labeled scenes (their
  sparse boxes and bank). The scenes are copied, not referenced, so that nothing read from the
  stream needs to stay on disk after its batch. ``split.json`` lists the labeled (memory and
  annotated) and the unlabeled scenes, as sparsify's does.
- :class:`MemoryStep` (``stream-memory``): the memory after a batch. It draws, by a seeded
  generator, up to ``memory`` of the batch's fully-annotated scenes (those the final bank holds at
  least one instance of) and writes each with its original points, its bank instances as its boxes
  and its bank instances themselves. Carried instances become annotations of the next batch:
  ``round_added`` 0 and ids ``<scene>/m<k>`` (a mined id ``<scene>/p<k>/r<t>`` of the next
  batch's rounds can then never collide with one carried from an earlier batch).

Both keep ``gt_boxes`` (the hidden truth, for evaluation and check-run only) of the scenes they
write. Shards hold ``per_shard`` scenes; every choice depends on the seed and the scene ids only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ss3dctl.errors import InputError
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import PipelineStep, Task, aligned_shards, run_step
from ss3dctl.engine.shards import atomic_write_json, has_table, list_shards, read_shard, shard_name, verify_folder, write_parquet
from ss3dctl.tables.common import CLASSES, conform
from ss3dctl.tables.names import check_scenes_known

TABLES = ("scenes", "boxes", "gt_boxes", "bank")
PER_SHARD = 32


def _ids_by_shard(scene_files) -> list[list[str]]:
    return [read_shard(p, "scenes", columns=["scene_id"]).column("scene_id").to_pylist() for p in scene_files]


def _rows_of(files: Sequence[Path], table: str, ids: Sequence[str]) -> pa.Table:
    """The rows of ``ids`` in ``table`` shards ``files``, grouped by scene in the order of ``ids``
    (within a scene, in file order)."""
    wanted = pa.array(list(ids), pa.string())
    parts = [t.filter(pc.is_in(t.column("scene_id"), value_set=wanted)) for t in (read_shard(Path(p), table) for p in files)]
    rows = conform(pa.concat_tables(parts), table) if parts else None
    if rows is None or rows.num_rows == 0:
        return rows
    rank = {sid: k for k, sid in enumerate(ids)}
    key = np.array([rank[s] for s in rows.column("scene_id").to_pylist()], dtype=np.int64)
    return rows.take(pa.array(np.argsort(key, kind="stable")))


class _Origin:
    """A dataset the stream reads scenes from: per scenes shard, its ids and the shards of each table."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.verified = verify_folder(self.folder)
        self.scene_files = list_shards(self.folder, "scenes")
        self.ids = _ids_by_shard(self.scene_files)
        self.shard_of = {sid: k for k, ids in enumerate(self.ids) for sid in ids}
        self.files = {t: (aligned_shards(self.folder, t, self.scene_files) if has_table(self.folder, t) else [[] for _ in self.scene_files])
                      for t in TABLES[1:]}
        self.files["scenes"] = [[p] for p in self.scene_files]

    def inputs_of(self, ids: Sequence[str]) -> list[str]:
        shards = sorted({self.shard_of[s] for s in ids})
        return [str(p) for k in shards for t in TABLES for p in self.files[t][k]]

    def rows(self, table: str, ids: Sequence[str]) -> pa.Table | None:
        shards = sorted({self.shard_of[s] for s in ids})
        files = [p for k in shards for p in self.files[table][k]]
        return _rows_of(files, table, ids) if files else None


def _chunks(items: Sequence, size: int) -> list[list]:
    return [list(items[i:i + size]) for i in range(0, len(items), size)]


def _write_shard(out: Path, index: int, tables: dict[str, pa.Table | None], step: str, round_: int) -> dict:
    from ss3dctl.tables.registry import TABLES as SCHEMAS

    counts = {}
    for name in TABLES:
        table = tables.get(name)
        if table is None:
            table = SCHEMAS[name].empty_table()
        write_parquet(out / name / shard_name(index), table, name, step, round_)
        counts[name] = table.num_rows
    return counts


class StreamInputStep(PipelineStep):
    """``S_t u M``: the memory's scenes, then ``scene_ids`` of the stream's sparse split ``source``."""

    name = "stream-input"
    round = 0

    def __init__(self, source: Path, scene_ids: Sequence[str], memory: Path | None, out_dir: Path, per_shard: int = PER_SHARD):
        super().__init__([out_dir])
        self.source, self.memory, self.scene_ids = Path(source), (Path(memory) if memory else None), list(scene_ids)
        self.per_shard = per_shard

    def prepare(self) -> None:
        from ss3dctl.run.layout import read_json

        self.origins = {"source": _Origin(self.source)}
        if self.memory is not None:
            self.origins["memory"] = _Origin(self.memory)
        self.inputs = [o.verified for o in self.origins.values()]
        split = read_json(self.source / "split.json")
        if not isinstance(split, dict) or not isinstance(split.get("labeled"), list):
            raise InputError(f"{self.source / 'split.json'}: no list of labeled scenes (not a sparsify output?)")
        self.source_labeled = set(split["labeled"])
        unknown = [s for s in self.scene_ids if s not in self.origins["source"].shard_of]
        if unknown:
            raise InputError(f"{self.source}: has no scene '{unknown[0]}'")
        memory_ids = [s for ids in self.origins["memory"].ids for s in ids] if self.memory is not None else []
        both = set(memory_ids) & set(self.scene_ids)
        if both:
            raise InputError(f"{self.memory}: memory already holds scene '{sorted(both)[0]}' of the batch")
        self.order = [("memory", s) for s in memory_ids] + [("source", s) for s in self.scene_ids]

    def settings(self) -> dict:
        return {"per_shard": self.per_shard}

    def tasks(self) -> list[Task]:
        out = []
        for i, chunk in enumerate(_chunks(self.order, self.per_shard)):
            inputs = [p for name, o in self.origins.items() for p in o.inputs_of([s for w, s in chunk if w == name])]
            out.append(Task(i, tuple((0, f"{t}/{shard_name(i)}") for t in TABLES), inputs=tuple(inputs), params=chunk, payload=chunk))
        return out

    def run_shard(self, task: Task) -> dict:
        tables: dict[str, pa.Table | None] = {}
        for name in TABLES:
            parts = []
            for origin in ("memory", "source"):
                ids = [s for w, s in task.payload if w == origin]
                if ids:
                    rows = self.origins[origin].rows(name, ids)
                    if rows is not None:
                        parts.append(rows)
            tables[name] = pa.concat_tables(parts) if parts else None
        counts = _write_shard(self.outs[0], task.index, tables, self.name, self.round)
        counts["memory_scenes"] = sum(w == "memory" for w, _ in task.payload)
        return counts

    def finalize(self, counts: list[dict]) -> dict:
        memory = [s for w, s in self.order if w == "memory"]
        labeled = set(memory) | (set(self.scene_ids) & self.source_labeled)
        all_ids = [s for _, s in self.order]
        atomic_write_json(self.outs[0] / "split.json", {"labeled": sorted(labeled), "unlabeled": sorted(set(all_ids) - labeled)})
        return {"step": self.name, "output": str(self.outs[0]), "source": str(self.source),
                "memory": str(self.memory) if self.memory else None, "scenes": len(all_ids), "memory_scenes": len(memory),
                "new_scenes": len(self.scene_ids), "labeled_scenes": len(labeled),
                **{f"{t}_rows": sum(c[t] for c in counts) for t in TABLES[1:]}}


def choose_memory(candidates: Sequence[str], size: int, seed: int, batch: int) -> list[str]:
    """Up to ``size`` of ``candidates`` drawn uniformly by ``(seed, batch)``, in the candidates' order."""
    if len(candidates) <= size:
        return list(candidates)
    rng = np.random.default_rng([seed, batch, 11])
    picked = set(rng.choice(len(candidates), size=size, replace=False).tolist())
    return [s for k, s in enumerate(candidates) if k in picked]


class MemoryStep(PipelineStep):
    """The memory after batch ``batch``: up to ``size`` fully-annotated scenes of ``dataset`` (the
    batch's stream-input) with the instances that ``bank`` (its final bank) holds of them."""

    name = "stream-memory"
    round = 0

    def __init__(self, dataset: Path, bank: Path, out_dir: Path, size: int, seed: int, batch: int, per_shard: int = PER_SHARD):
        super().__init__([out_dir])
        self.dataset, self.bank = Path(dataset), Path(bank)
        self.size, self.seed, self.batch, self.per_shard = size, seed, batch, per_shard

    def prepare(self) -> None:
        self.origin = _Origin(self.dataset)
        self.bank_verified = verify_folder(self.bank) if self.bank.resolve() != self.dataset.resolve() else None
        self.inputs = [self.origin.verified] + ([self.bank_verified] if self.bank_verified else [])
        # The final bank resolved (tables.bank: its base chain followed, retired instances out).
        from ss3dctl.tables.bank import resolve_bank

        self.resolved = resolve_bank(self.bank)
        known = {f.path.resolve() for f in self.inputs}
        self.inputs += [verify_folder(f) for f in self.resolved.folders if f.resolve() not in known]
        self.bank_files = self.resolved.files()
        annotated = set(pc.unique(self.resolved.table(columns=["scene_id"]).column("scene_id")).to_pylist())
        all_ids = [s for ids in self.origin.ids for s in ids]
        check_scenes_known(annotated, all_ids, self.bank, "bank holds instances of", self.dataset)
        self.candidates = [s for s in all_ids if s in annotated]
        self.chosen = choose_memory(self.candidates, self.size, self.seed, self.batch)
        self.scenes_in = len(all_ids)

    def settings(self) -> dict:
        return {"size": self.size, "seed": self.seed, "batch": self.batch, "per_shard": self.per_shard}

    def tasks(self) -> list[Task]:
        out = []
        for i, chunk in enumerate(_chunks(self.chosen, self.per_shard)):
            inputs = self.origin.inputs_of(chunk) + [str(p) for p in self.bank_files + self.resolved.retired_files()]
            out.append(Task(i, tuple((0, f"{t}/{shard_name(i)}") for t in TABLES), inputs=tuple(inputs), params=chunk, payload=chunk))
        return out

    def run_shard(self, task: Task) -> dict:
        ids = task.payload
        scenes = self.origin.rows("scenes", ids)
        bank = self.resolved.active(_rows_of(self.bank_files, "bank", ids))
        bank, boxes = carried_instances(scenes, bank)
        tables = {"scenes": scenes, "boxes": boxes, "gt_boxes": self.origin.rows("gt_boxes", ids), "bank": bank}
        counts = _write_shard(self.outs[0], task.index, tables, self.name, self.round)
        labels = bank.column("label").to_pylist()
        counts["instances"] = {c: labels.count(c) for c in CLASSES}
        counts["pseudo"] = sum(1 for s in bank.column("source").to_pylist() if s != "sparse_annotation")
        return counts

    def finalize(self, counts: list[dict]) -> dict:
        atomic_write_json(self.outs[0] / "split.json", {"labeled": sorted(self.chosen), "unlabeled": []})
        return {"step": self.name, "output": str(self.outs[0]), "batch": self.batch, "scenes_in": self.scenes_in,
                "fully_annotated_scenes": len(self.candidates), "scenes_kept": len(self.chosen),
                "scenes_dropped": self.scenes_in - len(self.chosen),
                "instances": {c: sum(x["instances"][c] for x in counts) for c in CLASSES},
                "pseudo_instances": sum(x["pseudo"] for x in counts)}


def carried_instances(scenes: pa.Table, bank: pa.Table) -> tuple[pa.Table, pa.Table]:
    """The bank rows re-stamped as annotations of the next batch (ids ``<scene>/m<k>``, round 0), and
    the boxes table they make (one box per instance, points counted in the scene)."""
    from ss3dctl.geometry.inside import count_points_in_boxes
    from ss3dctl.tables.boxes import boxes_to_table, concat_boxes, make_boxes
    from ss3dctl.tables.common import boxes_from_table
    from ss3dctl.tables.scenes import scenes_from_arrow

    sids = bank.column("scene_id").to_pylist()
    seen: dict[str, int] = {}
    new_ids = []
    for s in sids:
        new_ids.append(f"{s}/m{seen.get(s, 0)}")
        seen[s] = seen.get(s, 0) + 1
    bank = bank.set_column(bank.schema.get_field_index("instance_id"), "instance_id", pa.array(new_ids, pa.string()))
    bank = bank.set_column(bank.schema.get_field_index("round_added"), "round_added", pa.array(np.zeros(len(sids), np.int32)))
    all_boxes = boxes_from_table(bank).reshape(-1, 7)
    labels = np.asarray(bank.column("label").to_pylist(), dtype=object)
    sources = np.asarray(bank.column("source").to_pylist(), dtype=object)
    scores = bank.column("score").to_numpy()
    parts = []
    for scene in scenes_from_arrow(scenes):
        rows = np.nonzero(np.asarray(sids, dtype=object) == scene.scene_id)[0]
        if not len(rows):
            continue
        counts = count_points_in_boxes(scene.points[:, :3], all_boxes[rows])
        parts.append(make_boxes(scene.scene_id, labels[rows], all_boxes[rows], difficulty=0, num_points=counts, source=sources[rows],
                                score=scores[rows], box_index=np.arange(len(rows)), instance_id=np.asarray(new_ids, dtype=object)[rows]))
    return bank, boxes_to_table(concat_boxes(parts)) if parts else None


def stream_input(source: Path, scene_ids: Sequence[str], memory: Path | None, out_dir: Path,
                 executor: ExecutorConfig = ExecutorConfig(), force: bool = False) -> dict:
    """Write ``S_t u M`` to ``out_dir``; returns the summary."""
    return run_step(StreamInputStep(source, scene_ids, memory, out_dir), executor, force=force)


def stream_memory(dataset: Path, bank: Path, out_dir: Path, size: int, seed: int, batch: int,
                  executor: ExecutorConfig = ExecutorConfig(), force: bool = False) -> dict:
    """Write the memory after batch ``batch`` to ``out_dir``; returns the summary."""
    return run_step(MemoryStep(dataset, bank, out_dir, size, seed, batch), executor, force=force)


__all__ = ["StreamInputStep", "MemoryStep", "choose_memory", "carried_instances", "stream_input", "stream_memory"]
