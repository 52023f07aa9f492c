"""The ``ss3dctl`` command line: one thin function per step over the library.

click is imported only here, and library modules are imported inside each command so that
``ss3dctl --help`` starts fast (no numba, torch or pyarrow at start-up).
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import click

from ss3dctl import __version__

CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


class StepFailed(click.ClickException):
    """A library error shown as one line, exit code 2."""

    exit_code = 2

    def show(self, file=None) -> None:
        click.echo(f"error: {self.format_message()}", err=True)


def reports_errors(fn):
    """Turn library exceptions into one clear line and a non-zero exit (no traceback)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from ss3dctl.errors import SS3DError

        try:
            return fn(*args, **kwargs)
        except SS3DError as exc:
            raise StepFailed(str(exc)) from None
        except OSError as exc:
            where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
            raise StepFailed(f"{where}{exc.strerror or exc}") from None

    return wrapper


def quiet_option(fn):
    def set_quiet(ctx, param, value):
        if value:
            from ss3dctl.progress import set_quiet as _set

            _set(True)
        return value

    return click.option("--quiet", "-q", is_flag=True, expose_value=False, callback=set_quiet, is_eager=True, help="No progress bars.")(fn)


def workers_option(fn):
    return click.option("--workers", type=click.IntRange(1, 64), default=1, show_default=True, help="Worker processes for per-shard work.")(fn)


def print_summary(summary: dict, keys: list[str] | None = None) -> None:
    shown = {k: summary[k] for k in (keys or summary.keys()) if k in summary}
    for key, value in shown.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k}={v}" for k, v in value.items())
        elif isinstance(value, float):
            value = f"{value:.4g}"
        click.echo(f"  {key}: {value}")


@click.group(context_settings=CONTEXT)
@click.version_option(__version__, "--version", "-V", prog_name="ss3dctl")
@quiet_option
def main() -> None:
    """ss3dctl: curate a one-box-per-scene LiDAR dataset into fully-annotated training scenes (SS3D++).

    Steps read and write Parquet shards: ingest/synth -> sparsify -> pretrain -> rounds of
    predict -> mine -> break-background -> compose -> train; eval and report measure the result.
    """


# ------------------------------------------------------------------ data


@main.group(context_settings=CONTEXT)
def ingest() -> None:
    """Convert a public dataset into ss3dctl tables (DIR/scenes, DIR/boxes)."""


@ingest.command("kitti", context_settings=CONTEXT)
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output dataset folder.")
@click.option("--split", type=click.Path(path_type=Path), help="File of frame ids, one per line (default: every frame).")
@click.option("--per-shard", type=click.IntRange(1), default=32, show_default=True, help="Scenes per shard.")
@workers_option
@quiet_option
@reports_errors
def ingest_kitti_cmd(root, out, split, per_shard, workers):
    """Ingest a KITTI object ROOT (training/{velodyne|velodyne_reduced,label_2,calib})."""
    from ss3dctl.datasets.kitti import ingest_kitti

    summary = ingest_kitti(root, out, split=split, workers=workers, per_shard=per_shard)
    click.echo(f"ingested KITTI into {out}")
    print_summary(summary)


@main.command(context_settings=CONTEXT)
@click.option("--scenes", type=click.IntRange(1), default=100, show_default=True, help="Number of scenes.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output dataset folder.")
@click.option("--frames-per-sequence", type=click.IntRange(1), default=5, show_default=True)
@click.option("--azimuth-fov", type=click.FloatRange(1, 360), default=360.0, show_default=True,
              help="Horizontal field of view in degrees, centred on +x (180 = the front half).")
@click.option("--per-shard", type=click.IntRange(1), default=32, show_default=True, help="Scenes per shard.")
@workers_option
@quiet_option
@reports_errors
def synth(scenes, seed, out, frames_per_sequence, azimuth_fov, per_shard, workers):
    """Generate synthetic LiDAR scenes with full ground truth (ray-cast, 64 beams)."""
    from ss3dctl.datasets.synth import SynthConfig, synthesize

    config = SynthConfig(scenes=scenes, seed=seed, frames_per_sequence=frames_per_sequence, azimuth_fov_deg=azimuth_fov, scenes_per_shard=per_shard)
    summary = synthesize(out, config, workers=workers)
    click.echo(f"synthesised {scenes} scenes into {out}")
    print_summary(summary)


