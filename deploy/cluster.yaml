# Ray cluster launcher config for an on-premises cluster (machines you already have, reached over
# SSH). deploy/README.md walks through it; in short, from the repository root on your laptop:
#
#   ray get-auth-token --generate              # once: ~/.ray/auth_token, copied to every node below
#   export RAY_AUTH_MODE=token
#   ray up deploy/cluster.yaml                 # after filling in the placeholders
#   ray submit deploy/cluster.yaml deploy/train.py -- --config ~/poaql/configs/cluster.yaml
#   ray down deploy/cluster.yaml
#
# Placeholders to fill in (tests/test_cluster.py fills them and runs Ray's own validation):
#   <HEAD_IP>, <WORKER_IP_1>, <WORKER_IP_2>  addresses of the machines on your private network
#   <SSH_USER>                               the account ray up logs in as (needs Python 3.11)
#   <REPO_URL>, <REV>                        where to pip install poaql-dist from, and the commit:
#                                            sed -e "s|<REV>|$(git rev-parse HEAD)|" ...
#
# Resources. The local provider cannot declare node types: each node advertises what
# `ray start` detects (all its cores) unless the start commands below say otherwise. The actors
# ask for (configs/cluster.yaml):
#   rollout worker  runtime.worker_cpus  = 1 CPU each, spread over all nodes (SPREAD)
#   replay shard    runtime.replay_cpus  = 0.5 CPU each, on the driver's (head) node
#   learner         runtime.learner_cpus = 1 CPU (+ runtime.learner_num_gpus GPU), head node
#   coordinator     0 CPU, head node (it serves the status page on 127.0.0.1:8266)
# so the head needs >= 1 + 0.5 x replay_shards CPUs (3 for 4 shards) plus room for the GCS,
# the dashboard and the driver, and the cluster needs >= runtime.workers x worker_cpus CPUs
# (64 for configs/cluster.yaml) in total. The head's --num-cpus below keeps most of its cores
# free for those daemons; raise it on a big head machine.

cluster_name: poaql

provider:
  type: local
  head_ip: <HEAD_IP>
  worker_ips:
    - <WORKER_IP_1>
    - <WORKER_IP_2>

auth:
  ssh_user: <SSH_USER>
  # ssh_private_key: ~/.ssh/id_ed25519     # default: your SSH agent / ~/.ssh config

# min_workers / max_workers default to the number of worker_ips: every listed machine joins
# (the local provider cannot create machines).
idle_timeout_minutes: 5

# Copied from the laptop (paths relative to the directory you run `ray up` in: the repo root).
file_mounts:
  ~/poaql/configs: ./configs
  # The cluster's shared secret for Ray token authentication (mode 600 is kept by rsync).
  ~/.ray/auth_token: ~/.ray/auth_token

rsync_exclude:
  - "**/__pycache__"

# Every node: a Python 3.11 venv with this package at <REV>. The rollout workers and the learner
# run on CPU (torch's CPU wheel); for a GPU learner see deploy/cluster-aws.yaml (ray.head.gpu).
setup_commands:
  - test -x ~/poaql-venv/bin/python || python3.11 -m venv ~/poaql-venv
  - ~/poaql-venv/bin/pip install --quiet --upgrade pip
  - ~/poaql-venv/bin/pip install --quiet --index-url https://download.pytorch.org/whl/cpu torch==2.13.0
  - ~/poaql-venv/bin/pip install --quiet "poaql-dist @ git+<REPO_URL>@<REV>"
  # Login shells (ray submit / ray exec / ray attach) use the venv and keep token auth on.
  - >-
    grep -q poaql-venv ~/.bashrc ||
    echo 'source ~/poaql-venv/bin/activate; export RAY_AUTH_MODE=token OMP_NUM_THREADS=1' >> ~/.bashrc

head_setup_commands: []
worker_setup_commands: []

# `ray stop` here stops Ray on that (dedicated) cluster machine only.
# --dashboard-host=127.0.0.1: Ray's dashboard / job API stays on the head's loopback; reach it
# through `ray dashboard deploy/cluster.yaml` (an SSH tunnel), see deploy/README.md.
head_start_ray_commands:
  - ~/poaql-venv/bin/ray stop
  - >-
    ulimit -n 65536;
    RAY_AUTH_MODE=token ~/poaql-venv/bin/ray start --head --port=6379
    --num-cpus=4 --dashboard-host=127.0.0.1 --dashboard-port=8265
    --autoscaling-config=~/ray_bootstrap_config.yaml --disable-usage-stats

worker_start_ray_commands:
  - ~/poaql-venv/bin/ray stop
  - >-
    ulimit -n 65536;
    RAY_AUTH_MODE=token ~/poaql-venv/bin/ray start --address=$RAY_HEAD_IP:6379
    --disable-usage-stats
