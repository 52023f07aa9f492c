"""``compose``: confident fully-annotated scene generation (SS3D++ Sec. "Scene Generation").

GT-sampling from the whole instance bank into the broken scenes of ``break-background``: every
broken scene yields ``variants`` composed scenes, each with its own seeded draw of bank instances
(per-class targets, a minimum point count, BEV-overlap rejection, scene points under a pasted box
removed). The composed scene's box list is complete by construction: its bank instances plus the
pasted ones, over a background with the likely foreground removed.

Composed scene ids are ``<scene_id>#<k>``; each composed box's ``track_id`` is the bank
``instance_id`` it came from, ``source`` says whether it was in the scene (``sparse_annotation``/
``pseudo``) or pasted (``sampled``).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ss3dctl.errors import InputError
from ss3dctl.gt_sampling import SamplingConfig, sample_into_scene
from ss3dctl.records import Scene, boxes_from_arrow, concat_boxes, make_boxes, scenes_from_arrow
from ss3dctl.schema import SOURCE_SAMPLED
from ss3dctl.shards import StepOutput, list_shards, read_manifest, read_shard, read_table


@dataclass(frozen=True)
class ComposeConfig:
    variants: int = 2
    seed: int = 0
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    round: int = 1


def check_complete(folder: Path, step: str) -> dict:
    """The manifest of a finished ``step`` output; every file it lists must still be there."""
    manifest = read_manifest(folder)
    if manifest is None or manifest.get("step") != step:
        raise InputError(f"{folder}: not a finished '{step}' output (no manifest.json); run {step} first")
    for entry in manifest["files"]:
        if not (Path(folder) / entry["path"]).exists():
            raise InputError(f"{folder}: {entry['path']} listed in manifest.json is missing")
    return manifest


def compose(broken: Path, bank: Path, out_dir: Path, config: ComposeConfig = ComposeConfig()) -> dict:
    """Compose ``variants`` fully-annotated scenes per broken scene; returns the summary."""
    from ss3dctl.dataset import write_scene_shard
    from ss3dctl.progress import progress
    from ss3dctl.steps.background import load_bank

    broken, bank, out_dir = Path(broken), Path(bank), Path(out_dir)
    if config.variants < 1:
        raise InputError(f"--variants must be >= 1, got {config.variants}")
    manifest = check_complete(broken, "break-background")
    if manifest.get("round") != config.round:
        raise InputError(f"{broken}: broken scenes of round {manifest.get('round')}, expected round {config.round}")
    scene_files = list_shards(broken, "scenes")
    box_files = list_shards(broken, "boxes")
    if [p.name for p in scene_files] != [p.name for p in box_files]:
        raise InputError(f"{broken}: scenes and boxes shards are not aligned")
    ids = set(read_table(broken, "scenes", columns=["scene_id"]).column("scene_id").to_pylist())
    pool = load_bank(bank, ids)

    settings = {"broken": str(broken.resolve()), "bank": str(bank.resolve()), "variants": config.variants,
                "seed": config.seed, "targets": [list(t) for t in config.sampling.targets],
                "min_points": config.sampling.min_points}
    totals = {"scenes_in": 0, "scenes_out": 0, "boxes_in_scene": 0, "pasted": {}, "shards_skipped": 0}
    with StepOutput(out_dir, "compose", round_=config.round, config=settings) as out:
        for index, (spath, bpath) in progress(list(enumerate(zip(scene_files, box_files))), desc="compose", unit="shard"):
            if out.complete("scenes", index) and out.complete("boxes", index):
                totals["shards_skipped"] += 1
                continue
            scenes = scenes_from_arrow(read_shard(spath, "scenes"))
            boxes = boxes_from_arrow(read_shard(bpath, "boxes"))
            composed, parts = [], []
            for scene in scenes:
                mine = boxes.take(np.nonzero(boxes.scene_id == scene.scene_id)[0])
                totals["scenes_in"] += 1
                for k in range(config.variants):
                    rng = np.random.default_rng([config.seed, zlib.crc32(scene.scene_id.encode()), k])
                    pasted = sample_into_scene(scene.points, mine.boxes, mine.label, pool, rng, config.sampling, exclude_scene=scene.scene_id)
                    sid = f"{scene.scene_id}#{k}"
                    composed.append(Scene(sid, pasted.points, scene.sequence_id, scene.frame_index, scene.timestamp_ns,
                                          scene.ego_pose, scene.sensor, f"compose:{scene.scene_id}", scene.calib))
                    own = make_boxes(sid, mine.label, mine.boxes, difficulty=0, num_points=mine.num_points,
                                     source=mine.source, box_index=np.arange(len(mine)), track_id=mine.track_id)
                    counts = np.array([len(pool.points[i]) for i in pasted.pool_index], dtype=np.int32)
                    added = make_boxes(sid, pasted.labels, pasted.boxes, difficulty=0, num_points=counts, source=SOURCE_SAMPLED,
                                       box_index=len(mine) + np.arange(len(pasted.labels)), track_id=pool.instance_id[pasted.pool_index])
                    parts.append(concat_boxes([own, added]))
                    totals["scenes_out"] += 1
                    totals["boxes_in_scene"] += len(mine)
                    for lbl in pasted.labels:
                        totals["pasted"][lbl] = totals["pasted"].get(lbl, 0) + 1
            write_scene_shard(out, index, composed, concat_boxes(parts))
        summary = {"step": "compose", "round": config.round, "output": str(out_dir), "bank_instances": len(pool), **totals}
        out.write_summary(summary)
        out.finish()
    return summary
