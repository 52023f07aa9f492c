"""Reliability corpus: a corrupted value in any table is refused on read.

Each case corrupts one value of one table (or one KITTI point cloud) in a copy of a small valid
workspace, runs one CLI command on it, and expects: exit code 2, exactly one line on stderr naming the
corrupted file, no output written, and the input files unchanged. ``fault_cases()`` yields the cases and
``run_case()`` runs one, so ``bench/bench_faults.py`` (``make bench-faults``) reuses the corpus.

``validation_cases()`` adds corruptions of more than one value, each with the words its line must hold:
a referenced folder regenerated or swapped (a stale ``_ref.json``, ``_base.json`` or run.json), a name that
would break KITTI text or leave a folder, an external detector's absurd output, a malformed file, and a row
of a scene the dataset does not hold.

A content-checking step engine may refuse a corrupted shard earlier, because its sha256 no longer
matches the folder's manifest; that refusal is accepted too (one line, naming the manifest).
The value corruptions are *resealed* (the manifest updated to the bad file, as if the producing step
had written the bad values itself), so the value rules are what refuses them; a few "tampered" cases
leave the manifest stale. tests/test_value_rules.py calls ``schema.validate_values`` and the readers
directly.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from helpers import predictions_table, write_predictions

CLASS_NAMES = ("Car", "Pedestrian", "Cyclist")
NAN, INF = float("nan"), float("inf")


# ---------------------------------------------------------------- the valid workspace


def build_workspace(root: Path) -> Path:
    """A small valid run in ``root``: ``data`` (toy scenes + boxes), ``sparse`` (sparsify: boxes,
    gt_boxes, bank), ``pred1`` (round-1 predictions), ``broken`` (break-background), ``d0.json``,
    ``plain2``/``aug2`` (round-2 predictions), ``model.pt`` (an untrained micro detector) and
    ``kitti`` (``data`` exported as a KITTI object root)."""
    from click.testing import CliRunner

    from conftest import toy_dataset
    from ss3dctl.cli import main
    from ss3dctl.tables.dataset import read_boxes, write_dataset
    from ss3dctl.detector.fit import TrainConfig
    from ss3dctl.geometry.augment import scene_augment

    root = Path(root)
    scenes, boxes = toy_dataset(n_scenes=6)
    write_dataset(root / "data", scenes, boxes, per_shard=3)

    def cli(*args):
        result = CliRunner().invoke(main, ["--quiet", *map(str, args)])
        assert result.exit_code == 0, result.output
        return result

    cli("sparsify", root / "data", "--out", root / "sparse", "--seed", "0")
    gt = read_boxes(root / "sparse", "gt_boxes")
    gt = gt.take(np.nonzero(np.isin(gt.label, CLASS_NAMES))[0])
    scores = np.full(len(gt), 0.9, np.float32)
    write_predictions(root / "pred1", [predictions_table(gt.scene_id, gt.label, gt.boxes, scores, round_=1)], round_=1)
    write_predictions(root / "plain2", [predictions_table(gt.scene_id, gt.label, gt.boxes, scores, round_=2)], round_=2)
    augmented = []
    for sid in sorted(set(gt.scene_id)):
        rows = np.nonzero(gt.scene_id == sid)[0]
        aug = scene_augment(7, sid)
        augmented.append(predictions_table(gt.scene_id[rows], gt.label[rows], aug.apply_boxes(gt.boxes[rows]), scores[rows],
                                           frame="augmented", augment=aug.to_dict(), round_=2, pass_id="aug"))
    write_predictions(root / "aug2", augmented, round_=2)
    cli("break-background", root / "sparse", "--pred", root / "pred1", "--bank", root / "sparse", "--out", root / "broken", "--round", "1")
    cli("init-density", root / "pred1", "--dataset", root / "sparse", "--out", root / "d0.json")
    cli("export", "kitti", root / "data", "--out", root / "kitti")
    TrainConfig(size="micro").build_detector().save(root / "model.pt")
    return root


# ---------------------------------------------------------------- corruptions


def _table_file(ws: Path, table_dir: str) -> Path:
    return sorted((ws / table_dir).glob("part-*.parquet"))[0]


def _write_like(path: Path, table: pa.Table) -> None:
    """Rewrite ``path`` with ``table`` (same schema and metadata: only the values are wrong)."""
    pq.write_table(table, path)


def reseal(path: Path) -> None:
    """Make the manifest of ``path``'s folder agree with its new content, as if the step that wrote
    the folder had written the bad values itself (what a buggy producer does): then only the value
    rules, not the manifest check, can refuse it."""
    folder = path.parent.parent
    manifest_path = folder / "manifest.json"
    if not manifest_path.is_file():
        return
    manifest = json.loads(manifest_path.read_text())
    rel = str(path.relative_to(folder))
    entry = next((e for e in manifest["files"] if e["path"] == rel), None)
    if entry is None:
        entry = {"path": rel, "rows": 0, "bytes": 0, "sha256": ""}
        manifest["files"].append(entry)
    entry.update({"rows": pq.ParquetFile(path).metadata.num_rows, "bytes": path.stat().st_size,
                  "sha256": hashlib.sha256(path.read_bytes()).hexdigest()})
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    _reseal_references(folder)


def _reseal_references(folder: Path) -> None:
    """Re-record the digest in every ``_ref.json`` of the workspace that refers to ``folder`` (as if the
    step that made the referring folder had run again on the resealed one), so a reader reaches the
    bad value itself rather than stopping at the stale reference (ss3dctl.engine.refs)."""
    from ss3dctl.engine.refs import read_reference
    from ss3dctl.engine.shards import verify_folder

    for ref in sorted(folder.parent.glob("*/*/_ref.json")):
        target, _ = read_reference(ref)
        if target.resolve() == folder.resolve():
            record = json.loads(ref.read_text())
            ref.write_text(json.dumps({**record, "digest": verify_folder(folder).table_digest(ref.parent.name)}))


def tampered(corrupt: Callable[[Path], Path]) -> Callable[[Path], Path]:
    """``corrupt`` without resealing: the shard changed after its step finished."""

    def run(ws: Path) -> Path:
        return corrupt(ws, seal=False)

    return run


def set_value(table_dir: str, column: str, value, row: int = 1) -> Callable[[Path], Path]:
    """Corrupt ``column`` at ``row`` (for fixed-size lists: their first element) of the first shard."""

    def corrupt(ws: Path, seal: bool = True) -> Path:
        path = _table_file(ws, table_dir)
        table = pq.read_table(path)
        index = table.schema.get_field_index(column)
        field = table.schema.field(index)
        col = table.column(column).combine_chunks()
        if pa.types.is_fixed_size_list(field.type):
            width = field.type.list_size
            flat = col.values.to_numpy(zero_copy_only=False).copy()
            flat[row * width] = value
            new = pa.FixedSizeListArray.from_arrays(pa.array(flat, field.type.value_type), width)
        else:
            values = col.to_pylist()  # keeps nulls (numpy would turn them into NaN)
            values[row] = value
            new = pa.array(values, field.type)
        _write_like(path, table.set_column(index, field, new))
        if seal:
            reseal(path)
        return path

    return corrupt


def set_point(table_dir: str, axis: int, value, row: int = 1, point: int = 3) -> Callable[[Path], Path]:
    """Corrupt one coordinate (axis 0-2) or the intensity (axis 3) of one point of ``row``."""

    def corrupt(ws: Path, seal: bool = True) -> Path:
        path = _table_file(ws, table_dir)
        table = pq.read_table(path)
        col = table.column("points").combine_chunks()
        offsets = col.offsets.to_numpy()
        flat = col.values.values.to_numpy(zero_copy_only=False).copy()
        flat[(offsets[row] + point) * 4 + axis] = value
        points = pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float32()), 4))
        index = table.schema.get_field_index("points")
        _write_like(path, table.set_column(index, table.schema.field(index), points))
        if seal:
            reseal(path)
        return path

    return corrupt


def duplicate_row(table_dir: str, row: int = 1) -> Callable[[Path], Path]:
    """Append a copy of ``row`` to the first shard (a repeated key)."""

    def corrupt(ws: Path, seal: bool = True) -> Path:
        path = _table_file(ws, table_dir)
        table = pq.read_table(path)
        _write_like(path, pa.concat_tables([table, table.slice(row, 1)]))
        if seal:
            reseal(path)
        return path

    return corrupt


def key_across_shards(table_dir: str, key: tuple[str, ...]) -> Callable[[Path], Path]:
    """Give row 0 of the second shard the key of row 0 of the first (a key repeated across shards)."""

    def corrupt(ws: Path, seal: bool = True) -> Path:
        first, second = sorted((ws / table_dir).glob("part-*.parquet"))[:2]
        source, table = pq.read_table(first), pq.read_table(second)
        for column in key:
            index = table.schema.get_field_index(column)
            values = table.column(column).to_pylist()
            values[0] = source.column(column)[0].as_py()
            table = table.set_column(index, table.schema.field(index), pa.array(values, table.schema.field(index).type))
        _write_like(second, table)
        if seal:
            reseal(second)
        return second

    return corrupt


def duplicate_shard(table_dir: str) -> Callable[[Path], Path]:
    """Copy the first shard to a new one (every key of it repeated across shards)."""

    def corrupt(ws: Path, seal: bool = True) -> Path:
        path = _table_file(ws, table_dir)
        copy = path.with_name("part-00099.parquet")
        shutil.copy(path, copy)
        if seal:
            reseal(copy)
        return copy

    return corrupt


def kitti_point(axis: int, value, frame: int = 1, point: int = 5) -> Callable[[Path], Path]:
    """Corrupt one value of one KITTI ``.bin`` point cloud."""

    def corrupt(ws: Path) -> Path:
        path = sorted((ws / "kitti" / "training" / "velodyne").glob("*.bin"))[frame]
        points = np.fromfile(path, "<f4").reshape(-1, 4)
        points[point, axis] = value
        points.tofile(path)
        return path

    return corrupt


# ---------------------------------------------------------------- commands (workspace, out) -> argv


def _ws_args(*parts):
    return lambda ws, out: [str(p(ws, out)) if callable(p) else p for p in parts]


def _in(name):
    return lambda ws, out: ws / name


def _out(ws, out):
    return out


COMMANDS: dict[str, Callable[[Path, Path], list[str]]] = {
    "sparsify": _ws_args("sparsify", _in("data"), "--out", _out),
    "pretrain": _ws_args("pretrain", _in("sparse"), "--out", _out, "--epochs", "1", "--detector-size", "micro"),
    "train": _ws_args("train", _in("sparse"), "--init", _in("model.pt"), "--out", _out, "--epochs", "1"),
    "compose": _ws_args("compose", _in("broken"), "--bank", _in("sparse"), "--out", _out, "--round", "1"),
    "break-background": _ws_args("break-background", _in("sparse"), "--pred", _in("pred1"), "--bank", _in("sparse"),
                                 "--out", _out, "--round", "1"),
    "mine": _ws_args("mine", _in("sparse"), "--bank", _in("sparse"), "--plain", _in("plain2"), "--aug", _in("aug2"),
                     "--d0", _in("d0.json"), "--out", _out, "--round", "2", "--rounds", "3"),
    "init-density": _ws_args("init-density", _in("pred1"), "--dataset", _in("sparse"), "--out", _out),
    "eval": _ws_args("eval", "--gt", _in("sparse"), "--pred", _in("pred1"), "--json", _out),
    "ingest": _ws_args("ingest", "kitti", _in("kitti"), "--out", _out),
}

BOX_FAULTS = [
    ("NaN", "dx", NAN), ("inf", "dy", INF), ("negative size", "dz", -1.0), ("zero size", "dx", 0.0),
    ("heading out of range", "heading", 10.0), ("absurd coordinate", "x", 3e38), ("NaN", "y", NAN),
    ("score NaN", "score", NAN), ("score out of range", "score", 2.0),
]
POINT_FAULTS = [
    ("NaN point", 0, NAN), ("inf point", 2, -INF), ("absurd coordinate", 1, 3e38),
    ("intensity out of range", 3, -7.0), ("intensity out of range", 3, 1e30), ("intensity NaN", 3, NAN),
]


@dataclass(frozen=True)
class FaultCase:
    """One corruption and the command that must refuse it. ``kind`` groups cases in bench-faults."""

    name: str
    kind: str
    corrupt: Callable[[Path], Path]  # workspace -> the corrupted file
    command: Callable[[Path, Path], list[str]]  # (workspace, out) -> argv
    known_gap: str = ""  # why this case does not hold yet (the test expects it to fail until fixed)
    expect: str = ""  # the expected outcome beyond the refusal itself: words its one line must hold


def fault_cases() -> Iterator[FaultCase]:
    """Every corruption of the corpus with each command that reads the corrupted table."""

    def case(table: str, what: str, kind: str, corrupt, commands, known_gap: str = ""):
        for command in commands:
            yield FaultCase(f"{table}.{what}->{command}", kind, corrupt, COMMANDS[command], known_gap)

    # The instance bank: every consumer (the reported compose -> train case first).
    for kind, column, value in BOX_FAULTS:
        yield from case("bank", f"{column}={value}", kind, set_value("sparse/bank", column, value), ["compose", "train"])
    for kind, column, value in [("unknown source", "source", "bogus"), ("unknown label", "label", "Truck"),
                                ("score out of range", "consistency", 1.5), ("negative loss", "cls_loss", -1.0),
                                ("negative count", "num_points", -3)]:
        yield from case("bank", f"{column}={value}", kind, set_value("sparse/bank", column, value), ["compose"])
    for kind, axis, value in POINT_FAULTS:
        yield from case("bank", f"point[{axis}]={value}", kind, set_point("sparse/bank", axis, value), ["compose", "train"])
    yield from case("bank", "instance_id twice", "duplicate key", duplicate_row("sparse/bank"),
                    ["compose", "train", "pretrain", "break-background", "mine"])
    yield from case("bank", "dx=nan", "NaN", set_value("sparse/bank", "dx", NAN), ["pretrain", "break-background", "mine"])
    # Scenes (sparse/scenes refers to data/scenes).
    for kind, axis, value in POINT_FAULTS:
        yield from case("scenes", f"point[{axis}]={value}", kind, set_point("data/scenes", axis, value), ["sparsify", "break-background"])
    yield from case("scenes", "scene twice", "duplicate key", duplicate_row("data/scenes"), ["sparsify", "break-background"])
    yield from case("scenes", "ego_pose=nan", "NaN", set_value("data/scenes", "ego_pose", NAN), ["sparsify"])
    yield from case("scenes", "num_points=7", "count mismatch", set_value("data/scenes", "num_points", 7), ["sparsify"])
    yield from case("scenes", "broken point NaN", "NaN point", set_point("broken/scenes", 0, NAN), ["compose"])
    yield from case("scenes", "point[0]=nan", "NaN point", set_point("data/scenes", 0, NAN), ["pretrain", "train"])
    # Boxes: the full labels (sparsify), the sparse labels (training) and broken scenes' boxes (compose).
    for kind, column, value in BOX_FAULTS:
        yield from case("boxes", f"{column}={value}", kind, set_value("data/boxes", column, value), ["sparsify"])
    yield from case("boxes", "source=bogus", "unknown source", set_value("data/boxes", "source", "bogus"), ["sparsify"])
    yield from case("boxes", "difficulty=5", "out of range", set_value("data/boxes", "difficulty", 5), ["sparsify"])
    yield from case("boxes", "row twice", "duplicate key", duplicate_row("data/boxes"), ["sparsify"])
    yield from case("boxes", "sparse row twice", "duplicate key", duplicate_row("sparse/boxes", row=0), ["pretrain", "train"])
    yield from case("boxes", "sparse dx=nan", "NaN", set_value("sparse/boxes", "dx", NAN, row=0), ["pretrain", "train"])
    yield from case("boxes", "broken row twice", "duplicate key", duplicate_row("broken/boxes", row=0), ["compose"])
    yield from case("boxes", "broken heading=10", "heading out of range", set_value("broken/boxes", "heading", 10.0, row=0), ["compose"])
    yield from case("gt_boxes", "dx=nan", "NaN", set_value("sparse/gt_boxes", "dx", NAN), ["eval"])
    yield from case("gt_boxes", "row twice", "duplicate key", duplicate_row("sparse/gt_boxes"), ["eval"])
    # Predictions (the reported scores of NaN or 2.0 for mine and init-density).
    for kind, column, value in BOX_FAULTS:
        yield from case("predictions", f"{column}={value}", kind, set_value("pred1/predictions", column, value), ["init-density"])
        yield from case("predictions", f"{column}={value}", kind, set_value("plain2/predictions", column, value), ["mine"])
    for kind, column, value in [("score out of range", "class_probs", 2.0), ("unknown label", "label", "Truck"),
                                ("out of range", "frame", "sideways"), ("negative loss", "cls_loss", -1.0)]:
        yield from case("predictions", f"{column}={value}", kind, set_value("pred1/predictions", column, value), ["init-density"])
    yield from case("predictions", "score=2", "score out of range", set_value("pred1/predictions", "score", 2.0),
                    ["break-background", "eval"])
    yield from case("predictions", "shard twice", "duplicate key", duplicate_shard("pred1/predictions"),
                    ["init-density", "break-background"])
    # A key repeated across two shards: each shard is valid alone, the whole table is not
    # (shards.read_table and the steps' per-shard planning check keys across shards).
    yield from case("bank", "instance_id in two shards", "duplicate key across shards",  # break_background.index_bank
                    key_across_shards("sparse/bank", ("instance_id",)), ["train", "compose", "mine", "break-background"])
    yield from case("scenes", "scene_id in two shards", "duplicate key across shards",
                    key_across_shards("data/scenes", ("scene_id",)), ["sparsify"])
    yield from case("boxes", "box in two shards", "duplicate key across shards",
                    key_across_shards("sparse/boxes", ("scene_id", "box_index")), ["pretrain"])
    yield from case("gt_boxes", "box in two shards", "duplicate key across shards",
                    key_across_shards("sparse/gt_boxes", ("scene_id", "box_index")), ["eval"])
    # Shards changed after their step finished: the manifest check refuses them first.
    yield from case("bank", "dx=nan tampered", "tampered shard", tampered(set_value("sparse/bank", "dx", NAN)), ["compose"])
    yield from case("scenes", "point NaN tampered", "tampered shard", tampered(set_point("data/scenes", 0, NAN)), ["sparsify"])
    yield from case("predictions", "score=2 tampered", "tampered shard", tampered(set_value("plain2/predictions", "score", 2.0)), ["mine"])
    yield from case("predictions", "shard twice tampered", "tampered shard", tampered(duplicate_shard("plain2/predictions")), ["mine"])
    # Ingest: what it stores must obey the same rules.
    for kind, axis, value in [("intensity NaN", 3, NAN), ("intensity inf", 3, INF), ("intensity out of range", 3, -7.0),
                              ("intensity out of range", 3, 1e30), ("absurd coordinate", 0, 3e38),
                              ("absurd coordinate", 1, -3e38), ("NaN point", 2, NAN)]:
        yield from case("kitti", f"point[{axis}]={value}", kind, kitti_point(axis, value), ["ingest"])
    yield from validation_cases()  # references, names, imports, malformed files, unknown scenes (below)


# ---------------------------------------------------------------- references, names, imports, malformed files, unknown scenes
#
# Cases whose corruption is more than one resealed value: a referenced folder regenerated or swapped,
# a name that would break KITTI text or leave a folder, an external detector's absurd output, files
# that once reached users as exception names, and rows of a scene the dataset does not hold. Each
# case says what its one line must hold (``expect``).

INJECTED_LABEL = "Car\nCar 0.00 0 0.00 0.00 0.00 10.00 10.00 1.50 1.60 3.90 1.00 1.50 20.00 0.00"
RESULT_LINE = "Car 0 0 0 0 0 10 10 1.5 1.6 3.9 1 1 {z} 0.1 0.5\n"


def _toy(folder: Path, seed: int) -> Path:
    """A toy dataset of other content (another seed) written as a finished step output."""
    from conftest import toy_dataset
    from ss3dctl.tables.dataset import write_dataset

    scenes, boxes = toy_dataset(n_scenes=6, seed=seed)
    write_dataset(folder, scenes, boxes, per_shard=3)
    return folder


def scenes_regenerated(ws: Path) -> Path:
    """data (the scenes sparse/scenes refers to) made again with other settings."""
    shutil.rmtree(ws / "data")
    _toy(ws / "data", seed=11)
    return ws / "sparse" / "scenes" / "_ref.json"


def reference_swapped(ws: Path) -> Path:
    """sparse/scenes/_ref.json pointed at another dataset (its recorded digest kept)."""
    _toy(ws / "other", seed=12)
    ref = ws / "sparse" / "scenes" / "_ref.json"
    ref.write_text(json.dumps({**json.loads(ref.read_text()), "dataset": "../other"}))
    return ref


def reference_without_digest(ws: Path) -> Path:
    ref = ws / "sparse" / "scenes" / "_ref.json"
    ref.write_text(json.dumps({"dataset": json.loads(ref.read_text())["dataset"]}))  # as written before digests
    return ref


def reference_to_itself(ws: Path) -> Path:
    ref = ws / "sparse" / "scenes" / "_ref.json"
    ref.write_text(json.dumps({**json.loads(ref.read_text()), "dataset": "."}))
    return ref


def base_without_digest(ws: Path) -> Path:
    """A bank grown from sparse's (``grown``) whose _base.json records no digest."""
    from ss3dctl.engine.shards import read_table
    from ss3dctl.engine.tables_step import write_tables

    write_tables(ws / "grown", "mine", [{"bank": read_table(ws / "sparse", "bank").slice(0, 0)}], round_=2)
    base = ws / "grown" / "bank" / "_base.json"
    base.write_text(json.dumps({"dataset": "../sparse"}))
    return base


