# ss3dctl: the commands people and CI run. The SS3D++ loop is pipelines/loop.mk; its settings are
# pipelines/defaults.mk and can be overridden on the command line (make rounds T=10 RUN=runs/x).
# Everything runs in the checkout's own virtual environment (made by `make install`), so nothing
# depends on what the machine's Python has installed or on a PATH entry.
VENV ?= .venv
PYTHON ?= $(VENV)/bin/python

include pipelines/defaults.mk
include pipelines/smoke.mk
include pipelines/loop.mk
include pipelines/stream.mk

DEMO_RUN ?= runs/demo

.PHONY: install test demo smoke check-smoke bench bench-unlabeled bench-ablation bench-kernels bench-eval bench-synth bench-detector bench-round bench-faults bench-review schemas bench-world bench-scale bench-stream bench-temporal bench-removal

$(VENV)/bin/python:
	python3 -m venv $(VENV)

install: $(VENV)/bin/python
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e '.[test]'

test:
	$(PYTHON) -m pytest -q

# The main job on the embedded synthetic example: 200 training and 300 validation scenes, the sparse
# split, 20 pretraining epochs and 2 rounds of SS3D++ with the small detector, ending in the round
# table. (Fewer scenes or epochs leave a teacher too weak to mine from, and fewer validation scenes
# cannot tell a round's gain from noise: bench/RESULTS.md, make demo.)
demo:
	$(MAKE) --no-print-directory rounds RUN=$(DEMO_RUN) DATA=$(DEMO_RUN)/data/train VAL=$(DEMO_RUN)/data/val \
	  TRAIN_SCENES=200 VAL_SCENES=300 T=2 SIZE=small PRETRAIN_EPOCHS=20 TRAIN_EPOCHS=3
	$(SS3DCTL) view $(DEMO_RUN)/sparse --out $(DEMO_RUN)/report/sparse-scene.png --table boxes --table gt_boxes

# The whole loop on 10 synthetic scenes, 2 rounds, the smallest detector; then check every artifact.
smoke:
	$(MAKE) --no-print-directory rounds $(SMOKE_SETTINGS)
	$(SS3DCTL) check-run $(SMOKE_RUN)

schemas:
	$(SS3DCTL) schemas --out schemas

bench-kernels:
	$(PYTHON) bench/bench_kernels.py

bench-eval:
	$(PYTHON) bench/bench_eval.py

bench-synth:
	$(PYTHON) bench/bench_synth.py

bench-detector:
	$(PYTHON) bench/bench_detector.py

# The reliability corpus (tests/test_reliability.py): per kind of corruption, cases tried and held.
bench-faults:
	$(PYTHON) bench/bench_faults.py

# review on 200 synthetic scenes with 5% of the labels deleted and 2% shifted (targets: precision@50 >= 80%, recall@200 >= 70%).
bench-review:
	$(PYTHON) bench/bench_review.py

# One mining round on synthetic sequences with and without refine-temporal (target: mean 3D IoU of
# the mined boxes +0.03 or more, no loss of precision); --final-ap also trains round 2 both ways. Quick check:
# make bench-temporal BENCH_TEMPORAL_ARGS="--train-scenes 20 --val-scenes 10 --size micro --pretrain-epochs 2 --train-epochs 1 --out runs/bench-temporal-tiny"
BENCH_TEMPORAL_ARGS ?=
bench-temporal:
	$(PYTHON) bench/bench_temporal.py $(BENCH_TEMPORAL_ARGS)

# Break-background's removal curve: removal recall of the missing-annotated objects'
# points and background removed against tau_low and the margin, with the round-1 teacher; picks the
# cheapest setting at >= 98% removal. Default: 500 street scenes, small detector. Quick check:
# make bench-removal BENCH_REMOVAL_ARGS="--train-scenes 16 --size micro --pretrain-epochs 1 --out runs/bench-removal-tiny"
BENCH_REMOVAL_ARGS ?=
bench-removal:
	$(PYTHON) bench/bench_removal.py $(BENCH_REMOVAL_ARGS)

