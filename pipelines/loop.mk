# Algorithm 1 of SS3D++ as make rules. Every step writes its own folder; its manifest.json (or the
# checkpoint) is the target, so completed steps are skipped on rerun and nothing earlier is overwritten.
# These folders are the run layout of ss3dctl/run/layout.py (report and check-run read it from there);
# tests/test_layout.py checks that these rules agree with it.
#
#   sparsify DATA                       -> RUN/sparse                 (Alg. 1 line 1: initial bank)
#   pretrain RUN/sparse                 -> RUN/round-00/model         (line 2)
#   round t = 1..T, teacher M = teacher of round t-1 (the student carries on from round t-1's student):
#     predict plain / aug / no-NMS      -> RUN/round-t/pred/{plain,aug,nonms}
#     init-density (t = 1)              -> RUN/round-00/d0.json       (line 3, from the pretrained teacher)
#     mine (t > 1)                      -> RUN/round-t/mined          (lines 5-7, Algorithm 2)
#     refine-temporal (t > 1, TEMPORAL=1) -> RUN/round-t/refined      (after line 7, appendix Algorithm "refine")
#     break-background                  -> RUN/round-t/broken         (line 9, Algorithm 3)
#     compose (TRAIN_SOURCE composed, both) -> RUN/round-t/composed   (line 11)
#     train (student + EMA teacher)     -> RUN/round-t/model          (lines 10-14; TRAIN_SOURCE says on what)
#     eval on VAL (EVAL_MODEL: teacher) -> RUN/round-t/eval.json
#   curate                              -> RUN/curated                (the run's scenes, every box found)
#   report                              -> RUN/report
#
# The settings (RUN, DATA, T, ...) are those of ss3dctl/run/settings.py: `ss3dctl loop` passes every one
# on the make command line; the checkout's Makefile includes their defaults (`?=` lines made from it).
# With DETECTOR=external (pipelines/external.mk) pretrain and train are `external train` (model folder:
# checkpoint/ + external.json) and predict is `external predict`, through KITTI roots under RUN/kitti.

$(if $(filter student teacher,$(EVAL_MODEL)),,$(error EVAL_MODEL must be student or teacher, not '$(EVAL_MODEL)'))

# ---- made from the settings
# The CLI through the interpreter make was given (the checkout's venv, or the one `ss3dctl loop` runs in).
PYTHON ?= python3
SS3DCTL ?= $(PYTHON) -m ss3dctl
QUIET ?= --quiet
# A recursive make reads the makefile this make was started with (the checkout's Makefile, or the
# packaged loop.mk), so the loop's own sub-makes work the same from a checkout and from the package.
override MAKE := $(MAKE) -f $(firstword $(MAKEFILE_LIST))
# This file's folder (the checkout's pipelines/, or the installed package's): where its fragments lie.
LOOP_DIR := $(dir $(lastword $(MAKEFILE_LIST)))
ENGINE = --workers $(WORKERS) --executor $(EXECUTOR)$(if $(RAY_ADDRESS), --ray-address $(RAY_ADDRESS))
KERNEL_FLAGS = $(foreach k,$(KERNELS), --kernel $(k))
D_MIN_FLAGS = --d-min-car $(D_MIN_CAR) --d-min-pedestrian $(D_MIN_PEDESTRIAN) --d-min-cyclist $(D_MIN_CYCLIST)
# mine's switches (MINE_FLAGS, after them, can still change any of them).
MINE_SWITCHES = $(if $(filter 1,$(REVISE)),--revise,--no-revise) --retire-after $(RETIRE_AFTER) $(if $(filter 1,$(FUSE_TWIN)),--fuse-twin,--no-fuse-twin) \
  $(if $(filter 0,$(CLUTTER_GUARD)),--no-clutter-guard) $(if $(filter 0,$(TEACHER_GUARD)),--no-teacher-guard)

