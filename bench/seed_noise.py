"""Run-to-run noise of `make bench`: the final table's numbers for each run seed and their spread.

``bench_loop.py --seeds N`` repeats the whole experiment - SS3D++ for all its rounds and the
full-label reference for its own - with ``RUN_SEED`` 1 .. N-1 (ss3dctl/run/settings.py: pretraining's
initial weights and order, the augmented passes, compose and training), on the same training
scenes, validation scenes and sparse split. That is what rerunning one experiment changes, and
the errors a round makes feed the next round's mining, so the whole run is repeated rather than
its last round: a last round retrained alone would leave out the noise that rounds pass on. The
spread (max - min over seeds; for two seeds the absolute difference) per class is the noise a
change of one setting has to exceed. Nothing here runs a step.
"""

from __future__ import annotations

CLASSES = ("Car", "Pedestrian", "Cyclist")
SHORT = {"Car": "Car", "Pedestrian": "Ped", "Cyclist": "Cyc"}


def _moderate(ap: dict | None, label: str) -> float | None:
    return ((ap or {}).get(label, {}).get("3d", {}).get("R40", {}) or {}).get("moderate")


def final_numbers(report: dict, full_eval: dict) -> dict:
    """One seed's final numbers: SS3D++'s last round (moderate 3D AP R40, bank precision and
    recall in percent, its share of the full-label reference) and the reference's last round."""
    last = report["rounds"][-1]
    bank = last.get("bank") or {}
    out: dict[str, dict] = {"ss3d_ap": {}, "full_ap": {}, "share_of_full": {}, "bank_precision": {}, "bank_recall": {}}
    for c in CLASSES:
        s, f = _moderate(last.get("val_ap"), c), _moderate(full_eval, c)
        out["ss3d_ap"][c], out["full_ap"][c] = s, f
        out["share_of_full"][c] = None if s is None or not f else 100.0 * s / f
        for key, name in (("precision", "bank_precision"), ("recall", "bank_recall")):
            v = (bank.get(c) or {}).get(key)
            out[name][c] = None if v is None else 100.0 * float(v)
    return out


def spread(per_seed: list[dict]) -> dict:
    """Per metric and class: max - min over the seeds (None where a seed lacks the number)."""
    out: dict[str, dict] = {}
    for metric in per_seed[0]:
        out[metric] = {}
        for c in CLASSES:
            vals = [s[metric][c] for s in per_seed]
            out[metric][c] = None if len(vals) < 2 or any(v is None for v in vals) else max(vals) - min(vals)
    return out


_LABELS = {"ss3d_ap": "SS3D++ AP (moderate 3D)", "full_ap": "full-label AP", "share_of_full": "SS3D++ / full (%)",
           "bank_precision": "bank precision (%)", "bank_recall": "bank recall (%)"}


def format_noise(per_seed: list[dict], seeds: list[int]) -> str:
    """The table: for each metric and class the value of every seed and the spread."""
    cell = lambda v: "    -" if v is None else f"{v:5.1f}"  # noqa: E731
    d = spread(per_seed)
    head = f"{'final round':24s}" + "".join(f"| {SHORT[c]:3s} " + " ".join(f"{'s' + str(k):>5s}" for k in seeds) + " spread " for c in CLASSES)
    lines = [f"run-to-run noise: the same experiment with RUN_SEED {', '.join(map(str, seeds))} (training scenes, validation "
             "scenes and sparse split the same); spread = max - min", head, "-" * len(head)]
    for metric, label in _LABELS.items():
        cells = "".join("|     " + " ".join(cell(s[metric][c]) for s in per_seed) + f"  {cell(d[metric][c])} " for c in CLASSES)
        lines.append(f"{label:24s}{cells}")
    return "\n".join(lines)