# The main bench: T=10 on 500/200 street-world scenes; prints the per-round table and the targets
# (bench/round_table.py), and the full-label reference continued as many rounds as SS3D++ runs, so it
# trains the same optimizer steps (FULL_ROUNDS=N: N rounds, its AP curve; after 2 it had not plateaued).
# E.g. make bench BENCH_ARGS="--world kind --rounds 3"
BENCH_ARGS ?=
FULL_ROUNDS ?=
FULL_ROUNDS_ARG = $(if $(FULL_ROUNDS),--full-rounds $(FULL_ROUNDS))
bench:
	$(PYTHON) bench/bench_loop.py $(FULL_ROUNDS_ARG) $(BENCH_ARGS)

# The paper's offline setting: 15% of the scenes with one box each, the rest unlabeled, against the
# same labeled scenes alone (targets: coverage >= 60% at accuracy >= 90% per class, AP above). Quick check:
# make bench-unlabeled BENCH_UNLABELED_ARGS="--train-scenes 20 --val-scenes 4 --labeled-fraction 0.3 --rounds 2 --size micro --pretrain-epochs 1 --train-epochs 1 --out runs/bench-unlabeled-tiny"
BENCH_UNLABELED_ARGS ?=
bench-unlabeled:
	$(PYTHON) bench/bench_unlabeled.py $(BENCH_UNLABELED_ARGS)

# The stream (make stream) against the offline run on the same scenes: peak RSS after 5 and 10
# batches, Car moderate AP after the last batch vs offline (targets: RSS flat, >= 95% of offline).
# A quick check: make bench-stream BENCH_STREAM_ARGS="--tiny"
BENCH_STREAM_ARGS ?=
bench-stream:
	$(PYTHON) bench/bench_stream.py $(BENCH_STREAM_ARGS)

# One SS3D++ round, seconds per step (round 2 on 500/200 synthetic scenes; target: at most half the
# time of the code before its speed-ups, bench/RESULTS.md), then round 2's training against the
# machine: FLOPs per scene, achieved vs the measured fp32 GEMM peak, BEV occupancy, seconds per phase,
# one step by layer type. E.g. make bench-round BENCH_ROUND_ARGS="--pretrain-epochs 8 --train-epochs 4"
# (add --kernels gemm-wgrad sparse-first-conv for the alternative CPU kernels; --no-cost to skip the measurement).
BENCH_ROUND_ARGS ?=
bench-round:
	$(PYTHON) bench/bench_round.py $(BENCH_ROUND_ARGS)

# How hard a world is: full labels vs one box per scene, moderate 3D AP per class and the gap
# (target: >= 10 points on every class). Default: the street world; e.g.
# make bench-world BENCH_WORLD_ARGS="--world kind street --train-scenes 500 --val-scenes 200"
BENCH_WORLD_ARGS ?=
bench-world:
	$(PYTHON) bench/bench_world.py $(BENCH_WORLD_ARGS)

# The curation steps on 500 and 2,000 synthetic scenes: time per scene and peak RSS at both sizes,
# --workers 1 vs 2 and Ray vs local workers, each next to its target. Resumable: steps
# measured before are not rerun (--fresh redoes them); a quick check:
# make bench-scale BENCH_SCALE_ARGS="--scenes 20 80 --per-shard 8 --size micro --pretrain-epochs 1 --out runs/bench-scale-tiny"
BENCH_SCALE_ARGS ?=
bench-scale:
	$(PYTHON) bench/bench_scale.py $(BENCH_SCALE_ARGS)

# The ablations run to round ABLATION_ROUNDS (each of the seven that share round 1 with the main run
# costs ABLATION_ROUNDS - 1 rounds, "CMIM only" all of its rounds). The bank revision first acts in
# round 3 (round 2 mines from the sparse bank), so 3 is the least that measures its row; 10 = T.
ABLATION_ROUNDS ?= 3
bench-ablation:
	$(PYTHON) bench/bench_loop.py --ablation --ablation-rounds $(ABLATION_ROUNDS) $(FULL_ROUNDS_ARG) $(BENCH_ARGS)