def run_json(digests: bool):
    def corrupt(ws: Path) -> Path:
        from ss3dctl.run.layout import init_run

        init_run(ws / "run", ws / "sparse", ws / "data", rounds=1, size="micro")
        path = ws / "run" / "run.json"
        meta = json.loads(path.read_text())
        if digests:
            meta["digests"]["sparse"] = "0" * 64  # the sparse split remade since the run began
        else:
            meta.pop("digests")  # written before run.json carried digests
        path.write_text(json.dumps(meta))
        return path

    return corrupt


def kitti_renamed(name: str) -> Callable[[Path], Path]:
    """Frame 000001 of the KITTI root renamed to ``name`` (velodyne, label and calib)."""

    def corrupt(ws: Path) -> Path:
        training = ws / "kitti" / "training"
        for sub, ext in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt")):
            (training / sub / f"000001.{ext}").rename(training / sub / f"{name}.{ext}")
        return training / "velodyne" / f"{name}.bin"

    return corrupt


def kitti_label_named(label: str) -> Callable[[Path], Path]:
    def corrupt(ws: Path) -> Path:
        path = ws / "kitti" / "training" / "label_2" / "000001.txt"
        lines = path.read_text().splitlines()
        lines[0] = f"{label} " + lines[0].split(" ", 1)[1]
        path.write_text("\n".join(lines) + "\n")
        return path

    return corrupt


