"""``export kitti``: a dataset as a KITTI object root, on the step engine (format: :mod:`ss3dctl.kitti.interop`).

One task per scenes shard: it writes the four files of each of its scenes,
``{training|testing}/{velodyne/<id>.bin, calib/<id>.txt, image_2/<id>.png, label_2/<id>.txt}``,
and returns its counts (boxes written by label, boxes outside the camera, empty scenes, fields
from the table / computed, difficulty differing from the table's). Its sidecar
``ROOT/_shards/part-NNNNN.json`` records the sha256 of those files and the shard's fingerprint:
the content of the scenes shard and of the box-table shard(s) it reads, the settings that change
what a file holds (``table``, ``augment_seed``, ``forward_only``, ``fov``) and the ``(scene id,
KITTI id, folder)`` of each of its scenes. So a rerun after a kill writes only the missing
shards, and a changed input, a changed setting or a scene that moves between ``training`` and
``testing`` recomputes exactly the shards it touches. The split (train vs val) decides only
ImageSets, so finalize writes the whole-step files from the current split every time:
``ImageSets/{train,val,test}.txt`` and ``scene_ids.txt``; it also removes KITTI files an earlier
run wrote that no task writes now (a scene that left a folder) and killed writes' temp files.
Every file gets mode ``0o666 & ~umask`` (as every atomic write does, :mod:`ss3dctl.engine.files`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ss3dctl.errors import InputError
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.kitti.interop import (
    DEFAULT_CALIB,
    EMPTY_SCENE_LINE,
    SPLIT_FOLDER,
    SPLITS,
    ExportConfig,
    SceneLabels,
    blank_png,
    fraction_split,
    kitti_names,
    read_split_file,
    scene_label_lines,
)
from ss3dctl.engine.pipeline import PipelineStep, Task, aligned_shards, run_step
from ss3dctl.engine.files import temp_writer_gone
from ss3dctl.engine.shards import atomic_write_bytes, list_shards, read_shard, verify_folder

STEP = "export-kitti"
KITTI_FOLDERS = ("training", "testing")
COUNTS = ("outside_camera", "empty_scenes", "fields_from_table", "fields_computed", "difficulty_differs_from_table")


def scene_files(folder: str, name: str) -> tuple[str, str, str, str]:
    """The four files of one scene, relative to the root: velodyne, calib, image, label."""
    return (f"{folder}/velodyne/{name}.bin", f"{folder}/calib/{name}.txt", f"{folder}/image_2/{name}.png", f"{folder}/label_2/{name}.txt")


class ExportKittiStep(PipelineStep):
    """Shard ``i``: the KITTI files of the scenes of scenes shard ``i`` (module docstring)."""

    name = STEP
    round = -1

    def __init__(self, dataset: Path, out_root: Path, config: ExportConfig):
        super().__init__([out_root])
        self.dataset, self.config = Path(dataset), config

    def prepare(self) -> None:
        from ss3dctl.tables.common import check_unique_across
        from ss3dctl.tables.names import check_shards_in_scenes

        self.inputs = [verify_folder(self.dataset)]
        self.scene_files = list_shards(self.dataset, "scenes")
        metas = [read_shard(p, "scenes", columns=["scene_id", "sequence_id"]) for p in self.scene_files]
        check_unique_across(zip(map(str, self.scene_files), metas), "scenes")
        self.ids_by_shard = [t.column("scene_id").to_pylist() for t in metas]
        self.all_ids = [sid for ids in self.ids_by_shard for sid in ids]
        if self.config.split_file is not None:
            self.split_of = read_split_file(Path(self.config.split_file), self.all_ids)
        else:
            sequences = [q for t in metas for q in t.column("sequence_id").to_pylist()]
            self.split_of = fraction_split(self.all_ids, sequences, self.config.val_fraction)
        self.name_of, self.use_own = kitti_names(self.all_ids)
        if self.config.labelled:
            self.table_files = aligned_shards(self.dataset, self.config.table, self.scene_files)
            # Before any file is written: every box's scene is in the dataset (never dropped silently), and
            # its label is checked by the table's name rule on read, so it cannot break a label_2 line.
            check_shards_in_scenes(sorted({p for files in self.table_files for p in files}), self.config.table, self.all_ids,
                                   "holds boxes of", self.dataset, columns=("label",))
        else:
            self.table_files = [[] for _ in self.scene_files]  # no labels (A(P), or a root only predicted on): no box table is read

    def settings(self) -> dict:
        c = self.config
        return {"table": c.table, "augment_seed": c.augment_seed, "forward_only": c.forward_only, "fov": c.fov}

    def tasks(self) -> list[Task]:
        self._tasks = []
        for i, (path, ids) in enumerate(zip(self.scene_files, self.ids_by_shard)):
            rows = [(sid, self.name_of[sid], SPLIT_FOLDER[self.split_of[sid]]) for sid in ids]
            outputs = tuple((0, rel) for _, name, folder in rows for rel in scene_files(folder, name))
            self._tasks.append(Task(i, outputs, inputs=(str(path), *map(str, self.table_files[i])),
                                    params={"scenes": [list(r) for r in rows]}, payload=rows))
        return self._tasks

    def _boxes(self, task: Task, ids: set[str]):
        from ss3dctl.tables.boxes import boxes_from_arrow, concat_boxes

        parts = [boxes_from_arrow(read_shard(Path(p), self.config.table)) for p in task.inputs[1:]]
        b = concat_boxes(parts) if len(parts) > 1 else parts[0]
        return b.take(np.nonzero([sid in ids for sid in b.scene_id])[0])

    def run_shard(self, task: Task) -> dict:
        from ss3dctl.tables.dataset import read_scenes
        from ss3dctl.kitti.format import write_calib
        from ss3dctl.geometry.augment import scene_augment

        config, out = self.config, self.outs[0]
        scenes = read_scenes(Path(task.inputs[0]))
        if [s.scene_id for s in scenes] != [r[0] for r in task.payload]:
            raise InputError(f"{task.inputs[0]}: scenes changed while the step ran")
        boxes = self._boxes(task, {s.scene_id for s in scenes}) if config.labelled else None
        rows_of: dict[str, list[int]] = {}
        if boxes is not None:
            for i, sid in enumerate(boxes.scene_id):
                rows_of.setdefault(sid, []).append(i)
        counts = {"scenes": len(scenes), "boxes": {}, **{k: 0 for k in COUNTS}}
        for scene, (_, name, folder) in zip(scenes, task.payload):
            velodyne, calib_file, image, label = scene_files(folder, name)
            calib = scene.calib or DEFAULT_CALIB
            points = scene.points
            if config.augment_seed is not None:
                points = scene_augment(config.augment_seed, scene.scene_id, forward_only=config.forward_only).apply_points(points)
            atomic_write_bytes(out / velodyne, np.ascontiguousarray(points, np.float32).tobytes())
            write_calib(out / calib_file, calib)
            atomic_write_bytes(out / image, blank_png())
            if boxes is None:
                labels = SceneLabels([EMPTY_SCENE_LINE], empty=True)
            else:
                labels = scene_label_lines(boxes.take(rows_of.get(scene.scene_id, [])), calib, config.fov)
            atomic_write_bytes(out / label, ("\n".join(labels.lines) + "\n").encode())
            for lbl, n in labels.written.items():
                counts["boxes"][lbl] = counts["boxes"].get(lbl, 0) + n
            for key, value in zip(COUNTS, (labels.outside, int(labels.empty), labels.from_table, labels.computed, labels.differs)):
                counts[key] += int(value)
        return counts

    def finalize(self, counts: list[dict]) -> dict:
        out, config = self.outs[0], self.config
        keep = {rel for t in self._tasks for _, rel in t.outputs}
        for folder in KITTI_FOLDERS:  # what an earlier run wrote that no task writes now, and killed writes' temp files
            for path in sorted((out / folder).glob("*/*")):
                rel = str(path.relative_to(out))
                if path.is_file() and (temp_writer_gone(path) if path.name.startswith(".") else rel not in keep):
                    path.unlink()
        for split in SPLITS:
            names = [self.name_of[s] for s in self.all_ids if self.split_of[s] == split]
            atomic_write_bytes(out / "ImageSets" / f"{split}.txt", "".join(f"{n}\n" for n in names).encode())
        atomic_write_bytes(out / "scene_ids.txt", "".join(f"{self.name_of[s]} {s}\n" for s in self.all_ids).encode())
        boxes: dict[str, int] = {}
        for c in counts:
            for lbl, n in c["boxes"].items():
                boxes[lbl] = boxes.get(lbl, 0) + n
        labelled = config.labelled
        return {"step": STEP, "input": str(self.dataset), "output": str(out), "scenes": sum(c["scenes"] for c in counts),
                "splits": {s: sum(1 for v in self.split_of.values() if v == s) for s in SPLITS}, "boxes": boxes,
                **{k: sum(c[k] for c in counts) for k in COUNTS},
                "outside_camera_written": config.fov == "all", "labels": config.table if labelled else ("omitted (augmented pass)" if config.augment_seed is not None else "omitted"),
                "augment_seed": config.augment_seed, "ids": "scene ids" if self.use_own else "sequential (see scene_ids.txt)"}

    def manifest_extra(self) -> dict:
        return {"export_kitti": {**self.settings(), "val_fraction": self.config.val_fraction,
                                 "split_file": self.config.split_file, "whole_step_files": ["ImageSets", "scene_ids.txt"]}}


def export_kitti(dataset: Path, out_root: Path, config: ExportConfig = ExportConfig(), executor: ExecutorConfig | None = None,
                 force: bool = False) -> dict:
    """Write ``dataset`` (its scenes and ``config.table`` boxes) as a KITTI object root; returns the summary."""
    config.validate()
    out_root = Path(out_root)
    return run_step(ExportKittiStep(Path(dataset), out_root, config), executor or ExecutorConfig(), force=force)
