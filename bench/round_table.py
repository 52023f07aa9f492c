"""The per-round table of `make bench` and its targets, from a run's ``report/report.json``;
the headline rows: the final AP beside the curated dataset's precision and recall per class (from
``RUN/curated/summary.json``) against the target recall >= 85% at precision >= 95%.

One row per round: moderate 3D AP R40 per class, bank precision / recall per class, instances retired
that round per class, break-background's removal recall of the missing-annotated objects' points,
the share of all unannotated objects' points still trained as background (a denominator that does
not shrink as the bank grows, ``report.removal_stats``), seconds of the round's steps. The targets
are checked on the same numbers; nothing here runs a step.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

CLASSES = ("Car", "Pedestrian", "Cyclist")
SHORT = {"Car": "Car", "Pedestrian": "Ped", "Cyclist": "Cyc"}

# The targets of `make bench` (T = 10 on the street world).
MAX_FALL = 1.0  # moderate 3D AP points, from round 2 on, round to round
SHARE_OF_FULL = {"Car": 0.97, "Pedestrian": 0.90, "Cyclist": 0.90}
ABOVE_SPARSE = 10.0  # points above one box per scene
BANK_PRECISION, BANK_RECALL = 0.95, 0.85
# The target for the curated dataset (RUN/curated), per class: recall >= 85% at precision >= 95%.
CURATED_PRECISION, CURATED_RECALL = 0.95, 0.85
REMOVAL = 0.98
BENCH_MINUTES = 150.0


def moderate(val_ap: dict | None, label: str) -> float | None:
    return ((val_ap or {}).get(label, {}).get("3d", {}).get("R40", {}) or {}).get("moderate")


def train_steps(model_dir: Path) -> int | None:
    """Optimizer steps one training call made: epochs x ceil(scenes / batch size), from its summary
    and config (None where the folder lacks them)."""
    try:
        summary = json.loads((Path(model_dir) / "train_summary.json").read_text())
        config = json.loads((Path(model_dir) / "train_config.json").read_text())["train_config"]
        return int(summary["epochs"]) * math.ceil(int(summary["scenes"]) / int(config["batch_size"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def run_steps(run: Path, rounds: int) -> int | None:
    """Optimizer steps of a whole run: round 0's pretraining plus every round's training."""
    steps = [train_steps(Path(run) / f"round-{t:02d}" / "model") for t in range(rounds + 1)]
    return None if any(s is None for s in steps) else sum(steps)


def recorded_seconds(*runs: dict[int, dict]) -> float:
    """The seconds that steps recorded themselves, over runs given as ``report.step_seconds`` dicts
    (both of the bench's runs). Steps timed only by file times are left out: their gap would count
    any pause between two calls of a resumed bench. Unlike one call's wall time, it counts the rounds
    a resumed bench reused."""
    return sum(float(v) for run in runs for r in run.values() for name, v in r.get("steps", {}).items()
               if v is not None and name not in r.get("estimated", ()))


def _cell(v, fmt="{:6.2f}", width=6) -> str:
    return " " * (width - 1) + "-" if v is None else fmt.format(v)


def round_rows(report: dict) -> list[dict]:
    """Plain numbers per round from ``report.json`` (what the table prints and the targets read)."""
    rows = []
    for r in report["rounds"]:
        bank = r.get("bank") or {}
        retired = r.get("retired") or {}
        removal = r.get("removal") or {}
        steps = (r.get("seconds") or {}).get("steps") or {}
        rows.append({
            "round": int(r["round"]),
            "ap": {c: moderate(r.get("val_ap"), c) for c in CLASSES},
            "precision": {c: (bank.get(c) or {}).get("precision") for c in CLASSES},
            "recall": {c: (bank.get(c) or {}).get("recall") for c in CLASSES},
            "retired": {c: (retired.get(c) or {}).get("retired") for c in CLASSES},
            "removal": removal.get("missing_points_removed"),
            "as_background": removal.get("unannotated_points_as_background"),
            "seconds": sum(float(v) for v in steps.values()) if steps else None,
        })
    return rows


def format_rounds(rows: list[dict]) -> str:
    head = (f"{'round':>5} | " + " ".join(f"{SHORT[c]:>6}" for c in CLASSES) + " | bank P " + " ".join(f"{SHORT[c]:>5}" for c in CLASSES)
            + " | bank R " + " ".join(f"{SHORT[c]:>5}" for c in CLASSES) + " | retired " + " ".join(f"{SHORT[c]:>4}" for c in CLASSES)
            + " | removal | as bg | s")
    lines = ["moderate 3D AP R40, bank precision / recall (share), instances retired, removal recall,"
             " unannotated objects' points left as background, seconds per round", head, "-" * len(head)]
    for r in rows:
        pct = lambda v: _cell(None if v is None else 100 * v, "{:5.1f}", 5)  # noqa: E731
        lines.append(
            f"{r['round']:>5} | " + " ".join(_cell(r["ap"][c]) for c in CLASSES)
            + " |        " + " ".join(pct(r["precision"][c]) for c in CLASSES)
            + " |        " + " ".join(pct(r["recall"][c]) for c in CLASSES)
            + " |         " + " ".join(_cell(r["retired"][c], "{:4d}", 4) for c in CLASSES)
            + f" | {_cell(None if r['removal'] is None else 100 * r['removal'], '{:6.2f}', 6)}%"
            + f" | {_cell(None if r['as_background'] is None else 100 * r['as_background'], '{:5.2f}', 5)}%"
            + f" | {_cell(r['seconds'], '{:.0f}', 1)}")
    return "\n".join(lines)


def check_targets(rows: list[dict], full_ap: dict, sparse_ap: dict, minutes: float | None) -> list[tuple[str, bool | None, str]]:
    """(target, met (None: not measurable), the numbers behind it) for each of `make bench`'s targets."""
    out = []
    falls = [(c, rows[k - 1]["round"], rows[k]["round"], rows[k - 1]["ap"][c] - rows[k]["ap"][c])
             for k in range(1, len(rows)) if rows[k - 1]["round"] >= 2 for c in CLASSES
             if rows[k]["ap"][c] is not None and rows[k - 1]["ap"][c] is not None]
    worst = max(falls, key=lambda f: f[3], default=None)
    out.append((f"from round 2 on no class falls by more than {MAX_FALL:g} AP", None if worst is None else worst[3] <= MAX_FALL,
                "fewer than 2 rounds from round 2 on" if worst is None else f"largest fall {worst[3]:.2f} ({worst[0]}, round {worst[1]} -> {worst[2]})"))
    final = rows[-1]
    for c in CLASSES:
        f, s, v = full_ap.get(c), sparse_ap.get(c), final["ap"][c]
        if None in (f, s, v) or not f:
            out.append((f"{c}: >= {100 * SHARE_OF_FULL[c]:.0f}% of full labels and >= {ABOVE_SPARSE:g} above sparse", None, "not measured"))
            continue
        ok = v >= SHARE_OF_FULL[c] * f and v - s >= ABOVE_SPARSE
        out.append((f"{c}: >= {100 * SHARE_OF_FULL[c]:.0f}% of full labels and >= {ABOVE_SPARSE:g} above sparse", ok,
                    f"{v:.2f} = {100 * v / f:.1f}% of {f:.2f}, {v - s:+.2f} vs sparse {s:.2f}"))
    for c in CLASSES:
        p, r = final["precision"][c], final["recall"][c]
        out.append((f"{c}: final bank precision >= {100 * BANK_PRECISION:.0f}%, recall >= {100 * BANK_RECALL:.0f}%",
                    None if p is None or r is None else (p >= BANK_PRECISION and r >= BANK_RECALL),
                    "not measured" if p is None or r is None else f"precision {100 * p:.1f}%, recall {100 * r:.1f}%"))
    removals = [(r["round"], r["removal"]) for r in rows if r["removal"] is not None]
    low = min(removals, key=lambda x: x[1], default=None)
    out.append((f"break-background removes >= {100 * REMOVAL:.0f}% of the missing-annotated points (every round)",
                None if low is None else low[1] >= REMOVAL, "not measured" if low is None else f"lowest {100 * low[1]:.2f}% (round {low[0]})"))
    out.append((f"the whole bench within {BENCH_MINUTES:g} minutes", None if minutes is None else minutes <= BENCH_MINUTES,
                "not measured" if minutes is None else f"{minutes:.1f} min"))
    return out


def curated_rows(summary: dict | None) -> dict | None:
    """Per class, the curated dataset's boxes, precision and recall against the hidden truth, from
    ``RUN/curated/summary.json`` (None without one, or where the split holds no truth)."""
    truth = (summary or {}).get("truth")
    if not truth:
        return None
    return {c: {"boxes": (summary["boxes"].get("all") or {}).get(c), "precision": truth["all"][c]["precision"],
                "recall": truth["all"][c]["recall"]} for c in CLASSES}


def format_headline(name: str, ap: dict, curated: dict | None, summary: dict | None = None) -> str:
    """The headline rows: per class the final round's moderate 3D AP R40 beside the curated
    dataset's precision and recall, and whether it meets the target (recall >= 85% at precision >= 95%)."""
    pct = lambda v: "    -" if v is None else f"{100 * v:5.1f}"  # noqa: E731
    where = "" if not summary else f" (RUN/curated: round {summary.get('round')}" + (
        f", harvest >= {summary['harvest_score']:g})" if summary.get("harvest_score") is not None else ")")
    lines = [f"headline: {name}, moderate 3D AP R40 and the curated dataset{where}",
             f"{'class':10s} | AP R40 | curated P % | curated R % | boxes | target: R >= {100 * CURATED_RECALL:.0f}% at P >= {100 * CURATED_PRECISION:.0f}%"]
    for c in CLASSES:
        row = (curated or {}).get(c) or {}
        ok = None if row.get("precision") is None or row.get("recall") is None else (
            row["precision"] >= CURATED_PRECISION and row["recall"] >= CURATED_RECALL)
        verdict = {True: "met", False: "MISSED", None: "not measured"}[ok]
        lines.append(f"{c:10s} | {_cell(ap.get(c))} | {pct(row.get('precision')):>11s} | {pct(row.get('recall')):>11s} | "
                     f"{str(row.get('boxes', '-')):>5s} | {verdict}")
    return "\n".join(lines)


def curated_targets(curated: dict | None) -> list[tuple[str, bool | None, str]]:
    """The curated dataset's target per class, in :func:`check_targets`' form."""
    out = []
    for c in CLASSES:
        row = (curated or {}).get(c) or {}
        p, r = row.get("precision"), row.get("recall")
        out.append((f"{c}: curated dataset recall >= {100 * CURATED_RECALL:.0f}% at precision >= {100 * CURATED_PRECISION:.0f}%",
                    None if p is None or r is None else (p >= CURATED_PRECISION and r >= CURATED_RECALL),
                    "not measured" if p is None or r is None else f"precision {100 * p:.1f}%, recall {100 * r:.1f}%"))
    return out


def format_targets(results: list[tuple[str, bool | None, str]]) -> str:
    word = {True: "met", False: "MISSED", None: "not measured"}
    return "\n".join(f"  {word[ok]:>12}: {name} ({numbers})" for name, ok, numbers in results)


def format_curve(name: str, curve: list[tuple[int, dict]], steps: int | None) -> str:
    """A detector's AP by round (the full-label reference's: has it plateaued at its budget?)."""
    lines = [f"{name}: moderate 3D AP R40 by round" + ("" if steps is None else f" ({steps} optimizer steps in all)")]
    for t, ap in curve:
        lines.append(f"  round {t:>2}: " + "  ".join(f"{SHORT[c]} {_cell(ap.get(c))}" for c in CLASSES))
    if len(curve) >= 2:
        last = {c: (curve[-1][1].get(c), curve[-2][1].get(c)) for c in CLASSES}
        gains = [f"{SHORT[c]} {a - b:+.2f}" for c, (a, b) in last.items() if a is not None and b is not None]
        lines.append("  last round's change: " + ", ".join(gains))
    return "\n".join(lines)