# DATA and VAL: a dataset folder, or synth:N, N synthetic scenes made in SYNTH_DIR/train and SYNTH_DIR/val.
# From here on DATA and VAL are the folders. Data is synthesised only for synth:N: a folder that does
# not hold a dataset is an error, never a place to make one.
synth_count = $(patsubst synth:%,%,$(filter synth:%,$(1)))
SYNTH_TRAIN_SCENES := $(call synth_count,$(DATA))
SYNTH_VAL_SCENES := $(call synth_count,$(VAL))
$(foreach n,$(SYNTH_TRAIN_SCENES) $(SYNTH_VAL_SCENES),$(if $(shell echo '$(n)' | grep -Ex '[1-9][0-9]*'),,$(error synth:$(n): expected synth:N with N >= 1 scenes)))
override DATA := $(if $(SYNTH_TRAIN_SCENES),$(SYNTH_DIR)/train,$(DATA))
override VAL := $(if $(SYNTH_VAL_SCENES),$(SYNTH_DIR)/val,$(VAL))
$(if $(filter command line environment,$(origin TRAIN_SCENES) $(origin VAL_SCENES)),$(error TRAIN_SCENES and VAL_SCENES are gone: DATA=synth:N and VAL=synth:N say how many scenes to synthesise))
missing_data = $(foreach v,DATA VAL,$(if $(or $(SYNTH_$(if $(filter DATA,$(v)),TRAIN,VAL)_SCENES),$(wildcard $($(v))/manifest.json)),,$(v)))
ifneq ($(filter rounds pretrain-round round-%,$(MAKECMDGOALS)),)
$(foreach v,$(missing_data),$(error $(v)=$($(v)): no dataset there (no manifest.json); give a dataset folder, or $(v)=synth:N for N synthetic scenes))
endif

# eval --json and init-density --out refuse to replace a file unless --force: make remakes those
# targets only when they are out of date, so here replacing is what is wanted.
pad = $(shell printf '%02d' $(1))
# The seed of round $(1)'s random draws (RUN_SEED, ss3dctl/run/settings.py).
seed_of = $(if $(filter 0,$(RUN_SEED)),$(1),$(shell echo $$(( $(1) + 1000 * $(RUN_SEED) ))))
prev = $(shell echo $$(( $(1) - 1 )))
# The bank of round t: the sparse annotations in round 1, then what round t mined.
# With MINE=0 (the "RBMM only" ablation) the bank stays the sparse annotations in every round.
# With TEMPORAL=1 it is the refined bank of round t (refine-temporal on what round t mined).
# The rule is ss3dctl.run.layout.RunLayout.bank_dir: one python call per make run (on first use) lists every round's bank.
bank_of = $(word $(1),$(BANKS))
BANKS = $(eval BANKS := $$(shell command -v $(PYTHON) >/dev/null && $(PYTHON) -m ss3dctl layout banks --run $(RUN) --sparse $(SPARSE) \
  --rounds $$(words $$(ROUND_NUMBERS)) --mine $(MINE) --temporal $(TEMPORAL)))$(BANKS)

# What a round trains on (TRAIN_SOURCE, ss3dctl.run.layout.TrainSource): compose's variants (composed), the
# broken scenes GT-sampled from the round's bank at every step (broken+bank: compose is not run), or both.
# train_data: the folders train reads in round folder $(1); train_bank: its --bank for round t = $(1).
ifeq ($(filter $(TRAIN_SOURCE),composed broken+bank both),)
$(error TRAIN_SOURCE must be composed, broken+bank or both, not '$(TRAIN_SOURCE)')
endif
train_data = $(if $(filter-out broken+bank,$(TRAIN_SOURCE)),$(1)/composed) $(if $(filter-out composed,$(TRAIN_SOURCE)),$(1)/broken)
train_bank = $(if $(filter-out composed,$(TRAIN_SOURCE)),$(call bank_of,$(1)))

