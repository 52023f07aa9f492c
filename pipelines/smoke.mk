# make smoke: the whole loop on 10 synthetic scenes, 2 rounds, the smallest detector.
SMOKE_RUN ?= runs/smoke
SMOKE_SETTINGS = RUN=$(SMOKE_RUN) DATA=$(SMOKE_RUN)/data/train VAL=$(SMOKE_RUN)/data/val \
  TRAIN_SCENES=10 VAL_SCENES=10 T=2 SIZE=micro PRETRAIN_EPOCHS=3 TRAIN_EPOCHS=2 VARIANTS=2 BATCH=2
