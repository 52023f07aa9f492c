# ss3dctl: the commands people and CI run. The SS3D++ loop is pipelines/loop.mk; its settings are
# pipelines/defaults.mk and can be overridden on the command line (make rounds T=10 RUN=runs/x).
PYTHON ?= python3

include pipelines/defaults.mk
include pipelines/smoke.mk
include pipelines/loop.mk

DEMO_RUN ?= runs/demo

.PHONY: install test demo smoke check-smoke bench bench-ablation bench-kernels bench-synth bench-detector schemas

install:
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e '.[test]'

test:
	$(PYTHON) -m pytest -q

# The main job on the embedded synthetic example: 200 training and 50 validation scenes, the sparse
# split, 20 pretraining epochs and 2 rounds of SS3D++ with the small detector, ending in the round
# table. (With 100 scenes and 10 epochs the teacher was too weak to mine from: Car 15 moderate AP,
# and round 2 fell; with 200 and 20 every round gains.)
demo:
	$(MAKE) --no-print-directory rounds RUN=$(DEMO_RUN) DATA=$(DEMO_RUN)/data/train VAL=$(DEMO_RUN)/data/val \
	  TRAIN_SCENES=200 VAL_SCENES=50 T=2 SIZE=small PRETRAIN_EPOCHS=20 TRAIN_EPOCHS=3
	$(SS3DCTL) view $(DEMO_RUN)/sparse --out $(DEMO_RUN)/report/sparse-scene.png --table boxes --table gt_boxes

# The whole loop on 10 synthetic scenes, 2 rounds, the smallest detector; then check every artifact.
smoke:
	$(MAKE) --no-print-directory rounds $(SMOKE_SETTINGS)
	$(SS3DCTL) check-run $(SMOKE_RUN)

schemas:
	$(SS3DCTL) schemas --out schemas

bench-kernels:
	$(PYTHON) bench/bench_kernels.py

bench-synth:
	$(PYTHON) bench/bench_synth.py

bench-detector:
	$(PYTHON) bench/bench_detector.py

bench:
	$(PYTHON) bench/bench_loop.py

# The ablations run to round ABLATION_ROUNDS (each of the four that share round 1 with the main run
# costs one round from there, "CMIM only" all of its rounds); ABLATION_ROUNDS=3 compares final rounds.
ABLATION_ROUNDS ?= 2
bench-ablation:
	$(PYTHON) bench/bench_loop.py --ablation --ablation-rounds $(ABLATION_ROUNDS)