# The detector (DETECTOR): builtin, or external (pipelines/external.mk: TRAIN_CMD and PREDICT_CMD through
# KITTI files, which sets these hooks and adds its own training rules). PREDICT: the prediction command;
# TEACHER_FILE: the file of a model folder the next round predicts, mines and breaks with; MODEL_DONE:
# the file that says a model folder is finished; EVAL_FILE: the file of a model folder eval scores;
# DETECTOR_ROUND_RULES: the detector's own rules of round t (none for the built-in one); PREDICT_DEVICE: where
# the built-in predict runs (an external detector chooses its own).
PREDICT = $(SS3DCTL) $(QUIET) predict
PREDICT_DEVICE = --device $(DEVICE)
TEACHER_FILE = teacher.pt
MODEL_DONE = student.pt
EVAL_FILE = $(EVAL_MODEL).pt
include $(LOOP_DIR)external.mk

ifneq ($(SYNTH_TRAIN_SCENES),)
$(DATA)/manifest.json:
	$(SS3DCTL) $(QUIET) synth $(ENGINE) --scenes $(SYNTH_TRAIN_SCENES) --seed $(DATA_SEED) --out $(DATA) --azimuth-fov $(SYNTH_FOV) --world $(WORLD)
endif

ifneq ($(SYNTH_VAL_SCENES),)
$(VAL)/manifest.json:
	$(SS3DCTL) $(QUIET) synth $(ENGINE) --scenes $(SYNTH_VAL_SCENES) --seed $(VAL_SEED) --out $(VAL) --azimuth-fov $(SYNTH_FOV) --world $(WORLD)
endif

# A dataset folder that is not there (a goal above the check, or a file target): the same line.
$(foreach v,$(missing_data),$(eval $$($(v))/manifest.json: ; @echo "error: $(v)=$$(@D): no dataset there (no manifest.json); give a dataset folder, or $(v)=synth:N for N synthetic scenes" >&2; exit 2))

$(SPARSE)/manifest.json: $(DATA)/manifest.json
	$(SS3DCTL) $(QUIET) sparsify $(DATA) $(ENGINE) --out $(SPARSE) --per-scene $(PER_SCENE) --strategy $(STRATEGY) \
	  --labeled-fraction $(LABELED_FRACTION) --noise-ratio $(NOISE_RATIO) --seed $(SPARSE_SEED)

# run.json ties the run to the content of its sparse and val datasets (their digests): report and
# check-run refuse a dataset regenerated since, and run-init refuses to re-record one under rounds made from the old.
$(RUN)/run.json: $(SPARSE)/manifest.json $(VAL)/manifest.json
	$(SS3DCTL) $(QUIET) run-init $(RUN) --sparse $(SPARSE) --val $(VAL) --rounds $(T) --size $(SIZE)

$(RUN)/round-00/model/student.pt: $(SPARSE)/manifest.json | $(RUN)/run.json
	$(SS3DCTL) $(QUIET) pretrain $(SPARSE) --out $(RUN)/round-00/model --epochs $(PRETRAIN_EPOCHS) \
	  --detector-size $(SIZE) --batch-size $(BATCH) --lr $(PRETRAIN_LR) --seed $(RUN_SEED) --device $(DEVICE)$(KERNEL_FLAGS)

$(RUN)/round-00/eval.json: $(RUN)/round-00/model/$(MODEL_DONE) $(VAL)/manifest.json
	$(PREDICT) $(VAL) $(ENGINE) --model $(RUN)/round-00/model/$(EVAL_FILE) --out $(RUN)/round-00/val-pred --score-thresh $(SCORE_THRESH) $(PREDICT_DEVICE)
	$(SS3DCTL) $(QUIET) eval --gt $(VAL) --pred $(RUN)/round-00/val-pred --json $@ --force

# The rules of round t ($(1)), made for t = 1..T.
define ROUND_RULES
R$(1) := $(RUN)/round-$(call pad,$(1))
M$(1) := $(RUN)/round-$(call pad,$(call prev,$(1)))/model/$(TEACHER_FILE)
# Student and teacher both carry on from the previous round (Algorithm 1: one F_s, one F_m).
I$(1) := $(RUN)/round-$(call pad,$(call prev,$(1)))/model

# One forward pass writes the plain and the no-NMS predictions (they differ only after the network).
PLAIN_NONMS$(1) = $(PREDICT) $(SPARSE) $(ENGINE) --model $$(M$(1)) --out $$(R$(1))/pred/plain --round $(1) \
	  --score-thresh $(SCORE_THRESH) --no-nms-out $$(R$(1))/pred/nonms --no-nms-score-thresh $(TAU_LOW) $(PREDICT_DEVICE)

