"""Commands on datasets: ingest, synth, sparsify, view, schemas, export and import-predictions."""

from __future__ import annotations

from pathlib import Path

import click

from ss3dctl.cli.base import CONTEXT, ConfigDefault, engine_options, finished, main, print_summary, quiet_option, reports_errors


# ------------------------------------------------------------------ data


@main.group(context_settings=CONTEXT)
def ingest() -> None:
    """Convert a public dataset into ss3dctl tables (DIR/scenes, DIR/boxes)."""


@ingest.command("kitti", context_settings=CONTEXT)
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output dataset folder.")
@click.option("--split", type=click.Path(path_type=Path), help="File of frame ids, one per line (default: every frame).")
@click.option("--per-shard", type=click.IntRange(1), default=32, show_default=True, help="Scenes per shard.")
@quiet_option
@reports_errors
@engine_options
def ingest_kitti_cmd(root, out, split, per_shard, executor, force):
    """Ingest a KITTI object ROOT (training/{velodyne|velodyne_reduced,label_2,calib})."""
    from ss3dctl.kitti.ingest import ingest_kitti

    summary = ingest_kitti(root, out, split=split, per_shard=per_shard, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"ingested KITTI into {out}")
    print_summary(summary)


@ingest.command("av2", context_settings=CONTEXT)
@click.argument("roots", nargs=-1, required=True, type=click.Path(path_type=Path), metavar="ROOT...")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output dataset folder.")
@click.option("--logs", type=click.Path(path_type=Path), help="File of log ids, one per line: ingest only these logs.")
@click.option("--keep-unlabeled/--no-keep-unlabeled", default=ConfigDefault("ss3dctl.datasets.av2:Av2IngestConfig", "keep_unlabeled"),
              show_default=True, help="Keep sweeps without annotations (or logs without annotations.feather) as unlabeled scenes "
                                      "instead of refusing them.")
@click.option("--per-shard", type=click.IntRange(1), default=ConfigDefault("ss3dctl.datasets.av2:Av2IngestConfig", "per_shard"),
              show_default=True, help="Scenes per shard.")
@quiet_option
@reports_errors
@engine_options
def ingest_av2_cmd(roots, out, logs, keep_unlabeled, per_shard, executor, force):
    """Ingest Argoverse 2 sensor logs as downloaded; each ROOT is a split folder (ROOT/<log_id>/...) or one log folder
    (<log_id>/{sensors/lidar/<ts>.feather, annotations.feather, city_SE3_egovehicle.feather})."""
    from ss3dctl.datasets.av2 import Av2IngestConfig, ingest_av2

    config = Av2IngestConfig(per_shard=per_shard, keep_unlabeled=keep_unlabeled)
    summary = ingest_av2(roots, out, config, logs=logs, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"ingested Argoverse 2 into {out}")
    print_summary(summary)


@main.command(context_settings=CONTEXT)
@click.option("--scenes", type=click.IntRange(1), default=100, show_default=True, help="Number of scenes.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output dataset folder.")
@click.option("--frames-per-sequence", type=click.IntRange(1), default=5, show_default=True)
@click.option("--azimuth-fov", type=click.FloatRange(1, 360), default=360.0, show_default=True,
              help="Horizontal field of view in degrees, centred on +x (180 = the front half).")
@click.option("--per-shard", type=click.IntRange(1), default=32, show_default=True, help="Scenes per shard.")
@click.option("--world", type=click.Choice(["kind", "street", "yard", "yard-crowded"]), default="kind", show_default=True,
              help="kind = the original world; street = the harder one (ignored vans/trucks/buses, parked rows, "
                   "unlabeled bicycles and pedestrian-sized clutter, far objects, crowded scenes); yard = a suburban "
                   "street with other clutter, class variants and a 32-beam sensor; yard-crowded = yard, 20-40 objects a scene.")
