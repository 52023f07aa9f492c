"""Commands of an external detector inside the loop: external train, external predict."""

from __future__ import annotations

from pathlib import Path

import click

from ss3dctl.cli.base import CONTEXT, ConfigDefault, engine_options, main, print_summary, quiet_option, reports_errors

_EXTERNAL = "ss3dctl.detector.external:ExternalConfig"
_KITTI_HELP = "Folder of the KITTI exports the command reads (one root per dataset, reused while it is unchanged)."


def _config(allow_x_flip: bool, fov: str | None = None):
    from ss3dctl.detector.external import ExternalConfig

    return ExternalConfig(forward_only=not allow_x_flip, **({} if fov is None else {"fov": fov}))


def _shared(fn):
    options = [
        click.option("--kitti", "kitti_dir", required=True, type=click.Path(path_type=Path), help=_KITTI_HELP),
        click.option("--round", "round_", type=int, default=0, show_default=True, help="The loop's round (0: pretraining); SS3DCTL_ROUND."),
        click.option("--allow-x-flip", is_flag=True, help="Let the augmented pass's A flip x (a 360-degree detector)."),
    ]
    for option in reversed(options):
        fn = option(fn)
    return fn


@main.group(context_settings=CONTEXT)
def external() -> None:
    """Run another detector inside the loop through KITTI files (TRAIN_CMD, PREDICT_CMD; README "Your own detector")."""


@external.command("train", context_settings=CONTEXT)
@click.argument("dataset", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Model folder (checkpoint/, external.json, train.log).")
@click.option("--init", type=click.Path(path_type=Path), default=None, help="The previous round's model folder; without it, pretraining.")
@click.option("--train-cmd", envvar="SS3DCTL_TRAIN_CMD", show_envvar=True, required=True,
              help="Run as: TRAIN_CMD ROOT INIT OUT (INIT empty in pretraining).")
@click.option("--fov", type=click.Choice(["camera", "all"]), default=ConfigDefault(_EXTERNAL, "fov"), show_default=True,
              help="Labels: every box, or only those in the camera image (a detector that crops points to it).")
@_shared
@quiet_option
@reports_errors
@engine_options
def train(dataset, out, init, train_cmd, kitti_dir, round_, fov, allow_x_flip, executor, force):
    """Export DATASET as a KITTI root, run TRAIN_CMD on it and record its checkpoint in --out."""
    from ss3dctl.detector.external import external_train

    summary = external_train(list(dataset), out, train_cmd, kitti_dir, init=init, round_=round_, config=_config(allow_x_flip, fov),
                             executor=executor)
    click.echo(f"external detector {'already trained' if summary['skipped'] else 'trained'} in {out}")
    print_summary(summary, ["round", "kitti_root", "checkpoint_files", "train_seconds", "model_id"])


@external.command("predict", context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--model", required=True, type=click.Path(path_type=Path), help="A model folder of external train (or its external.json).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder (OUT/predictions).")
@click.option("--predict-cmd", envvar="SS3DCTL_PREDICT_CMD", show_envvar=True, required=True, help="Run as: PREDICT_CMD CHECKPOINT ROOT OUT.")
@click.option("--no-nms", is_flag=True, help="The no-NMS pass (SS3DCTL_NMS=0).")
@click.option("--score-thresh", type=float, default=ConfigDefault("ss3dctl.detector.infer:PredictConfig", "score_thresh"), show_default=True)
@click.option("--augment-seed", type=int, default=None, help="Predict on A(P) with this seed; store both frames.")
@click.option("--pass-id", default=None, help="Pass name (default: plain/aug/nonms).")
@click.option("--no-nms-out", type=click.Path(path_type=Path), default=None, help="Also the no-NMS pass into this folder.")
@click.option("--no-nms-score-thresh", type=float, default=ConfigDefault("ss3dctl.steps.break_background:TAU_LOW"), show_default=True,
              help="Score threshold of --no-nms-out (tau_low).")
@_shared
@quiet_option
@reports_errors
@engine_options
def predict(dataset, model, out, predict_cmd, no_nms, score_thresh, augment_seed, pass_id, no_nms_out, no_nms_score_thresh, kitti_dir,
            round_, allow_x_flip, executor, force):
    """Export DATASET's scenes as a KITTI root, run PREDICT_CMD on it and import its results into --out."""
    from ss3dctl.detector.external import external_predict

    summary = external_predict(dataset, model, out, predict_cmd, kitti_dir, round_=round_, score_thresh=score_thresh, nms=not no_nms,
                               augment_seed=augment_seed, nonms_out=no_nms_out, nonms_score_thresh=no_nms_score_thresh, pass_id=pass_id,
                               config=_config(allow_x_flip), executor=executor, force=force)
    for p in summary["passes"]:
        click.echo(f"wrote predictions to {p['out']}/predictions ({p['pass']}, results in {p['results']}"
                   f"{', reused' if p['results_reused'] else ''})")
        print_summary(p, ["boxes", "below_min_score", "command_seconds"])
