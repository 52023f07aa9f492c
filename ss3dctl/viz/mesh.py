"""3D export of a scene with trimesh: GLB (points + box wireframes + translucent boxes) or PLY (points).

``ss3dctl view DATASET --scene ID --out file.glb`` calls :func:`export_scene_mesh`.

- GLB: the points as a coloured point cloud, each box as a class-coloured wireframe (12 edges) plus
  a translucent box, under one root node that turns the LiDAR frame (z up) into glTF's y-up frame,
  so viewers show the scene upright (``trimesh.load`` gives back the LiDAR-frame geometry and the node
  transform).
- PLY: one coloured point cloud holding the points and the box edges sampled densely (class colours),
  since PLY viewers show vertices only.

Points are coloured by height (default) or intensity with a small built-in blue-green-yellow-red ramp.
:func:`class_meshes` gives trimesh meshes of the synthetic class shapes (the primitives of
:mod:`ss3dctl.datasets.synth`), for looking at the assets.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ss3dctl.errors import InputError, optional_module

__all__ = ["CLASS_COLORS", "export_scene_mesh", "export_dataset_scene", "scene_geometry", "class_meshes", "color_ramp"]


def _trimesh():
    """trimesh, from the optional ``mesh`` extra: the core install draws PNGs only."""
    return optional_module("trimesh", "3D output (view --out X.glb|X.ply)", "pip install 'trimesh>=4.0' (the ss3dctl[mesh] extra)")


CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "Car": (230, 57, 70),
    "Pedestrian": (40, 120, 230),
    "Cyclist": (245, 170, 30),
}
_OTHER_COLOR = (170, 170, 170)
_BOX_ALPHA = 60

# LiDAR (x forward, y left, z up) -> glTF (y up): x -> x, z -> y, y -> -z.
_Z_UP_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])

# Box edges as corner index pairs (corner order of ss3dctl.geometry.boxes.box_corners).
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])

_RAMP = np.array([[48, 18, 160], [30, 150, 220], [60, 200, 120], [245, 220, 40], [230, 60, 40]], np.float64)


def color_ramp(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Values -> ``(N, 4) uint8`` RGBA on a blue-green-yellow-red ramp over ``[lo, hi]``."""
    v = np.asarray(values, np.float64)
    t = np.clip((v - lo) / max(hi - lo, 1e-9), 0.0, 1.0) * (len(_RAMP) - 1)
    stops = np.arange(len(_RAMP))
    rgb = np.stack([np.interp(t, stops, _RAMP[:, k]) for k in range(3)], 1)
    out = np.empty((len(v), 4), np.uint8)
    out[:, :3] = np.round(rgb).astype(np.uint8)
    out[:, 3] = 255
    return out


def _class_color(label) -> tuple[int, int, int]:
    return CLASS_COLORS.get(str(label), _OTHER_COLOR)


def _point_colors(points: np.ndarray, color_by: str) -> np.ndarray:
    if color_by == "intensity":
        return color_ramp(points[:, 3] if points.shape[1] > 3 else np.zeros(len(points)), 0.0, 0.8)
    if color_by == "height":
        return color_ramp(points[:, 2], -2.0, 1.5)
    raise InputError(f"color_by must be 'height' or 'intensity', got '{color_by}'")


def _check_inputs(points, boxes, labels):
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputError(f"points must have shape (N, 3 or 4), got {pts.shape}")
    bx = np.asarray(boxes, np.float64).reshape(-1, 7) if np.size(boxes) else np.zeros((0, 7))
    labels = list(labels) if labels is not None else ["" for _ in range(len(bx))]
    if len(labels) != len(bx):
        raise InputError(f"{len(labels)} labels for {len(bx)} boxes")
    return pts, bx, labels


def scene_geometry(points, boxes, labels: Sequence[str] | None = None, color_by: str = "height", translucent: bool = True):
    """A ``trimesh.Scene`` of the points and boxes in the LiDAR frame (no y-up node)."""
    # trimesh needs scipy for paths and vertex normals; without it some of its fallbacks log a
    # traceback and go on. Import it here so a broken install fails at once, as one line.
    import scipy.sparse.csgraph  # noqa: F401

    trimesh = _trimesh()

    from ss3dctl.geometry.boxes import box_corners

    pts, bx, labels = _check_inputs(points, boxes, labels)
    scene = trimesh.Scene()
    if len(pts):
        scene.add_geometry(trimesh.PointCloud(pts[:, :3], colors=_point_colors(pts, color_by)), geom_name="points")
    corners = box_corners(bx) if len(bx) else np.zeros((0, 8, 3))
    for i, (box, label) in enumerate(zip(bx, labels)):
        rgb = _class_color(label)
        path = trimesh.load_path(corners[i][_EDGES])
        path.colors = np.tile([*rgb, 255], (len(path.entities), 1)).astype(np.uint8)
        scene.add_geometry(path, geom_name=f"box-{i}-{label}-edges")
        if translucent:
            transform = np.eye(4)
            c, s = np.cos(box[6]), np.sin(box[6])
            transform[:2, :2] = [[c, -s], [s, c]]
            transform[:3, 3] = box[:3]
            mesh = trimesh.creation.box(extents=np.maximum(box[3:6], 1e-3), transform=transform)
            mesh.visual.face_colors = np.tile([*rgb, _BOX_ALPHA], (len(mesh.faces), 1)).astype(np.uint8)
            scene.add_geometry(mesh, geom_name=f"box-{i}-{label}")
    return scene