def result_file(lines: list[str]) -> Callable[[Path], Path]:
    """An external detector's result file for KITTI frame 000000 (``results/``, ids as export wrote them)."""

    def corrupt(ws: Path) -> Path:
        (ws / "results").mkdir(exist_ok=True)
        path = ws / "results" / "000000.txt"
        path.write_text("".join(lines))
        return path

    return corrupt


def extra_column(table_dir: str) -> Callable[[Path], Path]:
    def corrupt(ws: Path) -> Path:
        path = _table_file(ws, table_dir)
        table = pq.read_table(path)
        _write_like(path, table.append_column("extra", pa.array([1] * table.num_rows)))
        reseal(path)
        return path

    return corrupt


def every_table_empty(ws: Path) -> Path:
    for path in sorted((ws / "data").glob("*/part-*.parquet")):
        _write_like(path, pq.read_table(path).slice(0, 0))
        reseal(path)
    return ws / "data"


def manifest_count(value) -> Callable[[Path], Path]:
    def corrupt(ws: Path) -> Path:
        path = ws / "data" / "manifest.json"
        manifest = json.loads(path.read_text())
        manifest["files"][0]["bytes"] = value
        path.write_text(json.dumps(manifest))
        return path

    return corrupt


def split_file(text: str) -> Callable[[Path], Path]:
    """``split.txt`` for eval --format kitti, and an empty result folder (no detections) beside it."""

    def corrupt(ws: Path) -> Path:
        (ws / "results").mkdir(exist_ok=True)
        return text_file("split.txt", text)(ws)

    return corrupt


