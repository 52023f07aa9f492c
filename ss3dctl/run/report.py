"""``report``: measure every round of a run against the hidden full ground truth (evaluation only).

Per round t:
- val AP: ``RUN/round-t/eval.json`` (written by ``ss3dctl eval`` in the loop; round 0 = pretrain);
- bank precision and recall per class: a bank instance is correct if its 3D IoU with a ground-truth
  box of its class is at least 0.7 (Car) / 0.5 (Pedestrian, Cyclist); recall is over the
  ground-truth boxes that hold at least one point;
- what the newly mined instances of round t are: correct, misplaced (on an object of their class,
  below the IoU), another class's object, or background (on no object at all);
- what round t retired from the bank (mine's self-correction) per class, and the share of those that
  were wrong against the truth (the same breakdown);
- removal by break-background: the share of the points of missing-annotated objects (ground-truth
  boxes no bank instance matches) that the broken scenes no longer hold (the paper reports 98%),
  and the share of background points (outside every ground-truth box) removed; and, over a set that
  does not shrink as the bank grows, the share of the unannotated objects' points still trained as
  background (neither under a bank box nor removed);
- the curated dataset of the round (``curate``): precision and recall per class, over all and per
  source (annotated, mined), of the annotated boxes with the round's bank, as ``curate`` makes it
  without a harvest (so over all the bank's figures); for the round ``RUN/curated`` was made from,
  its own ``summary.json`` figures instead (with the harvested source, if it harvested);
- the seconds each step of each round took: a step folder's ``manifest.json`` (or ``summary.json``)
  ``seconds``, training's ``train_summary.json``; else the gap between its file times and those of
  the artifact made before it (marked as estimated), else n/a.

The run's folders are those of :mod:`ss3dctl.run.layout`.

Writes ``RUN/report/report.json`` and PNGs: ``ap_rounds.png``, ``bank_quality.png`` (with RUN/curated
as stars at its round),
``stages.png`` (a scene before / after break-background / after compose) and copies nothing else:
all of them or none (they are drawn in a hidden temp folder, then moved into place).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ss3dctl.run.bank_quality import KINDS, box_accuracy, instance_kinds, retired_errors
from ss3dctl.errors import InputError
from ss3dctl.run.layout import PRED_PASSES, RunLayout, read_json
from ss3dctl.tables.common import CLASSES, SOURCE_SPARSE

MINED_KINDS = KINDS  # correct / misplaced / other class / background (ss3dctl.run.bank_quality.instance_kinds)


def mined_errors(bank_table, gt, round_: int) -> dict:
    """The instances a round added to the bank, per class, by kind (``MINED_KINDS``, see
    :func:`ss3dctl.run.bank_quality.instance_kinds`)."""
    added = np.asarray(bank_table.column("round_added").to_numpy()) == round_
    return instance_kinds(bank_table.filter(added), gt)


def removal_stats(sparse: Path, broken: Path, bank_table, gt) -> dict:
    """Share of missing-annotated objects' points and of background points break-background removed.

    ``missing_points_removed`` is over the objects missing from this round's bank, a set that shrinks
    as the bank grows, towards the objects the teacher finds least well; so it can fall while no
    object is treated worse. ``unannotated_points_as_background`` has a fixed denominator, the points
    of every class object without an annotation: the share of them left in the scene without a bank
    box (neither mined nor removed), i.e. what trains as background."""
    from ss3dctl.tables.dataset import iter_scenes
    from ss3dctl.geometry.inside import count_points_in_boxes, points_in_boxes
    from ss3dctl.geometry.iou import bev_iou
    from ss3dctl.tables.common import boxes_from_table

    broken_scenes = {s.scene_id: s.points for s in iter_scenes(broken)}
    bank_boxes = boxes_from_table(bank_table)
    bank_scenes = np.asarray(bank_table.column("scene_id").to_pylist(), dtype=object)
    real = np.array([l != "DontCare" for l in gt.label]) & np.isfinite(gt.boxes).all(axis=1)
    annotated = np.asarray(bank_table.column("source").to_pylist(), dtype=object) == SOURCE_SPARSE
    missing_before = missing_after = bg_before = bg_after = unannotated_before = 0
    for scene in iter_scenes(sparse):
        if scene.scene_id not in broken_scenes:
            raise InputError(f"{broken}: broken scene set lacks scene '{scene.scene_id}'")
        rows = np.nonzero((gt.scene_id == scene.scene_id) & real)[0]
        boxes = gt.boxes[rows]
        after_points = broken_scenes[scene.scene_id]
        in_bank = np.zeros(len(rows), dtype=bool)
        is_annotated = np.zeros(len(rows), dtype=bool)
        bi = np.nonzero(bank_scenes == scene.scene_id)[0]
        if len(bi) and len(rows):
            overlap = bev_iou(boxes, bank_boxes[bi]) >= 0.5
            in_bank = overlap.any(axis=1)
            is_annotated = overlap[:, annotated[bi]].any(axis=1)
        is_class = np.isin(gt.label[rows], list(CLASSES))
        unannotated = is_class & ~is_annotated
        missing = is_class & ~in_bank  # within unannotated: an annotation is a bank box
        if unannotated.any():
            counts = count_points_in_boxes(scene.points[:, :3], boxes[unannotated])  # each box's points, counted once
            unannotated_before += int(counts.sum())
            missing_before += int(counts[~in_bank[unannotated]].sum())
        if missing.any():
            missing_after += int(count_points_in_boxes(after_points[:, :3], boxes[missing]).sum())
        outside_before = points_in_boxes(scene.points[:, :3], boxes) < 0 if len(boxes) else np.ones(len(scene.points), bool)
        outside_after = points_in_boxes(after_points[:, :3], boxes) < 0 if len(boxes) else np.ones(len(after_points), bool)
        bg_before += int(outside_before.sum())
        bg_after += int(outside_after.sum())
    return {
        "missing_points": missing_before,
        "missing_points_removed": (1.0 - missing_after / missing_before) if missing_before else None,
        "background_points": bg_before,
        "background_points_removed": (1.0 - bg_after / bg_before) if bg_before else None,
        "unannotated_points": unannotated_before,
        "unannotated_points_as_background": (missing_after / unannotated_before) if unannotated_before else None,
    }


def scored_model(val_pred: Path) -> str | None:
    """Which checkpoint made a round's validation predictions (the loop's ``EVAL_MODEL``): the file
    stem its predictions' model id carries, e.g. ``teacher``; None when it made no box."""
    from ss3dctl.tables.predictions import scan_predictions

    model = scan_predictions(val_pred)[1]
    return None if model is None else model.split(":")[0]


