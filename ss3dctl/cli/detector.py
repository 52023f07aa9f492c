"""Commands of the detector: pretrain, train, predict, eval, review."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import click

from ss3dctl.cli.base import CONTEXT, ConfigDefault, engine_options, finished, main, print_summary, quiet_option, reports_errors


# ------------------------------------------------------------------ detector

_PRETRAIN = "ss3dctl.detector.fit:TrainConfig"  # pretrain's defaults
_TRAIN = "ss3dctl.steps.train:ROUND_TRAINING"  # a round's training defaults
_ROUND_INPUT = "ss3dctl.steps.train:ROUND_INPUT"  # what a round trains on
# PillarConfig.kernels (detector/conv_ops.py's KERNELS, named here so --help imports no torch).
_KERNELS = click.option("--kernel", "kernels", multiple=True, type=click.Choice(["gemm-wgrad", "sparse-first-conv"]),
                        help="An alternative CPU kernel of the pillar detector (repeatable): gemm-wgrad (weight gradients as "
                             "GEMMs), sparse-first-conv (the first convolution from the occupied pillars). Same arithmetic up to rounding.")


@main.command(context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Run folder (student.pt, teacher.pt, logs).")
@click.option("--epochs", type=click.IntRange(1), default=ConfigDefault(_PRETRAIN, "epochs"), show_default=True)
@click.option("--detector-size", type=click.Choice(["micro", "tiny", "small"]), default=ConfigDefault(_PRETRAIN, "size"), show_default=True)
@click.option("--batch-size", type=click.IntRange(1), default=ConfigDefault(_PRETRAIN, "batch_size"), show_default=True)
@click.option("--lr", type=float, default=ConfigDefault(_PRETRAIN, "lr"), show_default=True)
@click.option("--seed", type=int, default=ConfigDefault(_PRETRAIN, "seed"), show_default=True)
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default=ConfigDefault(_PRETRAIN, "precision"), show_default=True)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=ConfigDefault(_PRETRAIN, "device"), show_default=True,
              help="auto: CUDA when torch sees one.")
@_KERNELS
@quiet_option
@reports_errors
def pretrain(dataset, out, epochs, detector_size, batch_size, lr, seed, precision, device, kernels):
    """Train the detector from scratch on a (sparse) dataset (Algorithm 1, line 2)."""
    from ss3dctl.steps.pretrain import TrainConfig, pretrain as run

    config = TrainConfig(epochs=epochs, size=detector_size, batch_size=batch_size, lr=lr, seed=seed, precision=precision, device=device,
                         detector_options={"kernels": kernels} if kernels else ())
    summary = run(dataset, out, config)
    click.echo(f"pretrained detector in {out}")
    print_summary(summary)


@main.command(context_settings=CONTEXT)
@click.argument("datasets", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--init", required=True, type=click.Path(path_type=Path),
              help="Run folder with student.pt and teacher.pt to continue (or one checkpoint for both).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Run folder.")
@click.option("--epochs", type=click.IntRange(1), default=ConfigDefault(_TRAIN, "epochs"), show_default=True)
@click.option("--batch-size", type=click.IntRange(1), default=ConfigDefault(_TRAIN, "batch_size"), show_default=True)
@click.option("--lr", type=float, default=ConfigDefault(_TRAIN, "lr"), show_default=True)
@click.option("--ema", "ema_alpha", type=float, default=ConfigDefault(_TRAIN, "ema_alpha"), show_default=True,
              help="Teacher EMA coefficient alpha.")
@click.option("--seed", type=int, default=ConfigDefault(_TRAIN, "seed"), show_default=True)
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default=ConfigDefault(_TRAIN, "precision"), show_default=True)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=ConfigDefault(_TRAIN, "device"), show_default=True,
              help="auto: CUDA when torch sees one.")
@click.option("--source", type=click.Choice(["composed", "broken+bank", "both"]), default=ConfigDefault(_ROUND_INPUT, "source"),
              show_default=True, help="composed: DATASETS are compose's variants; broken+bank: break-background's scenes, "
              "GT-sampled from --bank at every step; both: the two, all GT-sampled.")
@click.option("--bank", type=click.Path(path_type=Path), default=None, help="Folder holding the round's bank (--source broken+bank or both).")
@click.option("--min-points", type=click.IntRange(0), default=ConfigDefault(_TRAIN, "gt_min_points"), show_default=True,
              help="GT-sampled instances need this many points.")
@click.option("--cars", type=click.IntRange(0), default=ConfigDefault(_TRAIN, "gt_sampling", "Car"), show_default=True,
              help="Cars wanted per scene after GT-sampling.")
@click.option("--pedestrians", type=click.IntRange(0), default=ConfigDefault(_TRAIN, "gt_sampling", "Pedestrian"), show_default=True)
@click.option("--cyclists", type=click.IntRange(0), default=ConfigDefault(_TRAIN, "gt_sampling", "Cyclist"), show_default=True)
@_KERNELS
@quiet_option
@reports_errors
def train(datasets, init, out, epochs, batch_size, lr, ema_alpha, seed, precision, device, source, bank, min_points, cars, pedestrians, cyclists,
          kernels):
    """Train the student on a round's scenes, keeping the teacher as its EMA (architecture from --init)."""
    from ss3dctl.steps.train import ROUND_TRAINING, train as run

    config = dataclasses.replace(ROUND_TRAINING, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, precision=precision,
                                 ema_alpha=ema_alpha, device=device, gt_min_points=min_points,
                                 gt_sampling={"Car": cars, "Pedestrian": pedestrians, "Cyclist": cyclists},
                                 detector_options={"kernels": kernels} if kernels else ())
    summary = run(list(datasets), out, init, config, bank=bank, source=source)
    click.echo(f"trained student/teacher in {out}")
    print_summary(summary)


