"""GT-sampling (SECOND) from the instance bank: paste bank instances into a scene.

Used by ``compose`` (confident fully-annotated scene generation) and by the detector's training
augmentation. An instance is pasted where it was observed (its bank box in its own scene's frame),
so its density and occlusion pattern stay realistic for its range.

Per class, ``target - present`` instances are drawn (without replacement) from instances with at
least ``min_points`` points; a draw whose BEV box overlaps a box already in the scene or an
earlier draw is rejected; scene points under an accepted box are removed before its points are added.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc


DEFAULT_TARGETS: tuple[tuple[str, int], ...] = (("Car", 15), ("Pedestrian", 10), ("Cyclist", 10))


@dataclass(frozen=True)
class SamplingConfig:
    """``targets``: (class, boxes wanted in a scene after sampling) pairs."""

    targets: tuple[tuple[str, int], ...] = DEFAULT_TARGETS
    min_points: int = 5
    remove_points_under: bool = True


@dataclass
class InstancePool:
    """Bank instances ready to paste. ``boxes`` ``(N, 7)``; ``points[i]`` ``(n_i, 4)`` in box frame."""

    instance_id: np.ndarray
    scene_id: np.ndarray
    label: np.ndarray
    boxes: np.ndarray
    points: list
    source: np.ndarray
    num_points: np.ndarray | None = None  # (N,) len(points[i]); None: counted here once, not per sampled scene

    def __post_init__(self) -> None:
        if self.num_points is None:
            self.num_points = np.array([len(p) for p in self.points], dtype=np.int64)
        self._eligible: dict = {}  # (class, min_points) -> pool rows; built once, read for every scene
        self._scene_code: dict | None = None

    def __len__(self) -> int:
        return len(self.label)

    def eligible(self, cls: str, min_points: int, exclude_scene: str | None = None) -> np.ndarray:
        """Rows of class ``cls`` with at least ``min_points`` points, not of ``exclude_scene``, in pool
        order. The class mask is computed once per pool; the scene test compares integer codes, so a
        draw costs no Python work per bank instance."""
        key = (cls, int(min_points))
        if key not in self._eligible:
            self._eligible[key] = np.nonzero((self.label == cls) & (self.num_points >= min_points))[0]
        rows = self._eligible[key]
        if exclude_scene is None or len(rows) == 0:
            return rows
        if self._scene_code is None:
            names, codes = np.unique(self.scene_id.astype(str), return_inverse=True)
            self._scene_code = {"codes": codes.reshape(-1), "of": {str(n): i for i, n in enumerate(names)}}
        code = self._scene_code["of"].get(exclude_scene, -1)
        return rows[self._scene_code["codes"][rows] != code]

    @staticmethod
    def from_bank(table: pa.Table, where: str = "bank table") -> "InstancePool":
        """The pool of a whole ``bank`` table (its shards were validated on read; a repeated
        instance_id across them is refused here, one SchemaError line)."""
        from ss3dctl.tables.common import check_unique
        from ss3dctl.tables.common import boxes_from_table, points_from_arrow

        check_unique(table, "bank", where)
        return InstancePool(
            instance_id=np.asarray(table.column("instance_id").to_pylist(), dtype=object),
            scene_id=np.asarray(table.column("scene_id").to_pylist(), dtype=object),
            label=np.asarray(table.column("label").to_pylist(), dtype=object),
            boxes=boxes_from_table(table),
            points=points_from_arrow(table.column("points")),
            source=np.asarray(table.column("source").to_pylist(), dtype=object),
            num_points=pc.list_value_length(table.column("points")).to_numpy(zero_copy_only=False).astype(np.int64),
        )

    def world_points(self, i: int) -> np.ndarray:
        from ss3dctl.geometry.boxes import points_from_box_frame

        return points_from_box_frame(self.points[i], self.boxes[i]).astype(np.float32)


@dataclass
class Pasted:
    points: np.ndarray  # (N', 4) the scene with the pasted instances
    boxes: np.ndarray  # (K, 7) the pasted boxes
    labels: np.ndarray  # (K,)
    pool_index: np.ndarray  # (K,) rows of the pool that were pasted


def sample_into_scene(
    points: np.ndarray,
    boxes: np.ndarray,
    labels,
    pool: InstancePool,
    rng: np.random.Generator,
    config: SamplingConfig = SamplingConfig(),
    exclude_scene: str | None = None,
) -> Pasted:
    """Paste pool instances into a scene holding ``boxes (M, 7)`` of ``labels``; returns what was pasted."""
    from ss3dctl.geometry.inside import points_in_boxes
    from ss3dctl.geometry.iou import bev_iou

    labels = np.asarray(labels, dtype=object)
    occupied = [np.asarray(boxes, np.float64).reshape(-1, 7)]
    chosen: list[int] = []
    for cls, target in config.targets:
        need = int(target) - int((labels == cls).sum())
        if need <= 0:
            continue
        eligible = pool.eligible(cls, config.min_points, exclude_scene)
        if len(eligible) == 0:
            continue
        draws = rng.choice(eligible, size=min(need, len(eligible)), replace=False)
        for i in draws:
            box = pool.boxes[i : i + 1]
            current = np.concatenate(occupied)
            if len(current) and bev_iou(box, current).max() > 0.0:
                continue
            occupied.append(box)
            chosen.append(int(i))
    chosen_arr = np.asarray(chosen, dtype=np.int64)
    if len(chosen_arr) == 0:
        return Pasted(points, np.zeros((0, 7)), np.zeros(0, dtype=object), chosen_arr)
    pasted_boxes = pool.boxes[chosen_arr]
    scene_points = points
    if config.remove_points_under:
        under = points_in_boxes(points[:, :3], pasted_boxes) >= 0
        scene_points = points[~under]
    new_points = np.concatenate([scene_points] + [pool.world_points(i) for i in chosen_arr]).astype(np.float32)
    return Pasted(new_points, pasted_boxes, pool.label[chosen_arr], chosen_arr)