def curated_of_round(layout: RunLayout, t: int, bank, gt) -> dict:
    """Round ``t``'s curated dataset against the truth (``all``, ``by_source``): ``RUN/curated``'s own
    figures if it was made from this round, else those of the annotated boxes and the bank as
    ``curate`` makes them without a harvest (``dataset`` None)."""
    from ss3dctl.run.bank_quality import accuracy_by_source
    from ss3dctl.steps.curate import bank_as_curated
    from ss3dctl.tables.common import SOURCE_ANNOTATED, SOURCE_MINED

    summary_path = layout.curated / "summary.json"
    if (layout.curated / "manifest.json").exists() and summary_path.exists():
        summary = read_json(summary_path)
        if isinstance(summary, dict) and summary.get("round") == t and isinstance(summary.get("truth"), dict):
            return {**summary["truth"], "dataset": str(layout.curated), "harvest_score": summary.get("harvest_score")}
    return {**accuracy_by_source(bank_as_curated(bank), gt, (SOURCE_ANNOTATED, SOURCE_MINED)), "dataset": None, "harvest_score": None}


def build_report(run: Path, sparse: Path | None = None) -> dict:
    from ss3dctl.eval.entry import ground_truth_table
    from ss3dctl.tables.boxes import boxes_from_arrow
    from ss3dctl.engine.shards import has_table
    from ss3dctl.tables.bank import read_bank_table

    layout = RunLayout(run)
    sparse = layout.sparse(sparse)
    layout.check_input("val")  # the eval.json files were scored on it: it must be the one run.json recorded
    if sparse is None or not has_table(sparse, "gt_boxes"):
        raise InputError(f"{layout.root}: need the sparse dataset with gt_boxes (run.json 'sparse' or --dataset)")
    gt = boxes_from_arrow(ground_truth_table(sparse))
    rounds = []
    for t, r in layout.rounds().items():
        entry: dict = {"round": t}
        if r.eval_json.exists():
            entry["val_ap"] = read_json(r.eval_json)
            if (r.val_pred / "manifest.json").exists():
                entry["scored_model"] = scored_model(r.val_pred)
        # With MINE=0 no round mines, and every round's bank is the sparse one; with TEMPORAL=1 it is
        # the refined one (layout.bank_dir, the settings read from the run folder), and the bank as mined is measured beside it.
        bank_dir = layout.bank_dir(t, sparse, mine=None, temporal=None)
        if bank_dir is not None and not has_table(bank_dir, "bank"):
            bank_dir = sparse
        if bank_dir is not None:
            bank = read_bank_table(bank_dir)  # the resolved, active bank (tables.bank)
            entry["bank"] = box_accuracy(bank, gt)
            if bank_dir == r.refined and has_table(r.mined, "bank"):
                entry["bank_before_refinement"] = box_accuracy(read_bank_table(r.mined), gt)
            if t >= 2 and (r.mined / "manifest.json").exists() and has_table(r.mined, "bank"):
                entry["retired"] = retired_errors(r.mined, gt, t)  # what the round's teacher retired, against the truth
            if t >= 2 and bank_dir != sparse:
                entry["mined"] = mined_errors(bank, gt, t)
            if (r.broken / "manifest.json").exists():
                entry["removal"] = removal_stats(sparse, r.broken, bank, gt)
            entry["curated"] = curated_of_round(layout, t, bank, gt)
        if r.thresholds.exists():
            classes = read_json(r.thresholds).get("classes", {})
            entry["thresholds"] = {c: {k: v for k, v in classes[c].items() if k != "histogram"} for c in CLASSES if c in classes}
        if (r.mined / "summary.json").exists() and "guards" in (mine_summary := read_json(r.mined / "summary.json")):
            entry["guards"] = mine_summary["guards"]  # what the clutter and weak-teacher guards stopped (ss3dctl.mining.guards)
            if mine_summary.get("retire_after", 1) > 1:  # unsupported but kept: mine --retire-after
                entry["on_probation"] = mine_summary["on_probation"]
        rounds.append(entry)
    seconds = step_seconds(layout)
    for entry in rounds:
        entry["seconds"] = seconds.get(entry["round"], {})
    return {"run": str(layout.root), "sparse": str(sparse), "rounds": rounds}


