"""``stream``: SS3D++ on streaming unlabeled scenes with a bounded memory (paper Sec. "online manner",
appendix Algorithm "stream_input").

The input is a sparse split (``sparsify --labeled-fraction``): its ``initial`` labeled scenes start
the detector, its unlabeled scenes arrive, in the dataset's order, in batches of ``batch_size``::

    initial stage: SS3D++ (pretrain + initial_rounds rounds) on the labeled scenes
                   -> memory-00: up to `memory` of them, fully annotated (seeded draw)
    batch t = 1..: stream-input S_t u M -> `rounds` SS3D++ rounds on it, starting from the detector
                   so far -> memory-t drawn from its fully-annotated scenes; the rest is deleted

The rounds are the loop's own make rules (``pipelines/loop.mk``, run with ``RUN`` = the batch's work
folder and ``SPARSE`` = its stream-input), so the stream runs exactly the rounds ``make rounds``
runs, with the same settings (``--set KEY=VALUE`` or, under ``make stream``, the make command line).
The previous detector seeds the batch's round 0 (``round-00/model`` and its ``eval.json``, copied
after the batch's input is made, so make sees round 0 as done). After a batch only its memory, its
detector (``model-TT``) and its AP are kept: the work folder, the previous memory and the previous
detector are deleted, so disk and memory use follow the memory and batch sizes, not the scenes seen.

``OUT/stream.json`` (rewritten after every batch) holds the config and one entry per batch: scenes
seen, Car/Pedestrian/Cyclist moderate 3D AP R40 on VAL, peak RSS (this process and the largest step
process) and disk use; with ``offline`` (the eval.json of ``make rounds`` on the whole split) also
the offline AP and the last batch's share of it. ``OUT/stream.png`` draws the curve, the offline
result dashed. A rerun resumes after the last finished batch; another config in OUT is refused.
"""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from ss3dctl.errors import ConfigError, InputError, SS3DError
from ss3dctl.tables.common import CLASSES

REPO = Path(__file__).resolve().parents[2]
STATE = "stream.json"
CURVE = "stream.png"
# Make variables the stream sets itself for each run of the loop.
RESERVED = ("RUN", "SPARSE", "DATA", "VAL", "T", "PYTHON")


