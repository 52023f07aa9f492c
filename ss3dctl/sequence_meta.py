"""The sequence columns of a dataset's scenes, checked before frames are linked (refine-temporal).

A sequence's frames are linked through their ego poses, so every pose must be a finite rigid
transform, frame indices unique and timestamps increasing within a sequence, and a multi-frame
sequence must have poses at all (every pose the identity means they are unknown).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from ss3dctl.errors import InputError

SCENE_COLUMNS = ["scene_id", "sequence_id", "frame_index", "timestamp_ns", "ego_pose"]


def check_poses(meta: pa.Table, where: str) -> None:
    """Refuse a scene whose ego pose is not a finite rigid transform."""
    from ss3dctl.tracking import rigid_problem

    poses = meta.column("ego_pose").combine_chunks().flatten().to_numpy().reshape(-1, 4, 4)
    for sid, pose in zip(meta.column("scene_id").to_pylist(), poses):
        problem = rigid_problem(pose)
        if problem:
            raise InputError(f"{where}: scene '{sid}' ego_pose is not a rigid transform: {problem}")


def check_frame_order(meta: pa.Table, where: str) -> None:
    """Refuse duplicate frame indices in a sequence, timestamps that do not increase with the frame
    index, and a multi-frame sequence whose poses are all the identity (poses unknown)."""
    ids = meta.column("scene_id").to_pylist()
    frames = meta.column("frame_index").to_pylist()
    stamps = meta.column("timestamp_ns").to_pylist()
    poses = meta.column("ego_pose").combine_chunks().flatten().to_numpy().reshape(-1, 4, 4)
    by_seq: dict[str, list[int]] = {}
    for i, seq in enumerate(meta.column("sequence_id").to_pylist()):
        by_seq.setdefault(seq, []).append(i)
    for seq, rows in by_seq.items():
        rows = sorted(rows, key=lambda i: frames[i])
        for a, b in zip(rows, rows[1:]):
            if frames[a] == frames[b]:
                raise InputError(f"{where}: frames out of order: scenes '{ids[a]}' and '{ids[b]}' of sequence '{seq}' share frame_index {frames[a]}")
        if any(stamps[i] for i in rows):
            for a, b in zip(rows, rows[1:]):
                if not 0 < stamps[a] < stamps[b]:
                    raise InputError(f"{where}: frames out of order: scene '{ids[b]}' (frame {frames[b]}) of sequence '{seq}' "
                                     f"is not later than scene '{ids[a]}' (frame {frames[a]})")
        if len(rows) > 1 and all(np.array_equal(poses[i], np.eye(4)) for i in rows):
            raise InputError(f"{where}: sequence '{seq}' has no ego poses (every pose is the identity), so its frames cannot be linked")


def read_scene_meta(dataset: Path) -> tuple[pa.Table, list[Path], list[list[str]]]:
    """The scenes' sequence columns (no points), their shard files and each shard's scene ids;
    every shard's poses and the sequences' frame order checked."""
    from ss3dctl.engine.shards import list_shards, read_shard

    files = list_shards(dataset, "scenes")
    parts = []
    for path in files:
        part = read_shard(path, "scenes", columns=SCENE_COLUMNS)
        check_poses(part, str(path))
        parts.append(part)
    meta = pa.concat_tables(parts)
    check_frame_order(meta, str(Path(dataset) / "scenes"))
    return meta, files, [part.column("scene_id").to_pylist() for part in parts]
