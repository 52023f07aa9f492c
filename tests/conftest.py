from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ss3dctl.tables.boxes import make_boxes
from ss3dctl.tables.scenes import Scene

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture
def quiet():
    """Progress bars off for the test, on again after it."""
    from ss3dctl.engine.progress import set_quiet

    set_quiet(True)
    yield
    set_quiet(False)


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not found at {SHARED_DATA}")
    return SHARED_DATA


def toy_scene(scene_id: str, boxes: np.ndarray, rng: np.random.Generator, per_box: int = 60, background: int = 500) -> Scene:
    """A scene with ``per_box`` points inside each box and uniform background points elsewhere."""
    clouds = []
    for box in boxes:
        local = rng.uniform(-0.45, 0.45, size=(per_box, 3)) * box[3:6]
        c, s = np.cos(box[6]), np.sin(box[6])
        world = np.stack([c * local[:, 0] - s * local[:, 1] + box[0], s * local[:, 0] + c * local[:, 1] + box[1], local[:, 2] + box[2]], 1)
        clouds.append(world)
    bg = np.stack([rng.uniform(0, 70, background), rng.uniform(-40, 40, background), np.full(background, -1.7)], 1)
    xyz = np.concatenate(clouds + [bg]) if clouds else bg
    pts = np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 1))], 1).astype(np.float32)
    return Scene(scene_id=scene_id, points=pts, sequence_id="toy", sensor="toy", source="test")


def toy_dataset(n_scenes: int = 6, seed: int = 0):
    """Scenes and full ground truth: 3-6 boxes a scene of all three classes, with point counts."""
    from ss3dctl.geometry.inside import count_points_in_boxes

    rng = np.random.default_rng(seed)
    sizes = {"Car": (3.9, 1.6, 1.55), "Pedestrian": (0.8, 0.6, 1.75), "Cyclist": (1.75, 0.6, 1.75)}
    scenes, parts = [], []
    for i in range(n_scenes):
        n = int(rng.integers(3, 7))
        labels = rng.choice(list(sizes), n)
        boxes = []
        for j, lbl in enumerate(labels):
            dx, dy, dz = sizes[lbl]
            boxes.append([5 + 10 * j, rng.uniform(-15, 15), -1.73 + dz / 2, dx, dy, dz, rng.uniform(-np.pi, np.pi)])
        boxes = np.asarray(boxes)
        scene = toy_scene(f"toy-{i:04d}", boxes, rng)
        scenes.append(scene)
        parts.append(
            make_boxes(
                scene.scene_id,
                labels,
                boxes,
                difficulty=rng.integers(-1, 3, n),
                num_points=count_points_in_boxes(scene.points[:, :3], boxes),
            )
        )
    from ss3dctl.tables.boxes import concat_boxes

    return scenes, concat_boxes(parts)


@pytest.fixture
def toy_data_dir(tmp_path) -> Path:
    from ss3dctl.tables.dataset import write_dataset

    scenes, boxes = toy_dataset()
    out = tmp_path / "toy"
    write_dataset(out, scenes, boxes, per_shard=4)
    return out