@dataclass(frozen=True)
class StreamConfig:
    initial: int = 200  # labeled scenes the split must hold (the initial stage trains on them)
    batch_size: int = 100  # unlabeled scenes per batch
    memory: int = 100  # scenes the memory keeps between batches
    rounds: int = 2  # SS3D++ rounds per batch (mining starts in round 2)
    initial_rounds: int = 2  # SS3D++ rounds of the initial stage after pretraining
    seed: int = 0  # the memory's draws
    max_batches: int = 0  # 0: every batch the split holds

    def validate(self) -> None:
        for name in ("initial", "batch_size", "memory", "rounds"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        for name in ("initial_rounds", "max_batches"):
            if getattr(self, name) < 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")


STREAM = StreamConfig()


def plan(sparse: Path, config: StreamConfig) -> tuple[list[str], list[list[str]]]:
    """The initial (labeled) scenes and the batches of unlabeled scenes, in the dataset's order."""
    from ss3dctl.run.layout import read_json
    from ss3dctl.engine.shards import list_shards, read_shard, verify_folder

    verify_folder(sparse)
    split = read_json(Path(sparse) / "split.json")
    if not isinstance(split, dict) or not all(isinstance(split.get(k), list) for k in ("labeled", "unlabeled")):
        raise InputError(f"{Path(sparse) / 'split.json'}: needs lists 'labeled' and 'unlabeled' (a sparsify output)")
    order = [s for p in list_shards(sparse, "scenes") for s in read_shard(p, "scenes", columns=["scene_id"]).column("scene_id").to_pylist()]
    labeled, unlabeled = set(split["labeled"]), set(split["unlabeled"])
    initial = [s for s in order if s in labeled]
    if len(initial) != config.initial:
        raise ConfigError(f"{Path(sparse) / 'split.json'}: {len(initial)} labeled scenes, but the stream starts from --initial "
                          f"{config.initial} (sparsify with --labeled-fraction {config.initial}/{len(order)})")
    rest = [s for s in order if s in unlabeled]
    batches = [rest[i:i + config.batch_size] for i in range(0, len(rest), config.batch_size)]
    if config.max_batches:
        batches = batches[:config.max_batches]
    if not batches:
        raise ConfigError(f"{Path(sparse) / 'split.json'}: no unlabeled scenes to stream")
    return initial, batches


def parse_settings(pairs) -> dict[str, str]:
    """``KEY=VALUE`` pairs for the loop's make rules (pipelines/defaults.mk names)."""
    out = {}
    for pair in pairs:
        key, sep, value = str(pair).partition("=")
        if not sep or not key.isidentifier() or key.upper() != key:
            raise ConfigError(f"--set '{pair}': expected KEY=VALUE with a pipelines/defaults.mk name, e.g. TRAIN_EPOCHS=3")
        if key in RESERVED:
            raise ConfigError(f"--set {key}: the stream sets {', '.join(RESERVED)} itself")
        out[key] = value
    return out


def run_make(targets: list[str], variables: dict, quiet: bool) -> float:
    """The loop's make rules, this interpreter's ss3dctl; returns the peak RSS (MiB) of the make and
    every step it ran (wait4's usage of the child). A failure is one SS3DError line."""
    if shutil.which("make") is None:
        raise ConfigError("stream runs the rounds through pipelines/loop.mk, and `make` is not on PATH")
    if not (REPO / "Makefile").is_file():
        raise ConfigError(f"{REPO}: no Makefile; stream runs the rounds through a checkout's pipelines/loop.mk")
    args = ["make", "--no-print-directory", "-C", str(REPO), *targets, *(f"{k}={v}" for k, v in variables.items())]
    with tempfile.TemporaryFile(mode="w+") as err:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL if quiet else None, stderr=err if quiet else None)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        text = err.read()
    if proc.returncode != 0:
        lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("make")]
        why = lines[-1] if lines else "see the output above"
        raise SS3DError(f"make {' '.join(targets)} (RUN={variables['RUN']}) failed with exit {proc.returncode}: {why}")
    return usage.ru_maxrss / 1024


def final_bank(run: Path, rounds: int, sparse: Path) -> Path:
    """The bank of the last round as the run folder holds it: refined (TEMPORAL=1), else mined, else the input's."""
    from ss3dctl.run.layout import RunLayout

    r = RunLayout(run).round(rounds)
    for folder in (r.folder / "refined", r.mined):
        if rounds >= 2 and (folder / "manifest.json").is_file():
            return folder
    return Path(sparse)


