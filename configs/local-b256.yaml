# configs/local.yaml (the paper's training case) at batch 256 per buffer, the learning rate and
# the target period scaled: the batch-size study of issue 23 (docs/scaling.md, "Batch size").
#   make train-local WORKERS=2 CONFIG=configs/local-b256.yaml     (or poaql train --config ...)
# At replay ratio 1 a batch of 256 takes a quarter of the Adam steps of batch 64 per env step:
# lr x 4 (the linear scaling rule) and a target copy every 250 updates keep the step size per
# sample and the target period in samples those of the Table I recipe. One update costs about
# 3.1x batch 64's on one CPU core, so a sample costs about 0.78x (docs/scaling.md).
base: local.yaml
name: local-b256
train:
  batch_size: 256
  lr: 4.0e-4
  target_update: 250
