"""Scale benchmark: the curation steps on a small and a large synthetic dataset (500 and 2,000 scenes).

    python bench/bench_scale.py                                  # make bench-scale
    python bench/bench_scale.py --scenes 20 80 --per-shard 8 --size micro --pretrain-epochs 1 --out runs/bench-scale-tiny

Runs sparsify, predict (plain + no-NMS in one forward pass), predict --augment-seed, init-density,
mine, break-background and compose of round 2 of the loop (as pipelines/loop.mk writes them; the
sparse bank is round 2's previous bank) on both sizes, each step as its own ``python -m ss3dctl``
process, so its wall time, CPU time and peak RSS (``os.wait4``) are its own. Peak RSS is compared
on the ``--workers 1`` runs, where the step's one process does all the work (the pool's and Ray's
workers are not children it reaps, so their memory is not in a w2/Ray record). On the large size by default (``--parallel-scenes``)
the sharded steps also run with ``--workers 1`` vs ``--workers 2`` and with ``--executor ray`` on a
local Ray of 2 CPUs started once for the bench (so Ray's start-up, printed apart, is not in each
step's time) vs ``--workers 2``. Prints one table with every target next to its number:

- seconds per scene at the large size within 15% of the small size's;
- peak RSS at the large size within 20% of the small size's;
- ``--workers 2`` >= 1.7x ``--workers 1`` on the CPU-bound steps: every sharded step here (each
  reads local shards and computes; the "w1 cores" column, CPU seconds / wall seconds of the
  ``--workers 1`` run, shows how busy one process keeps the machine: predict's torch already uses
  every core);
- Ray within 20% of local ``--workers 2`` (Ray seconds / local seconds <= 1.2).

Writes OUT/bench.json. Data (``synth --azimuth-fov 180``, same seed for both sizes) and the teacher
(pretrained briefly on the small sparse split; it only has to make predictions) are cached under
OUT/data and OUT/model. Every measured step writes a fresh folder OUT/measure/<variant>-n<N>/<step>
(so the engine reuses nothing), records OUT/.../<step>/record.json when it succeeds, and is not run
again while its command and the records it read from are unchanged: an interrupted bench resumes at
the first step not measured. ``--fresh`` measures everything again (the caches are kept). The
outputs of the ``--workers 2`` and Ray runs are deleted once measured unless ``--keep-outputs``.
The machine's load average is printed with the table: timings on a shared machine vary.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the checkout's ss3dctl (its loop settings)
    sys.path.insert(0, str(REPO))
ROUND = 2  # the first round that mines: every step of a round runs
TARGETS = {"time": 1.15, "rss": 1.20, "speedup": 1.7, "ray": 1.20}
STEPS = ("sparsify", "predict", "predict-aug", "init-density", "mine", "break-background", "compose")
PARALLEL_STEPS = ("sparsify", "predict", "init-density", "mine", "break-background", "compose")  # predict-aug: predict's code


def loop_default(name: str) -> str:
    """The default of the loop setting with make name ``name`` (ss3dctl/run/settings.py, its one source)."""
    from ss3dctl.run.settings import defaults, lookup, make_text

    return make_text(defaults()[lookup(name, "bench_scale").key])


def cli(*args) -> list[str]:
    return [sys.executable, "-m", "ss3dctl", "--quiet", *map(str, args)]


def run_measured(cmd: list[str], log: Path) -> dict:
    """Run ``cmd`` (stdout and stderr to ``log``); its wall seconds, CPU seconds and peak RSS."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as fh:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=fh, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    return {"rc": proc.returncode, "seconds": round(seconds, 3), "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 3),
            "max_rss_mib": round(usage.ru_maxrss / 1024, 1)}  # ru_maxrss is in KiB on Linux


