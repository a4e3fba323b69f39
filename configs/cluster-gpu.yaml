# configs/cluster.yaml with GPU learner ranks: only for clusters with GPU nodes
# (deploy/cluster-aws.yaml: head_node_type ray.head.gpu, or GPU worker nodes). Each rank keeps
# its networks and batches on CUDA and the group all-reduces with NCCL. On a cluster with too
# few GPUs the run stops at start with a one-line error instead of waiting forever.
# The balance at replay ratio 1 (docs/scaling.md, "Sizing a cluster with learner ranks"):
#   64 rollout workers x 7,577 egoistic samples/s = 485,000 samples/s             [measured
#                                                                                  per worker]
#   a GPU rank at batch 1024: 120 updates/s = 122,900 egoistic samples/s         [ASSUMED: no
#     GPU was available here; measure with `poaql bench learner --device cuda` and redo this]
#   4 ranks x 122,900 = 491,600 >= 485,000: no worker waits.
# CPUs: 64 workers + 4 ranks x 1 + 4 shards x 0.5 = 70; GPUs: 4 x 1. The ranks step on
# 4 x 1024 = 4,096 samples per buffer per update: the learning rate for that batch is not
# tuned (the 2-rank recipe doubles it; linear scaling would give 6.4e-3).
base: cluster.yaml
name: cluster-gpu
train:
  batch_size: 1024
runtime:
  workers: 64
  learners: 4
  replay_shards: 4
  learner_num_gpus: 1
