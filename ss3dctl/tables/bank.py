"""The ``bank`` table: the instance bank, one row per instance (key ``instance_id``) with its points in
the box's own frame; its schema, value rules and builder."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from ss3dctl.tables.common import box_columns, points_to_arrow
from ss3dctl.tables.common import (
    BANK_SOURCES,
    BOX_RANGES,
    CLASSES,
    DIFFICULTY,
    IOU,
    NON_NEGATIVE,
    POINTS_TYPE,
    UNIT,
    TableRules,
    _box_fields,
)

BANK = pa.schema(
    [
        pa.field("instance_id", pa.string(), nullable=False),  # unique in the bank
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("label", pa.string(), nullable=False),
        *_box_fields(),
        pa.field("source", pa.string(), nullable=False),  # sparse_annotation | pseudo
        pa.field("round_added", pa.int32(), nullable=False),  # 0 = the sparse annotations
        pa.field("score", pa.float32(), nullable=False),
        pa.field("cls_loss", pa.float32(), nullable=True),  # DLF criterion value
        pa.field("consistency", pa.float32(), nullable=True),  # DCS criterion value (paired IoU)
        pa.field("num_points", pa.int32(), nullable=False),  # DCF criterion value
        pa.field("difficulty", pa.int8(), nullable=False),
        pa.field("points", POINTS_TYPE, nullable=False),  # in the box's own frame
    ]
)

RULES = TableRules(
    ranges={**BOX_RANGES, "round_added": NON_NEGATIVE, "score": UNIT, "cls_loss": NON_NEGATIVE, "consistency": IOU,
            "num_points": NON_NEGATIVE, "difficulty": DIFFICULTY},
    allowed={"label": CLASSES, "source": BANK_SOURCES},
    non_empty=("instance_id", "scene_id"),
    key=("instance_id",),
    row_label=("instance_id", "instance"),
    points=("points",),
    counts_points=True,
)
KEY = RULES.key


def bank_to_table(instance_id, scene_id, label, boxes, source, round_added, score, num_points, difficulty, points,
                  cls_loss=None, consistency=None) -> pa.Table:
    """A ``bank`` table: one row per instance, ``boxes (N, 7)``, ``points[i] (n_i, 4)`` in the box frame.

    Scalars broadcast to every row; ``cls_loss`` / ``consistency`` None means null (not measured).
    """
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 7)
    n = len(boxes)

    def col(value, dtype, arrow_type):
        if value is None:
            return pa.nulls(n, arrow_type)
        arr = np.asarray(value, dtype=dtype)
        return pa.array(np.full(n, arr.item(), dtype=dtype) if arr.ndim == 0 else arr, arrow_type)

    def strings(value):
        return pa.array([value] * n if isinstance(value, str) else list(value), pa.string())

    cols = {"instance_id": strings(instance_id), "scene_id": strings(scene_id), "label": strings(label)}
    cols.update({name: pa.array(values, pa.float32()) for name, values in box_columns(boxes).items()})
    cols.update(
        {
            "source": strings(source),
            "round_added": col(round_added, np.int32, pa.int32()),
            "score": col(score, np.float32, pa.float32()),
            "cls_loss": col(cls_loss, np.float32, pa.float32()),
            "consistency": col(consistency, np.float32, pa.float32()),
            "num_points": col(num_points, np.int32, pa.int32()),
            "difficulty": col(difficulty, np.int8, pa.int8()),
            "points": points_to_arrow(points),
        }
    )
    return pa.table(cols)


# ---------------------------------------------------------------- the resolved bank (the one reader)
#
# A bank folder's ``bank`` table holds the instances its step added; ``bank/_base.json`` (written by
# ``mine``) names the bank it grew from, ``{"dataset": <path relative to the folder>, "digest": <that
# bank's resolved digest>}``, and its ``retired`` table the instances this round retired. The bank of
# round t is therefore the chain sparse -> round 2 -> ... -> round t: every level's instances (shards
# aligned with the scenes), less those any level retired. A folder without ``_base.json`` (sparsify,
# refine-temporal, a bank made elsewhere) is a whole bank. Every reader goes through resolve_bank.

BASE_FILE = "_base.json"
HISTORY_COLUMNS = (pa.field("retired_round", pa.int32(), nullable=True), pa.field("retire_reason", pa.string(), nullable=True))


@dataclass(frozen=True)
class BankLevel:
    """One folder of a bank chain: the instances it added and the retirements it made."""

    folder: Path
    bank: tuple[Path, ...]
    retired: tuple[Path, ...]


@dataclass(frozen=True)
class ResolvedBank:
    """The bank of a folder with its base chain followed (oldest level first), checked without its points.

    ``shards[i]``: the bank files (every level) that can hold scenes shard ``i``'s instances (given
    ``scene_files``); ``retired_ids``: the instances some level retired; ``instances``: the active
    ones; ``history_size``: every instance ever added; ``max_round``: the newest round that added or
    retired an instance (-1 for an empty bank); ``digest``: the content identity of the whole chain."""

    folder: Path
    levels: tuple[BankLevel, ...]
    shards: tuple[tuple[Path, ...], ...]
    retired_ids: frozenset
    instances: int
    history_size: int
    max_round: int
    digest: str

    @property
    def folders(self) -> list[Path]:
        return [level.folder for level in self.levels]

    def files(self) -> list[Path]:
        """Every bank file of the chain, grouped by shard name (level order within a name): the order
        of the whole bank as one folder holding each shard's earlier instances, then its newer ones."""
        order: dict[str, list[Path]] = {}
        for level in self.levels:
            for p in level.bank:
                order.setdefault(p.name, []).append(p)
        return [p for name in sorted(order) for p in order[name]]

    def active(self, table: pa.Table) -> pa.Table:
        """The rows of ``table`` (bank rows of this chain) that no level retired."""
        if table is None or not self.retired_ids or table.num_rows == 0:
            return table
        import pyarrow.compute as pc

        gone = pc.is_in(table.column("instance_id"), value_set=pa.array(sorted(self.retired_ids), pa.string()))
        return table.filter(pc.invert(gone))

    def retired_files(self) -> list[Path]:
        return [p for level in self.levels for p in level.retired]

    def _read(self, files, columns=None, scene_ids=None) -> pa.Table:
        import pyarrow.compute as pc

        from ss3dctl.engine.shards import read_shard
        from ss3dctl.tables.common import conform

        cols = None if columns is None else list(dict.fromkeys([*columns, "instance_id", *(["scene_id"] if scene_ids is not None else [])]))
        parts = []
        for p in files:
            t = read_shard(Path(p), "bank", columns=cols)
            if scene_ids is not None:
                t = t.filter(pc.is_in(t.column("scene_id"), value_set=pa.array(sorted(set(scene_ids)), pa.string())))
            parts.append(t)
        if not parts:
            from ss3dctl.tables.registry import TABLES

            schema = TABLES["bank"] if cols is None else pa.schema([TABLES["bank"].field(c) for c in cols])
            return schema.empty_table()
        table = pa.concat_tables(parts) if columns is not None else pa.concat_tables([conform(t, "bank") for t in parts])
        return table

    def table(self, columns=None, history: bool = False) -> pa.Table:
        """The active bank (``history``: every instance ever added, with ``retired_round`` and
        ``retire_reason``, null where still active), in the order of :meth:`files`."""
        table = self._read(self.files(), columns)
        if history:
            return self._with_history(table)
        table = self.active(table)
        return table if columns is None else table.select(list(columns))

    def rows(self, index: int, scene_ids, columns=None) -> pa.Table:
        """The active instances of ``scene_ids`` from the files of scenes shard ``index``."""
        table = self.active(self._read(self.shards[index], columns, scene_ids))
        return table if columns is None else table.select(list(columns))

    def retirements(self) -> pa.Table:
        """Every retirement of the chain (the ``retired`` table of each level, oldest first)."""
        from ss3dctl.engine.shards import read_shard
        from ss3dctl.tables.retired import RETIRED

        parts = [read_shard(p, "retired") for level in self.levels for p in level.retired]
        return pa.concat_tables(parts) if parts else RETIRED.empty_table()

    def _with_history(self, table: pa.Table) -> pa.Table:
        gone = self.retirements()
        by_id = dict(zip(gone.column("instance_id").to_pylist(), zip(gone.column("retired_round").to_pylist(),
                                                                       gone.column("retire_reason").to_pylist())))
        ids = table.column("instance_id").to_pylist()
        rounds = [by_id.get(i, (None, None))[0] for i in ids]
        reasons = [by_id.get(i, (None, None))[1] for i in ids]
        table = table.append_column(HISTORY_COLUMNS[0], pa.array(rounds, pa.int32()))
        return table.append_column(HISTORY_COLUMNS[1], pa.array(reasons, pa.string()))