def _sample_edges(corners: np.ndarray, step: float = 0.03) -> np.ndarray:
    segs = corners[_EDGES]  # (12, 2, 3)
    out = []
    for a, b in segs:
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        out.append(a + t * (b - a))
    return np.concatenate(out)


def export_scene_mesh(
    points,
    boxes,
    labels: Sequence[str] | None,
    path,
    color_by: str = "height",
    translucent: bool = True,
) -> Path:
    """Write the points ``(N, 4)`` and boxes ``(M, 7)`` (with their ``labels``) to ``path``: GLB (``.glb``,
    ``.gltf`` is written as binary GLB too) or PLY (``.ply``), chosen by the extension."""
    from ss3dctl.geometry.boxes import box_corners

    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".glb", ".ply"):
        raise InputError(f"{path}: unsupported 3D format '{ext or path.name}' (use .glb or .ply)")
    trimesh = _trimesh()
    pts, bx, labels = _check_inputs(points, boxes, labels)
    path.parent.mkdir(parents=True, exist_ok=True)
    if ext == ".ply":
        xyz = [pts[:, :3]]
        colors = [_point_colors(pts, color_by)]
        corners = box_corners(bx) if len(bx) else np.zeros((0, 8, 3))
        for i, label in enumerate(labels):
            edge_pts = _sample_edges(corners[i])
            xyz.append(edge_pts)
            colors.append(np.tile([*_class_color(label), 255], (len(edge_pts), 1)).astype(np.uint8))
        all_xyz = np.concatenate(xyz) if sum(len(x) for x in xyz) else np.zeros((0, 3))
        cloud = trimesh.PointCloud(all_xyz, colors=np.concatenate(colors))
        data = cloud.export(file_type="ply")
    else:
        geometry = scene_geometry(pts, bx, labels, color_by=color_by, translucent=translucent)
        scene = trimesh.Scene()
        for name, geom in geometry.geometry.items():
            scene.add_geometry(geom, geom_name=name, transform=_Z_UP_TO_Y_UP)
        data = scene.export(file_type="glb")
    from ss3dctl.engine.shards import atomic_write_bytes

    atomic_write_bytes(path, data if isinstance(data, bytes) else data.encode())
    return path


def export_dataset_scene(dataset, scene_id: str, path, table: str = "boxes", color_by: str = "height") -> Path:
    """Export scene ``scene_id`` of ``dataset`` with its boxes from ``table`` (``boxes``, ``gt_boxes``)
    to ``path`` (what ``ss3dctl view DATASET --scene ID --out FILE`` does). Reads one scenes shard;
    the boxes come from the aligned shard of the same name, or the whole table if that is absent."""
    from ss3dctl.tables.boxes import boxes_from_arrow
    from ss3dctl.tables.scenes import scenes_from_arrow
    from ss3dctl.engine.shards import list_shards, read_shard, read_table, table_dir

    dataset = Path(dataset)
    for shard in list_shards(dataset, "scenes"):
        ids = read_shard(shard, "scenes", columns=["scene_id"]).column("scene_id").to_pylist()
        if scene_id not in ids:
            continue
        scene = scenes_from_arrow(read_shard(shard, "scenes").slice(ids.index(scene_id), 1))[0]
        aligned = table_dir(dataset, table) / shard.name
        boxes_tab = read_shard(aligned, table) if aligned.exists() else read_table(dataset, table, required=False)
        boxes = boxes_from_arrow(boxes_tab)
        mine = np.flatnonzero(boxes.scene_id == scene_id)
        boxes = boxes.take(mine)
        return export_scene_mesh(scene.points, boxes.boxes, list(boxes.label), path, color_by=color_by)
    raise InputError(f"{dataset}: no scene '{scene_id}'")


def _primitive_mesh(kind: int, row: np.ndarray):
    trimesh = _trimesh()

    from ss3dctl.datasets import raycast as rc

    cx, cy, cz, a, b, c, yaw = row
    transform = np.eye(4)
    co, si = np.cos(yaw), np.sin(yaw)
    transform[:2, :2] = [[co, -si], [si, co]]
    transform[:3, 3] = [cx, cy, cz]
    if kind == rc.BOX:
        mesh = trimesh.creation.box(extents=[2 * a, 2 * b, 2 * c])
    elif kind == rc.VCYL:
        mesh = trimesh.creation.cylinder(radius=a, height=2 * c, sections=24)
    elif kind == rc.HCYL:
        mesh = trimesh.creation.cylinder(radius=a, height=2 * b, sections=24)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    else:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        mesh.apply_scale([a, b, c])
    mesh.apply_transform(transform)
    return mesh


def class_meshes(dims: dict[str, Sequence[float]] | None = None) -> dict:
    """Trimesh meshes of the synthetic class shapes at the mean class size (or ``dims[label]``),
    in the box frame (origin at the box centre, +x forward): ``{label: trimesh.Trimesh}``."""
    trimesh = _trimesh()

    from ss3dctl.datasets.shapes import SIZE_MEAN, class_shape

    out = {}
    for label, mean in SIZE_MEAN.items():
        size = (dims or {}).get(label, mean)
        shape = class_shape(label, size)
        meshes = [_primitive_mesh(int(k), row) for k, row in zip(shape.kinds, shape.params)]
        mesh = trimesh.util.concatenate(meshes)
        mesh.visual.face_colors = np.tile([*_class_color(label), 255], (len(mesh.faces), 1)).astype(np.uint8)
        out[label] = mesh
    return out