def log_tail(log: Path, lines: int = 8) -> str:
    try:
        return "\n".join(log.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def run_cached(what: str, cmd: list[str], done: Path, log: Path) -> None:
    """Make a cache entry (data or model) unless ``done`` exists; exits on failure."""
    if done.exists():
        return
    print(f"+ {what} (cached for later runs)", flush=True)
    result = run_measured(cmd, log)
    if result["rc"] != 0:
        raise SystemExit(f"{what} failed (exit {result['rc']}); see {log}:\n{log_tail(log)}")
    print(f"  {result['seconds']:.0f} s", flush=True)


@dataclass
class Job:
    """One measured step run: its folder, command, outputs and the measurements it reads from."""

    key: str  # "<variant>-n<N>/<step>"
    step: str
    scenes: int
    variant: str  # w1, w2 or ray
    folder: Path
    cmd: list[str]
    outputs: list[Path]
    deps: list[str] = field(default_factory=list)
    keep: bool = True  # outputs stay (later steps read them)


class Bench:
    def __init__(self, args):
        self.args = args
        self.out = args.out.resolve()
        self.records: dict[str, dict] = {}
        self.ray_address: str | None = None
        self.ray_holder: subprocess.Popen | None = None
        self.ray_start_seconds: float | None = None
        self.notes: list[str] = []

    # -- caches
    def data(self, n: int) -> Path:
        return self.out / "data" / (f"synth-{n}" + (f"-p{self.args.per_shard}" if self.args.per_shard else ""))

    def teacher(self) -> Path:
        a = self.args
        return self.out / "model" / (f"{a.size}-e{a.pretrain_epochs}-{self.data(min(a.scenes)).name}") / "teacher.pt"

    def make_data(self) -> None:
        for n in sorted(set(self.args.scenes)):
            data = self.data(n)
            shards = ["--per-shard", self.args.per_shard] if self.args.per_shard else []
            run_cached(f"synth {n} scenes", cli("synth", "--scenes", n, "--seed", loop_default("DATA_SEED"), "--azimuth-fov", loop_default("SYNTH_FOV"),
                                                "--out", data, "--workers", self.args.cache_workers, *shards),
                       data / "manifest.json", data.with_name(data.name + ".log"))

    def make_model(self) -> None:
        teacher = self.teacher()
        if teacher.exists():
            return
        partial = teacher.parent.with_name(teacher.parent.name + ".partial")  # renamed when done: a killed pretrain is redone
        shutil.rmtree(partial, ignore_errors=True)
        a = self.args
        sparse = self.paths("w1", min(a.scenes))["sparse"]
        run_cached(f"pretrain {a.size} for {a.pretrain_epochs} epoch(s) on {sparse.relative_to(self.out)}",
                   cli("pretrain", sparse, "--out", partial, "--epochs", a.pretrain_epochs, "--detector-size", a.size),
                   teacher, teacher.parent.with_name(teacher.parent.name + ".log"))
        partial.rename(teacher.parent)

    # -- the jobs
    def folder(self, variant: str, n: int, step: str) -> Path:
        return self.out / "measure" / f"{variant}-n{n}" / step

    def paths(self, variant: str, n: int) -> dict[str, Path]:
        f = lambda step: self.folder(variant, n, step)  # noqa: E731
        return {"sparse": f("sparsify") / "out", "plain": f("predict") / "plain", "nonms": f("predict") / "nonms",
                "aug": f("predict-aug") / "out", "d0": f("init-density") / "d0.json", "mined": f("mine") / "out",
                "broken": f("break-background") / "out", "composed": f("compose") / "out"}

    def job(self, step: str, n: int, variant: str) -> Job:
        """``step`` on ``n`` scenes; inputs are always the ``--workers 1`` chain's outputs."""
        src, mine = self.paths("w1", n), self.paths(variant, n)
        engine = ["--executor", "ray", "--ray-address", "RAY_ADDRESS"] if variant == "ray" else ["--workers", variant[1:]]
        teacher, r = self.teacher(), ROUND
        w1 = lambda *steps: [f"w1-n{n}/{s}" for s in steps]  # noqa: E731
        table = {
            "sparsify": (cli("sparsify", self.data(n), "--out", mine["sparse"], *engine), [mine["sparse"]], []),
            "predict": (cli("predict", src["sparse"], "--model", teacher, "--out", mine["plain"], "--round", r,
                            "--no-nms-out", mine["nonms"], *engine), [mine["plain"], mine["nonms"]], w1("sparsify")),
            "predict-aug": (cli("predict", src["sparse"], "--model", teacher, "--out", mine["aug"], "--round", r,
                                "--augment-seed", r, *engine), [mine["aug"]], w1("sparsify")),
            "init-density": (cli("init-density", src["plain"], "--dataset", src["sparse"], "--out", mine["d0"], "--round", r, *engine),
                             [mine["d0"]], w1("sparsify", "predict")),
            "mine": (cli("mine", src["sparse"], "--bank", src["sparse"], "--plain", src["plain"], "--aug", src["aug"], "--d0", src["d0"],
                         "--out", mine["mined"], "--round", r, "--rounds", loop_default("T"), "--teacher", teacher, *engine),
                     [mine["mined"]], w1("sparsify", "predict", "predict-aug", "init-density")),
            "break-background": (cli("break-background", src["sparse"], "--pred", src["nonms"], "--bank", src["mined"],
                                     "--out", mine["broken"], "--round", r, "--teacher", teacher, *engine),
                                 [mine["broken"]], w1("sparsify", "predict", "mine")),
            "compose": (cli("compose", src["broken"], "--bank", src["mined"], "--out", mine["composed"], "--round", r,
                            "--seed", r, *engine), [mine["composed"]], w1("mine", "break-background")),
        }
        cmd, outputs, deps = table[step]
        # The w1 sparsify run is the chain's sparse split; w2/ray outputs are only measured.
        keep = variant == "w1" or self.args.keep_outputs
        return Job(f"{variant}-n{n}/{step}", step, n, variant, self.folder(variant, n, step), cmd, outputs, deps, keep)

    # -- measuring
    def valid(self, job: Job) -> dict | None:
        try:
            record = json.loads((job.folder / "record.json").read_text())
        except (OSError, ValueError):
            return None
        if record.get("cmd") != [str(c) for c in job.cmd] or record.get("rc") != 0:
            return None
        for dep, at in record.get("deps", {}).items():
            if self.records.get(dep, {}).get("measured_at") != at:
                return None  # an input was measured (remade) again since
        if job.keep and not all(p.exists() for p in job.outputs):
            return None
        return record

    def measure(self, job: Job) -> dict | None:
        missing = [d for d in job.deps if d not in self.records]
        if missing:
            print(f"- {job.key}: skipped, needs {', '.join(missing)}", flush=True)
            return None
        record = self.valid(job)
        if record is not None:
            print(f"= {job.key}: measured before ({record['seconds']:.1f} s)", flush=True)
            self.records[job.key] = record
            return record
        cmd = [str(c) for c in job.cmd]
        if job.variant == "ray":
            cmd = [self.start_ray() if c == "RAY_ADDRESS" else c for c in cmd]
        shutil.rmtree(job.folder, ignore_errors=True)  # a fresh folder: nothing for the engine to reuse
        job.folder.mkdir(parents=True)
        print(f"+ {job.key}", flush=True)
        result = run_measured(cmd, job.folder / "log.txt")
        if result["rc"] != 0:
            print(f"  FAILED (exit {result['rc']}), see {job.folder / 'log.txt'}:\n{log_tail(job.folder / 'log.txt')}", flush=True)
            self.notes.append(f"{job.key} failed with exit {result['rc']} (log: {job.folder / 'log.txt'})")
            return None
        record = {"step": job.step, "scenes": job.scenes, "variant": job.variant, **result, "cmd": [str(c) for c in job.cmd],
                  "deps": {d: self.records[d]["measured_at"] for d in job.deps}, "measured_at": time.time(),
                  "engine": engine_seconds(job.outputs[0])}
        if not job.keep:
            for path in job.outputs:
                shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
        (job.folder / "record.json").write_text(json.dumps(record, indent=1))
        # Peak RSS is the largest process the step waited for: with --workers 1 the step itself; the
        # pool's and Ray's workers are not its reaped children, so w2/ray RSS is the driver's only.
        rss = f", peak RSS {result['max_rss_mib']:.0f} MiB" if job.variant == "w1" else ""
        print(f"  {result['seconds']:.1f} s, {result['seconds'] / job.scenes * 1000:.1f} ms/scene{rss}", flush=True)
        self.records[job.key] = record
        return record

    # -- Ray: one local cluster of 2 CPUs for every Ray run, held by a process of ours
    def start_ray(self) -> str:
        if self.ray_address is not None:
            return self.ray_address
        tmp = Path(f"/tmp/ss3dctl-bench-ray-{os.getuid()}")  # short: Ray's socket paths have a length limit
        holder = (
            "import sys, ray\n"
            f"ray.init(num_cpus=2, num_gpus=0, include_dashboard=False, _temp_dir={str(tmp)!r}, configure_logging=False, log_to_driver=False)\n"
            "print('ADDRESS', ray.get_runtime_context().gcs_address, flush=True)\n"
            "sys.stdin.read()\n"  # until the bench closes our stdin
            "ray.shutdown()\n"
        )
        print("+ start a local Ray of 2 CPUs", flush=True)
        t0 = time.perf_counter()
        self.ray_holder = subprocess.Popen([sys.executable, "-c", holder], cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                           stderr=subprocess.DEVNULL, text=True, env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
        line = ""
        while not line.startswith("ADDRESS "):
            line = self.ray_holder.stdout.readline()
            if not line:
                raise RuntimeError("could not start a local Ray (its holder process exited without an address)")
        self.ray_address = line.split()[1]
        self.ray_start_seconds = round(time.perf_counter() - t0, 2)
        print(f"  {self.ray_address} in {self.ray_start_seconds:.1f} s", flush=True)
        return self.ray_address

    def stop_ray(self) -> None:
        if self.ray_holder is not None:
            self.ray_holder.stdin.close()
            try:
                self.ray_holder.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.ray_holder.terminate()
            self.ray_holder = None

    def run(self) -> None:
        a = self.args
        small, large = sorted(a.scenes)
        self.make_data()
        for n in (small, large):
            self.measure(self.job("sparsify", n, "w1"))
        if "w1-n%d/sparsify" % small not in self.records:
            raise SystemExit("the small sparsify failed: no sparse split to pretrain on")
        self.make_model()
        for n in (small, large):
            for step in STEPS[1:]:
                self.measure(self.job(step, n, "w1"))
        n = a.parallel_scenes
        if n not in (small, large):
            raise SystemExit(f"--parallel-scenes must be one of --scenes ({small}, {large})")
        for step in PARALLEL_STEPS:
            self.measure(self.job(step, n, "w2"))
        if a.no_ray:
            self.notes.append("Ray runs skipped (--no-ray)")
        elif importlib.util.find_spec("ray") is None:
            self.notes.append("Ray runs skipped: the 'ray' package is not importable (pip install -e '.[ray]')")
        else:
            try:
                for step in PARALLEL_STEPS:
                    self.measure(self.job(step, n, "ray"))
            except RuntimeError as exc:
                self.notes.append(f"Ray runs stopped: {exc}")
            finally:
                self.stop_ray()


def engine_seconds(output: Path) -> dict | None:
    """The step's own ``seconds`` and ``shard_seconds`` from its manifest (none for init-density)."""
    try:
        manifest = json.loads((output / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    return {"seconds": manifest.get("seconds"), "shard_seconds": manifest.get("shard_seconds")}


def verdict(value: float | None, target: float, at_least: bool = False) -> str:
    if value is None:
        return "-"
    met = value >= target if at_least else value <= target
    return f"{value:.2f} {'met' if met else 'MISSED'}"


def rows(bench: Bench) -> list[dict]:
    small, large = sorted(bench.args.scenes)
    par = bench.args.parallel_scenes
    get = lambda variant, n, step: bench.records.get(f"{variant}-n{n}/{step}")  # noqa: E731
    out = []
    for step in STEPS:
        s, l, w1, w2, ray = get("w1", small, step), get("w1", large, step), get("w1", par, step), get("w2", par, step), get("ray", par, step)
        row = {"step": step,
               "s_per_scene": {str(small): s and s["seconds"] / small, str(large): l and l["seconds"] / large},
               "rss_mib": {str(small): s and s["max_rss_mib"], str(large): l and l["max_rss_mib"]},
               "workers1_s": w1 and w1["seconds"], "workers2_s": w2 and w2["seconds"], "ray_s": ray and ray["seconds"],
               "workers1_cpu_per_wall": w1 and w1["cpu_seconds"] / max(w1["seconds"], 1e-9)}
        row["time_ratio"] = s and l and row["s_per_scene"][str(large)] / row["s_per_scene"][str(small)]
        row["rss_ratio"] = s and l and l["max_rss_mib"] / s["max_rss_mib"]
        row["speedup"] = w1 and w2 and w1["seconds"] / w2["seconds"]
        row["ray_ratio"] = ray and w2 and ray["seconds"] / w2["seconds"]
        row["met"] = {"time": row["time_ratio"] is not None and row["time_ratio"] <= TARGETS["time"],
                      "rss": row["rss_ratio"] is not None and row["rss_ratio"] <= TARGETS["rss"]}
        if row["speedup"] is not None:
            row["met"]["speedup"] = row["speedup"] >= TARGETS["speedup"]
        if row["ray_ratio"] is not None:
            row["met"]["ray"] = row["ray_ratio"] <= TARGETS["ray"]
        out.append(row)
    return out


def table(bench: Bench, rows_: list[dict]) -> str:
    small, large = sorted(bench.args.scenes)
    par = bench.args.parallel_scenes
    ms = lambda v: "-" if v is None else f"{v * 1000:.1f}"  # noqa: E731
    num = lambda v, f="{:.0f}": "-" if v is None else f.format(v)  # noqa: E731
    head = (f"| step             | ms/scene @{small} | ms/scene @{large} | time ratio (<= {TARGETS['time']}) "
            f"| RSS MiB @{small} | RSS MiB @{large} | RSS ratio (<= {TARGETS['rss']}) "
            f"| w1 s @{par} | w1 cores | w2 s @{par} | speed-up (>= {TARGETS['speedup']}) | Ray s @{par} | Ray / w2 (<= {TARGETS['ray']}) |")
    lines = [head, "|" + "|".join("-" * len(c) for c in head.split("|")[1:-1]) + "|"]
    for r in rows_:
        cells = [r["step"], ms(r["s_per_scene"][str(small)]), ms(r["s_per_scene"][str(large)]), verdict(r["time_ratio"], TARGETS["time"]),
                 num(r["rss_mib"][str(small)]), num(r["rss_mib"][str(large)]), verdict(r["rss_ratio"], TARGETS["rss"]),
                 num(r["workers1_s"], "{:.1f}"), num(r["workers1_cpu_per_wall"], "{:.2f}"), num(r["workers2_s"], "{:.1f}"),
                 verdict(r["speedup"], TARGETS["speedup"], at_least=True), num(r["ray_s"], "{:.1f}"),
                 verdict(r["ray_ratio"], TARGETS["ray"])]
        widths = [len(c) for c in head.split("|")[1:-1]]
        lines.append("|" + "|".join(f" {c:<{w - 2}} " if i == 0 else f" {c:>{w - 2}} " for i, (c, w) in enumerate(zip(cells, widths))) + "|")
    met = [v for r in rows_ for v in r["met"].values()]
    lines.append(f"\ntargets met: {sum(met)} of {len(met)}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, nargs=2, default=[500, 2000], metavar=("SMALL", "LARGE"))
    ap.add_argument("--parallel-scenes", type=int, help="size of the workers and Ray comparisons (default: LARGE)")
    ap.add_argument("--size", default="small", help="detector size of the teacher")
    ap.add_argument("--pretrain-epochs", type=int, default=2)
    ap.add_argument("--cache-workers", type=int, default=2, help="workers of the (unmeasured) synth runs")
    ap.add_argument("--per-shard", type=int, help="scenes per shard of the data (default: synth's); small sizes need fewer")
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench-scale")
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray runs")
    ap.add_argument("--keep-outputs", action="store_true", help="keep the outputs of the --workers 2 and Ray runs")
    ap.add_argument("--fresh", action="store_true", help="measure every step again (data and model caches kept)")
    args = ap.parse_args(argv)
    if args.scenes[0] == args.scenes[1]:
        ap.error("--scenes needs two different sizes")
    args.parallel_scenes = args.parallel_scenes or max(args.scenes)
    t0 = time.time()
    bench = Bench(args)
    if args.fresh:
        shutil.rmtree(bench.out / "measure", ignore_errors=True)
    startup = run_measured(cli("--version"), bench.out / "startup.log")
    bench.run()
    rows_ = rows(bench)
    text = table(bench, rows_)
    print()
    print(text)
    load = os.getloadavg()
    context = (f"(cpu count {os.cpu_count()}, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; teacher {args.size}, "
               f"{args.pretrain_epochs} epoch(s); 'python -m ss3dctl --version' takes {startup['seconds']:.2f} s, in every step's time"
               + (f"; Ray started once in {bench.ray_start_seconds:.1f} s, not in the Ray column" if bench.ray_start_seconds else "") + ")")
    print(context)
    for note in bench.notes:
        print("note:", note)
    total = time.time() - t0
    print(f"whole bench (this call; steps measured before are not rerun): {total:.0f} s")
    (bench.out / "bench.json").write_text(json.dumps({
        "settings": {"scenes": sorted(args.scenes), "parallel_scenes": args.parallel_scenes, "size": args.size,
                     "pretrain_epochs": args.pretrain_epochs, "per_shard": args.per_shard, "round": ROUND, "cpu_count": os.cpu_count(), "load_average": load},
        "targets": TARGETS, "rows": rows_, "records": bench.records, "notes": bench.notes,
        "startup_seconds": startup["seconds"], "ray_start_seconds": bench.ray_start_seconds, "seconds": total, "table": text,
    }, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
