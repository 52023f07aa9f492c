# Settings of the SS3D++ loop. Override any of them on the make command line:
#   make rounds T=10 RUN=runs/exp1 DATA=data/train VAL=data/val SIZE=small
# The CLI through the checkout's virtual environment (PYTHON, set by the Makefile), not a PATH entry.
SS3DCTL ?= $(PYTHON) -m ss3dctl
QUIET ?= --quiet
# Where the sharded steps run: WORKERS local processes (each with cores/WORKERS threads), or
# EXECUTOR=ray (pip install -e '.[ray]'; RAY_ADDRESS=... joins a cluster, else a local Ray starts).
WORKERS ?= 1
EXECUTOR ?= local
RAY_ADDRESS ?=
ENGINE = --workers $(WORKERS) --executor $(EXECUTOR)$(if $(RAY_ADDRESS), --ray-address $(RAY_ADDRESS))

# Datasets: DATA is fully annotated (its truth is hidden by sparsify), VAL is for AP only.
DATA ?= runs/data/train
VAL ?= runs/data/val
TRAIN_SCENES ?= 200
VAL_SCENES ?= 100
DATA_SEED ?= 1
VAL_SEED ?= 2
# The built-in detector looks forward (x in [0, 70.4]); the front half of the sweep is all it sees.
SYNTH_FOV ?= 180
# The synthetic world: kind (the original one, which the early benchmarks measured) or street
# (ignored vans/trucks/buses, parked rows, unlabeled bicycles and clutter, far objects, crowds).
WORLD ?= kind

# The run folder: RUN/sparse, RUN/round-00 (pretrain), RUN/round-01 ... RUN/report.
RUN ?= runs/default
SPARSE ?= $(RUN)/sparse
PER_SCENE ?= 1
STRATEGY ?= random
LABELED_FRACTION ?= 1.0
NOISE_RATIO ?= 0.0
SPARSE_SEED ?= 0

# Rounds and the detector.
T ?= 10
SIZE ?= small
PRETRAIN_EPOCHS ?= 20
TRAIN_EPOCHS ?= 6
BATCH ?= 4
PRETRAIN_LR ?= 3e-3
TRAIN_LR ?= 1.5e-3
# A round trains ~1000 steps here (the paper's runs are far longer): with alpha = 0.999 the teacher
# would still be 37% the pretrained weights after round 1, so the default window is ~100 steps.
EMA ?= 0.99
# Alternative CPU kernels of the pillar detector for pretrain and train (the same arithmetic up to
# rounding; bench/train_cost.py measures them), e.g. KERNELS="gemm-wgrad sparse-first-conv". None by default.
KERNELS ?=
KERNEL_FLAGS = $(foreach k,$(KERNELS), --kernel $(k))
# Which of a round's two detectors eval scores on VAL: the EMA teacher, the one the round hands on
# (the next round mines with it), or the student. The teacher is the steadier one: two seeds of one
# round put the students further apart than the teachers (bench/RESULTS.md, "Which detector a round
# is scored by"). make does not track this setting: after
# changing it, delete RUN/round-*/eval.json to rescore a run.
EVAL_MODEL ?= teacher

# Curation thresholds.
SCORE_THRESH ?= 0.1
# From the removal curve (make bench-removal, bench/RESULTS.md): >= 98% of the missing objects' points
# removed at a small share of the background (the paper: 0.01 with no margin).
TAU_LOW ?= 0.1
MARGIN ?= 0.2
MINE_MIN_SCORE ?= 0.1
# Caps on the adaptive thresholds (a weak teacher's breakpoints can admit nearly everything):
# lambda_u <= -ln 0.5 (a mined box scores >= ~0.5), lambda_v <= 0.5 (paired IoU >= 0.5).
MAX_CLS_LOSS ?= 0.6931471805599453
MAX_REG_LOSS ?= 0.5
# The density curriculum (DCF): lambda_k falls from d0 (init-density, floored at d_min) to d_min per
# class over rounds 0..T_down, T_down = DOWN_FRACTION * T (the paper: 4/5), and never rises.
DOWN_FRACTION ?= 0.8
D_MIN_CAR ?= 10.0
D_MIN_PEDESTRIAN ?= 5.0
D_MIN_CYCLIST ?= 5.0
D_MIN_FLAGS = --d-min-car $(D_MIN_CAR) --d-min-pedestrian $(D_MIN_PEDESTRIAN) --d-min-cyclist $(D_MIN_CYCLIST)
# Bank self-correction: each mining round re-checks every mined bank instance with its teacher and
# retires those no same-class candidate at 3D IoU >= REVISE_IOU supports at the round's thresholds.
REVISE_IOU ?= 0.5
# Ablations: MINE_FLAGS=--no-dlf (or --no-dcs, --no-dcf) switches one criterion off;
# MINE_FLAGS=--no-revise keeps every mined instance (no bank self-correction), --retire-after 2
# retires only what two rounds running do not support;
# MINE=0 mines nothing, so the bank stays the sparse annotations ("RBMM only");
# BREAK_FLAGS=--keep-points deletes no background ("CMIM only").
MINE_FLAGS ?=
MINE ?= 1
# TEMPORAL=1 refines each round's mined bank with the sequences (refine-temporal, the paper's appendix
# Algorithm "refine"); the refined bank is what break-background, compose and the next round's mine read.
TEMPORAL ?= 0
# e.g. REFINE_FLAGS="--motion none" (the paper's algorithm; the default --motion linear measured better), "--size-from median".
REFINE_FLAGS ?=
BREAK_FLAGS ?=
# What a round trains on: composed (compose's VARIANTS per scene), broken+bank (the broken scenes,
# GT-sampled from the round's bank at every step with the targets below; compose is not run), or both.
TRAIN_SOURCE ?= composed
VARIANTS ?= 2
MIN_POINTS ?= 5
CARS ?= 15
PEDESTRIANS ?= 10
CYCLISTS ?= 10

# make stream (pipelines/stream.mk, `ss3dctl stream`): SS3D++ on streaming unlabeled scenes. The stream
# starts from STREAM_INITIAL sparsely labeled scenes, then STREAM_BATCHES batches of STREAM_BATCH
# unlabeled scenes arrive; each runs STREAM_ROUNDS rounds on the batch and the memory (at most
# STREAM_MEMORY scenes, redrawn with STREAM_SEED after each batch). The loop settings above apply to
# every round; STREAM_OFFLINE_ROUNDS is the offline run's T on the same scenes (make stream-offline).
STREAM_RUN ?= runs/stream
STREAM_INITIAL ?= 200
STREAM_BATCH ?= 100
STREAM_MEMORY ?= 100
STREAM_ROUNDS ?= 2
STREAM_INITIAL_ROUNDS ?= 2
STREAM_SEED ?= 0
STREAM_BATCHES ?= 10
STREAM_OFFLINE_ROUNDS ?= 3