$$(R$(1))/pred/plain/manifest.json: | $$(M$(1))
	$$(PLAIN_NONMS$(1))

$$(R$(1))/pred/aug/manifest.json: | $$(M$(1))
	$(PREDICT) $(SPARSE) $(ENGINE) --model $$(M$(1)) --out $$(R$(1))/pred/aug --round $(1) --score-thresh $(SCORE_THRESH) --augment-seed $(call seed_of,$(1)) $(PREDICT_DEVICE)

# Made with the plain pass where a later step reads the plain one (init-density in round 1, mine);
# the same command again (all shards reused) only if it went missing. Otherwise (MINE=0, t > 1) alone.
$(if $(or $(filter 1,$(1)),$(filter-out 0,$(MINE))),
$$(R$(1))/pred/nonms/manifest.json: $$(R$(1))/pred/plain/manifest.json
	$$(PLAIN_NONMS$(1))
,
$$(R$(1))/pred/nonms/manifest.json: | $$(M$(1))
	$(PREDICT) $(SPARSE) $(ENGINE) --model $$(M$(1)) --out $$(R$(1))/pred/nonms --round $(1) --no-nms --score-thresh $(TAU_LOW) $(PREDICT_DEVICE)
)

$(if $(filter 1,$(1)),
$(RUN)/round-00/d0.json: $$(R1)/pred/plain/manifest.json
	$(SS3DCTL) $(QUIET) init-density $$(R1)/pred/plain $(ENGINE) --dataset $(SPARSE) --out $$@ --round 1 --force $(D_MIN_FLAGS) --min-score $(D0_MIN_SCORE)
,
$$(R$(1))/mined/manifest.json: $$(R$(1))/pred/plain/manifest.json $$(R$(1))/pred/aug/manifest.json $(RUN)/round-00/d0.json | $(call bank_of,$(call prev,$(1)))/manifest.json
	$(SS3DCTL) $(QUIET) mine $(SPARSE) $(ENGINE) --bank $(call bank_of,$(call prev,$(1))) --plain $$(R$(1))/pred/plain --aug $$(R$(1))/pred/aug \
	  --d0 $(RUN)/round-00/d0.json --out $$(R$(1))/mined --round $(1) --rounds $(T) --min-score $(MINE_MIN_SCORE) \
	  --max-cls-loss $(MAX_CLS_LOSS) --max-reg-loss $(MAX_REG_LOSS) --teacher $$(M$(1)) --down-fraction $(DOWN_FRACTION) $(D_MIN_FLAGS) --revise-iou $(REVISE_IOU) $(MINE_SWITCHES) $(MINE_FLAGS)
)

# The round's mined bank refined along the sequences (a rule wherever the round mines; TEMPORAL=1 reads it).
$(if $(and $(filter-out 1,$(1)),$(filter-out 0,$(MINE))),
$$(R$(1))/refined/manifest.json: $$(R$(1))/mined/manifest.json
	$(SS3DCTL) $(QUIET) refine-temporal $(SPARSE) $(ENGINE) --bank $$(R$(1))/mined --out $$(R$(1))/refined --round $(1) --motion $(MOTION) $(REFINE_FLAGS)
)

$$(R$(1))/broken/manifest.json: $$(R$(1))/pred/nonms/manifest.json $(call bank_of,$(1))/manifest.json $(if $(filter 1,$(1)),$(RUN)/round-00/d0.json)
	$(SS3DCTL) $(QUIET) break-background $(SPARSE) $(ENGINE) --pred $$(R$(1))/pred/nonms --bank $(call bank_of,$(1)) --out $$(R$(1))/broken \
	  --round $(1) --margin $(MARGIN) --score-thresh $(TAU_LOW) --teacher $$(M$(1)) $(BREAK_FLAGS)

