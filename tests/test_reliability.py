"""Reliability corpus: a corrupted value in any table is refused on read.

Each case corrupts one value of one table (or one KITTI point cloud) in a copy of a small valid
workspace, runs one CLI command on it, and expects: exit code 2, exactly one line on stderr naming the
corrupted file, no output written, and the input files unchanged. ``fault_cases()`` yields the cases and
``run_case()`` runs one, so ``bench/bench_faults.py`` (``make bench-faults``) reuses the corpus.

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
    named = f"{bad_file.parent.name}/{bad_file.name}" in message or "manifest" in message
    problems = []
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
