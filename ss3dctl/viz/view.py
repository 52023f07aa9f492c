"""``ss3dctl view``: one scene of a dataset with its boxes, as a BEV PNG or a 3D GLB/PLY."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ss3dctl.errors import InputError
from ss3dctl.tables.scenes import scenes_from_arrow
from ss3dctl.engine.shards import has_table, list_shards, read_shard, read_table, verify_folder
from ss3dctl.tables.common import boxes_from_table
from ss3dctl.tables.names import check_shards_in_scenes

LINESTYLES = {"boxes": "-", "gt_boxes": ":", "predictions": "--"}


def find_scene(dataset: Path, scene_id: str | None):
    """The scene ``scene_id`` (or the first scene) of ``dataset``."""
    for path in list_shards(dataset, "scenes"):
        ids = read_shard(path, "scenes", columns=["scene_id"]).column("scene_id").to_pylist()
        if ids and (scene_id is None or scene_id in ids):
            table = read_shard(path, "scenes")
            row = 0 if scene_id is None else ids.index(scene_id)
            return scenes_from_arrow(table.slice(row, 1))[0]
    raise InputError(f"{dataset}: no scene '{scene_id}'" if scene_id is not None else f"{dataset}: holds no scenes (every scenes shard is empty)")


def view_scene(dataset: Path, out: Path, scene_id: str | None = None, tables: Sequence[str] = ("boxes",)) -> Path:
    from ss3dctl.viz.bev import BoxLayer, bev_png

    dataset, out = Path(dataset), Path(out)
    verify_folder(dataset)  # a half-written or foreign folder is refused, as every step does
    scene = find_scene(dataset, scene_id)
    known = read_table(dataset, "scenes", columns=["scene_id"]).column("scene_id").to_pylist()
    layers = []
    for name in tables:
        if name not in LINESTYLES:
            raise InputError(f"--table must be one of {', '.join(LINESTYLES)}, got '{name}'")
        if not has_table(dataset, name):
            raise InputError(f"{dataset}: no '{name}' table")
        check_shards_in_scenes(list_shards(dataset, name), name, known, f"holds {name} of", dataset)  # never drawn as nothing
        table = read_table(dataset, name)
        ids = np.asarray(table.column("scene_id").to_pylist(), dtype=object)
        labels_all = np.asarray(table.column("label").to_pylist(), dtype=object)
        # DontCare rows are 2D-only regions (NaN boxes): nothing to draw.
        table = table.take(np.nonzero((ids == scene.scene_id) & (labels_all != "DontCare"))[0])
        boxes, labels = boxes_from_table(table), table.column("label").to_pylist()
        layers.append(BoxLayer(f"{name} ({len(boxes)})", boxes, labels, linestyle=LINESTYLES[name]))
    suffix = out.suffix.lower()
    if suffix == ".png":
        return bev_png(out, scene.points, layers, title=f"{dataset.name}: {scene.scene_id}")
    if suffix in (".glb", ".ply"):
        from ss3dctl.viz.mesh import export_scene_mesh

        boxes = np.concatenate([l.boxes for l in layers]) if layers else np.zeros((0, 7))
        labels = [lbl for l in layers for lbl in l.labels]
        return Path(export_scene_mesh(scene.points, boxes, labels, out))
    raise InputError(f"{out}: output must end in .png, .glb or .ply")
