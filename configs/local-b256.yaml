# configs/local.yaml (the paper's training case) at batch 256 per buffer, the learning rate and
# the target period scaled: the batch-size study of issue 23 (docs/scaling.md, "Batch size").
# The recipe `make train-local WORKERS=2` trains (the Makefile's CONFIG) and `poaql bench
# learner` measures by default: chosen by time to quality (10.3 and 12.1 minutes on 2 cores).
# At replay ratio 1 a batch of 256 takes a quarter of the Adam steps of batch 64 per env step:
# lr x 4 (the linear scaling rule) and a target copy every 250 updates keep the step size per
# sample and the target period in samples those of the Table I recipe. One rank drew 8,787
# samples/s at batch 256 in bf16, 2.63x the December 17 learner at batch 64 (2.09x in fp32;
# docs/scaling.md, "Mixed precision").
base: local.yaml
name: local-b256
train:
  batch_size: 256
  lr: 4.0e-4
  target_update: 250
  # bf16 mixed precision where the CPU (or GPU) multiplies bfloat16 in hardware, else fp32
  # (poaql_dist/learning/precision.py; docs/scaling.md, "Mixed precision").
  precision: auto
