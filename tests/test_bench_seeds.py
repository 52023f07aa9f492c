"""make bench's measurement: 1,000 validation scenes, a second run seed and its spread, any world."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench import bench_loop as bench_loop_module
from bench import seed_noise
from ss3dctl.datasets.world import WORLDS
from tests.test_layout import loop_commands, option

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench_loop():
    return bench_loop_module


def test_bench_defaults_measure_on_1000_scenes_with_two_seeds(bench_loop):
    args = bench_loop.parse_args([])
    assert args.val_scenes >= 1000 and args.seeds == 2 and args.world == "street" and args.out == REPO / "runs" / "bench"
    # Another world gets its own folder (make would reuse a dataset by its path alone).
    assert bench_loop.parse_args(["--world", "yard-crowded"]).out == REPO / "runs" / "bench-yard-crowded"
    assert bench_loop.parse_args(["--world", "yard", "--out", "x"]).out == Path("x")
    with pytest.raises(SystemExit):
        bench_loop.parse_args(["--seeds", "0"])
    with pytest.raises(SystemExit):
        bench_loop.parse_args(["--world", "city"])


def test_a_dataset_of_another_world_or_size_is_refused(bench_loop, tmp_path, capsys):
    data = tmp_path / "train"
    data.mkdir()
    manifest = json.dumps({"step": "synth", "synth": {"world": WORLDS["street"].to_dict(), "scenes": 8}})
    (data / "manifest.json").write_text(manifest)
    bench_loop.check_world(data, "street", 8)  # the same settings: reused
    bench_loop.check_world(tmp_path / "missing", "yard", 8)  # not made yet: synthesised
    for world, scenes in (("yard", 8), ("street", 500)):
        with pytest.raises(SystemExit) as e:
            bench_loop.check_world(data, world, scenes)
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2 and len(err.splitlines()) == 1 and str(data) in err and f"--world {world} with {scenes}" in err
    assert (data / "manifest.json").read_text() == manifest  # nothing touched


def _report(ap: dict, precision: float, recall: float) -> dict:
    val_ap = {c: {"3d": {"R40": {"moderate": v}}} for c, v in ap.items()}
    bank = {c: {"precision": precision, "recall": recall} for c in ap}
    return {"rounds": [{"round": 0}, {"round": 1, "val_ap": val_ap, "bank": bank}]}


def test_the_noise_is_the_spread_between_seeds():
    full = {c: {"3d": {"R40": {"moderate": 80.0}}} for c in seed_noise.CLASSES}
    a = seed_noise.final_numbers(_report({"Car": 70.0, "Pedestrian": 50.0, "Cyclist": None}, 0.9, 0.5), full)
    b = seed_noise.final_numbers(_report({"Car": 71.5, "Pedestrian": 47.0, "Cyclist": 30.0}, 0.92, 0.45), full)
    assert a["share_of_full"]["Car"] == pytest.approx(87.5) and a["bank_precision"]["Car"] == pytest.approx(90.0)
    d = seed_noise.spread([a, b])
    assert d["ss3d_ap"]["Car"] == pytest.approx(1.5) and d["ss3d_ap"]["Pedestrian"] == pytest.approx(3.0)
    assert d["ss3d_ap"]["Cyclist"] is None  # a seed without the number: no spread claimed
    assert d["bank_recall"]["Car"] == pytest.approx(5.0) and d["full_ap"]["Car"] == 0.0
    c = seed_noise.final_numbers(_report({"Car": 68.0, "Pedestrian": 49.0, "Cyclist": 31.0}, 0.9, 0.5), full)
    assert seed_noise.spread([a, b, c])["ss3d_ap"]["Car"] == pytest.approx(3.5)  # max - min over three seeds
    text = seed_noise.format_noise([a, b], [0, 1])
    assert "RUN_SEED 0, 1" in text and "  1.5" in text and "bank recall" in text


def test_run_seed_reseeds_the_run_and_leaves_the_data_alone(tmp_path):
    run = tmp_path / "run"
    targets = [run / "round-02" / "model" / "student.pt"]
    base = loop_commands(run, targets)
    seeded = loop_commands(run, targets, RUN_SEED=1)
    by_step = lambda cmds: {(a[0], option(a, "--out")): a for a in cmds}  # noqa: E731
    b, s = by_step(base), by_step(seeded)
    assert b.keys() == s.keys()
    for key, argv in b.items():
        other = s[key]
        step = key[0]
        if step in ("synth", "sparsify"):  # the data and the sparse split: the same seeds
            assert argv == other
        elif step == "pretrain":
            assert option(argv, "--seed") == "0" and option(other, "--seed") == "1"
        elif step in ("train", "compose"):
            r = int(Path(option(argv, "--out")).parts[-2][len("round-"):])  # RUN/round-t/model or composed
            assert option(argv, "--seed") == str(r) and option(other, "--seed") == str(r + 1000)
        elif "--augment-seed" in argv:
            assert int(option(other, "--augment-seed")) == int(option(argv, "--augment-seed")) + 1000