def in_folder(corrupt: Callable[[Path], Path]) -> Callable[[Path], Path]:
    """``corrupt``, naming the folder of the file it changed (what a folder-wide check names)."""
    return lambda ws: corrupt(ws).parent.parent


def text_file(name: str, text: str) -> Callable[[Path], Path]:
    def corrupt(ws: Path) -> Path:
        (ws / name).write_text(text)
        return ws / name

    return corrupt


VALIDATION_COMMANDS: dict[str, Callable[[Path, Path], list[str]]] = {
    "export": _ws_args("export", "kitti", _in("data"), "--out", _out),
    "export sparse": _ws_args("export", "kitti", _in("sparse"), "--out", _out),
    "view": _ws_args("view", _in("data"), "--out", lambda ws, out: out / "scene.png"),
    "view sparse": _ws_args("view", _in("sparse"), "--out", lambda ws, out: out / "scene.png"),
    "compose grown": _ws_args("compose", _in("broken"), "--bank", _in("grown"), "--out", _out, "--round", "1"),
    "report": _ws_args("report", _in("run")),
    "import": _ws_args("import-predictions", "kitti", _in("results"), "--dataset", _in("data"), "--out", _out,
                       "--id-map", lambda ws, out: ws / "kitti" / "scene_ids.txt"),
    "eval kitti": _ws_args("eval", "--format", "kitti", "--gt", lambda ws, out: ws / "kitti" / "training" / "label_2",
                           "--pred", _in("results"), "--split", _in("split.txt"),
                           "--json", lambda ws, out: out / "ap.json"),
}
COMMANDS.update(VALIDATION_COMMANDS)


