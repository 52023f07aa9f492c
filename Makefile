# ss3dctl: the commands people and CI run. Settings of the loop live in pipelines/.
PYTHON ?= python3
SS3DCTL ?= ss3dctl
OUT ?= runs/demo
DEMO_SCENES ?= 40

.PHONY: install test demo bench-kernels bench-synth bench-detector schemas

install:
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e '.[test]'

test:
	$(PYTHON) -m pytest -q

# The main job on the embedded synthetic example: scenes -> sparse split -> BEV pictures.
demo:
	$(SS3DCTL) synth --scenes $(DEMO_SCENES) --seed 0 --out $(OUT)/data --workers 2
	$(SS3DCTL) sparsify $(OUT)/data --out $(OUT)/sparse --seed 0
	$(SS3DCTL) view $(OUT)/sparse --out $(OUT)/scene.png --table boxes --table gt_boxes
	@echo "demo written to $(OUT) (look at $(OUT)/scene.png)"

schemas:
	$(SS3DCTL) schemas --out schemas

bench-kernels:
	$(PYTHON) bench/bench_kernels.py

bench-synth:
	$(PYTHON) bench/bench_synth.py

bench-detector:
	$(PYTHON) bench/bench_detector.py
