"""Test helpers: write predictions tables as any detector would."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa

from ss3dctl.tables.predictions import predictions_to_table
from ss3dctl.tables.common import CLASSES
from ss3dctl.engine.tables_step import write_tables


def predictions_table(scene_ids, labels, boxes, scores, frame="original", augment=None, round_=1, pass_id="plain", model_id="test") -> pa.Table:
    probs = np.zeros((len(labels), len(CLASSES)), np.float32)
    for i, lbl in enumerate(labels):
        probs[i, CLASSES.index(lbl)] = scores[i]
    return predictions_to_table(list(scene_ids), list(labels), boxes, scores, round_=round_, pass_id=pass_id, frame=frame,
                                model_id=model_id, augment=json.dumps(augment) if augment else None, class_probs=probs)


def write_predictions(out: Path, tables, round_=1) -> Path:
    write_tables(out, "predict", [{"predictions": pa.concat_tables(tables) if len(tables) > 1 else tables[0]}], round_=round_)
    return out


def write_manifest(folder: Path, step: str = "synth", round_: int = -1) -> Path:
    """A proper ``manifest.json`` for the part files now in ``folder`` (what the step engine writes),
    for tests that build or alter a dataset by hand and still want it to pass input verification."""
    import pyarrow.parquet as pq

    from ss3dctl.engine.shards import atomic_write_json, sha256_file

    folder = Path(folder)
    files = [{"path": str(p.relative_to(folder)), "rows": pq.ParquetFile(p).metadata.num_rows, "bytes": p.stat().st_size,
              "sha256": sha256_file(p)} for p in sorted(folder.glob("*/part-*.parquet"))]
    path = folder / "manifest.json"
    atomic_write_json(path, {"step": step, "round": round_, "files": files})
    return path


def assert_mine_option_refused(tmp_path: Path, option: str, value: str) -> None:
    """``ss3dctl mine`` with ``option value`` out of its range: a usage error naming the option (exit 2),
    no traceback, and no output folder (the inputs need not exist: click refuses first)."""
    from click.testing import CliRunner

    from ss3dctl.cli import main

    out = tmp_path / "mined"
    result = CliRunner().invoke(main, ["mine", str(tmp_path / "sparse"), "--bank", str(tmp_path / "sparse"), "--plain", str(tmp_path / "p"),
                                       "--aug", str(tmp_path / "p"), "--d0", str(tmp_path / "d0.json"), "--out", str(out),
                                       "--round", "2", "--rounds", "10", option, value])
    assert result.exit_code == 2 and option in result.output and "Traceback" not in result.output, result.output
    assert not out.exists()


def foreign_sparse(folder: Path, n_scenes: int = 3, seed: int = 9) -> Path:
    """The sparse split ``folder/sparse`` of a toy dataset ``folder/data`` whose scene ids (``other-...``)
    no other toy dataset holds: a split a bank of another dataset does not belong to."""
    from conftest import toy_dataset
    from ss3dctl.steps.sparsify import sparsify
    from ss3dctl.tables.dataset import write_dataset

    scenes, boxes = toy_dataset(n_scenes, seed=seed)
    for s in scenes:
        s.scene_id = "other-" + s.scene_id
    boxes.scene_id = np.array(["other-" + s for s in boxes.scene_id], dtype=object)
    write_dataset(Path(folder) / "data", scenes, boxes)
    sparsify(Path(folder) / "data", Path(folder) / "sparse")
    return Path(folder) / "sparse"


def invoke(*args):
    """``ss3dctl --quiet ARGS`` in-process (paths may be Path objects)."""
    from click.testing import CliRunner

    from ss3dctl.cli import main

    return CliRunner().invoke(main, ["--quiet", *map(str, args)])


def tree(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder``: to show a refused command changed nothing."""
    import hashlib

    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def assert_refused(result, *words) -> str:
    """A refusal as the CLI promises it: exit 2, one line on stderr holding ``words``, no unexpected exception."""
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert "unexpected" not in lines[0] and "Traceback" not in result.output, lines[0]
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def toy_kitti_dirs(folder: Path, dataset: Path) -> tuple[Path, Path]:
    """``folder/labels`` and ``folder/results``: the Car/Pedestrian/Cyclist truth of ``dataset`` as KITTI
    label files and as result files (score 0.8), one ``NNNNNN.txt`` per scene in scene-id order."""
    from ss3dctl.kitti.interop import DEFAULT_CALIB, kitti_lines
    from ss3dctl.tables.dataset import read_boxes

    labels, results = Path(folder) / "labels", Path(folder) / "results"
    labels.mkdir(parents=True)
    results.mkdir()
    gt = read_boxes(dataset)
    for i, sid in enumerate(sorted(set(gt.scene_id))):
        rows = np.nonzero((gt.scene_id == sid) & np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"]))[0]
        (labels / f"{i:06d}.txt").write_text("\n".join(kitti_lines(gt.label[rows], gt.boxes[rows], DEFAULT_CALIB)) + "\n")
        lines = kitti_lines(gt.label[rows], gt.boxes[rows], DEFAULT_CALIB, scores=np.full(len(rows), 0.8))
        (results / f"{i:06d}.txt").write_text("\n".join(lines) + "\n")
    return labels, results