def base_of(folder: Path) -> Path | None:
    """The bank folder ``folder``'s bank grew from (``bank/_base.json``), or None for a whole bank."""
    from ss3dctl.engine.refs import read_reference

    path = Path(folder) / "bank" / BASE_FILE
    if not path.exists():
        return None
    return read_reference(path, base=folder, what="bank base reference")[0]


def write_base(out: Path, base: Path, digest: str) -> Path:
    """``OUT/bank/_base.json``: the bank of ``out`` grew from the bank of ``base`` (whose resolved digest is ``digest``)."""
    from ss3dctl.engine.refs import reference
    from ss3dctl.engine.shards import atomic_write_json

    path = Path(out) / "bank" / BASE_FILE
    atomic_write_json(path, reference(base, out, digest))
    return path


def bank_chain(bank_dir: Path) -> list[Path]:
    """The bank folders ``bank_dir`` grew from, oldest first, ending with ``bank_dir`` (a cycle is an InputError)."""
    from ss3dctl.errors import InputError

    chain, seen, folder = [], set(), Path(bank_dir)
    while folder is not None:
        key = str(folder.resolve())
        if key in seen:
            raise InputError(f"{folder / 'bank' / BASE_FILE}: bank base cycle")
        seen.add(key)
        chain.append(folder)
        folder = base_of(folder)
    return chain[::-1]