def peak_rss_mib() -> dict[str, float]:
    """Peak resident set size so far: of this process and of the largest finished child (a step)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    steps = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return {"peak_rss_mib": round(max(own, steps), 1), "peak_rss_self_mib": round(own, 1), "peak_rss_steps_mib": round(steps, 1)}


def disk_mib(folder: Path) -> float:
    return round(sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file()) / 2**20, 2)


def moderate_ap(eval_json: Path) -> dict[str, float | None]:
    from ss3dctl.run.layout import read_json

    ap = read_json(eval_json)
    return {c: (ap.get(c, {}).get("3d", {}).get("R40", {}).get("moderate") if isinstance(ap, dict) else None) for c in CLASSES}


def _copy_model(src: Path, dst: Path) -> None:
    """A detector folder copied with fresh times (make then sees it newer than the batch's input),
    without the training state its run could resume from (checkpoint-last.pt: optimiser and all)."""
    dst.mkdir(parents=True, exist_ok=True)
    for p in sorted(Path(src).iterdir()):
        if p.is_file() and p.name != "checkpoint-last.pt":
            shutil.copyfile(p, dst / p.name)


class Stream:
    """One stream run folder: its state file, its folders, and the stages that fill them."""

    def __init__(self, sparse: Path, val: Path, out: Path, config: StreamConfig, settings: dict[str, str], quiet: bool = True):
        self.sparse, self.val, self.out = Path(sparse), Path(val), Path(out)
        self.config, self.settings, self.quiet = config, dict(settings), quiet
        self.state_path = self.out / STATE

    def folder(self, kind: str, k: int) -> Path:
        return self.out / f"{kind}-{k:02d}"

    def eval_copy(self, k: int) -> Path:
        return self.out / "evals" / f"batch-{k:02d}.json"

    def load_state(self) -> dict:
        from ss3dctl.run.layout import read_json

        config = asdict(self.config)
        key = {"config": config, "sparse": str(self.sparse.resolve()), "val": str(self.val.resolve()), "settings": self.settings}
        if not self.state_path.exists():
            return {**key, "batches": []}
        state = read_json(self.state_path)
        if not isinstance(state, dict) or not isinstance(state.get("batches"), list) or not isinstance(state.get("config"), dict):
            raise InputError(f"{self.state_path}: not a stream state file")
        for name, value in key.items():
            held = state.get(name)
            if name == "config":  # more (or fewer) batches continue the same stream
                held, value = {**held, "max_batches": None}, {**value, "max_batches": None}
            if held != value:
                raise InputError(f"{self.out}: a stream with another {name} ({state.get(name)!r}); choose another --out or delete it")
        return {**state, "config": config}

    def loop_vars(self, run: Path, rounds: int) -> dict:
        return {**self.settings, "PYTHON": sys.executable, "RUN": run, "SPARSE": run / "input", "DATA": self.sparse, "VAL": self.val, "T": rounds}

    def stage(self, k: int, new_ids: list[str]) -> dict:
        """Batch ``k`` (0: the initial stage): input, rounds, memory-k, model-k, evals/batch-k.json."""
        from ss3dctl.run.layout import RunLayout
        from ss3dctl.steps.stream import stream_input, stream_memory

        t0 = time.time()
        run = self.out / f"work-{k:02d}"
        rounds = self.config.initial_rounds if k == 0 else self.config.rounds
        memory = self.folder("memory", k - 1) if k > 0 else None
        if memory is not None and not (memory / "scenes").exists():
            memory = None  # the previous memory kept no scene (nothing was annotated)
        variables = self.loop_vars(run, rounds)
        stream_input(self.sparse, new_ids, memory, run / "input")
        layout = RunLayout(run)
        peaks = [0.0]
        if k == 0:
            peaks.append(run_make(["pretrain-round"], variables, self.quiet))
        elif not layout.round(0).eval_json.exists():
            _copy_model(self.folder("model", k - 1), layout.round(0).model)
            shutil.copyfile(self.eval_copy(k - 1), layout.round(0).eval_json)
        for t in range(1, rounds + 1):
            peaks.append(run_make([f"round-{t}"], variables, self.quiet))
        last = layout.round(rounds)
        summary = stream_memory(run / "input", final_bank(run, rounds, run / "input"), self.folder("memory", k), self.config.memory,
                                self.config.seed, k)
        _copy_model(last.model, self.folder("model", k))
        self.eval_copy(k).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(last.eval_json, self.eval_copy(k))
        return {"batch": k, "new_scenes": len(new_ids), "rounds": rounds, "memory_scenes": summary["scenes_kept"],
                "memory_instances": summary["instances"], "memory_pseudo_instances": summary["pseudo_instances"],
                "ap": moderate_ap(self.eval_copy(k)), "eval": str(self.eval_copy(k).relative_to(self.out)),
                # the most this batch held (its work folder, both memories, both detectors), and what it keeps
                "peak_disk_mib": disk_mib(self.out),
                "kept_disk_mib": round(disk_mib(self.folder("memory", k)) + disk_mib(self.folder("model", k)), 2),
                "seconds": round(time.time() - t0, 1), "batch_peak_rss_steps_mib": round(max(peaks), 1), **peak_rss_mib()}

    def drop(self, k: int) -> None:
        """Delete what batch ``k`` no longer needs: its work folder, the previous memory and detector."""
        for old in (self.out / f"work-{k:02d}", self.folder("memory", k - 1), self.folder("model", k - 1)):
            shutil.rmtree(old, ignore_errors=True)

    def run(self, offline: Path | None = None, progress=None) -> dict:
        self.config.validate()
        initial, batches = plan(self.sparse, self.config)
        state = self.load_state()
        self.out.mkdir(parents=True, exist_ok=True)
        stages = [initial] + batches
        if state["batches"]:
            self.drop(len(state["batches"]) - 1)  # a run stopped between its state and its deletions
        for k in range(len(state["batches"]), len(stages)):
            entry = self.stage(k, stages[k])
            entry["scenes_seen"] = sum(len(s) for s in stages[:k + 1])
            state["batches"].append(entry)
            write_results(self.out, state, offline)
            self.drop(k)
            if progress:
                progress(entry)
        return write_results(self.out, state, offline)


def write_results(out: Path, state: dict, offline: Path | None) -> dict:
    """stream.json (the state, with the offline AP if given) and stream.png."""
    from ss3dctl.engine.shards import atomic_write_json

    state = dict(state)
    if offline is not None:
        state["offline"] = {"eval": str(offline), "ap": moderate_ap(offline)}
        last, ref = state["batches"][-1]["ap"], state["offline"]["ap"]
        state["offline"]["share_of_offline"] = {c: (last[c] / ref[c] if last[c] is not None and ref[c] else None) for c in CLASSES}
    atomic_write_json(out / STATE, state)
    plot_stream(state, out / CURVE)
    return state


def plot_stream(state: dict, path: Path) -> Path:
    """Moderate 3D AP R40 per class against the scenes seen; the offline result as dashed lines."""
    from ss3dctl.viz.bev import CLASS_COLOURS, _pyplot, save_png

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    xs = [b["scenes_seen"] for b in state["batches"]]
    top = 1.0
    for c in CLASSES:
        pts = [(x, b["ap"][c]) for x, b in zip(xs, state["batches"]) if b["ap"].get(c) is not None]
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", color=CLASS_COLOURS[c], label=c)
            top = max(top, *(p[1] for p in pts))
        ref = state.get("offline", {}).get("ap", {}).get(c)
        if ref is not None:
            ax.axhline(ref, color=CLASS_COLOURS[c], linestyle="--", linewidth=1, label=f"{c} offline")
            top = max(top, ref)
    ax.set_ylim(0, 1.1 * top)
    ax.set_xlabel("scenes seen (initial labeled, then unlabeled batches)")
    ax.set_ylabel("moderate 3D AP R40 (%)")
    ax.set_title(f"streaming SS3D++ (memory {state['config']['memory']} scenes)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    return save_png(fig, path)


def run_stream(sparse: Path, val: Path, out: Path, config: StreamConfig = STREAM, settings: dict[str, str] | None = None,
               offline: Path | None = None, quiet: bool = True, progress=None) -> dict:
    """Run (or resume) the stream of ``sparse`` into ``out``, AP on ``val``; returns the state (stream.json)."""
    from ss3dctl.run.layout import read_json

    if offline is not None:
        read_json(offline)  # a missing or garbled offline eval.json is refused before hours of work
    return Stream(sparse, val, out, config, settings or {}, quiet).run(offline, progress)


def format_entry(entry: dict) -> str:
    """One line per batch: what the stream saw, its AP, its memory and its peak RSS."""
    ap = "/".join("-" if entry["ap"].get(c) is None else f"{entry['ap'][c]:.1f}" for c in CLASSES)
    return (f"batch {entry['batch']}: {entry['scenes_seen']} scenes seen, Car/Ped/Cyc moderate 3D AP R40 {ap}, "
            f"memory {entry['memory_scenes']} scenes, peak RSS {entry['peak_rss_mib']:.0f} MiB, {entry['seconds']:.0f} s")
