# SS3D++ on streaming unlabeled scenes (paper Sec. "online manner", appendix Algorithm "stream_input";
# `ss3dctl stream`, ss3dctl/run/stream.py). Settings: ss3dctl/run/settings.py (STREAM_*); the loop's own
# settings (SIZE, PRETRAIN_EPOCHS, TRAIN_EPOCHS, ...) reach every batch's rounds (LOOP_STREAM_SETTINGS).
#
#   make stream-data     STREAM_RUN/data/train: STREAM_INITIAL + STREAM_BATCHES * STREAM_BATCH synthetic
#                        scenes, STREAM_RUN/data/val: VAL's N with VAL=synth:N (else VAL itself is the
#                        validation dataset), and STREAM_RUN/sparse: their sparse split with exactly
#                        STREAM_INITIAL labeled scenes (the rest unlabeled: the stream)
#   make stream-offline  the offline comparison: `make rounds` on the whole split (STREAM_OFFLINE_ROUNDS
#                        rounds) into STREAM_RUN/offline
#   make stream          the stream into STREAM_RUN/stream (stream.json, stream.png after every batch);
#                        draws the offline result as the dashed line when stream-offline has run

STREAM_DATA = $(STREAM_RUN)/data/train
STREAM_VAL = $(if $(SYNTH_VAL_SCENES),$(STREAM_RUN)/data/val,$(VAL))
STREAM_SPARSE = $(STREAM_RUN)/sparse
STREAM_SCENES = $(shell echo $$(( $(STREAM_INITIAL) + $(STREAM_BATCHES) * $(STREAM_BATCH) )))
# The labeled share that leaves exactly STREAM_INITIAL labeled scenes (sparsify keeps round(f * n)).
STREAM_FRACTION = $(shell awk 'BEGIN { printf "%.12g", $(STREAM_INITIAL) / $(STREAM_SCENES) }')
STREAM_OFFLINE_EVAL = $(STREAM_RUN)/offline/round-$(call pad,$(STREAM_OFFLINE_ROUNDS))/eval.json

# Each rule only where the loop (loop.mk) has none for the same folder: the sub-makes of stream-offline
# and of `ss3dctl stream` set DATA, VAL or SPARSE to these folders.
stream_own = $(if $(filter $(abspath $(1)),$(abspath $(DATA) $(VAL) $(SPARSE))),,yes)
ifeq ($(call stream_own,$(STREAM_DATA)),yes)
$(STREAM_DATA)/manifest.json:
	$(SS3DCTL) $(QUIET) synth $(ENGINE) --scenes $(STREAM_SCENES) --seed $(DATA_SEED) --out $(STREAM_DATA) --azimuth-fov $(SYNTH_FOV) --world $(WORLD)
endif

ifeq ($(call stream_own,$(STREAM_VAL)),yes)
$(STREAM_VAL)/manifest.json:
	$(SS3DCTL) $(QUIET) synth $(ENGINE) --scenes $(SYNTH_VAL_SCENES) --seed $(VAL_SEED) --out $(STREAM_VAL) --azimuth-fov $(SYNTH_FOV) --world $(WORLD)
endif

ifeq ($(call stream_own,$(STREAM_SPARSE)),yes)
$(STREAM_SPARSE)/manifest.json: $(STREAM_DATA)/manifest.json
	$(SS3DCTL) $(QUIET) sparsify $(STREAM_DATA) $(ENGINE) --out $(STREAM_SPARSE) --per-scene $(PER_SCENE) --strategy $(STRATEGY) \
	  --labeled-fraction $(STREAM_FRACTION) --noise-ratio $(NOISE_RATIO) --seed $(SPARSE_SEED)
endif

.PHONY: stream-data stream stream-offline
stream-data: $(STREAM_SPARSE)/manifest.json $(STREAM_VAL)/manifest.json

stream-offline: stream-data
	$(MAKE) --no-print-directory rounds RUN=$(STREAM_RUN)/offline SPARSE=$(STREAM_SPARSE) DATA=$(STREAM_DATA) VAL=$(STREAM_VAL) \
	  T=$(STREAM_OFFLINE_ROUNDS)

# The offline eval.json is looked up when the recipe runs (stream-offline may have run in this make).
# Every loop setting goes to the batches' rounds with --set (LOOP_STREAM_SETTINGS: their make names).
stream: stream-data
	$(SS3DCTL) $(QUIET) stream $(STREAM_SPARSE) --val $(STREAM_VAL) --out $(STREAM_RUN)/stream --initial $(STREAM_INITIAL) \
	  --batch-size $(STREAM_BATCH) --memory $(STREAM_MEMORY) --rounds $(STREAM_ROUNDS) --initial-rounds $(STREAM_INITIAL_ROUNDS) \
	  --seed $(STREAM_SEED) $$(test -f $(STREAM_OFFLINE_EVAL) && echo --offline $(STREAM_OFFLINE_EVAL)) \
	  $(foreach v,$(LOOP_STREAM_SETTINGS),--set '$(v)=$($(v))')