def chain_digest(chain: list[Path], rehash: bool = True) -> str:
    """The content digest of a bank chain (oldest first): every level's manifest verified (``rehash=False``:
    its listing only, trusting its sha256s, for check-run, which compares files with manifests itself)
    and each level's recorded base digest checked against the levels below it; a mismatch (or none recorded) is a StaleReferenceError (ss3dctl.engine.refs)."""
    from ss3dctl.engine.pipeline import json_digest
    from ss3dctl.engine.refs import check_digest, read_reference
    from ss3dctl.engine.shards import verify_folder

    digest = None
    for k, folder in enumerate(chain):
        verified = verify_folder(folder, rehash=rehash)
        if k:
            path = folder / "bank" / BASE_FILE
            recorded = read_reference(path, base=folder, what="bank base reference")[1]
            check_digest(path, recorded, digest, chain[k - 1], f"rerun the step that made {folder}")
        digest = json_digest([digest, verified.table_digest("bank", "retired")])
    return digest


def changed_base(bank_dir: Path) -> str | None:
    """check-run's test of ``bank_dir``'s recorded base digests, without rehashing: the problem line, or
    None when they hold (or a manifest is unreadable: check-run reports that on its own)."""
    from ss3dctl.engine.refs import stale_line

    return stale_line(lambda: chain_digest(bank_chain(bank_dir), rehash=False))


def resolve_bank(bank_dir: Path, scene_files=None, shard_ids: list[list[str]] | None = None, verify: bool = True) -> ResolvedBank:
    """The bank of ``bank_dir`` with its base chain: every level's folder verified against its
    manifest, its recorded base digest checked, every column but the points checked one shard at a
    time (values, scenes all in the dataset when ``shard_ids`` is given, ``instance_id`` unique over
    the whole history, retirements naming instances of the history), so nothing is written for a bad
    bank and no step holds all of it. A level's bank shard ``i`` serves scenes shard ``i`` when it is
    laid out like the scenes; otherwise every scenes shard reads all of that level's shards,
    filtered by scene. The points are validated where a shard reads them. ``verify=False`` (check-run,
    which checks every manifest itself) skips the manifests and the digests (``digest`` is then "")."""
    import pyarrow.compute as pc

    from ss3dctl.errors import InputError
    from ss3dctl.engine.shards import list_shards, read_shard
    from ss3dctl.tables.common import SOURCE_SPARSE, check_unique_across
    from ss3dctl.tables.names import check_scenes_known
    from ss3dctl.tables.registry import TABLES

    chain = bank_chain(bank_dir)
    digest = chain_digest(chain) if verify else None
    levels = [BankLevel(folder, tuple(list_shards(folder, "bank", required=k == 0)), tuple(list_shards(folder, "retired", required=False)))
              for k, folder in enumerate(chain)]
    all_ids = set().union(*map(set, shard_ids)) if shard_ids is not None else None
    columns = [c for c in TABLES["bank"].names if c != "points"]
    keys, history, max_round, per_shard = [], {}, -1, []
    for level in levels:
        aligned = scene_files is not None and [p.name for p in level.bank] == [Path(p).name for p in scene_files]
        for k, path in enumerate(level.bank):
            table = read_shard(path, "bank", columns=columns)
            ids = set(pc.unique(table.column("scene_id")).to_pylist())
            if all_ids is not None:
                check_scenes_known(ids, all_ids, level.folder, "bank holds instances of", "this dataset")
            aligned = aligned and ids <= set(shard_ids[k])
            keys.append((str(path), table.select(["instance_id"])))
            history.update(zip(table.column("instance_id").to_pylist(), table.column("source").to_pylist()))
            if table.num_rows:
                max_round = max(max_round, int(pc.max(table.column("round_added")).as_py()))
        if scene_files is not None:
            per_shard.append([(p,) for p in level.bank] if aligned else [tuple(level.bank)] * len(scene_files))
    check_unique_across(keys, "bank")
    retired: set[str] = set()
    for level in levels:
        for path in level.retired:
            table = read_shard(path, "retired", columns=["instance_id", "retired_round"])
            if table.num_rows:
                max_round = max(max_round, int(pc.max(table.column("retired_round")).as_py()))
            for iid in table.column("instance_id").to_pylist():
                if iid not in history:
                    raise InputError(f"{path}: retires instance '{iid}', which the bank never held")
                if history[iid] == SOURCE_SPARSE or iid in retired:
                    raise InputError(f"{path}: retires instance '{iid}', " + ("an annotation" if iid not in retired else "retired before"))
                retired.add(iid)
    shards = tuple(tuple(p for level in per_shard for p in level[i]) for i in range(len(scene_files))) if scene_files is not None else ()
    return ResolvedBank(Path(bank_dir), tuple(levels), shards, frozenset(retired), len(history) - len(retired), len(history), max_round,
                        digest or "")


def read_bank_table(bank_dir: Path, columns=None, history: bool = False) -> pa.Table:
    """The resolved (active) bank of ``bank_dir`` as one table (``history``: every instance, see
    :meth:`ResolvedBank.table`)."""
    return resolve_bank(bank_dir).table(columns, history=history)
