# ss3dctl: the commands people and CI run. The SS3D++ loop is pipelines/loop.mk (the same rules the
# installed package runs as `ss3dctl loop CONFIG`); its settings and their defaults are
# ss3dctl/run/settings.py, and any of them can be overridden on the command line
# (make rounds T=10 RUN=runs/x DATA=my/train, or PRESET=paper).
# Everything runs in the checkout's own virtual environment (made by `make install`), so nothing
# depends on what the machine's Python has installed or on a PATH entry.
VENV ?= .venv
PYTHON ?= $(VENV)/bin/python

# The settings' defaults as make `?=` lines, made from ss3dctl/run/settings.py by
# `ss3dctl loop --print-config --format make` and remade when a module they are read from changes.
# Before `make install` has made the venv they cannot be made: then the loop's goals make themselves
# again in a sub-make (which finds the venv that `make install` of the same command has just made).
LOOP_SETTINGS_MK := build/loop-settings.mk
-include $(LOOP_SETTINGS_MK)
$(LOOP_SETTINGS_MK): $(wildcard ss3dctl/run/settings.py $(LOOP_SETTINGS_SOURCES))
	@mkdir -p $(@D)
	@if $(PYTHON) -m ss3dctl loop --print-config --format make > $@.$$$$.tmp 2> $(@D)/loop-settings.err; \
	  then mv $@.$$$$.tmp $@; else rm -f $@.$$$$.tmp $@; fi

ifdef LOOP_SETTINGS_SOURCES
include pipelines/loop.mk
include pipelines/stream.mk
else
define LOOP_AGAIN
	@if [ -n "$(LOOP_SETTINGS_RETRY)" ]; then echo "error: the loop's settings could not be read ($(LOOP_SETTINGS_MK)):" \
	  "$$(tail -n 1 build/loop-settings.err 2>/dev/null || echo 'no venv: run make install')" >&2; exit 2; fi
	@$(MAKE) --no-print-directory $@ LOOP_SETTINGS_RETRY=1
endef
.PHONY: rounds pretrain-round report curate stream stream-data stream-offline
rounds pretrain-round report curate stream stream-data stream-offline:
	$(LOOP_AGAIN)
round-%:
	$(LOOP_AGAIN)
endif

DEMO_RUN ?= runs/demo
SMOKE_RUN ?= runs/smoke
# The settings an example config (pipelines/examples/NAME.toml) gives, as make arguments, read when
# the recipe runs (after an install in the same command); `ss3dctl loop NAME` runs the same example.
example_settings = $(PYTHON) -m ss3dctl loop $(1) --print-config --format make-args

.PHONY: install test demo smoke bench bench-ablation schemas

$(VENV)/bin/python:
	python3 -m venv $(VENV)

install: $(VENV)/bin/python
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e '.[test]'

test:
	$(PYTHON) -m pytest -q

# The main job on the embedded synthetic example (pipelines/examples/demo.toml): 200 training and 300
# validation scenes, the sparse split, 20 pretraining epochs and 2 rounds of SS3D++ with the small
# detector, ending in the round table. (Fewer scenes or epochs leave a teacher too weak to mine from, and
# fewer validation scenes cannot tell a round's gain from noise: bench/RESULTS.md, make demo.)
demo:
	@args="$$($(call example_settings,demo))" && eval "$(MAKE) --no-print-directory rounds $$args RUN=$(DEMO_RUN)"
	$(PYTHON) -m ss3dctl view $(DEMO_RUN)/sparse --out $(DEMO_RUN)/report/sparse-scene.png --table boxes --table gt_boxes

# The whole loop on 10 synthetic scenes, 2 rounds, the smallest detector (pipelines/examples/smoke.toml);
# then check every artifact.
smoke:
	@args="$$($(call example_settings,smoke))" && eval "$(MAKE) --no-print-directory rounds $$args RUN=$(SMOKE_RUN)"
	$(PYTHON) -m ss3dctl check-run $(SMOKE_RUN)

schemas:
	$(PYTHON) -m ss3dctl schemas --out schemas