def validation_cases() -> Iterator[FaultCase]:
    """Every case of this block with each command that must refuse it, and what its line says."""

    def case(what: str, kind: str, corrupt, commands, expect: str):
        for command in commands:
            yield FaultCase(f"{what}->{command}", kind, corrupt, COMMANDS[command], expect=expect)

    # A reference between folders is tied to the content it refers to (ss3dctl.engine.refs).
    yield from case("scenes regenerated under a sparse split", "stale reference", scenes_regenerated,
                    ["export sparse", "view sparse", "pretrain", "break-background"], "changed since this reference was made")
    yield from case("_ref.json pointed at another dataset", "stale reference", reference_swapped, ["export sparse", "pretrain"],
                    "changed since this reference was made")
    yield from case("_ref.json without a digest", "stale reference", reference_without_digest, ["export sparse", "mine"],
                    "records no content digest")
    yield from case("_ref.json to its own dataset", "stale reference", reference_to_itself, ["export sparse"], "reference cycle")
    yield from case("bank _base.json without a digest", "stale reference", base_without_digest, ["compose grown"], "records no content digest")
    yield from case("run.json digest of another sparse split", "stale reference", run_json(digests=True), ["report"], "changed since")
    yield from case("run.json without digests", "stale reference", run_json(digests=False), ["report"], "ss3dctl run-init")
    # Scene ids and labels obey one rule before they become KITTI text or file names (ss3dctl.tables.names).
    yield from case("label holding a KITTI line", "unsafe name", set_value("data/boxes", "label", INJECTED_LABEL), ["export", "sparsify"],
                    "is not a valid name")
    yield from case("scene id with a space", "unsafe name", set_value("data/scenes", "scene_id", "toy 0001"), ["export", "sparsify"],
                    "is not a valid name")
    for name in ("000001 x", "000001\nx", "-000001"):
        yield from case(f"KITTI file name {name!r}", "unsafe name", kitti_renamed(name), ["ingest"], "file name (the scene id)")
    yield from case("KITTI label 'Car/../x'", "unsafe name", kitti_label_named("Car/../x"), ["ingest"], "label 'Car/../x' is not a valid name")
    for frame in ("../secret", "/etc/passwd", "000000/../../x"):  # eval --format kitti reads <id>.txt under --gt and --pred
        yield from case(f"split id {frame!r}", "path escape", split_file(f"000000\n{frame}\n"), ["eval kitti"], "is not a valid name")
    # An external detector's output is checked against the predictions table's ranges and capped per scene.
    for field, value in ((13, "1e30"), (11, "-2e3"), (8, "2e3")):
        fields = RESULT_LINE.format(z=10).split()
        fields[field] = value
        yield from case(f"result field {field} = {value}", "import out of range", result_file([RESULT_LINE.format(z=10), " ".join(fields) + "\n"]),
                        ["import"], "000000.txt:2: box ")
    yield from case("501 results for one scene", "import over the cap", result_file([RESULT_LINE.format(z=5 + i % 30) for i in range(501)]),
                    ["import"], "more than 500 detections")
    # Files that reached users as exception names.
    yield from case("extra column in one shard", "malformed file", extra_column("data/boxes"), ["view", "sparsify"], "are not part of the")
    yield from case("every table empty", "malformed file", every_table_empty, ["view"], "holds no scenes")
    for value in ("abc", True, -3):
        yield from case(f"manifest bytes {value!r}", "malformed file", manifest_count(value), ["sparsify"], "not a count")
    yield from case("calib not JSON", "malformed file", set_value("data/scenes", "calib", "{not json"), ["export"], "calib is not valid JSON")
    yield from case("augment not JSON", "malformed file", set_value("aug2/predictions", "augment", "{"), ["mine"], "augment is not valid JSON")
    yield from case("d0 NaN", "malformed file", text_file("d0.json", '{"d0": {"Car": NaN, "Pedestrian": 1, "Cyclist": 1}}'), ["mine"],
                    "not an init-density file")
    # A row of a scene the dataset does not hold is refused by every reader (ss3dctl.tables.names.check_scenes_known).
    yield from case("box of an unknown scene", "unknown scene", set_value("data/boxes", "scene_id", "nosuch", row=0),
                    ["export", "view", "sparsify"], "which is not in")
    yield from case("label of an unknown scene", "unknown scene", set_value("sparse/boxes", "scene_id", "nosuch", row=0), ["pretrain"],
                    "which is not in")
    yield from case("broken box of an unknown scene", "unknown scene", set_value("broken/boxes", "scene_id", "nosuch", row=0), ["compose"],
                    "which is not in")
    yield from case("truth of an unknown scene", "unknown scene", set_value("sparse/gt_boxes", "scene_id", "nosuch", row=0), ["eval"],
                    "which is not in")
    yield from case("prediction of an unknown scene", "unknown scene", in_folder(set_value("pred1/predictions", "scene_id", "nosuch", row=0)),
                    ["eval", "init-density", "break-background"], "which is not in")


