# configs/cluster.yaml with a GPU reserved for the learner: only for clusters whose head node
# has a GPU (deploy/cluster-aws.yaml: head_node_type ray.head.gpu). On a cluster without one the
# learner is never scheduled and the run hangs.
# Note: the learner keeps its networks on the CPU today (poaql_dist/learning/learner.py does
# not move them to CUDA), so this reserves the GPU without using it yet.
base: cluster.yaml
name: cluster-gpu
runtime:
  learner_num_gpus: 1