# The benchmarks: `make bench-NAME ARGS="..."` runs bench/bench_NAME.py with ARGS (--help lists them).
#   bench-kernels, bench-eval, bench-synth, bench-detector: component timings
#   bench-faults    the reliability corpus (tests/test_reliability.py): per kind of corruption, cases tried and held
#   bench-review    review on 200 synthetic scenes with 5% of the labels deleted and 2% shifted
#                   (targets: precision@50 >= 80%, recall@200 >= 70%), and on the same scenes with complete
#                   labels (target: false alarms <= 20% of the top 50)
#   bench-temporal  one mining round on synthetic sequences with and without refine-temporal (mean 3D IoU of the
#                   mined boxes, precision); --final-ap also trains round 2 both ways. Quick check:
#                   ARGS="--train-scenes 20 --val-scenes 10 --size micro --pretrain-epochs 2 --train-epochs 1 --out runs/bench-temporal-tiny"
#   bench-removal   break-background's removal curve against tau_low and the margin with the round-1 teacher
#                   (500 street scenes). Quick check: ARGS="--train-scenes 16 --size micro --pretrain-epochs 1 --out runs/bench-removal-tiny"
#   bench-unlabeled the paper's offline setting: 15% of the scenes with one box each, the rest unlabeled, against the
#                   labeled scenes alone (coverage >= 60% at accuracy >= 90% per class, AP above). Quick check:
#                   ARGS="--train-scenes 20 --val-scenes 4 --labeled-fraction 0.3 --rounds 2 --size micro --pretrain-epochs 1 --train-epochs 1 --out runs/bench-unlabeled-tiny"
#   bench-stream    make stream against the offline run on the same scenes: peak RSS after 5 and 10 batches, Car
#                   moderate AP after the last batch vs offline (RSS flat, >= 95% of offline). Quick check: ARGS="--tiny"
#   bench-round     one SS3D++ round, seconds per step (round 2 on 500/200 synthetic scenes), then round 2's training
#                   against the machine: FLOPs per scene, achieved vs the measured fp32 GEMM peak, BEV occupancy,
#                   seconds per phase, one step by layer type; e.g. ARGS="--pretrain-epochs 8 --train-epochs 4"
#                   (--kernels gemm-wgrad sparse-first-conv: the alternative CPU kernels; --no-cost skips the measurement)
#   bench-world     how hard a world is: full labels vs one box per scene, moderate 3D AP per class and the gap
#                   (>= 10 points on every class), e.g. ARGS="--world kind street --train-scenes 500 --val-scenes 200"
#   bench-scale     the curation steps on 500 and 2,000 synthetic scenes: time per scene and peak RSS, --workers 1 vs 2,
#                   Ray vs local workers. Resumable (--fresh redoes). Quick check:
#                   ARGS="--scenes 20 80 --per-shard 8 --size micro --pretrain-epochs 1 --out runs/bench-scale-tiny"
#   bench-guards    mine's guards replayed on a run's round (bench/bench_guards.py --help)
ARGS ?=
$(foreach v,$(filter BENCH_%ARGS,$(.VARIABLES)),$(if $(filter command line,$(origin $(v))),$(error $(v) is gone: make bench-NAME ARGS="..." gives every bench its options)))
bench-%:
	@test -f bench/bench_$*.py || { echo "error: no benchmark bench/bench_$*.py (make bench-NAME runs bench/bench_NAME.py)" >&2; exit 2; }
	$(PYTHON) bench/bench_$*.py $(ARGS)

# The loop's bench: T=10 on 500 training / 1,000 validation street-world scenes, the whole experiment run
# with two run seeds (their spread is the noise it prints); prints the headline (final AP beside the curated
# dataset's precision and recall), the per-round table and the targets (bench/round_table.py), and the
# full-label reference continued as many rounds as SS3D++ runs, so it trains the same optimizer steps
# (ARGS="--full-rounds N": N rounds, its AP curve). PRESET=paper runs the paper's algorithm into
# runs/bench-paper; ARGS="--world yard" (or yard-crowded) the same settings on the second world. Quick check:
# ARGS="--train-scenes 8 --val-scenes 4 --rounds 1 --size micro --pretrain-epochs 1 --train-epochs 1 --seeds 2 --out runs/bench-tiny"
bench:
	$(PYTHON) bench/bench_loop.py --preset $(or $(PRESET),default) $(ARGS)

# The ablations run to round ABLATION_ROUNDS (each of those that share round 1 with the main run
# costs ABLATION_ROUNDS - 1 rounds, "CMIM only" and "paper, exact" all of theirs). The bank revision
# first acts in round 3 (round 2 mines from the sparse bank), so 3 is the least that measures its row; 10 = T.
ABLATION_ROUNDS ?= 3
bench-ablation:
	$(PYTHON) bench/bench_loop.py --ablation --ablation-rounds $(ABLATION_ROUNDS) $(ARGS)
