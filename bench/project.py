"""Project a whole SS3D++ run's time from measured per-scene costs (one CPU host, and one GPU).

    python bench/project.py --bench-json runs/bench-round/bench.json [--scenes 3712 --val-scenes 3769 --rounds 10]
    python bench/project.py --train-flops 36.75e9 --forward-flops 12.26e9 --train-scenes-per-s 2.8 --data-s 0.012 \\
        --step-s predict=0.16 predict-aug=0.16 mine=0.026 break-background=0.023 compose=0.042 --val-predict-s 0.16

The measured inputs (from a ``bench/bench_round.py`` bench.json, whose cost section
``bench/train_cost.py`` wrote, or given one by one):

- training: FLOPs per scene (forward + backward), scene-steps per second on the measuring host,
  the data pipeline's seconds per scene (the prefetch thread's busy time, CPU);
- curation: seconds per scene of each step of a full round (round 2; a step named ``predict...``
  runs the network once a scene), and the prediction on the validation scenes that scores the round.

The run (defaults: a KITTI-sized one, 3,712 training and 3,769 validation scenes, T = 10, the loop's
schedule): ``pretrain_epochs * N`` scene-steps of pretraining, then per round
``train_epochs * variants * N`` scene-steps of training (compose's variants; ``--variants 1`` for
TRAIN_SOURCE=broken+bank) plus every curation step on the N scenes and eval's prediction on the
validation scenes. Every round is costed like the measured round 2 (round 1 does not mine: a slight
over-estimate).

On the measuring host: time = work / the measured rates (nothing assumed). On a GPU host, per
scene-step of training: ``max(FLOPs / gpu_flops + step_overhead / batch, data_s / data_workers)``
-- the GPU's arithmetic at an assumed achieved rate with a fixed per-step cost (kernel launches,
optimizer, host-device copies), or the CPU data pipeline (its measured CPU seconds per scene over
``--gpu-data-workers``: one, the loop's prefetch thread, unless TrainConfig.num_workers is raised),
whichever is slower; prediction: the forward FLOPs on the GPU plus its CPU part (decoding, NMS: the measured
predict time less the forward at the CPU's achieved rate) over the host's cores; the other curation
steps are CPU work spread over the host's cores (the engine's workers scale about linearly,
bench-scale). The GPU assumptions are arguments and are printed with the result.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["RunShape", "Measured", "GpuHost", "project", "measured_from_bench", "format_projection"]


@dataclass(frozen=True)
class RunShape:
    scenes: int = 3712  # KITTI's train split
    val_scenes: int = 3769  # KITTI's val split (eval predicts on it every round)
    rounds: int = 10
    pretrain_epochs: int = 20
    train_epochs: int = 6
    variants: int = 2
    batch: int = 4


@dataclass(frozen=True)
class Measured:
    train_flops: float  # per training scene, forward + backward
    train_scenes_per_s: float  # scene-steps per second on the measuring host
    data_s: float  # CPU seconds of the data pipeline per scene
    step_s: dict = field(default_factory=dict)  # curation step -> seconds per training scene; "predict*" run the network once
    val_predict_s: float = 0.0  # seconds per validation scene of eval's prediction
    forward_flops: float = 0.0  # per scene (predict's network)
    host_cores: int = 2


@dataclass(frozen=True)
class GpuHost:
    # One H100: 989 TFLOP/s dense bf16 (the loop's precision=auto on CUDA); a network of 64-128
    # channel convolutions at batch 4 reaches a small share of that, 10% assumed.
    flops: float = 100e12
    step_overhead_s: float = 0.004  # per optimizer step: a few hundred kernel launches, optimizer, copies
    cores: int = 16  # for the curation steps (the engine's --workers)
    data_workers: int = 1  # processes making training batches: the loop's one prefetch thread (TrainConfig.num_workers spreads it)


def project(m: Measured, shape: RunShape = RunShape(), gpu: GpuHost = GpuHost()) -> dict:
    """Seconds of each part of the run on the measuring host and on ``gpu``."""
    pre_steps = shape.pretrain_epochs * shape.scenes
    round_steps = shape.train_epochs * shape.variants * shape.scenes
    cpu_train = 1.0 / m.train_scenes_per_s
    cpu_rate = m.train_flops * m.train_scenes_per_s  # achieved FLOP/s while training
    gpu_compute = m.train_flops / gpu.flops + gpu.step_overhead_s / shape.batch
    gpu_data = m.data_s / gpu.data_workers  # CPU seconds of batch making per scene, over the data workers
    gpu_train = max(gpu_compute, gpu_data)
    spread = m.host_cores / gpu.cores
    gpu_step = {}
    for name, sec in m.step_s.items():
        if name.startswith("predict") and m.forward_flops and cpu_rate:
            cpu_part = max(0.0, sec - m.forward_flops / cpu_rate)
            gpu_step[name] = m.forward_flops / gpu.flops + cpu_part * spread
        else:
            gpu_step[name] = sec * spread
    val_cpu_part = max(0.0, m.val_predict_s - (m.forward_flops / cpu_rate if m.forward_flops and cpu_rate else 0.0))
    gpu_val = (m.forward_flops / gpu.flops if m.forward_flops else 0.0) + val_cpu_part * spread

    def parts(train_s, steps, val_s):
        curation = sum(steps.values()) * shape.scenes + val_s * shape.val_scenes
        out = {"pretrain": pre_steps * train_s, "train per round": round_steps * train_s, "curation per round": curation}
        out["round"] = out["train per round"] + out["curation per round"]
        out["total"] = out["pretrain"] + shape.rounds * out["round"]
        return out

    return {"shape": shape.__dict__, "cpu": parts(cpu_train, m.step_s, m.val_predict_s),
            "gpu": parts(gpu_train, gpu_step, gpu_val),
            "gpu_train_bound": "data pipeline (CPU)" if gpu_data > gpu_compute else "GPU arithmetic",
            "gpu_train_s_per_scene": {"compute": gpu_compute, "data": gpu_data},
            "cpu_achieved_flops_per_s": cpu_rate, "gpu_host": dict(gpu.__dict__),
            "scene_steps": {"pretrain": pre_steps, "per round": round_steps, "all": pre_steps + shape.rounds * round_steps}}


def measured_from_bench(path: Path) -> tuple[Measured, dict]:
    """The per-scene costs of a bench_round.py bench.json (one run; the first source of several)."""
    data = json.loads(Path(path).read_text())
    if "by_source" in data:
        data = {"settings": data["settings"], **next(iter(data["by_source"].values()))}
    settings = data["settings"]
    n, n_val = int(settings["TRAIN_SCENES"]), int(settings["VAL_SCENES"])
    cost = data.get("cost") or {}
    if not cost:
        raise SystemExit(f"{path}: no cost section (rerun bench/bench_round.py without --no-cost)")
    steps, val = {}, 0.0
    for row in data["round2_steps"]:
        name, sec = row["step"], row.get("seconds")
        if sec is None or name in ("train", "eval"):
            continue
        if name == "predict val":
            val += sec / n_val
        else:
            steps[name] = steps.get(name, 0.0) + sec / n
    train = data["train"]
    scenes_seen = (train.get("scenes") or 0) * (train.get("epochs") or 0)
    data_s = (cost.get("data_cpu_seconds") or 0.0) / scenes_seen if scenes_seen else 0.0
    m = Measured(train_flops=cost["flops"]["total_per_scene"], train_scenes_per_s=cost["scenes_per_s"], data_s=data_s,
                 step_s=steps, val_predict_s=val, forward_flops=cost["flops"]["forward_per_scene"], host_cores=cost.get("threads", 2))
    return m, {"source": str(path), "batch": cost["flops"].get("batch_size", 4)}


def _hours(s: float) -> str:
    return f"{s / 3600:7.1f} h"


def format_projection(p: dict, m: Measured) -> list[str]:
    g = p["gpu_host"]
    lines = [f"run: {p['shape']['scenes']} scenes (val {p['shape']['val_scenes']}), T = {p['shape']['rounds']}, "
             f"{p['scene_steps']['all']:,} training scene-steps ({p['scene_steps']['pretrain']:,} pretraining, "
             f"{p['scene_steps']['per round']:,} a round)",
             f"measured: {m.train_flops / 1e9:.2f} GFLOP a training scene, {m.train_scenes_per_s:.3f} scenes/s "
             f"({p['cpu_achieved_flops_per_s'] / 1e9:.1f} GFLOP/s achieved), data {m.data_s:.3f} s/scene, curation "
             + ", ".join(f"{k} {v:.3f}" for k, v in m.step_s.items()) + f" s/scene, val predict {m.val_predict_s:.3f} s/scene",
             f"GPU assumed: {g['flops'] / 1e12:.0f} TFLOP/s achieved, {1e3 * g['step_overhead_s']:.1f} ms a step, "
             f"{g['cores']} host cores, {g['data_workers']} data worker(s); training bound by the {p['gpu_train_bound']} "
             f"({1e3 * p['gpu_train_s_per_scene']['compute']:.2f} ms compute vs {1e3 * p['gpu_train_s_per_scene']['data']:.2f} ms data a scene)",
             "", f"{'part':22s} {str(m.host_cores) + ' CPU cores':>12s} {'one GPU':>12s}"]
    for key in ("pretrain", "train per round", "curation per round", "round", "total"):
        lines.append(f"{key:22s} {_hours(p['cpu'][key]):>12s} {_hours(p['gpu'][key]):>12s}")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench-json", type=Path, help="bench/bench_round.py's bench.json (with its cost section)")
    parser.add_argument("--train-flops", type=float, help="training FLOPs per scene (forward + backward)")
    parser.add_argument("--forward-flops", type=float, default=0.0, help="forward FLOPs per scene (prediction)")
    parser.add_argument("--train-scenes-per-s", type=float, help="measured training scene-steps per second")
    parser.add_argument("--data-s", type=float, default=0.0, help="CPU seconds of the data pipeline per training scene")
    parser.add_argument("--step-s", nargs="*", default=[], metavar="STEP=S", help="curation seconds per scene, e.g. predict=0.2 mine=0.03")
    parser.add_argument("--val-predict-s", type=float, default=0.0, help="eval's predict seconds per validation scene")
    parser.add_argument("--host-cores", type=int, default=2, help="cores of the measuring host")
    for name, default in RunShape.__dataclass_fields__.items():
        parser.add_argument("--" + name.replace("_", "-"), type=int, default=default.default)
    parser.add_argument("--gpu-flops", type=float, default=GpuHost.flops, help="the GPU's achieved FLOP/s (assumed)")
    parser.add_argument("--gpu-step-overhead", type=float, default=GpuHost.step_overhead_s, help="seconds per optimizer step on the GPU")
    parser.add_argument("--gpu-host-cores", type=int, default=GpuHost.cores, help="cores the curation steps spread over")
    parser.add_argument("--gpu-data-workers", type=int, default=GpuHost.data_workers, help="processes making training batches")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    if args.bench_json:
        m, _ = measured_from_bench(args.bench_json)
    else:
        if args.train_flops is None or args.train_scenes_per_s is None:
            parser.error("give --bench-json, or --train-flops and --train-scenes-per-s")
        steps = {}
        for item in args.step_s:
            key, _, value = item.partition("=")
            steps[key] = float(value)
        m = Measured(args.train_flops, args.train_scenes_per_s, args.data_s, steps, args.val_predict_s, args.forward_flops,
                     host_cores=args.host_cores)
    shape = RunShape(**{k: getattr(args, k) for k in RunShape.__dataclass_fields__})
    p = project(m, shape, GpuHost(args.gpu_flops, args.gpu_step_overhead, args.gpu_host_cores, args.gpu_data_workers))
    print("\n".join(format_projection(p, m)))
    if args.json:
        args.json.write_text(json.dumps(p, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