# ---------------------------------------------------------------- running one case


def tree_digest(folder: Path, skip: Path | None = None) -> dict[str, str]:
    """sha256 of every file under ``folder`` (except under ``skip``)."""
    out = {}
    for path in sorted(Path(folder).rglob("*")):
        if path.is_file() and (skip is None or skip not in path.parents):
            out[str(path.relative_to(folder))] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


@dataclass(frozen=True)
class Outcome:
    held: bool
    problem: str  # why it did not hold ("" when it held)
    message: str  # the one stderr line


def run_case(case: FaultCase, workspace: Path, scratch: Path) -> Outcome:
    """Run ``case`` on a fresh copy of ``workspace`` in ``scratch``; did the refusal hold?"""
    from click.testing import CliRunner

    from ss3dctl.cli import main
    from ss3dctl.engine.progress import set_quiet
    from ss3dctl.errors import one_line

    ws, out = Path(scratch) / "ws", Path(scratch) / "out"
    for folder in (ws, out):
        if folder.exists():
            shutil.rmtree(folder)
    shutil.copytree(workspace, ws)
    bad_file = case.corrupt(ws)
    before = tree_digest(ws)
    set_quiet(True)
    result = CliRunner().invoke(main, ["--quiet", *case.command(ws, out)])
    lines = result.stderr.strip().splitlines()
    message = lines[0] if lines else ""
    where = f"{bad_file.parent.name}/{bad_file.name}"
    named = where in message or one_line(where) in message or "manifest" in message  # a newline in a name is shown escaped
    problems = []
    if "unexpected " in message or "Traceback" in result.output:
        problems.append("an unexpected exception")
    if case.expect and case.expect not in message:
        problems.append(f"the message does not say {case.expect!r}")
    if result.exit_code != 2:
        problems.append(f"exit code {result.exit_code}")
    if len(lines) != 1:
        problems.append(f"{len(lines)} lines on stderr")
    if not named:
        problems.append("the message does not name the file")
    if out.exists():
        problems.append("output written")
    if tree_digest(ws) != before:
        problems.append("inputs changed")
    return Outcome(not problems, "; ".join(problems), message)


