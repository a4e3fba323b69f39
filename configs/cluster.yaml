# The paper's training case on a CPU-only Ray cluster (deploy/README.md), sized so that no
# rollout worker waits at replay ratio 1 (train.replay_ratio, the paper's setting):
#   ray job submit --working-dir . --runtime-env deploy/runtime_env.yaml -- \
#       poaql train --config configs/cluster.yaml --runs /home/ubuntu/poaql-runs
# The balance (docs/scaling.md, "Sizing a cluster with learner ranks"):
#   a rollout worker at full speed makes   s_e = 7,577 egoistic samples/s          [measured]
#   a CPU learner rank at batch 64 draws   U x B = 2,519 egoistic samples/s         [measured]
#   a group of many ranks over 10 GbE      e = 0.6 of that per rank                 [assumed;
#                                          2 ranks on one machine measured 0.80]
#   no worker waits when L x e x 2,519 >= N x 7,577 x ratio:
#   52 x 0.6 x 2,519 = 78,600  >=  10 x 7,577 x 1 = 75,800 egoistic samples/s.
# CPUs: 10 workers x 1 + 52 ranks x 1 + 2 shards x 0.5 = 63 (Ray waits, the run sits still,
# until they exist). The 52 ranks step on 52 x 64 = 3,328 samples per buffer per update: how
# well the method learns at that batch (and which learning rate it needs) was never measured;
# configs/local-2ranks.yaml doubles lr for 2 ranks. The replay carries 10 workers with one
# shard (about 18 per shard); two keep sampling for 52 ranks (2,000 requests/s) off one queue.
base: local.yaml
name: cluster
runtime:
  workers: 10
  learners: 52
  learner_placement: SPREAD
  replay_shards: 2
  worker_cpus: 1.0
  learner_cpus: 1.0
  replay_cpus: 0.5
  # 0 on purpose: a GPU request on a CPU-only cluster is never scheduled and the run hangs
  # waiting for it. configs/cluster-gpu.yaml asks for GPUs.
  learner_num_gpus: 0
  # The status page binds the head's loopback only; open it through an SSH tunnel.
  dashboard_host: 127.0.0.1
  dashboard_port: 8266