$$(R$(1))/composed/manifest.json: $$(R$(1))/broken/manifest.json
	$(SS3DCTL) $(QUIET) compose $$(R$(1))/broken $(ENGINE) --bank $(call bank_of,$(1)) --out $$(R$(1))/composed --round $(1) \
	  --variants $(VARIANTS) --seed $(call seed_of,$(1)) --min-points $(MIN_POINTS) --cars $(CARS) --pedestrians $(PEDESTRIANS) --cyclists $(CYCLISTS)

TD$(1) := $(strip $(call train_data,$(RUN)/round-$(call pad,$(1))))
TB$(1) := $(call train_bank,$(1))
$$(R$(1))/model/student.pt: $$(addsuffix /manifest.json,$$(TD$(1)) $$(TB$(1)))
	$(SS3DCTL) $(QUIET) train $$(TD$(1)) --init $$(I$(1)) --out $$(R$(1))/model --source $(TRAIN_SOURCE)$$(if $$(TB$(1)), --bank $$(TB$(1))) \
	  --epochs $(TRAIN_EPOCHS) --batch-size $(BATCH) --lr $(TRAIN_LR) --ema $(EMA) --seed $(call seed_of,$(1)) \
	  --min-points $(MIN_POINTS) --cars $(CARS) --pedestrians $(PEDESTRIANS) --cyclists $(CYCLISTS) --device $(DEVICE)$(KERNEL_FLAGS)

$$(R$(1))/eval.json: $$(R$(1))/model/$(MODEL_DONE) $(VAL)/manifest.json
	$(PREDICT) $(VAL) $(ENGINE) --model $$(R$(1))/model/$(EVAL_FILE) --out $$(R$(1))/val-pred --round $(1) --score-thresh $(SCORE_THRESH) $(PREDICT_DEVICE)
	$(SS3DCTL) $(QUIET) eval --gt $(VAL) --pred $$(R$(1))/val-pred --json $$@ --force

$$(R$(1))/model/teacher.pt: $$(R$(1))/model/student.pt

.PHONY: round-$(1)
round-$(1): $(if $(filter 1,$(1)),$(RUN)/round-00/eval.json)
	@test -f $$(M$(1)) || { echo "error: round-$(1) needs the model of round $(call prev,$(1)) ($$(M$(1))): run make round-$(call prev,$(1)) first" >&2; exit 2; }
	@$$(MAKE) --no-print-directory $$(R$(1))/eval.json
	@echo "round $(1) done: $$(R$(1))"
endef

# Rounds 1..max(T, 12) get rules, so `make round-N` works for any N up to that without setting T.
ROUND_NUMBERS := $(shell seq 1 $(shell echo $$(( $(T) > 12 ? $(T) : 12 ))))
$(foreach n,$(ROUND_NUMBERS),$(eval $(call ROUND_RULES,$(n))))
$(foreach n,$(ROUND_NUMBERS),$(eval $(call DETECTOR_ROUND_RULES,$(n))))

# The teacher of round 1 is the pretrained detector: pretrain writes student.pt and teacher.pt together.
$(RUN)/round-00/model/teacher.pt: $(RUN)/round-00/model/student.pt

.PHONY: pretrain-round rounds report curate
pretrain-round: $(RUN)/round-00/eval.json

rounds: $(RUN)/round-00/eval.json
	@for n in $$(seq 1 $(T)); do $(MAKE) --no-print-directory round-$$n || exit $$?; done
	@$(MAKE) --no-print-directory curate CURATE_ROUND=$(or $(CURATE_ROUND),$(T))
	$(SS3DCTL) report $(RUN)

# The curated dataset of a run: its own scenes with every annotated box and the bank of round CURATE_ROUND
# (empty: the last finished round), HARVEST_SCORE=S adding the final teacher's predictions that overlap
# no kept box. Always called: the step reuses every shard whose inputs are unchanged.
curate:
	$(SS3DCTL) $(QUIET) curate $(RUN) $(ENGINE) --out $(RUN)/curated$(if $(CURATE_ROUND), --round $(CURATE_ROUND))$(if $(HARVEST_SCORE), --harvest-score $(HARVEST_SCORE))

report:
	$(SS3DCTL) report $(RUN)