# The timed steps of a round, in loop order: (name shown, kind, path).
def _timed_steps(layout: RunLayout, t: int) -> list[tuple[str, str, Path]]:
    r = layout.round(t)
    if t == 0:
        steps = [("pretrain", "model", r.model)]
    else:
        steps = [(f"predict-{p}", "folder", r.pred(p)) for p in PRED_PASSES]
        steps += [("init-density", "file", layout.d0)] if t == 1 else [("mine", "folder", r.mined), ("refine-temporal", "folder", r.refined)]
        steps += [("break-background", "folder", r.broken), ("compose", "folder", r.composed), ("train", "model", r.model)]
    return steps + [("predict-val", "folder", r.val_pred), ("eval", "file", r.eval_json)]


def _marker(kind: str, path: Path) -> Path:
    """The file a step writes last (its mtime is when the step finished)."""
    if kind == "folder":
        return path / "manifest.json"
    if kind == "model":
        return path / "train_summary.json"
    return path


def _recorded_seconds(kind: str, path: Path) -> float | None:
    """Seconds a step recorded itself: a step folder's manifest or summary, training's summary or log."""
    def number(data, key):
        value = data.get(key) if isinstance(data, dict) else None
        return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None

    if kind == "folder":
        for name in ("manifest.json", "summary.json"):
            if (path / name).exists() and (value := number(read_json(path / name), "seconds")) is not None:
                return value
    elif kind == "model":
        if (path / "train_summary.json").exists() and (value := number(read_json(path / "train_summary.json"), "train_seconds")) is not None:
            return value
        log = path / "train_log.jsonl"
        if log.exists():
            import json

            try:
                epochs = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
            except ValueError as exc:
                raise InputError(f"{log}: not valid JSON lines ({exc})") from None
            values = [number(e, "seconds") for e in epochs]
            if values and None not in values:
                return sum(values)
    return None


