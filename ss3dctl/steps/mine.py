"""``mine``: confident missing-annotated instance mining (SS3D++ Algorithm 2; rounds t > 1).

Candidates are the teacher's plain predictions on P_i that do not overlap an annotated box or an
instance already in the bank. Three criteria, each switchable for ablations, select among them:

- DLF, dynamic loss-based filtering: the candidate's classification loss must be below lambda_u,
  set per class at the histogram breakpoint of the candidates' losses;
- DCS, dynamic consistency-guided suppression: the candidate mapped through the scene's global
  augmentation A, A(r), is paired with the best-overlapping same-class prediction on A(P_i), r~;
  the regression loss 1 - IoU3D(A(r), r~) must be below lambda_v, set per class the same way;
- DCF, density-aware curriculum filtering: the candidate must hold at least
  lambda_k(t) = max(d_min, d0 - (d0 - d_min) t / T_down) points, T_down = 4/5 of the rounds.

Each adaptive threshold is capped by an absolute bound (``max_cls_loss``, ``max_reg_loss``): the
breakpoint follows the teacher's loss distribution, and a weak teacher's distribution is a broad
hump whose steepest fall can sit far to the right, admitting nearly every candidate. The caps keep
"confident" meaning confident: by default a mined box scores at least ~0.5 and pairs with its
augmented twin at IoU >= 0.5. A strong teacher's breakpoints lie below them, so they do not bind.

Selected instances join the bank with their points in the box frame, the round, the score and each
criterion's value; nothing already in the bank is replaced or dropped, so the bank only grows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from ss3dctl.errors import InputError, StepOrderError
from ss3dctl.schema import CLASSES, SOURCE_PSEUDO
from ss3dctl.records import bank_to_table
from ss3dctl.shards import StepOutput, boxes_from_table, read_table

DEFAULT_D_MIN: tuple[tuple[str, float], ...] = (("Car", 10.0), ("Pedestrian", 5.0), ("Cyclist", 5.0))


@dataclass(frozen=True)
class MineConfig:
    round: int
    total_rounds: int
    use_dlf: bool = True
    use_dcs: bool = True
    use_dcf: bool = True
    min_score: float = 0.1  # candidates below this score are not considered at all
    max_cls_loss: float = 0.6931471805599453  # lambda_u never above -ln(0.5): a mined box scores >= ~0.5
    max_reg_loss: float = 0.5  # lambda_v never above 0.5: paired IoU >= 0.5
    teacher_id: str | None = None  # model id the predictions must carry (None: plain and aug just agree)
    overlap_iou: float = 0.1  # BEV IoU above which a candidate is "already known"
    bins: int = 20
    d_min: tuple[tuple[str, float], ...] = DEFAULT_D_MIN
    down_fraction: float = 0.8


@dataclass
class Candidates:
    scene_id: list = field(default_factory=list)
    label: list = field(default_factory=list)
    boxes: list = field(default_factory=list)
    score: list = field(default_factory=list)
    cls_loss: list = field(default_factory=list)
    consistency: list = field(default_factory=list)
    num_points: list = field(default_factory=list)
    points: list = field(default_factory=list)  # in the box frame


def read_d0(path: Path) -> dict[str, float]:
    path = Path(path)
    if not path.exists():
        raise StepOrderError(f"{path}: no initial density d0; run `ss3dctl init-density` after pretrain")
    try:
        d0 = json.loads(path.read_text())["d0"]
        return {c: float(d0[c]) for c in CLASSES}
    except (ValueError, KeyError, TypeError):
        raise InputError(f"{path}: not an init-density file (needs d0 per class)") from None


def paired_consistency(boxes: np.ndarray, labels: np.ndarray, augment: dict | None, aug_pred) -> np.ndarray:
    """Best 3D IoU between A(r) and a same-class prediction on A(P); 0 where nothing pairs."""
    from ss3dctl.geometry.augment import GlobalAugment
    from ss3dctl.geometry.iou import iou3d

    out = np.zeros(len(boxes), np.float64)
    if aug_pred is None or len(aug_pred) == 0 or augment is None or len(boxes) == 0:
        return out
    mapped = GlobalAugment.from_dict(augment).apply_boxes(boxes)
    iou = iou3d(mapped, aug_pred.boxes)
    same = labels[:, None] == aug_pred.labels[None, :]
    iou = np.where(same, iou, 0.0)
    return iou.max(axis=1)


def collect_candidates(dataset: Path, bank_table: pa.Table, plain: dict, aug: dict, config: MineConfig) -> tuple[Candidates, dict]:
    """Every new candidate with its three criterion values (nothing selected yet)."""
    from ss3dctl.geometry.boxes import points_to_box_frame
    from ss3dctl.geometry.inside import points_in_boxes
    from ss3dctl.geometry.iou import bev_iou
    from ss3dctl.progress import progress
    from ss3dctl.records import scenes_from_arrow
    from ss3dctl.shards import list_shards, read_shard

    known_tables = [read_table(dataset, "boxes")]
    known: dict[str, list[np.ndarray]] = {}
    for table in known_tables + [bank_table]:
        if table.num_rows == 0:
            continue
        b = boxes_from_table(table)
        for sid, box in zip(table.column("scene_id").to_pylist(), b):
            known.setdefault(sid, []).append(box)
    cand = Candidates()
    dropped = {"below_min_score": 0, "overlaps_known": 0, "not_a_class": 0}
    for path in progress(list_shards(dataset, "scenes"), desc="mine", unit="shard"):
        for scene in scenes_from_arrow(read_shard(path, "scenes")):
            p = plain.get(scene.scene_id)
            if p is None or len(p) == 0:
                continue
            keep = p.scores >= config.min_score
            dropped["below_min_score"] += int((~keep).sum())
            is_class = np.array([lbl in CLASSES for lbl in p.labels], dtype=bool)
            dropped["not_a_class"] += int((keep & ~is_class).sum())
            keep &= is_class
            rows = np.nonzero(keep)[0]
            if scene.scene_id in known and len(rows):
                iou = bev_iou(p.boxes[rows], np.stack(known[scene.scene_id]))
                new = iou.max(axis=1) <= config.overlap_iou
                dropped["overlaps_known"] += int((~new).sum())
                rows = rows[new]
            if len(rows) == 0:
                continue
            boxes = p.boxes[rows]
            a = aug.get(scene.scene_id)
            consistency = paired_consistency(boxes, p.labels[rows], a.augment if a is not None else None, a)
            owner = points_in_boxes(scene.points[:, :3], boxes)
            for j, r in enumerate(rows):
                local = points_to_box_frame(scene.points[owner == j], boxes[j]).astype(np.float32)
                cand.scene_id.append(scene.scene_id)
                cand.label.append(p.labels[r])
                cand.boxes.append(boxes[j])
                cand.score.append(float(p.scores[r]))
                cand.cls_loss.append(float(p.cls_loss[r]))
                cand.consistency.append(float(consistency[j]))
                cand.num_points.append(len(local))
                cand.points.append(local)
    return cand, dropped


def select(cand: Candidates, d0: dict[str, float], config: MineConfig) -> tuple[np.ndarray, dict]:
    """Boolean mask of selected candidates and the per-class thresholds/histograms behind it."""
    from ss3dctl.curriculum import density_threshold, histogram_breakpoint

    labels = np.asarray(cand.label, dtype=object)
    loss = np.asarray(cand.cls_loss, np.float64)
    reg = 1.0 - np.asarray(cand.consistency, np.float64)
    density = np.asarray(cand.num_points, np.float64)
    selected = np.ones(len(labels), dtype=bool)
    d_min = dict(config.d_min)
    loss_hi = float(-np.log(max(config.min_score, 1e-6)))
    report = {}
    for c in CLASSES:
        m = labels == c
        entry = {"candidates": int(m.sum())}
        dlf = histogram_breakpoint(loss[m], bins=config.bins, value_range=(0.0, loss_hi))
        dcs = histogram_breakpoint(reg[m], bins=config.bins, value_range=(0.0, 1.0))
        lam_k = density_threshold(d0[c], d_min.get(c, 5.0), config.round, config.total_rounds, config.down_fraction)
        lam_u = min(dlf.threshold, config.max_cls_loss)
        lam_v = min(dcs.threshold, config.max_reg_loss)
        pass_u = loss < lam_u
        pass_v = reg < lam_v
        pass_k = density >= lam_k
        entry["dlf"] = {"enabled": config.use_dlf, "lambda_u": lam_u, "breakpoint": dlf.threshold, "capped": bool(dlf.threshold > lam_u),
                        "passed": int((m & pass_u).sum()), "histogram": dlf.to_dict()}
        entry["dcs"] = {"enabled": config.use_dcs, "lambda_v": lam_v, "breakpoint": dcs.threshold, "capped": bool(dcs.threshold > lam_v),
                        "passed": int((m & pass_v).sum()), "histogram": dcs.to_dict()}
        entry["dcf"] = {"enabled": config.use_dcf, "lambda_k": lam_k, "d0": d0[c], "d_min": d_min.get(c, 5.0), "passed": int((m & pass_k).sum())}
        mask = m.copy()
        if config.use_dlf:
            mask &= pass_u
        if config.use_dcs:
            mask &= pass_v
        if config.use_dcf:
            mask &= pass_k
        selected[m] = mask[m]
        entry["selected"] = int(mask.sum())
        report[c] = entry
    return selected, report


def suppress_overlaps(cand: Candidates, selected: np.ndarray, overlap_iou: float) -> np.ndarray:
    """Among selected candidates of one scene keep the higher-score one of any overlapping pair."""
    from ss3dctl.geometry.iou import bev_iou

    ids = np.asarray(cand.scene_id, dtype=object)
    scores = np.asarray(cand.score)
    out = selected.copy()
    for sid in set(ids[selected]):
        rows = np.nonzero(selected & (ids == sid))[0]
        rows = rows[np.argsort(-scores[rows], kind="stable")]
        boxes = np.stack([cand.boxes[i] for i in rows])
        iou = bev_iou(boxes, boxes)
        kept: list[int] = []
        for a in range(len(rows)):
            if any(iou[a, b] > overlap_iou for b in kept):
                out[rows[a]] = False
            else:
                kept.append(a)
    return out


def mine(dataset: Path, bank: Path, plain_pred: Path, aug_pred: Path, d0_path: Path, out_dir: Path, config: MineConfig) -> dict:
    """Algorithm 2: grow the bank of round t-1 into the bank of round t; returns the summary."""
    from ss3dctl.predictions import load_predictions

    if config.round < 2:
        raise StepOrderError(f"mine runs from round 2 on (the paper mines nothing in round 1), got --round {config.round}")
    dataset, bank, out_dir = Path(dataset), Path(bank), Path(out_dir)
    bank_table = read_table(bank, "bank")
    scene_ids = set(read_table(dataset, "scenes", columns=["scene_id"]).column("scene_id").to_pylist())
    foreign = set(bank_table.column("scene_id").to_pylist()) - scene_ids
    if foreign:
        raise InputError(f"{bank}: bank holds instances of scene '{sorted(foreign)[0]}' which is not in {dataset}")
    rounds = bank_table.column("round_added").to_numpy()
    if len(rounds) and rounds.max() >= config.round:
        raise StepOrderError(f"{bank}: bank already holds instances of round {int(rounds.max())}; mine round {config.round} needs the bank of round {config.round - 1}")
    d0 = read_d0(d0_path)
    plain = load_predictions(Path(plain_pred), frame="original", round_=config.round, model_id=config.teacher_id)
    aug = load_predictions(Path(aug_pred), frame="augmented", round_=config.round, model_id=config.teacher_id)
    plain_model = next((p.model_id for p in plain.values()), None)
    aug_model = next((p.model_id for p in aug.values()), None)
    if plain_model and aug_model and plain_model != aug_model:
        raise InputError(f"{aug_pred}: predictions of model '{aug_model}', but {plain_pred} holds model '{plain_model}': "
                         "both passes must come from the same teacher")
    for name, preds in (("plain", plain), ("augmented", aug)):
        unknown = set(preds) - scene_ids
        if unknown:
            raise InputError(f"{plain_pred if name == 'plain' else aug_pred}: predictions for scene '{sorted(unknown)[0]}' which is not in {dataset}")

    cand, dropped = collect_candidates(dataset, bank_table, plain, aug, config)
    selected, report = select(cand, d0, config)
    before = int(selected.sum())
    selected = suppress_overlaps(cand, selected, config.overlap_iou)
    dropped["overlaps_selected"] = before - int(selected.sum())
    rows = np.nonzero(selected)[0]
    new_table = bank_to_table(
        [f"{cand.scene_id[i]}/p{k}/r{config.round}" for k, i in enumerate(rows)],
        [cand.scene_id[i] for i in rows],
        [cand.label[i] for i in rows],
        np.array([cand.boxes[i] for i in rows]).reshape(-1, 7),
        SOURCE_PSEUDO,
        round_added=config.round,
        score=[cand.score[i] for i in rows],
        num_points=[cand.num_points[i] for i in rows],
        difficulty=-1,
        points=[cand.points[i] for i in rows],
        cls_loss=[cand.cls_loss[i] for i in rows],
        consistency=[cand.consistency[i] for i in rows],
    )
    settings = {"dataset": str(dataset.resolve()), "bank": str(bank.resolve()), "plain": str(Path(plain_pred).resolve()),
                "aug": str(Path(aug_pred).resolve()), "d0": str(Path(d0_path).resolve()),
                "criteria": {"dlf": config.use_dlf, "dcs": config.use_dcs, "dcf": config.use_dcf},
                "total_rounds": config.total_rounds, "min_score": config.min_score, "overlap_iou": config.overlap_iou,
                "max_cls_loss": config.max_cls_loss, "max_reg_loss": config.max_reg_loss, "teacher_id": config.teacher_id}
    with StepOutput(out_dir, "mine", round_=config.round, config=settings) as out:
        from ss3dctl.schema import conform

        # The previous bank is copied as it is (instances are never replaced), then the new ones.
        out.write("bank", 0, pa.concat_tables([conform(bank_table, "bank"), conform(new_table, "bank")]))
        out.write_json("thresholds.json", {"round": config.round, "classes": report})
        png = out.out / "histograms.png"
        plot_histograms(report, png)
        out.written.append(png)
        summary = {
            "step": "mine",
            "round": config.round,
            "output": str(out_dir),
            "candidates": len(cand.label),
            "selected": {c: report[c]["selected"] for c in CLASSES},
            "selected_total": int(len(rows)),
            "dropped": dropped,
            "bank_before": bank_table.num_rows,
            "bank_after": bank_table.num_rows + len(rows),
            "thresholds": {c: {"lambda_u": report[c]["dlf"]["lambda_u"], "lambda_v": report[c]["dcs"]["lambda_v"],
                               "lambda_k": report[c]["dcf"]["lambda_k"]} for c in CLASSES},
        }
        out.write_summary(summary)
        out.finish()
    return summary


def plot_histograms(report: dict, path: Path) -> None:
    """The histograms behind lambda_u and lambda_v per class, with the chosen breakpoint marked."""
    from ss3dctl.viz import _pyplot, save_png

    plt = _pyplot()
    fig, axes = plt.subplots(2, len(CLASSES), figsize=(4 * len(CLASSES), 6), dpi=100, squeeze=False)
    for col, c in enumerate(CLASSES):
        for row, (key, lam, title) in enumerate((("dlf", "lambda_u", "classification loss"), ("dcs", "lambda_v", "1 - paired IoU"))):
            ax = axes[row][col]
            hist = report[c][key]["histogram"]
            if hist["counts"]:
                edges = np.asarray(hist["edges"])
                ax.bar(edges[:-1], hist["counts"], width=np.diff(edges), align="edge", color="#9ecae1", edgecolor="#3182bd")
                if np.isfinite(report[c][key][lam]):
                    capped = " (capped)" if report[c][key].get("capped") else ""
                    ax.axvline(report[c][key][lam], color="blue", linestyle="--", label=f"{lam} = {report[c][key][lam]:.3f}{capped}")
                    if report[c][key].get("capped") and np.isfinite(report[c][key]["breakpoint"]):
                        ax.axvline(report[c][key]["breakpoint"], color="grey", linestyle=":", label=f"breakpoint {report[c][key]['breakpoint']:.3f}")
                    ax.legend(fontsize=7)
            else:
                ax.text(0.5, 0.5, "too few candidates", ha="center", va="center", transform=ax.transAxes)
            ax.set_title(f"{c}: {title}", fontsize=9)
    save_png(fig, path)


def init_density(dataset: Path, predictions: Path, out_path: Path, min_score: float = 0.3, round_: int | None = None) -> dict:
    """d0 per class (Eq. con:init): mean points inside the pretrained detector's boxes.

    A class the detector never predicted above ``min_score`` falls back to the mean point count of
    its annotated bank instances (the sparse annotations), so the curriculum still has a start.
    """
    from ss3dctl.curriculum import initial_density
    from ss3dctl.geometry.inside import count_points_in_boxes
    from ss3dctl.predictions import load_predictions
    from ss3dctl.records import scenes_from_arrow
    from ss3dctl.shards import atomic_write_json, list_shards, read_shard

    dataset = Path(dataset)
    preds = load_predictions(Path(predictions), frame="original", round_=round_, min_score=min_score)
    labels, counts = [], []
    for path in list_shards(dataset, "scenes"):
        for scene in scenes_from_arrow(read_shard(path, "scenes")):
            p = preds.get(scene.scene_id)
            if p is None or len(p) == 0:
                continue
            labels.extend(p.labels)
            counts.extend(count_points_in_boxes(scene.points[:, :3], p.boxes))
    d0 = initial_density(np.asarray(labels, dtype=object), np.asarray(counts), CLASSES, fallback=np.nan)
    fallback_used = []
    bank = read_table(dataset, "bank", required=False)
    for c in CLASSES:
        if not np.isfinite(d0[c]):
            if bank.num_rows:
                lbl = np.asarray(bank.column("label").to_pylist(), dtype=object)
                n = bank.column("num_points").to_numpy()[lbl == c]
                d0[c] = float(n.mean()) if len(n) else 0.0
            else:
                d0[c] = 0.0
            fallback_used.append(c)
    result = {"d0": d0, "boxes": {c: int(sum(1 for l in labels if l == c)) for c in CLASSES}, "min_score": min_score,
              "fallback_to_bank": fallback_used, "predictions": str(predictions)}
    atomic_write_json(Path(out_path), result)
    return result
