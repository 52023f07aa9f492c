# An external detector in the loop (DETECTOR=external): the rounds' training and prediction passes
# run TRAIN_CMD and PREDICT_CMD through KITTI roots (RUN/kitti) by `ss3dctl external train|predict`
# (the contract: ss3dctl/detector/external.py); mine, break-background, compose, eval and report are
# unchanged. Included by loop.mk, which holds the built-in values of the hooks set here.
ifeq ($(filter $(DETECTOR),builtin external),)
$(error DETECTOR must be builtin or external, not '$(DETECTOR)')
endif

ifeq ($(DETECTOR),external)
ifeq ($(TRAIN_SOURCE),both)
$(error DETECTOR=external trains on one KITTI root: TRAIN_SOURCE must be composed or broken+bank, not both)
endif

# Without TRAIN_CMD / PREDICT_CMD: the built-in detector behind the contract, with the loop's settings.
BUILTIN_TRAIN_CMD = $(PYTHON) -m ss3dctl.adapters.builtin train --size $(SIZE) --pretrain-epochs $(PRETRAIN_EPOCHS) \
  --pretrain-lr $(PRETRAIN_LR) --epochs $(TRAIN_EPOCHS) --lr $(TRAIN_LR) --batch-size $(BATCH) --ema $(EMA)
BUILTIN_PREDICT_CMD = $(PYTHON) -m ss3dctl.adapters.builtin predict
# The commands reach ss3dctl through the environment, so no quoting of theirs is make's business.
export SS3DCTL_TRAIN_CMD = $(or $(strip $(TRAIN_CMD)),$(BUILTIN_TRAIN_CMD))
export SS3DCTL_PREDICT_CMD = $(or $(strip $(PREDICT_CMD)),$(BUILTIN_PREDICT_CMD))

EXTERNAL_KITTI = --kitti $(RUN)/kitti
PREDICT = $(SS3DCTL) $(QUIET) external predict $(EXTERNAL_KITTI)
PREDICT_DEVICE =
TEACHER_FILE = external.json
MODEL_DONE = external.json
EVAL_FILE = external.json

# Pretraining (round 0) on the sparse split (its labeled scenes: the others go to test.txt).
$(RUN)/round-00/model/external.json: $(SPARSE)/manifest.json | $(RUN)/run.json
	$(SS3DCTL) $(QUIET) external train $(SPARSE) $(ENGINE) --out $(RUN)/round-00/model --round 0 $(EXTERNAL_KITTI) --fov $(EXTERNAL_FOV)

# Round t ($(1)) trains on its train_data folder from the model of round t-1.
define DETECTOR_ROUND_RULES
$(RUN)/round-$(call pad,$(1))/model/external.json: $(addsuffix /manifest.json,$(call train_data,$(RUN)/round-$(call pad,$(1))))
	$(SS3DCTL) $(QUIET) external train $(strip $(call train_data,$(RUN)/round-$(call pad,$(1)))) $(ENGINE) \
	  --init $(RUN)/round-$(call pad,$(call prev,$(1)))/model --out $(RUN)/round-$(call pad,$(1))/model --round $(1) $(EXTERNAL_KITTI) --fov $(EXTERNAL_FOV)
endef
endif