def step_seconds(layout: RunLayout) -> dict[int, dict]:
    """Per round: ``{step: seconds or None}`` and ``estimated``, the steps timed by file times (the gap
    to the artifact finished just before, so only meaningful for a serial run)."""
    rounds = sorted(layout.rounds())
    finished = []  # (mtime, round, step)
    out: dict[int, dict] = {}
    for t in rounds:
        out[t] = {"steps": {}, "estimated": []}
        for name, kind, path in _timed_steps(layout, t):
            marker = _marker(kind, path)
            if marker.exists():
                out[t]["steps"][name] = _recorded_seconds(kind, path)
                finished.append((marker.stat().st_mtime, t, name))
    start = layout.run_json.stat().st_mtime if layout.run_json.exists() else None
    for mtime, t, name in sorted(finished):
        if out[t]["steps"][name] is None and start is not None:
            out[t]["steps"][name] = max(0.0, mtime - start)
            out[t]["estimated"].append(name)
        start = mtime
    return out


def format_rounds(report: dict) -> str:
    def f(v, pct=True):
        if v is None:
            return "  -  "
        return f"{100 * v:5.1f}" if pct else f"{v:5.1f}"

    head = ("round | Car/Ped/Cyc mod 3D AP R40 | bank P (Car/Ped/Cyc)  | bank R (Car/Ped/Cyc)  | bank n | missing pts removed | bg pts removed"
            " | unannotated pts as bg")
    lines = [head, "-" * len(head)]
    for r in report["rounds"]:
        ap = r.get("val_ap", {})
        aps = "/".join(f((ap.get(c, {}).get("3d", {}).get("R40", {}).get("moderate")), pct=False) for c in CLASSES) if ap else "   -   "
        bank = r.get("bank", {})
        p = "/".join(f(bank.get(c, {}).get("precision")) for c in CLASSES) if bank else "-"
        rc = "/".join(f(bank.get(c, {}).get("recall")) for c in CLASSES) if bank else "-"
        n = bank.get("all", {}).get("instances", "-") if bank else "-"
        rem = r.get("removal", {})
        lines.append(f"{r['round']:5d} | {aps:25s} | {p:21s} | {rc:21s} | {str(n):6s} | {f(rem.get('missing_points_removed')):>19s} | {f(rem.get('background_points_removed')):>14s}"
                     f" | {f(rem.get('unannotated_points_as_background')):>21s}")
    scored = [r for r in report["rounds"] if r.get("scored_model")]
    if scored:  # a run can mix them: EVAL_MODEL changed between rounds
        lines.append("val AP scored by: " + "  ".join(f"{r['round']} {r['scored_model']}" for r in scored))
    mined = [r for r in report["rounds"] if r.get("mined")]
    if mined:
        lines += ["", "mined in the round: correct / misplaced / other class / background"]
        for r in mined:
            cells = "   ".join(f"{c[:3]} " + "/".join(str(r["mined"][c][k]) for k in MINED_KINDS) for c in CLASSES)
            lines.append(f"{r['round']:5d} | {cells}")
    retired = [r for r in report["rounds"] if r.get("retired")]
    if retired:
        lines += ["", "retired in the round (teacher no longer supports): n / wrong against the truth (share)"]
        for r in retired:
            cells = "   ".join(f"{c[:3]} {r['retired'][c]['retired']}/{r['retired'][c]['wrong']} ({f(r['retired'][c]['wrong_share'])}%)"
                               for c in CLASSES)
            waiting = r.get("on_probation")
            lines.append(f"{r['round']:5d} | {cells}" + (" | on probation " + " ".join(f"{c[:3]} {waiting[c]}" for c in CLASSES) if waiting else ""))
    refined = [r for r in report["rounds"] if r.get("bank_before_refinement")]
    if refined:
        lines += ["", "bank P (Car/Ped/Cyc) as mined -> after refine-temporal (TEMPORAL=1)"]
        for r in refined:
            before, after = r["bank_before_refinement"], r["bank"]
            lines.append(f"{r['round']:5d} | " + "/".join(f(before.get(c, {}).get("precision")) for c in CLASSES) + " -> "
                         + "/".join(f(after.get(c, {}).get("precision")) for c in CLASSES))
    return "\n".join(lines + format_curated(report) + format_guards(report) + format_seconds(report))


