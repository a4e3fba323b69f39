# configs/local.yaml (the paper's training case and Table I recipe) with two data-parallel
# learner ranks and two rollout workers on one machine:
#   make train-local CONFIG=configs/local-2ranks.yaml     (or poaql train --config ...)
# Two ranks at batch 64 take one Adam step on 128 samples per buffer and, at replay ratio 1,
# half as many steps per env step as one learner: lr x 2 (the linear scaling rule for data-
# parallel SGD) and a target copy every 500 updates keep the step size per sample and the
# target period in env steps those of the one-learner recipe. worker_nice lets the ranks,
# which wait on each other in every all_reduce, run first when they share cores with the
# workers (docs/scaling.md has the measurements).
base: local.yaml
name: local-2ranks
train:
  lr: 2.0e-4
  target_update: 500
runtime:
  workers: 2
  learners: 2
  worker_nice: 10