@main.command(context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--model", required=True, type=click.Path(path_type=Path), help="Checkpoint (.pt).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder (OUT/predictions).")
@click.option("--no-nms", is_flag=True, help="Keep near-duplicate boxes (for background mining).")
@click.option("--score-thresh", type=float, default=ConfigDefault("ss3dctl.detector.infer:PredictConfig", "score_thresh"), show_default=True)
@click.option("--augment-seed", type=int, default=None, help="Predict on A(P) with this seed; store both frames.")
@click.option("--round", "round_", type=int, default=0, show_default=True)
@click.option("--pass-id", default=None, help="Pass name stored with each row (default: plain/aug/nonms).")
@click.option("--max-dets", type=click.IntRange(1), default=None, help="Boxes kept per scene (default 100; with --no-nms no cap).")
@click.option("--no-nms-out", type=click.Path(path_type=Path), default=None,
              help="Also write the no-NMS predictions of the same forward pass here (for break-background).")
@click.option("--no-nms-score-thresh", type=float, default=ConfigDefault("ss3dctl.steps.break_background:TAU_LOW"),
              show_default=True, help="Score threshold of --no-nms-out (tau_low).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True, help="auto: CUDA when torch sees one.")
@quiet_option
@reports_errors
@engine_options
def predict(dataset, model, out, no_nms, score_thresh, augment_seed, round_, pass_id, max_dets, no_nms_out, no_nms_score_thresh, device,
            executor, force):
    """Run a checkpoint on a dataset's scenes and write the predictions table."""
    from ss3dctl.steps.predict import PredictConfig, predict as run

    if pass_id is None:
        pass_id = "nonms" if no_nms else ("aug" if augment_seed is not None else "plain")
    caps = {} if max_dets is None else ({"nonms_max_dets": max_dets} if no_nms else {"max_dets": max_dets})
    config = PredictConfig(score_thresh=score_thresh, nms=not no_nms, augment_seed=augment_seed, round=round_, pass_id=pass_id, **caps)
    summary = run(dataset, model, out, config, nonms_out=no_nms_out, nonms_score_thresh=no_nms_score_thresh, executor=executor,
                  force=force, device=device)
    if not finished(summary):
        return
    click.echo(f"wrote predictions to {out}/predictions" + (f" and {no_nms_out}/predictions (no NMS)" if no_nms_out else ""))
    print_summary(summary)


@main.command("eval", context_settings=CONTEXT)
@click.option("--gt", required=True, type=click.Path(path_type=Path), help="Dataset (gt_boxes or boxes), or KITTI label dir.")
@click.option("--pred", required=True, type=click.Path(path_type=Path), help="Predictions folder, or KITTI result dir.")
@click.option("--format", "fmt", type=click.Choice(["ss3dctl", "kitti"]), default="ss3dctl", show_default=True)
@click.option("--split", type=click.Path(path_type=Path), help="KITTI: file of frame ids to evaluate.")
@click.option("--pass-id", default=None, help="Only predictions of this pass (default: all rows in the original frame).")
@click.option("--json", "json_out", type=click.Path(path_type=Path), help="Write the AP table as JSON here.")
@click.option("--force", is_flag=True, help="Replace an existing --json file.")
@quiet_option
@reports_errors
def eval_cmd(gt, pred, fmt, split, pass_id, json_out, force):
    """KITTI-protocol AP (3D and BEV, R40 and R11, easy/moderate/hard) for Car, Pedestrian, Cyclist."""
    import contextlib

    from ss3dctl.eval.entry import evaluate_kitti_dirs, evaluate_dataset
    from ss3dctl.eval.ap import format_table
    from ss3dctl.engine.outputs import file_output

    with file_output(json_out, force) if json_out else contextlib.nullcontext():
        results = evaluate_kitti_dirs(gt, pred, split) if fmt == "kitti" else evaluate_dataset(gt, pred, pass_id=pass_id)
        click.echo(format_table(results))
        if json_out:
            from ss3dctl.engine.shards import atomic_write_json

            atomic_write_json(json_out, results)
            click.echo(f"wrote {json_out}")


@main.command(context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--model", required=True, type=click.Path(path_type=Path), help="Checkpoint (.pt) of the detector to review with.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder (review table, index.html, items/).")
@click.option("--bank", type=click.Path(path_type=Path), default=None, help="Review this bank's instances (on DATASET's scenes) instead of the labels.")
@click.option("--top", type=click.IntRange(1), default=None, help="Items on the page (default 200; the table holds all).")
@click.option("--min-missing-score", type=click.FloatRange(0, 1), default=None, help="Detections listed as missing labels need this score (default 0.3).")
@click.option("--ranking", type=click.Choice(["evidence", "score"]), default=ConfigDefault("ss3dctl.steps.review:ReviewConfig", "ranking"),
              show_default=True, help="evidence: the detector's disagreement weighed by the points in the box and a second, augmented pass; "
              "score: the disagreement alone (no second pass).")
@click.option("--min-score", type=click.FloatRange(0, 1), default=None, help="List only items ranked at least this share of their reason's ceiling (default 0.6 under evidence, 0 under score).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True, help="auto: CUDA when torch sees one.")
@quiet_option
@reports_errors
@engine_options
def review(dataset, model, out, bank, top, min_missing_score, ranking, min_score, device, executor, force):
    """Rank suspected label errors (missing labels, labels the detector does not support) into a table and an offline page."""
    from ss3dctl.steps.review import ReviewConfig, review as run

    given = {k: v for k, v in {"top": top, "min_missing_score": min_missing_score, "min_score": min_score}.items() if v is not None}
    given["ranking"] = ranking
    summary = run(dataset, model, out, ReviewConfig(**given), bank=bank, device=device, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"review: {summary['items']} items, top {summary['shown']} on {summary['page']}")
    print_summary(summary, ["by_reason", "not_listed", "labels_reviewed", "labels_not_reviewed", "detections", "shards_reused"])
