"""What one training step of the detector costs against what the machine can do.

    python bench/train_cost.py --data DATASET [--size small | --model RUN/student.pt] [--batch 4] [--threads N]
    python bench/train_cost.py --data DATASET --json runs/cost.json --breakdown

On a real batch of ``--data`` (the training loop's own sampling, augmentation and collation):

- FLOPs per training scene, forward and backward (``torch.utils.flop_counter.FlopCounterMode``; it
  counts the matrix products and convolutions, which is where the arithmetic is: BatchNorm, ReLU and
  the pillar scatter add a handful of operations per element and are counted as bytes instead);
- the share of BEV cells that hold a point;
- the machine's fp32 peak as torch reaches it: the best of N large square fp32 GEMMs, and its
  memory bandwidth: the best of N copies of a tensor far larger than the caches, both in this process
  with the thread count training uses;
- with ``--breakdown``: one step (forward, backward, gradient clipping, optimizer, EMA) with every aten
  operation timed, its FLOPs counted and its bytes estimated (every tensor it reads and writes, once:
  the least traffic the operation can have), grouped by layer type. Bytes / seconds is the bandwidth
  an operation achieved; one near the measured bandwidth is memory-bound, one near the GEMM peak
  compute-bound.

:func:`achieved` combines the FLOPs per scene with a training run's measured scenes per second (its
train_summary.json) into achieved FLOP/s and the share of the peak; ``bench/bench_round.py`` prints
it for round 2's training.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten
from torch.utils.flop_counter import FlopCounterMode, flop_registry

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

__all__ = ["gemm_peak", "memory_bandwidth", "real_batch", "step_flops", "occupancy", "breakdown", "achieved", "cost_report"]


# wall; cpu: this thread's CPU time (one torch thread: every kernel runs in it, time spent
# descheduled on a busy machine is not counted); process: all threads' CPU time (with
# OMP_WAIT_POLICY=PASSIVE, so waiting threads sleep instead of spinning: the work of a multi-threaded step).
_CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time, "process": time.process_time}


def gemm_peak(n: int = 4096, repeats: int = 5, threads: int | None = None, clock: str = "wall") -> dict:
    """Best FLOP/s of ``repeats`` fp32 ``n x n`` GEMMs (2 n^3 FLOPs each) with ``threads`` torch
    threads; ``clock="cpu"``: this thread's CPU time (one thread)."""
    tick = _CLOCKS[clock]
    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        a, b = torch.randn(n, n), torch.randn(n, n)
        out = torch.empty(n, n)
        torch.mm(a, b, out=out)  # warm-up: the library picks its kernels and threads
        best = float("inf")
        for _ in range(repeats):
            t0 = tick()
            torch.mm(a, b, out=out)
            best = min(best, tick() - t0)
        return {"n": n, "repeats": repeats, "threads": torch.get_num_threads(), "clock": clock, "seconds": best,
                "flops_per_s": 2.0 * n**3 / best}
    finally:
        torch.set_num_threads(old)