def format_curated(report: dict) -> list[str]:
    """Per round and source: the curated dataset's precision / recall per class (``*``: RUN/curated's own figures)."""
    rows = [r for r in report["rounds"] if r.get("curated")]
    if not rows:
        return []

    def pct(v):
        return "  -  " if v is None else f"{100 * v:5.1f}"

    lines = ["", "curated dataset: precision / recall % (Car | Ped | Cyc); * = RUN/curated (else the annotated boxes and the bank)"]
    for r in rows:
        cur = r["curated"]
        mark = "*" if cur.get("dataset") else " "
        sources = [(n, acc) for n, acc in cur["by_source"].items() if n != "harvested" or cur.get("harvest_score") is not None]
        for name, acc in (("all", cur["all"]), *sources):
            lines.append(f"{r['round']:4d}{mark} | {name:9s} | " + " | ".join(f"{pct(acc[c]['precision'])}/{pct(acc[c]['recall'])}" for c in CLASSES))
    return lines


def format_guards(report: dict) -> list[str]:
    """Per mining round and class: new candidates the clutter guard rejected, and the weak-teacher
    guard's decision with the teacher's recall of the annotated boxes (mine's summary.json)."""
    rows = [r for r in report["rounds"] if r.get("guards")]
    if not rows:
        return []
    lines = ["", "guards: clutter rejected | teacher recall of annotated boxes -> mines? (withheld)"]
    for r in rows:
        g, cells = r["guards"], []
        for c in CLASSES:
            t = g["teacher"].get(c, {})
            recall = "-" if t.get("recall") is None else f"{100 * t['recall']:.0f}%"
            decision = "yes" if t.get("mine", True) else f"NO ({t.get('withheld', 0)})"
            cells.append(f"{c[:3]} {sum(g['clutter_rejected'].get(c, {}).values())} | {recall} -> {decision}")
        lines.append(f"{r['round']:5d} | " + "   ".join(cells))
    return lines


def format_seconds(report: dict) -> list[str]:
    """The seconds each step of each round took (~: estimated from file times; -: not run; n/a: unknown)."""
    names = []
    for r in report["rounds"]:
        names += [n for n in r.get("seconds", {}).get("steps", {}) if n not in names]
    if not names:
        return []
    order = ["pretrain", *(f"predict-{p}" for p in PRED_PASSES), "init-density", "mine", "refine-temporal", "break-background", "compose", "train",
             "predict-val", "eval"]
    names.sort(key=lambda n: order.index(n) if n in order else len(order))
    lines = ["", "seconds per step (~ estimated from file times)", "round | " + " | ".join(names) + " | total"]
    for r in report["rounds"]:
        timing = r.get("seconds", {})
        steps, estimated = timing.get("steps", {}), set(timing.get("estimated", []))
        cells = []
        for n in names:
            v = steps.get(n, "-")
            text = "-" if v == "-" else ("n/a" if v is None else f"{'~' if n in estimated else ''}{v:.1f}")
            cells.append(f"{text:>{len(n)}s}")
        known = [v for v in steps.values() if isinstance(v, (int, float))]
        lines.append(f"{r['round']:5d} | " + " | ".join(cells) + f" | {sum(known):5.1f}")
    return lines


def write_report(run: Path, sparse: Path | None = None) -> dict:
    """Build the report and write RUN/report: every output or, on failure, nothing (the previous
    report is left as it was)."""
    from ss3dctl.engine.lock import OutputLock

    layout = RunLayout(run)
    report = build_report(layout.root, sparse)
    final = layout.report
    with OutputLock(final):  # one report writer at a time (ss3dctl.engine.lock)
        _publish_report(report, layout, final)
    return report


