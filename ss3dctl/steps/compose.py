"""``compose``: confident fully-annotated scene generation (SS3D++ Sec. "Scene Generation").

GT-sampling from the whole (resolved, active) instance bank into the broken scenes of ``break-background``: every
broken scene yields ``variants`` composed scenes, each with its own seeded draw of bank instances
(per-class targets, a minimum point count, BEV-overlap rejection, scene points under a pasted box
removed). The composed scene's box list is complete by construction: its bank instances plus the
pasted ones, over a background with the likely foreground removed.

Composed scene ids are ``<scene_id>#<k>``; each composed box's ``instance_id`` is the bank
instance it came from (``track_id`` stays the broken box's, null for pasted ones), ``source`` says whether it was in the scene (``sparse_annotation``/
``pseudo``) or pasted (``sampled``).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ss3dctl.errors import InputError
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.mining.gt_sampling import SamplingConfig, sample_into_scene
from ss3dctl.engine.pipeline import PipelineStep, Task, cached, run_step
from ss3dctl.kitti.fields import computed_fields
from ss3dctl.tables.boxes import boxes_from_arrow, boxes_to_table, concat_boxes, make_boxes
from ss3dctl.tables.scenes import Scene, scenes_from_arrow, scenes_to_table
from ss3dctl.tables.common import SOURCE_SAMPLED
from ss3dctl.tables.names import check_scenes_known
from ss3dctl.engine.shards import list_shards, read_shard, shard_name, verify_folder, write_parquet


@dataclass(frozen=True)
class ComposeConfig:
    variants: int = 2
    seed: int = 0
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    round: int = 1


class ComposeStep(PipelineStep):
    """``compose`` on the step engine: composed scenes/boxes shard ``i`` from broken shard ``i``."""

    name = "compose"

    def __init__(self, broken: Path, bank: Path, out_dir: Path, config: ComposeConfig):
        super().__init__([out_dir])
        self.broken, self.bank, self.config = Path(broken), Path(bank), config
        self.round = config.round

    def prepare(self) -> None:
        from ss3dctl.steps.break_background import scene_ids_by_shard
        from ss3dctl.tables.bank import resolve_bank

        if self.config.variants < 1:
            raise InputError(f"--variants must be >= 1, got {self.config.variants}")
        broken = verify_folder(self.broken, "break-background")
        if broken.round != self.config.round:
            raise InputError(f"{self.broken}: broken scenes of round {broken.round}, expected round {self.config.round}")
        self.inputs = [broken, verify_folder(self.bank)]
        self.scene_files = list_shards(self.broken, "scenes")
        self.box_files = list_shards(self.broken, "boxes")
        if [p.name for p in self.scene_files] != [p.name for p in self.box_files]:
            raise InputError(f"{self.broken}: scenes and boxes shards are not aligned")
        # Checked without its points (they are validated where a worker loads the pool, once).
        # The resolved bank (base chain followed; retired instances are never pasted).
        self.resolved = resolved = resolve_bank(self.bank, self.scene_files, scene_ids_by_shard(self.scene_files))
        self.bank_instances, self.bank_digest, self.extra_roots = resolved.instances, resolved.digest, resolved.folders

    def settings(self) -> dict:
        c = self.config
        return {"variants": c.variants, "seed": c.seed, "targets": [list(t) for t in c.sampling.targets],
                "min_points": c.sampling.min_points, "bank": self.bank_digest}

    def tasks(self) -> list[Task]:
        return [Task(i, ((0, f"scenes/{shard_name(i)}"), (0, f"boxes/{shard_name(i)}")), inputs=(str(s), str(b)))
                for i, (s, b) in enumerate(zip(self.scene_files, self.box_files))]

    def run_shard(self, task: Task) -> dict:
        from ss3dctl.mining.gt_sampling import InstancePool

        config = self.config
        # The bank resolved (and checked) in prepare; a worker reads its files once, points included.
        pool = cached(("bank", self.bank_digest), lambda: InstancePool.from_bank(self.resolved.table()))
        scenes = scenes_from_arrow(read_shard(Path(task.inputs[0]), "scenes"))
        boxes = boxes_from_arrow(read_shard(Path(task.inputs[1]), "boxes"))
        check_scenes_known(boxes.scene_id, [s.scene_id for s in scenes], task.inputs[1], "holds boxes of", task.inputs[0])
        totals = {"scenes_in": 0, "scenes_out": 0, "boxes_in_scene": 0, "pasted": {}}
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
                # KITTI's label fields of the composed scene (pasted objects occlude each other), so an
                # export's difficulty is the table's.
                fields = computed_fields(np.concatenate([np.asarray(mine.label, object), np.asarray(pasted.labels, object)]),
                                         np.concatenate([mine.boxes.reshape(-1, 7), np.asarray(pasted.boxes).reshape(-1, 7)]),
                                         scene.calib)
                own = make_boxes(sid, mine.label, mine.boxes, num_points=mine.num_points,
                                 source=mine.source, box_index=np.arange(len(mine)), track_id=mine.track_id,
                                 instance_id=mine.instance_id, **fields.rows(slice(0, len(mine))))
                counts = pool.num_points[pasted.pool_index].astype(np.int32)
                added = make_boxes(sid, pasted.labels, pasted.boxes, num_points=counts, source=SOURCE_SAMPLED,
                                   box_index=len(mine) + np.arange(len(pasted.labels)),
                                   instance_id=pool.instance_id[pasted.pool_index], **fields.rows(slice(len(mine), None)))
                parts.append(concat_boxes([own, added]))
                totals["scenes_out"] += 1
                totals["boxes_in_scene"] += len(mine)
                for lbl in pasted.labels:
                    totals["pasted"][str(lbl)] = totals["pasted"].get(str(lbl), 0) + 1
        out = self.outs[0]
        write_parquet(out / task.outputs[0][1], scenes_to_table(composed), "scenes", self.name, self.round)
        write_parquet(out / task.outputs[1][1], boxes_to_table(concat_boxes(parts)), "boxes", self.name, self.round)
        return totals

    def finalize(self, counts: list[dict]) -> dict:
        pasted: dict[str, int] = {}
        for c in counts:
            for lbl, n in c["pasted"].items():
                pasted[lbl] = pasted.get(lbl, 0) + n
        totals = {key: sum(c[key] for c in counts) for key in ("scenes_in", "scenes_out", "boxes_in_scene")}
        return {"step": self.name, "round": self.round, "output": str(self.outs[0]), "bank_instances": self.bank_instances,
                **totals, "pasted": pasted}


def compose(broken: Path, bank: Path, out_dir: Path, config: ComposeConfig = ComposeConfig(), executor: ExecutorConfig = ExecutorConfig(),
            force: bool = False) -> dict:
    """Compose ``variants`` fully-annotated scenes per broken scene; returns the summary."""
    summary = run_step(ComposeStep(broken, bank, out_dir, config), executor, force=force)
    if summary.get("finalized"):
        summary["shards_skipped"] = summary["shards_reused"]
    return summary