@quiet_option
@reports_errors
@engine_options
def synth(scenes, seed, out, frames_per_sequence, azimuth_fov, per_shard, world, executor, force):
    """Generate synthetic LiDAR scenes with full ground truth (ray-cast; 64 beams, 32 in the yard worlds)."""
    from ss3dctl.datasets.synth import SynthConfig, synthesize
    from ss3dctl.datasets.world import world_named

    config = SynthConfig(scenes=scenes, seed=seed, frames_per_sequence=frames_per_sequence, azimuth_fov_deg=azimuth_fov,
                         scenes_per_shard=per_shard, world=world_named(world))
    summary = synthesize(out, config, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"synthesised {scenes} scenes into {out}")
    print_summary(summary)


@main.command(context_settings=CONTEXT)
@click.argument("in_dir", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output (sparse) dataset folder.")
@click.option("--per-scene", type=int, default=ConfigDefault("ss3dctl.steps.sparsify:SparsifyConfig", "per_scene"), show_default=True, help="Boxes kept per labeled scene (K).")
@click.option("--strategy", type=click.Choice(["random", "easy", "hard"]), default=ConfigDefault("ss3dctl.steps.sparsify:SparsifyConfig", "strategy"), show_default=True)
@click.option("--labeled-fraction", type=float, default=ConfigDefault("ss3dctl.steps.sparsify:SparsifyConfig", "labeled_fraction"), show_default=True, help="Share of scenes that keep boxes.")
@click.option("--noise-ratio", type=float, default=ConfigDefault("ss3dctl.steps.sparsify:SparsifyConfig", "noise_ratio"), show_default=True, help="Share of kept boxes perturbed to IoU 0.45-0.55.")
@click.option("--seed", type=int, default=0, show_default=True)
@quiet_option
@reports_errors
@engine_options
def sparsify(in_dir, out, per_scene, strategy, labeled_fraction, noise_ratio, seed, executor, force):
    """Keep K boxes per scene (the sparse split), write the initial instance bank and cost report."""
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify as run

    config = SparsifyConfig(per_scene=per_scene, strategy=strategy, labeled_fraction=labeled_fraction, noise_ratio=noise_ratio, seed=seed)
    summary = run(in_dir, out, config, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"sparse split in {out}: kept {summary['kept_total']} of {summary['class_boxes_total']} boxes "
               f"(annotation cost {100 * summary['annotation_cost']:.1f}%)")
    print_summary(summary, ["scenes", "labeled_scenes", "unlabeled_scenes", "kept", "dropped", "perturbed", "shards_skipped"])


@main.command(context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--scene", "scene_id", help="Scene id (default: the first scene).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output file: .png (BEV) or .glb/.ply (3D).")
@click.option("--table", "tables", multiple=True, default=("boxes",), show_default=True, help="Box tables to draw (repeatable).")
@quiet_option
@reports_errors
def view(dataset, scene_id, out, tables):
    """Draw one scene with its boxes: a BEV PNG, or a GLB/PLY to open in a 3D viewer."""
    from ss3dctl.viz.view import view_scene

    path = view_scene(dataset, out, scene_id=scene_id, tables=tables)
    click.echo(f"wrote {path}")


@main.command("schemas", context_settings=CONTEXT)
@click.option("--out", type=click.Path(path_type=Path), default=Path("schemas"), show_default=True)
@reports_errors
def schemas_cmd(out):
    """Write the Arrow schema of every table as JSON (the machine-readable data contract)."""
    from ss3dctl.tables.common import schema_as_json
    from ss3dctl.tables.registry import TABLES

    out.mkdir(parents=True, exist_ok=True)
    for name in TABLES:
        (out / f"{name}.schema.json").write_text(schema_as_json(name) + "\n")
    click.echo(f"wrote {len(TABLES)} schemas to {out}")




@main.group(context_settings=CONTEXT)
def export() -> None:
    """Write a curated dataset in another tool's format."""


@export.command("kitti", context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="KITTI object root to write.")
@click.option("--table", default="boxes", show_default=True, help="Box table to write as labels.")
@click.option("--no-labels", is_flag=True, help="Write no labels (every label file the empty-scene line): a root only predicted on.")
@click.option("--augment-seed", type=int, default=None, help="Write A(P) (no labels) for an external augmented pass.")
@click.option("--allow-x-flip", is_flag=True, help="Let A flip x (only for a 360-degree external detector).")
@click.option("--split", "split_file", type=click.Path(path_type=Path), help="Lines '<scene_id> train|val|test', every scene once.")
@click.option("--val-fraction", type=float, default=None, help="Share of scene groups for val.txt without --split (default 0.1).")
@click.option("--fov", type=click.Choice(["camera", "all"]), default=None, help="camera (default): leave out boxes outside the image; all: keep them.")
@quiet_option
@reports_errors
@engine_options
def export_kitti_cmd(dataset, out, table, no_labels, augment_seed, allow_x_flip, split_file, val_fraction, fov, executor, force):
    """Export scenes and boxes as training/{velodyne,label_2,calib,image_2} + ImageSets (OpenPCDet)."""
    from ss3dctl.steps.export_kitti import ExportConfig, export_kitti

    given = {"val_fraction": val_fraction, "fov": fov, "split_file": None if split_file is None else str(split_file)}
    config = ExportConfig(table=None if no_labels else table, augment_seed=augment_seed, forward_only=not allow_x_flip, **{k: v for k, v in given.items() if v is not None})
    summary = export_kitti(dataset, out, config, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"exported {summary['scenes']} scenes to {out}")
    print_summary(summary, ["splits", "boxes", "outside_camera", "empty_scenes", "difficulty_differs_from_table", "ids"])


_IMPORT = "ss3dctl.steps.import_predictions:ImportConfig"  # import-predictions' defaults


@main.group("import-predictions", context_settings=CONTEXT)
def import_predictions() -> None:
    """Turn another detector's results into the predictions table."""


@import_predictions.command("kitti", context_settings=CONTEXT)
@click.argument("result_dir", type=click.Path(path_type=Path))
@click.option("--dataset", required=True, type=click.Path(path_type=Path), help="The dataset the results are of.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder (OUT/predictions).")
@click.option("--round", "round_", type=int, default=0, show_default=True)
@click.option("--model-id", default=None, help="Identity stored with each row.")
@click.option("--augment-seed", type=int, default=None, help="Results are on A(P) exported with this seed.")
@click.option("--id-map", type=click.Path(path_type=Path), help="scene_ids.txt written by export kitti.")
@click.option("--allow-x-flip", is_flag=True, help="The export used --allow-x-flip.")
@click.option("--max-per-scene", type=click.IntRange(1), default=ConfigDefault(_IMPORT, "max_per_scene"), show_default=True,
              help="Refuse a result file with more detections than this.")
@click.option("--pass-id", default="external", show_default=True, help="Pass name stored with each row.")
@click.option("--min-score", type=click.FloatRange(0, 1), default=0.0, show_default=True, help="Drop boxes scored below this.")
@quiet_option
@reports_errors
@engine_options
def import_predictions_kitti(result_dir, dataset, out, round_, model_id, augment_seed, id_map, allow_x_flip, max_per_scene, pass_id, min_score,
                             executor, force):
    """Import KITTI-format result files (OpenPCDet output: 15 label columns + score)."""
    from ss3dctl.steps.import_predictions import ImportConfig, import_kitti_predictions

    summary = import_kitti_predictions(result_dir, dataset, out, round_=round_, model_id=model_id, augment_seed=augment_seed, id_map=id_map,
                                       forward_only=not allow_x_flip, executor=executor, force=force,
                                       config=ImportConfig(max_per_scene=max_per_scene), pass_id=pass_id, min_score=min_score)
    if not finished(summary):
        return
    click.echo(f"imported {summary['files']} result files into {out}/predictions")
    print_summary(summary, ["boxes", "dropped_other_classes", "below_min_score"])