def _publish_report(report: dict, layout: RunLayout, final: Path) -> None:
    from ss3dctl.engine.shards import atomic_write_json

    tmp = Path(tempfile.mkdtemp(prefix=".report-", dir=layout.root))  # same file system: moves are renames
    try:
        plot_rounds(report, tmp)
        plot_stages(layout.root, Path(report["sparse"]), tmp)
        names = sorted(p.name for p in tmp.glob("*.png"))
        report["pictures"] = [str(final / n) for n in names]
        atomic_write_json(tmp / "report.json", report)
        final.mkdir(exist_ok=True)
        # Pictures of an earlier report this one does not draw would be stale: remove them.
        for old in final.glob("*.png"):
            if old.name in REPORT_PICTURES and old.name not in names:
                old.unlink()
        for name in names + ["report.json"]:  # report.json last: it lists the pictures
            os.replace(tmp / name, final / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


REPORT_PICTURES = ("ap_rounds.png", "bank_quality.png", "stages.png")


def plot_rounds(report: dict, out: Path) -> None:
    from ss3dctl.viz.bev import CLASS_COLOURS, _pyplot, save_png

    plt = _pyplot()
    rounds = report["rounds"]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for c in CLASSES:
        xs, ys = [], []
        for r in rounds:
            v = r.get("val_ap", {}).get(c, {}).get("3d", {}).get("R40", {}).get("moderate")
            if v is not None:
                xs.append(r["round"])
                ys.append(v)
        if xs:
            ax.plot(xs, ys, "o-", color=CLASS_COLOURS[c], label=c)
    ax.set_xlabel("round (0 = pretrain on sparse labels)")
    ax.set_ylabel("moderate 3D AP R40 (%)")
    ax.set_title("val AP across rounds")
    _legend_or_note(ax, "no round evaluated yet")
    save_png(fig, out / "ap_rounds.png")

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    for key, ax in zip(("precision", "recall"), axes):
        for c in CLASSES:
            xs = [r["round"] for r in rounds if r.get("bank", {}).get(c, {}).get(key) is not None]
            ys = [100 * r["bank"][c][key] for r in rounds if r.get("bank", {}).get(c, {}).get(key) is not None]
            if xs:
                ax.plot(xs, ys, "o-", color=CLASS_COLOURS[c], label=c)
        # The curated dataset RUN/curated (with its harvest, if any) as stars at its round.
        label = "RUN/curated"
        for r in rounds:
            if (r.get("curated") or {}).get("dataset"):
                for c in CLASSES:
                    if (v := r["curated"]["all"][c][key]) is not None:
                        ax.plot([r["round"]], [100 * v], "*", color=CLASS_COLOURS[c], markersize=12, markeredgecolor="black", label=label)
                        label = None
        ax.set_xlabel("round")
        ax.set_ylabel(f"bank {key} (%)")
        ax.set_ylim(0, 105)
        _legend_or_note(ax, "no bank yet (round 1 on)")
    save_png(fig, out / "bank_quality.png")


def _legend_or_note(ax, note: str) -> None:
    """A legend of the plotted classes; with nothing plotted (a run with only round 0), a note instead,
    since ``legend()`` on an axis without labelled artists warns on stderr."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    else:
        ax.text(0.5, 0.5, note, ha="center", va="center", transform=ax.transAxes, color="grey")


def plot_stages(run: Path, sparse: Path, out: Path) -> Path | None:
    """A scene of the last round: original (with hidden truth), broken (with bank), composed."""
    from ss3dctl.tables.boxes import boxes_from_arrow
    from ss3dctl.engine.shards import has_table, read_table
    from ss3dctl.viz.view import find_scene
    from ss3dctl.viz.bev import BoxLayer, bev_panels_png

    rounds = [r for r in RunLayout(run).rounds().values() if has_table(r.composed, "scenes")]
    if not rounds:
        return None
    r = rounds[-1]
    composed_ids = read_table(r.composed, "scenes", columns=["scene_id"]).column("scene_id").to_pylist()
    first = composed_ids[0]
    sid = first.split("#")[0]
    original = find_scene(sparse, sid)
    broken = find_scene(r.broken, sid)
    composed = find_scene(r.composed, first)
    gt = boxes_from_arrow(read_table(sparse, "gt_boxes"))
    g = gt.take(np.nonzero((gt.scene_id == sid) & np.isin(gt.label, list(CLASSES)))[0])
    bb = boxes_from_arrow(read_table(r.broken, "boxes"))
    b = bb.take(np.nonzero(bb.scene_id == sid)[0])
    cb = boxes_from_arrow(read_table(r.composed, "boxes"))
    c = cb.take(np.nonzero(cb.scene_id == first)[0])
    path = out / "stages.png"
    return bev_panels_png(path, [
        (f"{sid}: scene + hidden truth", original.points, [BoxLayer("truth", g.boxes, list(g.label), linestyle=":")]),
        (f"round {r.t}: broken + bank", broken.points, [BoxLayer("bank", b.boxes, list(b.label))]),
        (f"composed {first}", composed.points, [BoxLayer("boxes", c.boxes, list(c.label))]),
    ])
