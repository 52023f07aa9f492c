"""Streaming SS3D++ (make stream) against the offline run on the same scenes (make stream-offline).

    python bench/bench_stream.py                 # the paper's setting: 200 labeled, 10 batches of 100, memory 100
    python bench/bench_stream.py --tiny          # a quick check of the machinery (micro detector, minutes)

Everything runs through the Makefile (pipelines/stream.mk) into --out, so an interrupted bench resumes.
Prints one row per batch (scenes seen, moderate 3D AP R40, peak RSS, disk), then the targets:

- peak RSS bounded by the memory size, not by the scenes seen: the largest step process of batches
  1-5 vs 1-10 (and the whole stream process tree), target: batches 6-10 no higher than 1.1 x batches 1-5;
- Car moderate AP after the last batch >= 95% of the offline run's.

Writes OUT/bench.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CLASSES = ("Car", "Pedestrian", "Cyclist")


def make(target: str, settings: dict) -> float:
    args = ["make", "--no-print-directory", "-C", str(REPO), target] + [f"{k}={v}" for k, v in settings.items()]
    print("+", " ".join(args[4:]), flush=True)
    start = time.time()
    subprocess.run(args, check=True)
    return time.time() - start


def fmt(v) -> str:
    return "  -  " if v is None else f"{v:5.1f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "bench-stream")
    parser.add_argument("--initial", type=int, default=200)
    parser.add_argument("--batch", type=int, default=100)
    parser.add_argument("--memory", type=int, default=100)
    parser.add_argument("--batches", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=2, help="SS3D++ rounds per batch")
    parser.add_argument("--initial-rounds", type=int, default=2)
    parser.add_argument("--offline-rounds", type=int, default=3)
    parser.add_argument("--val-scenes", type=int, default=100)
    parser.add_argument("--size", default="small")
    parser.add_argument("--pretrain-epochs", type=int, default=20)
    parser.add_argument("--train-epochs", type=int, default=3)
    parser.add_argument("--tiny", action="store_true", help="micro detector, 6 labeled scenes, 10 batches of 3, memory 3")
    args = parser.parse_args()
    if args.tiny:
        args.initial, args.batch, args.memory, args.rounds, args.initial_rounds, args.offline_rounds = 6, 3, 3, 2, 1, 2
        args.val_scenes, args.size, args.pretrain_epochs, args.train_epochs = 4, "micro", 1, 1
    settings = {"STREAM_RUN": args.out, "STREAM_INITIAL": args.initial, "STREAM_BATCH": args.batch, "STREAM_MEMORY": args.memory,
                "STREAM_BATCHES": args.batches, "STREAM_ROUNDS": args.rounds, "STREAM_INITIAL_ROUNDS": args.initial_rounds,
                "STREAM_OFFLINE_ROUNDS": args.offline_rounds, "VAL": f"synth:{args.val_scenes}", "SIZE": args.size,
                "PRETRAIN_EPOCHS": args.pretrain_epochs, "TRAIN_EPOCHS": args.train_epochs}
    if args.tiny:
        settings.update({"VARIANTS": 1, "BATCH": 2})
    seconds = {"offline": make("stream-offline", settings), "stream": make("stream", settings)}
    state = json.loads((args.out / "stream" / "stream.json").read_text())
    rows = state["batches"]
    print(f"\n{'batch':>5} | {'scenes':>6} | {'Car':>5} {'Ped':>5} {'Cyc':>5} | {'steps peak RSS (MiB)':>20} | {'tree peak':>9} | {'disk peak':>9} | {'s':>6}")
    for r in rows:
        print(f"{r['batch']:>5} | {r['scenes_seen']:>6} | {' '.join(fmt(r['ap'][c]) for c in CLASSES)} | {r['batch_peak_rss_steps_mib']:>20.0f} | "
              f"{r['peak_rss_mib']:>9.0f} | {r['peak_disk_mib']:>9.1f} | {r['seconds']:>6.0f}")
    offline = state.get("offline", {}).get("ap", {})
    print(f"{'offline':>5} | {rows[-1]['scenes_seen']:>6} | {' '.join(fmt(offline.get(c)) for c in CLASSES)} | (make stream-offline, "
          f"{args.offline_rounds} rounds on every scene)")
    result = {"settings": {k: str(v) for k, v in settings.items()}, "seconds": seconds, "batches": rows, "offline": state.get("offline")}
    streamed = [r for r in rows if r["batch"] >= 1]
    if len(streamed) >= 10:
        first = max(r["batch_peak_rss_steps_mib"] for r in streamed[:5])
        second = max(r["batch_peak_rss_steps_mib"] for r in streamed[:10])
        later = max(r["batch_peak_rss_steps_mib"] for r in streamed[5:10])
        tree5, tree10 = streamed[4]["peak_rss_mib"], streamed[9]["peak_rss_mib"]
        ok = later <= 1.1 * first
        print(f"\npeak RSS of the largest step: after 5 batches {first:.0f} MiB, after 10 batches {second:.0f} MiB "
              f"(batches 6-10: {later:.0f} MiB; target <= 1.1 x batches 1-5: {'met' if ok else 'MISSED'}); "
              f"whole stream process tree: {tree5:.0f} / {tree10:.0f} MiB")
        print(f"disk after 5 / 10 batches: peak {streamed[4]['peak_disk_mib']:.1f} / {streamed[9]['peak_disk_mib']:.1f} MiB, "
              f"kept {streamed[4]['kept_disk_mib']:.1f} / {streamed[9]['kept_disk_mib']:.1f} MiB")
        result["rss"] = {"after_5_mib": first, "after_10_mib": second, "batches_6_10_mib": later, "tree_after_5_mib": tree5,
                         "tree_after_10_mib": tree10, "target_met": ok}
    else:
        print(f"\n(only {len(streamed)} batches: peak RSS after 5 and 10 batches needs --batches 10)")
    car, ref = rows[-1]["ap"]["Car"], offline.get("Car")
    if car is not None and ref:
        share = car / ref
        print(f"Car moderate 3D AP R40 after the last batch: {car:.2f} vs offline {ref:.2f} = {100 * share:.1f}% "
              f"(target >= 95%: {'met' if share >= 0.95 else 'MISSED'})")
        result["car_share_of_offline"] = share
    print(f"wall time: offline {seconds['offline']:.0f} s, stream {seconds['stream']:.0f} s")
    (args.out / "bench.json").write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