CASES = list(fault_cases())


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    from ss3dctl.engine.progress import set_quiet

    set_quiet(True)
    yield build_workspace(tmp_path_factory.mktemp("reliability"))
    set_quiet(False)


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.xfail(strict=True, reason=c.known_gap)) if c.known_gap else c
                                  for c in CASES], ids=[c.name for c in CASES])
def test_corruption_is_refused(case, workspace, tmp_path):
    outcome = run_case(case, workspace, tmp_path)
    assert outcome.held, f"{outcome.problem}: {outcome.message!r}"


def test_valid_workspace_is_accepted(workspace, tmp_path):
    """The control: the uncorrupted workspace passes every command of the corpus (so a refusal above
    is about the corrupted value, not the setup)."""
    from click.testing import CliRunner

    from ss3dctl.cli import main

    ws = tmp_path / "ws"
    shutil.copytree(workspace, ws)
    for name in ("sparsify", "compose", "break-background", "mine", "init-density", "eval", "ingest"):
        out = tmp_path / f"out-{name}"
        result = CliRunner().invoke(main, ["--quiet", *COMMANDS[name](ws, out)])
        assert result.exit_code == 0, (name, result.output)


def test_valid_workspace_passes_the_validation_commands(workspace, tmp_path):
    """The control of validation_cases(): each of their commands succeeds on the uncorrupted workspace
    (with a valid run.json, result file, split and grown bank), so each refusal is about its corruption."""
    from click.testing import CliRunner

    from ss3dctl.cli import main
    from ss3dctl.engine.refs import reference
    from ss3dctl.run.layout import init_run
    from ss3dctl.tables.bank import resolve_bank

    ws = tmp_path / "ws"
    shutil.copytree(workspace, ws)
    init_run(ws / "run", ws / "sparse", ws / "data", rounds=1, size="micro")
    split_file("000000\n000002\n")(ws)
    base = base_without_digest(ws)
    result_file([RESULT_LINE.format(z=10)])(ws)
    base.write_text(json.dumps(reference(ws / "sparse", ws / "grown", resolve_bank(ws / "sparse").digest)))
    for name in VALIDATION_COMMANDS:
        out = tmp_path / f"out-{name.replace(' ', '-')}"
        result = CliRunner().invoke(main, ["--quiet", *map(str, COMMANDS[name](ws, out))])
        assert result.exit_code == 0, (name, result.output)