def memory_bandwidth(mib: int = 512, repeats: int = 5, threads: int | None = None) -> dict:
    """Best bytes/s of ``repeats`` copies of a ``mib`` MiB fp32 tensor (read + write counted)."""
    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        src = torch.ones(mib * (1 << 20) // 4)
        dst = torch.empty_like(src)
        dst.copy_(src)
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            dst.copy_(src)
            best = min(best, time.perf_counter() - t0)
        return {"mib": mib, "threads": torch.get_num_threads(), "seconds": best, "bytes_per_s": 2.0 * src.nbytes / best}
    finally:
        torch.set_num_threads(old)


def real_batch(data, detector, config, index: int = 0, bank: Path | None = None):
    """Batch ``index`` of epoch 0 as the training loop makes it (GT-sampling, augmentation,
    collation) from ``data`` (a dataset folder or a list of them), GT-sampled from ``bank`` if given."""
    from ss3dctl.detector.fit import _Samples
    from ss3dctl.detector.train_data import SceneSource

    datasets = [Path(d) for d in data] if isinstance(data, (list, tuple)) else [Path(data)]
    source = SceneSource(datasets, bank=bank)
    return _Samples(source, detector, config, 0, np.arange(len(source)))[index]


def occupancy(detector, batch) -> float:
    """Share of the batch's BEV cells that hold at least one point."""
    ny, nx = detector.config.grid
    return len(batch.pillar_rows) / float(batch.batch_size * ny * nx)


def step_flops(detector, batch) -> dict:
    """FLOPs of one forward + backward of ``detector.loss(batch)``, in all and per scene."""
    detector.module.train()
    with FlopCounterMode(display=False) as counter:
        loss, _ = detector.loss(batch)
        forward = counter.get_total_flops()
        loss.backward()
        total = counter.get_total_flops()
    detector.module.zero_grad(set_to_none=True)
    b = batch.batch_size
    return {"forward": forward, "backward": total - forward, "total": total,
            "forward_per_scene": forward / b, "total_per_scene": total / b, "batch_size": b}


# ---------------------------------------------------------------- the per-operation breakdown


def layer_type(name: str) -> str:
    """An aten operation's layer type (the groups the breakdown prints)."""
    if "convolution" in name:
        return "conv"
    if "batch_norm" in name:
        return "batchnorm"
    if name in ("relu", "relu_", "threshold_backward", "clamp_min_", "clamp_min"):
        return "relu"
    if name in ("addmm", "mm", "bmm", "linear"):
        return "linear (point MLP)"
    if name.startswith("_foreach") or name.startswith("_fused_adam"):
        return "foreach (optimizer/EMA/clip)"
    if name in ("copy_", "clone", "cat", "constant_pad_nd", "contiguous", "_to_copy", "permute", "view", "_unsafe_view",
                "as_strided", "t", "transpose", "expand", "slice", "select", "reshape", "detach", "alias"):
        return "layout/copy"
    return "other"


def _bytes(tensors) -> int:
    seen, total = set(), 0
    for t in tensors:
        if isinstance(t, torch.Tensor) and t.device.type != "meta":
            key = (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape))
            if key in seen:
                continue
            seen.add(key)
            total += t.numel() * t.element_size()
    return total


class _OpTimer(TorchDispatchMode):
    """Times every aten operation (CPU operations are synchronous), counts its FLOPs with the flop
    counter's formulas and its least bytes moved (inputs read once, outputs written once)."""

    def __init__(self, clock=time.perf_counter):
        super().__init__()
        self.clock = clock
        self.rows: dict[tuple[str, str], list[float]] = defaultdict(lambda: [0, 0.0, 0.0, 0.0])
        self.region: str | None = None
        self.overhead = 0.0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        entered = self.clock()
        kwargs = kwargs or {}
        t0 = self.clock()
        out = func(*args, **kwargs)
        seconds = self.clock() - t0
        name = func._overloadpacket.__name__
        flops = 0
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            flops = formula(*args, **kwargs, out_val=out)
        inputs, _ = tree_flatten((args, kwargs))
        outputs, _ = tree_flatten(out)
        moved = _bytes(inputs) + _bytes(outputs)
        group = self.region or layer_type(name)
        row = self.rows[(group, name)]
        row[0] += 1
        row[1] += seconds
        row[2] += flops
        row[3] += moved
        self.overhead += self.clock() - entered - seconds  # this bookkeeping: not part of the step
        return out


