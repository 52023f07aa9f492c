"""`make bench`'s per-round table and its targets (bench/round_table.py), on a made-up report."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rt():
    spec = importlib.util.spec_from_file_location("round_table", REPO / "bench" / "round_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def ap(car, ped, cyc):
    return {c: {"3d": {"R40": {"moderate": v}}} for c, v in zip(("Car", "Pedestrian", "Cyclist"), (car, ped, cyc))}


def bank(p, r):
    return {c: {"precision": p, "recall": r, "instances": 10} for c in ("Car", "Pedestrian", "Cyclist")}


def report(aps, removal=0.99, precision=0.97, recall=0.9):
    rounds = [{"round": 0, "val_ap": ap(*aps[0]), "seconds": {"steps": {"pretrain": 100.0}}}]
    for t, row in enumerate(aps[1:], start=1):
        rounds.append({"round": t, "val_ap": ap(*row), "bank": bank(precision, recall),
                       "retired": {c: {"retired": t - 1} for c in ("Car", "Pedestrian", "Cyclist")},
                       "removal": {"missing_points_removed": removal, "unannotated_points_as_background": 0.031}, "seconds": {"steps": {"mine": 2.0, "train": 8.0}}})
    return {"rounds": rounds}


def met(results, prefix):
    (hit,) = [ok for name, ok, _ in results if name.startswith(prefix)]
    return hit


def test_rows_read_the_report(rt):
    rows = rt.round_rows(report([(50, 40, 30), (60, 50, 40), (70, 60, 50)]))
    assert [r["round"] for r in rows] == [0, 1, 2]
    assert rows[2]["ap"] == {"Car": 70, "Pedestrian": 60, "Cyclist": 50} and rows[2]["retired"]["Car"] == 1
    assert rows[0]["precision"]["Car"] is None and rows[1]["seconds"] == 10.0 and rows[2]["removal"] == 0.99
    text = rt.format_rounds(rows)
    assert len(text.splitlines()) == 3 + 3 and "99.00%" in text
    assert rows[2]["as_background"] == 0.031 and rows[0]["as_background"] is None and " 3.10%" in text.splitlines()[-1]


def test_a_fall_counts_only_from_round_2_on(rt):
    full, sparse = {"Car": 72, "Pedestrian": 62, "Cyclist": 52}, {"Car": 50, "Pedestrian": 40, "Cyclist": 30}
    # round 1 -> 2 falls by 5 (not counted), round 2 -> 3 by 0.9 (allowed)
    rows = rt.round_rows(report([(50, 40, 30), (75, 65, 55), (70, 60, 50), (69.1, 60, 50)]))
    results = rt.check_targets(rows, full, sparse, 100.0)
    assert met(results, "from round 2 on") is True
    rows = rt.round_rows(report([(50, 40, 30), (75, 65, 55), (70, 60, 50), (70, 58.5, 50)]))
    results = rt.check_targets(rows, full, sparse, 100.0)
    assert met(results, "from round 2 on") is False
    assert "Pedestrian, round 2 -> 3" in [v for n, _, v in results if n.startswith("from round 2")][0]


def test_share_of_full_and_gain_over_sparse(rt):
    rows = rt.round_rows(report([(50, 40, 30), (60, 55, 45), (70, 55, 47)]))
    results = rt.check_targets(rows, {"Car": 72, "Pedestrian": 62, "Cyclist": 52}, {"Car": 50, "Pedestrian": 40, "Cyclist": 30}, 151.0)
    assert met(results, "Car: >=") is True  # 70 >= 0.97 * 72 = 69.84 and 20 above sparse
    assert met(results, "Pedestrian: >=") is False  # 55 < 0.9 * 62 = 55.8
    assert met(results, "Cyclist: >=") is True  # 47 >= 46.8 and 17 above sparse
    assert met(results, "the whole bench") is False


def test_bank_and_removal_targets(rt):
    rows = rt.round_rows(report([(50, 40, 30), (60, 50, 40)], removal=0.975, precision=0.96, recall=0.8))
    results = rt.check_targets(rows, {}, {}, None)
    assert met(results, "Car: final bank") is False and met(results, "break-background") is False
    assert met(results, "the whole bench") is None and met(results, "Car: >=") is None
    rows = rt.round_rows(report([(50, 40, 30), (60, 50, 40)], removal=0.985, precision=0.96, recall=0.9))
    results = rt.check_targets(rows, {}, {}, None)
    assert met(results, "Car: final bank") is True and met(results, "break-background") is True


def test_optimizer_steps_of_a_run(rt, tmp_path):
    for t, (epochs, scenes, batch) in enumerate([(20, 10, 4), (4, 21, 4)]):
        model = tmp_path / f"round-{t:02d}" / "model"
        model.mkdir(parents=True)
        (model / "train_summary.json").write_text(json.dumps({"epochs": epochs, "scenes": scenes}))
        (model / "train_config.json").write_text(json.dumps({"train_config": {"batch_size": batch}}))
    assert rt.run_steps(tmp_path, 1) == 20 * 3 + 4 * 6
    assert rt.run_steps(tmp_path, 2) is None  # round 2 was not trained


def test_recorded_seconds_counts_reused_rounds_but_not_file_time_gaps(rt):
    ss3d = {0: {"steps": {"pretrain": 2000.0, "eval": 5.0}, "estimated": ["eval"]},
            1: {"steps": {"train": 900.0, "init-density": 3000.0, "predict-val": None}, "estimated": ["init-density"]}}
    full = {0: {"steps": {"pretrain": 1500.0}, "estimated": []}}
    assert rt.recorded_seconds(ss3d, full) == 2000.0 + 900.0 + 1500.0  # a pause before init-density is not a step's time
    assert rt.recorded_seconds() == 0.0


def test_the_full_label_reference_trains_ss3d_budget_by_default():
    """`make bench`'s reference continues as many rounds as SS3D++ runs (the same optimizer steps),
    unless --full-rounds says otherwise (at 2 rounds it had not plateaued)."""
    spec = importlib.util.spec_from_file_location("bench_loop", REPO / "bench" / "bench_loop.py")
    bench_loop = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_loop)
    assert bench_loop.parse_args([]).full_rounds == 10
    assert bench_loop.parse_args(["--rounds", "3"]).full_rounds == 3
    assert bench_loop.parse_args(["--rounds", "3", "--full-rounds", "0"]).full_rounds == 0


def test_headline_rows_put_the_curated_datasets_precision_and_recall_beside_ap(rt):
    """`make bench`'s headline: the final AP and RUN/curated/summary.json's precision / recall per class,
    against the target recall >= 85% at precision >= 95%."""
    truth = {"all": {"Car": {"precision": 0.97, "recall": 0.9}, "Pedestrian": {"precision": 0.96, "recall": 0.6},
                     "Cyclist": {"precision": 0.9, "recall": 0.95}}, "by_source": {}}
    summary = {"round": 10, "harvest_score": 0.6, "truth": truth, "boxes": {"all": {"Car": 120, "Pedestrian": 30, "Cyclist": 12}}}
    curated = rt.curated_rows(summary)
    assert curated["Pedestrian"] == {"boxes": 30, "precision": 0.96, "recall": 0.6}
    text = rt.format_headline("SS3D++ (10 rounds)", {"Car": 61.0, "Pedestrian": 40.5, "Cyclist": None}, curated, summary)
    lines = text.splitlines()
    assert "RUN/curated: round 10, harvest >= 0.6" in lines[0]
    car, ped, cyc = lines[2:5]
    assert car.split("|")[1].strip() == "61.00" and "97.0" in car and "90.0" in car and car.endswith("met")
    assert ped.endswith("MISSED") and "60.0" in ped  # recall short
    assert cyc.endswith("MISSED") and cyc.split("|")[1].strip() == "-"  # precision short; no AP measured
    assert [ok for _, ok, _ in rt.curated_targets(curated)] == [True, False, False]
    assert rt.curated_rows(None) is None and rt.curated_rows({"boxes": {}}) is None  # no RUN/curated, or no truth
    assert [ok for _, ok, _ in rt.curated_targets(None)] == [None, None, None]
    assert all(line.endswith("not measured") for line in rt.format_headline("x", {}, None).splitlines()[2:])
