# The paper's training case on a Ray cluster (deploy/README.md): 64 rollout workers spread over
# the nodes (SPREAD), 4 replay shards and the learner on the driver's (head) node.
#   ray job submit --working-dir . --runtime-env deploy/runtime_env.yaml -- \
#       poaql train --config configs/cluster.yaml --runs /home/ubuntu/poaql-runs
# The cluster needs 64 x worker_cpus CPUs for the workers, and the head
# learner_cpus + 4 x replay_cpus = 3 CPUs: Ray waits (the run sits still) until they exist.
# docs/scaling.md explains why one learner cannot keep 64 workers busy at replay_ratio 1.
base: local.yaml
name: cluster
runtime:
  workers: 64
  replay_shards: 4
  worker_cpus: 1.0
  learner_cpus: 1.0
  replay_cpus: 0.5
  # 0 on purpose: a GPU request on a CPU-only cluster is never scheduled and the run hangs
  # waiting for it. configs/cluster-gpu.yaml asks for one.
  learner_num_gpus: 0
  # The status page binds the head's loopback only; open it through an SSH tunnel.
  dashboard_host: 127.0.0.1
  dashboard_port: 8266
