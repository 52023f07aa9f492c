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
# The synthetic world: kind (the original one, which the README's benchmarks measured) or street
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

# Curation thresholds.
SCORE_THRESH ?= 0.1
TAU_LOW ?= 0.01
MARGIN ?= 0.0
MINE_MIN_SCORE ?= 0.1
# Caps on the adaptive thresholds (a weak teacher's breakpoints can admit nearly everything):
# lambda_u <= -ln 0.5 (a mined box scores >= ~0.5), lambda_v <= 0.5 (paired IoU >= 0.5).
MAX_CLS_LOSS ?= 0.6931471805599453
MAX_REG_LOSS ?= 0.5
# Ablations: MINE_FLAGS=--no-dlf (or --no-dcs, --no-dcf) switches one criterion off;
# MINE=0 mines nothing, so the bank stays the sparse annotations ("RBMM only");
# BREAK_FLAGS=--keep-points deletes no background ("CMIM only").
MINE_FLAGS ?=
MINE ?= 1
BREAK_FLAGS ?=
VARIANTS ?= 2
MIN_POINTS ?= 5
CARS ?= 15
PEDESTRIANS ?= 10
CYCLISTS ?= 10