def _timed_region(timer: _OpTimer, name: str, fn, extra: dict):
    """``fn`` with every aten operation inside it filed under ``name``; the time it spends outside
    aten (numba kernels, Python; not the timer's own bookkeeping) is added as ``(name, "numba/python")``."""

    def wrapped(*args, **kwargs):
        before = {k: v[1] for k, v in timer.rows.items()}
        overhead = timer.overhead
        previous, timer.region = timer.region, name
        t0 = timer.clock()
        try:
            return fn(*args, **kwargs)
        finally:
            seconds = timer.clock() - t0
            timer.region = previous
            inner = sum(v[1] - before.get(k, 0.0) for k, v in timer.rows.items()) + timer.overhead - overhead
            extra[name] = extra.get(name, 0.0) + max(0.0, seconds - inner)

    return wrapped


def breakdown(detector, batch, ema_alpha: float = 0.99, grad_clip: float = 10.0, warmup: int = 1, clock: str = "wall") -> dict:
    """One full training step with every operation timed (see the module docstring), after
    ``warmup`` untimed steps. ``clock="cpu"``: the calling thread's CPU time (with one torch thread
    every kernel runs in it, and time the thread spends descheduled on a busy machine is not counted). -> ``{"groups": {type: {...}}, "ops": [...], "step_seconds": s}``."""
    from ss3dctl.detector import conv_ops, pillar_ops
    from ss3dctl.detector.fit import ema_update

    detector.module.train()
    teacher = type(detector)(detector.config)
    teacher.module.load_state_dict(detector.module.state_dict())
    params = [p for p in detector.module.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.99))

    def step():
        loss, _ = detector.loss(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
        optimizer.step()
        ema_update(teacher.module, detector.module, ema_alpha)

    for _ in range(warmup):
        step()
    tick = _CLOCKS[clock]
    timer = _OpTimer(tick)
    extra: dict[str, float] = {}
    # The custom autograd functions: everything inside one is filed under its layer type.
    regions = [(pillar_ops._PillarMaxCPU, "pillar scatter"), (pillar_ops._PillarPoolCPU, "pillar scatter"),
               (conv_ops._WgradConv, "conv"), (conv_ops._SparseConv, "conv (sparse first)")]
    saved = [(cls, cls.forward, cls.backward) for cls, _ in regions]
    for cls, name in regions:
        cls.forward = staticmethod(_timed_region(timer, name, cls.forward, extra))
        cls.backward = staticmethod(_timed_region(timer, name, cls.backward, extra))
    try:
        t0 = tick()
        with timer:
            step()
        wall = tick() - t0
    finally:
        for cls, forward, backward in saved:
            cls.forward, cls.backward = staticmethod(forward), staticmethod(backward)
    ops = [{"group": g, "op": op, "calls": int(r[0]), "seconds": r[1], "flops": r[2], "bytes": r[3]} for (g, op), r in timer.rows.items()]
    for name, seconds in extra.items():
        ops.append({"group": name, "op": "numba/python", "calls": 0, "seconds": seconds, "flops": 0, "bytes": 0})
    groups: dict[str, dict] = {}
    for op in ops:
        g = groups.setdefault(op["group"], {"seconds": 0.0, "flops": 0.0, "bytes": 0.0, "calls": 0})
        for k in ("seconds", "flops", "bytes", "calls"):
            g[k] += op[k]
    wall -= timer.overhead  # the step as it runs without the timer
    timed = sum(g["seconds"] for g in groups.values())
    groups["python/autograd overhead"] = {"seconds": max(0.0, wall - timed), "flops": 0.0, "bytes": 0.0, "calls": 0}
    return {"groups": groups, "ops": sorted(ops, key=lambda o: -o["seconds"]), "step_seconds": wall, "batch_size": batch.batch_size,
            "clock": clock, "threads": torch.get_num_threads(), "timer_overhead_seconds": timer.overhead}


def format_breakdown(result: dict, peak: float | None = None, bandwidth: float | None = None, top: int = 12) -> list[str]:
    total = result["step_seconds"]
    lines = [f"{'layer type':30s} {'ms':>8s} {'share':>6s} {'GFLOP':>8s} {'GFLOP/s':>8s} {'MiB':>8s} {'GB/s':>7s}"]
    for name, g in sorted(result["groups"].items(), key=lambda kv: -kv[1]["seconds"]):
        s = g["seconds"]
        rate = g["flops"] / s / 1e9 if s > 0 and g["flops"] else None
        bw = g["bytes"] / s / 1e9 if s > 0 and g["bytes"] else None
        lines.append(f"{name:30s} {1e3 * s:8.1f} {100 * s / total:5.1f}% {g['flops'] / 1e9:8.2f} "
                     f"{(f'{rate:8.1f}' if rate else '       -')} {g['bytes'] / 2**20:8.1f} {(f'{bw:7.2f}' if bw else '      -')}")
    lines.append(f"{'step (timed, ' + result.get('clock', 'wall') + ' clock)':30s} {1e3 * total:8.1f}")
    if peak:
        lines.append(f"(GEMM peak {peak / 1e9:.1f} GFLOP/s" + (f", copy bandwidth {bandwidth / 1e9:.2f} GB/s)" if bandwidth else ")"))
    lines.append("")
    lines.append(f"top operations: {'op':28s} {'calls':>5s} {'ms':>8s} {'GFLOP/s':>8s} {'GB/s':>7s}")
    for op in result["ops"][:top]:
        s = op["seconds"]
        rate = f"{op['flops'] / s / 1e9:8.1f}" if s > 0 and op["flops"] else "       -"
        bw = f"{op['bytes'] / s / 1e9:7.2f}" if s > 0 and op["bytes"] else "      -"
        lines.append(f"  {op['group'][:14]:14s} {op['op'][:28]:28s} {op['calls']:5d} {1e3 * s:8.1f} {rate} {bw}")
    return lines


# ---------------------------------------------------------------- A/B of detector variants


def compare(detectors: dict, batch, repeats: int = 5, clock: str = "wall", grad_clip: float = 10.0) -> dict:
    """Seconds of one training step (forward, backward, clipping, AdamW) of each named detector on
    the same batch, the variants interleaved (A B C A B C ...) so a machine whose load changes
    affects them alike; best and median of ``repeats`` after one warm-up step each, and the loss of
    the first step (the variants start from the same weights: an exact variant gives the same loss
    up to rounding)."""
    tick = _CLOCKS[clock]
    state = {}
    for name, det in detectors.items():
        det.module.train()
        params = [p for p in det.module.parameters() if p.requires_grad]
        state[name] = (det, params, torch.optim.AdamW(params, lr=1e-6, betas=(0.9, 0.99)))
    times: dict[str, list[float]] = {name: [] for name in detectors}
    losses: dict[str, float] = {}

    def step(name):
        det, params, opt = state[name]
        loss, _ = det.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
        opt.step()
        return float(loss.detach())

    for name in detectors:
        losses[name] = step(name)
    for _ in range(repeats):
        for name in detectors:
            t0 = tick()
            step(name)
            times[name].append(tick() - t0)
    return {name: {"best": min(ts), "median": float(np.median(ts)), "seconds": ts, "first_loss": losses[name]} for name, ts in times.items()}


# ---------------------------------------------------------------- a run's achieved rate


def achieved(flops_per_scene: float, scenes_per_s: float, peak_flops_per_s: float) -> dict:
    """Achieved FLOP/s of a run that trained ``scenes_per_s`` (scene-steps per second, the summary's
    ``scenes_per_s``) and its share of the measured peak."""
    rate = flops_per_scene * scenes_per_s
    return {"flops_per_s": rate, "share_of_peak": rate / peak_flops_per_s if peak_flops_per_s > 0 else None}


def cost_report(detector, config, data, peak_repeats: int = 5, gemm_n: int = 4096, clock: str = "wall", bank: Path | None = None) -> dict:
    """FLOPs per scene, occupancy, GEMM peak and copy bandwidth for ``detector`` on ``data``."""
    batch = real_batch(data, detector, config, bank=bank)
    flops = step_flops(detector, batch)
    threads = torch.get_num_threads()
    return {"flops": flops, "occupancy": occupancy(detector, batch), "points_per_scene": batch.n_points / batch.batch_size,
            "grid": list(detector.config.grid), "peak": gemm_peak(gemm_n, peak_repeats, threads, clock),
            "bandwidth": memory_bandwidth(threads=threads), "threads": threads, "precision": getattr(detector, "precision", None)}


def cost_lines(report: dict, scenes_per_s: float | None = None) -> list[str]:
    f, peak = report["flops"], report["peak"]["flops_per_s"]
    lines = [f"training FLOPs per scene     {f['total_per_scene'] / 1e9:8.2f} GFLOP (forward {f['forward_per_scene'] / 1e9:.2f}, "
             f"backward {(f['total_per_scene'] - f['forward_per_scene']) / 1e9:.2f}; {report['precision']})",
             f"BEV cells holding a point    {100 * report['occupancy']:8.2f} %  (grid {report['grid'][0]} x {report['grid'][1]}, "
             f"{report['points_per_scene']:.0f} points a scene)",
             f"fp32 GEMM peak               {peak / 1e9:8.1f} GFLOP/s ({report['peak']['n']}^2, best of {report['peak']['repeats']}, "
             f"{report['peak']['threads']} threads, {report['peak']['clock']} clock)",
             f"copy bandwidth               {report['bandwidth']['bytes_per_s'] / 1e9:8.2f} GB/s"]
    if scenes_per_s:
        a = achieved(f["total_per_scene"], scenes_per_s, peak)
        lines.append(f"achieved in training         {a['flops_per_s'] / 1e9:8.1f} GFLOP/s = {100 * a['share_of_peak']:.1f} % of the peak "
                     f"({scenes_per_s:.2f} scenes/s)")
    return lines


def run_cost(model_dir: Path, breakdown_step: bool = True) -> dict:
    """The cost report of a finished training run folder (train_config.json, student.pt,
    train_summary.json): its detector on a batch of its own training data, the run's achieved
    FLOP/s against the peak measured here, its seconds per phase and (``breakdown_step``) one
    step timed by layer type."""
    import json as _json

    from ss3dctl.detector.base import get_detector, load_detector
    from ss3dctl.detector.fit import TrainConfig

    model_dir = Path(model_dir)
    ident = _json.loads((model_dir / "train_config.json").read_text())
    summary = _json.loads((model_dir / "train_summary.json").read_text())
    tc = {k: v for k, v in ident["train_config"].items() if k != "scenes_only"}
    config = TrainConfig.from_dict(tc)
    runtime_fields = get_detector(ident["detector"]).runtime_fields
    runtime = {k: v for k, v in config.detector_options if k in runtime_fields}
    detector = load_detector(model_dir / "student.pt", precision=config.precision, **runtime)
    bank = Path(ident["bank"]) if ident.get("bank") else None
    report = cost_report(detector, config, ident["datasets"], bank=bank)
    report["achieved"] = achieved(report["flops"]["total_per_scene"], summary["scenes_per_s"], report["peak"]["flops_per_s"])
    report["scenes_per_s"] = summary["scenes_per_s"]
    report["phase_seconds"] = summary.get("phase_seconds")
    report["data_cpu_seconds"] = summary.get("data_cpu_seconds")
    report["kernels"] = list(getattr(detector.config, "kernels", ()))
    if breakdown_step:
        report["breakdown"] = breakdown(detector, real_batch(ident["datasets"], detector, config, bank=bank),
                                        ema_alpha=config.ema_alpha, grad_clip=config.grad_clip)
    return report


def phase_lines(phases: dict | None, data_thread: float | None = None) -> list[str]:
    if not phases:
        return ["(no phase times in train_summary.json)"]
    total = sum(phases.values())
    lines = [f"{'phase of a training step':26s} {'seconds':>9s} {'share':>6s}"]
    for k, v in sorted(phases.items(), key=lambda kv: -kv[1]):
        lines.append(f"{k:26s} {v:9.1f} {100 * v / total:5.1f}%")
    if data_thread is not None:
        lines.append(f"{'(data thread CPU, overlapped)':26s} {data_thread:9.1f}")
    return lines


def run_cost_lines(report: dict) -> list[str]:
    lines = cost_lines(report, report.get("scenes_per_s"))
    lines += [""] + phase_lines(report.get("phase_seconds"), report.get("data_cpu_seconds"))
    if report.get("breakdown"):
        lines += ["", "one training step by layer type (wall clock, the threads training uses):"]
        lines += format_breakdown(report["breakdown"], report["peak"]["flops_per_s"], report["bandwidth"]["bytes_per_s"])
    return lines


def main() -> int:
    from ss3dctl.detector.base import load_detector
    from ss3dctl.detector.fit import TrainConfig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, help="a dataset folder (scenes, boxes; bank if any)")
    parser.add_argument("--run", type=Path, help="a finished training run folder instead: its detector, data and measured rate")
    parser.add_argument("--size", default="small")
    parser.add_argument("--model", type=Path, help="a detector checkpoint (default: a fresh --size detector)")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--kernels", nargs="*", default=[], help="PillarConfig.kernels of the detector measured")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--breakdown", action="store_true", help="time every operation of one step, by layer type")
    parser.add_argument("--clock", choices=tuple(_CLOCKS), default="wall",
                        help="wall; cpu: this thread's CPU time (robust on a busy machine; with --threads 1); process: all "
                             "threads' CPU time (with OMP_WAIT_POLICY=PASSIVE)")
    parser.add_argument("--scenes-per-s", type=float, help="a run's training rate: print its achieved FLOP/s")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--compare", nargs="+", metavar="KERNELS",
                        help="A/B training steps of detector variants, each a comma-separated PillarConfig.kernels list "
                             "('native' = none), e.g. native gemm-wgrad sparse-first-conv gemm-wgrad,sparse-first-conv")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.run:
        report = run_cost(args.run, args.breakdown)
        print("\n".join(run_cost_lines(report)))
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(report, indent=2))
        return 0
    if args.data is None:
        parser.error("give --data or --run")
    options = {"kernels": tuple(args.kernels)} if args.kernels else {}
    config = TrainConfig(size=args.size, batch_size=args.batch, detector_options=options)
    detector = load_detector(args.model, **options) if args.model else config.build_detector()
    report = cost_report(detector, config, args.data, args.repeats, clock=args.clock)
    print("\n".join(cost_lines(report, args.scenes_per_s)))
    if args.breakdown:
        result = breakdown(detector, real_batch(args.data, detector, config), clock=args.clock)
        print()
        print("\n".join(format_breakdown(result, report["peak"]["flops_per_s"], report["bandwidth"]["bytes_per_s"])))
        report["breakdown"] = result
    if args.compare:
        import dataclasses

        variants = {}
        for spec in args.compare:
            kernels = tuple(k for k in spec.split(",") if k and k != "native")
            det = type(detector)(dataclasses.replace(detector.config, kernels=kernels))
            det.module.load_state_dict(detector.module.state_dict())
            variants[spec] = det
        result = compare(variants, real_batch(args.data, detector, config), args.repeats, args.clock)
        first = next(iter(result.values()))
        print(f"\n{'variant':40s} {'best s':>8s} {'median s':>9s} {'vs first':>8s} {'GFLOP/s':>8s}  first-step loss")
        for name, r in result.items():
            print(f"{name:40s} {r['best']:8.3f} {r['median']:9.3f} {r['median'] / first['median']:8.3f} "
                  f"{report['flops']['total'] / r['median'] / 1e9:8.1f}  {r['first_loss']:.7g}")
        report["compare"] = result
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
