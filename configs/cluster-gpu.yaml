# configs/cluster.yaml with a GPU reserved for the learner: only for clusters whose head node
# has a GPU (deploy/cluster-aws.yaml: head_node_type ray.head.gpu). The learner keeps its
# networks and batches on CUDA there (poaql_dist/learning/learner.py: learner_device). On a
# cluster with no GPU the run stops at start with a one-line error instead of waiting forever.
base: cluster.yaml
name: cluster-gpu
runtime:
  learner_num_gpus: 1