@main.command(context_settings=CONTEXT)
@click.argument("in_dir", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output (sparse) dataset folder.")
@click.option("--per-scene", type=int, default=1, show_default=True, help="Boxes kept per labeled scene (K).")
@click.option("--strategy", type=click.Choice(["random", "easy", "hard"]), default="random", show_default=True)
@click.option("--labeled-fraction", type=float, default=1.0, show_default=True, help="Share of scenes that keep boxes.")
@click.option("--noise-ratio", type=float, default=0.0, show_default=True, help="Share of kept boxes perturbed to IoU 0.45-0.55.")
@click.option("--seed", type=int, default=0, show_default=True)
@quiet_option
@reports_errors
def sparsify(in_dir, out, per_scene, strategy, labeled_fraction, noise_ratio, seed):
    """Keep K boxes per scene (the sparse split), write the initial instance bank and cost report."""
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify as run

    config = SparsifyConfig(per_scene=per_scene, strategy=strategy, labeled_fraction=labeled_fraction, noise_ratio=noise_ratio, seed=seed)
    summary = run(in_dir, out, config)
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
    from ss3dctl.views import view_scene

    path = view_scene(dataset, out, scene_id=scene_id, tables=tables)
    click.echo(f"wrote {path}")


@main.command("schemas", context_settings=CONTEXT)
@click.option("--out", type=click.Path(path_type=Path), default=Path("schemas"), show_default=True)
@reports_errors
def schemas_cmd(out):
    """Write the Arrow schema of every table as JSON (the machine-readable data contract)."""
    from ss3dctl.schema import TABLES, schema_as_json

    out.mkdir(parents=True, exist_ok=True)
    for name in TABLES:
        (out / f"{name}.schema.json").write_text(schema_as_json(name) + "\n")
    click.echo(f"wrote {len(TABLES)} schemas to {out}")


# ------------------------------------------------------------------ detector


@main.command(context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Run folder (student.pt, teacher.pt, logs).")
@click.option("--epochs", type=click.IntRange(1), default=20, show_default=True)
@click.option("--detector-size", type=click.Choice(["micro", "tiny", "small"]), default="small", show_default=True)
@click.option("--batch-size", type=click.IntRange(1), default=4, show_default=True)
@click.option("--lr", type=float, default=3e-3, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default="auto", show_default=True)
@quiet_option
@reports_errors
def pretrain(dataset, out, epochs, detector_size, batch_size, lr, seed, precision):
    """Train the detector from scratch on a (sparse) dataset (Algorithm 1, line 2)."""
    from ss3dctl.detector.fit import TrainConfig, pretrain as run

    config = TrainConfig(epochs=epochs, size=detector_size, batch_size=batch_size, lr=lr, seed=seed, precision=precision)
    summary = run(dataset, out, config)
    click.echo(f"pretrained detector in {out}")
    print_summary(summary)


@main.command(context_settings=CONTEXT)
@click.argument("datasets", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--init", required=True, type=click.Path(path_type=Path),
              help="Run folder with student.pt and teacher.pt to continue (or one checkpoint for both).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Run folder.")
@click.option("--epochs", type=click.IntRange(1), default=10, show_default=True)
@click.option("--batch-size", type=click.IntRange(1), default=4, show_default=True)
@click.option("--lr", type=float, default=1.5e-3, show_default=True)
@click.option("--ema", "ema_alpha", type=float, default=0.999, show_default=True, help="Teacher EMA coefficient alpha.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default="auto", show_default=True)
@quiet_option
@reports_errors
def train(datasets, init, out, epochs, batch_size, lr, ema_alpha, seed, precision):
    """Train the student on composed scenes, keeping the teacher as its EMA (architecture from --init)."""
    from ss3dctl.detector.fit import TrainConfig, train as run

    config = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, precision=precision, ema_alpha=ema_alpha)
    summary = run(list(datasets), out, init, config)
    click.echo(f"trained student/teacher in {out}")
    print_summary(summary)


@main.command(context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--model", required=True, type=click.Path(path_type=Path), help="Checkpoint (.pt).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder (OUT/predictions).")
@click.option("--no-nms", is_flag=True, help="Keep near-duplicate boxes (for background mining).")
@click.option("--score-thresh", type=float, default=0.1, show_default=True)
@click.option("--augment-seed", type=int, default=None, help="Predict on A(P) with this seed; store both frames.")
@click.option("--round", "round_", type=int, default=0, show_default=True)
@click.option("--pass-id", default=None, help="Pass name stored with each row (default: plain/aug/nonms).")
@click.option("--max-dets", type=click.IntRange(1), default=None, help="Boxes kept per scene (default 100, 500 with --no-nms).")
@quiet_option
@reports_errors
def predict(dataset, model, out, no_nms, score_thresh, augment_seed, round_, pass_id, max_dets):
    """Run a checkpoint on a dataset's scenes and write the predictions table."""
    from ss3dctl.detector.infer import PredictConfig, predict as run

    if pass_id is None:
        pass_id = "nonms" if no_nms else ("aug" if augment_seed is not None else "plain")
    caps = {} if max_dets is None else ({"nonms_max_dets": max_dets} if no_nms else {"max_dets": max_dets})
    config = PredictConfig(score_thresh=score_thresh, nms=not no_nms, augment_seed=augment_seed, round=round_, pass_id=pass_id, **caps)
    summary = run(dataset, model, out, config)
    click.echo(f"wrote predictions to {out}/predictions")
    print_summary(summary)


@main.command("eval", context_settings=CONTEXT)
@click.option("--gt", required=True, type=click.Path(path_type=Path), help="Dataset (gt_boxes or boxes), or KITTI label dir.")
@click.option("--pred", required=True, type=click.Path(path_type=Path), help="Predictions folder, or KITTI result dir.")
@click.option("--format", "fmt", type=click.Choice(["ss3dctl", "kitti"]), default="ss3dctl", show_default=True)
@click.option("--split", type=click.Path(path_type=Path), help="KITTI: file of frame ids to evaluate.")
@click.option("--pass-id", default=None, help="Only predictions of this pass (default: all rows in the original frame).")
@click.option("--json", "json_out", type=click.Path(path_type=Path), help="Write the AP table as JSON here.")
@quiet_option
@reports_errors
def eval_cmd(gt, pred, fmt, split, pass_id, json_out):
    """KITTI-protocol AP (3D and BEV, R40 and R11, easy/moderate/hard) for Car, Pedestrian, Cyclist."""
    from ss3dctl.evaluation import evaluate_kitti_dirs, evaluate_dataset
    from ss3dctl.evaluate import format_table

    if fmt == "kitti":
        results = evaluate_kitti_dirs(gt, pred, split)
    else:
        results = evaluate_dataset(gt, pred, pass_id=pass_id)
    click.echo(format_table(results))
    if json_out:
        from ss3dctl.shards import atomic_write_json

        atomic_write_json(json_out, results)
        click.echo(f"wrote {json_out}")


# ------------------------------------------------------------------ the loop


@main.command("init-density", context_settings=CONTEXT)
@click.argument("predictions", type=click.Path(path_type=Path))
@click.option("--dataset", required=True, type=click.Path(path_type=Path), help="The sparse dataset the predictions are of.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="d0.json to write.")
@click.option("--min-score", type=float, default=0.3, show_default=True, help="Boxes counted in the mean.")
@click.option("--round", "round_", type=int, default=None, help="Require predictions of this round.")
@quiet_option
@reports_errors
def init_density_cmd(predictions, dataset, out, min_score, round_):
    """d0 per class: mean points in the pretrained detector's boxes (Eq. con:init, once after pretrain)."""
    from ss3dctl.steps.mine import init_density

    result = init_density(dataset, predictions, out, min_score=min_score, round_=round_)
    click.echo(f"wrote {out}")
    print_summary(result, ["d0", "boxes", "fallback_to_bank"])


@main.command(context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--bank", required=True, type=click.Path(path_type=Path), help="Folder holding the bank of round t-1.")
@click.option("--plain", required=True, type=click.Path(path_type=Path), help="Predictions on P (the teacher's).")
@click.option("--aug", required=True, type=click.Path(path_type=Path), help="Predictions on A(P) (predict --augment-seed).")
@click.option("--d0", "d0_path", required=True, type=click.Path(path_type=Path), help="d0.json from init-density.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder (OUT/bank, thresholds).")
@click.option("--round", "round_", required=True, type=click.IntRange(2), help="This round t (mining starts at 2).")
@click.option("--rounds", "total_rounds", required=True, type=click.IntRange(1), help="Total rounds T.")
@click.option("--no-dlf", is_flag=True, help="Switch off dynamic loss-based filtering.")
@click.option("--no-dcs", is_flag=True, help="Switch off dynamic consistency-guided suppression.")
@click.option("--no-dcf", is_flag=True, help="Switch off density-aware curriculum filtering.")
@click.option("--min-score", type=float, default=0.1, show_default=True, help="Candidates need at least this score.")
@click.option("--max-cls-loss", type=click.FloatRange(min=0, min_open=True), default=0.6931471805599453, show_default="0.693 = -ln 0.5",
              help="Cap on the adaptive lambda_u.")
@click.option("--max-reg-loss", type=click.FloatRange(0, 1, min_open=True), default=0.5, show_default=True,
              help="Cap on the adaptive lambda_v (1 - paired IoU).")
@click.option("--teacher", type=click.Path(path_type=Path), default=None,
              help="The round's teacher checkpoint: refuse predictions another model made.")
@quiet_option
@reports_errors
def mine(dataset, bank, plain, aug, d0_path, out, round_, total_rounds, no_dlf, no_dcs, no_dcf, min_score, max_cls_loss, max_reg_loss, teacher):
    """Mine confident missing-annotated instances into the bank (Algorithm 2)."""
    from ss3dctl.predictions import teacher_model_id
    from ss3dctl.steps.mine import MineConfig, mine as run

    config = MineConfig(round=round_, total_rounds=total_rounds, use_dlf=not no_dlf, use_dcs=not no_dcs, use_dcf=not no_dcf, min_score=min_score,
                        max_cls_loss=max_cls_loss, max_reg_loss=max_reg_loss, teacher_id=teacher_model_id(teacher))
    summary = run(dataset, bank, plain, aug, d0_path, out, config)
    click.echo(f"round {round_}: mined {summary['selected_total']} of {summary['candidates']} candidates; bank {summary['bank_before']} -> {summary['bank_after']}")
    print_summary(summary, ["selected", "dropped"])


@main.command("break-background", context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--pred", required=True, type=click.Path(path_type=Path), help="No-NMS predictions (predict --no-nms --score-thresh 0.01).")
@click.option("--bank", required=True, type=click.Path(path_type=Path), help="Folder holding the bank of this round.")
@click.option("--out", required=True, type=click.Path(path_type=Path))
@click.option("--round", "round_", required=True, type=click.IntRange(1))
@click.option("--margin", type=float, default=0.0, show_default=True, help="Metres added around predicted boxes.")
@click.option("--score-thresh", type=float, default=0.01, show_default=True, help="tau_low.")
@click.option("--keep-points", is_flag=True, help="Delete nothing (ablation: no reliable background mining).")
@click.option("--teacher", type=click.Path(path_type=Path), default=None,
              help="The round's teacher checkpoint: refuse predictions another model made.")
@quiet_option
@reports_errors
def break_background_cmd(dataset, pred, bank, out, round_, margin, score_thresh, keep_points, teacher):
    """Delete points in every low-threshold prediction, put the bank's instances back (Algorithm 3)."""
    from ss3dctl.predictions import teacher_model_id
    from ss3dctl.steps.background import BackgroundConfig, break_background

    config = BackgroundConfig(score_thresh=score_thresh, margin=margin, round=round_, delete_predicted=not keep_points,
                              teacher_id=teacher_model_id(teacher))
    summary = break_background(dataset, pred, bank, out, config)
    click.echo(f"broke {summary['scenes']} scenes into {out}: deleted {summary['points_deleted']} points, restored {summary['points_restored']}")
    print_summary(summary, ["predicted_boxes", "bank_instances", "deleted_share", "shards_skipped"])


@main.command(context_settings=CONTEXT)
@click.argument("broken", type=click.Path(path_type=Path))
@click.option("--bank", required=True, type=click.Path(path_type=Path), help="Folder holding the bank of this round.")
@click.option("--out", required=True, type=click.Path(path_type=Path))
@click.option("--round", "round_", required=True, type=click.IntRange(1))
@click.option("--variants", type=click.IntRange(1), default=2, show_default=True, help="Composed scenes per broken scene.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--min-points", type=click.IntRange(0), default=5, show_default=True, help="Sampled instances need this many points.")
@click.option("--cars", type=click.IntRange(0), default=15, show_default=True, help="Cars wanted per scene.")
@click.option("--pedestrians", type=click.IntRange(0), default=10, show_default=True)
@click.option("--cyclists", type=click.IntRange(0), default=10, show_default=True)
@quiet_option
@reports_errors
def compose(broken, bank, out, round_, variants, seed, min_points, cars, pedestrians, cyclists):
    """GT-sample bank instances into broken scenes: confident fully-annotated scenes."""
    from ss3dctl.gt_sampling import SamplingConfig
    from ss3dctl.steps.compose import ComposeConfig, compose as run

    sampling = SamplingConfig(targets=(("Car", cars), ("Pedestrian", pedestrians), ("Cyclist", cyclists)), min_points=min_points)
    summary = run(broken, bank, out, ComposeConfig(variants=variants, seed=seed, sampling=sampling, round=round_))
    click.echo(f"composed {summary['scenes_out']} scenes from {summary['scenes_in']} into {out}")
    print_summary(summary, ["bank_instances", "pasted", "shards_skipped"])


@main.group(context_settings=CONTEXT)
def export() -> None:
    """Write a curated dataset in another tool's format."""


@export.command("kitti", context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="KITTI object root to write.")
@click.option("--table", default="boxes", show_default=True, help="Box table to write as labels.")
@click.option("--augment-seed", type=int, default=None, help="Write A(P) (no labels) for an external augmented pass.")
@click.option("--allow-x-flip", is_flag=True, help="Let A flip x (only for a 360-degree external detector).")
@quiet_option
@reports_errors
def export_kitti_cmd(dataset, out, table, augment_seed, allow_x_flip):
    """Export scenes and boxes as training/{velodyne,label_2,calib,image_2} + ImageSets (OpenPCDet)."""
    from ss3dctl.interop import export_kitti

    summary = export_kitti(dataset, out, table=table, augment_seed=augment_seed, forward_only=not allow_x_flip)
    click.echo(f"exported {summary['scenes']} scenes to {out}")
    print_summary(summary, ["boxes", "ids"])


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
@quiet_option
@reports_errors
def import_predictions_kitti(result_dir, dataset, out, round_, model_id, augment_seed, id_map, allow_x_flip):
    """Import KITTI-format result files (OpenPCDet output: 15 label columns + score)."""
    from ss3dctl.interop import import_kitti_predictions

    summary = import_kitti_predictions(result_dir, dataset, out, round_=round_, model_id=model_id, augment_seed=augment_seed, id_map=id_map,
                                       forward_only=not allow_x_flip)
    click.echo(f"imported {summary['files']} result files into {out}/predictions")
    print_summary(summary, ["boxes", "dropped_other_classes"])


@main.command(context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("--dataset", type=click.Path(path_type=Path), help="Sparse dataset with gt_boxes (default: RUN/run.json).")
@quiet_option
@reports_errors
def report(run_dir, dataset):
    """Round table of a run (val AP, bank precision/recall, removal) and its PNGs in RUN/report."""
    from ss3dctl.report import format_rounds, write_report

    result = write_report(run_dir, dataset)
    click.echo(format_rounds(result))
    click.echo(f"wrote {run_dir}/report/report.json and {len(result['pictures'])} pictures")


@main.command("check-run", context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(path_type=Path))
@reports_errors
def check_run_cmd(run_dir):
    """Verify a run: every file's schema, every manifest, and that the bank only grows."""
    from ss3dctl.checks import check_run

    result = check_run(run_dir)
    click.echo(f"run {run_dir} is sound: {result['parquet_files']} Parquet files, {result['manifests']} manifests, "
               f"bank sizes by round {result['bank_sizes']}")


def _entry() -> None:  # pragma: no cover - console script shim
    main()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
