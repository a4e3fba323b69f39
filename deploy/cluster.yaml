# Ray cluster launcher config for an on-premises cluster (machines you already have, reached over
# SSH). deploy/README.md walks through it; in short, from the repository root on your laptop:
#
#   ray get-auth-token --generate              # once: ~/.ray/auth_token, copied to every node below
#   export RAY_AUTH_MODE=token
#   python deploy/fill_cluster.py deploy/cluster.yaml my-site.yaml --fill REPO_URL=... \
#       --fill REV=$(git rev-parse HEAD) -o deploy/my-cluster.yaml
#   ray up deploy/my-cluster.yaml
#   ray submit deploy/my-cluster.yaml deploy/train.py -- --config ~/poaql/configs/cluster.yaml
#   ray rsync-down deploy/my-cluster.yaml '~/poaql-runs/cluster' runs/
#   ray down deploy/my-cluster.yaml
#
# Placeholders, filled in by deploy/fill_cluster.py (this file stays valid under Ray's schema as
# it is; tests/test_cluster.py checks that, then runs the commands above against two SSH nodes):
#   <HEAD_IP>, <WORKER_IP_1>, <WORKER_IP_2>  provider.head_ip / worker_ips in your override file:
#                                            the machines' addresses on your private network
#   <SSH_USER>                               auth.ssh_user (the account ray up logs in as, with
#                                            Python 3.11), next to auth.ssh_private_key
#   <REPO_URL>, <REV>                        --fill: where to pip install poaql-dist from, and
#                                            the commit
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
  # ssh_private_key: ~/.ssh/id_ed25519     # default: your SSH agent / ~/.ssh config. Set it
  # for the local provider: `ray up` copies it to the head, whose autoscaler logs in to the
  # worker machines with it.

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
# through `ray dashboard deploy/my-cluster.yaml` (an SSH tunnel), see deploy/README.md.
# RAY_enable_autoscaler_v2=0: the head's autoscaler is the one that sets up the worker machines
# (over SSH, with the key `ray up` copies to the head), and Ray 2.60's default v2 autoscaler
# never does so for the local provider (it adds "1 node" every 5 s and launches none); v1 does.
# (`ray up` exports RAY_enable_autoscaler_v2=1 before these commands; this setting wins.)
head_start_ray_commands:
  - ~/poaql-venv/bin/ray stop
  - >-
    ulimit -n 65536;
    RAY_AUTH_MODE=token RAY_enable_autoscaler_v2=0 ~/poaql-venv/bin/ray start --head --port=6379
    --num-cpus=4 --dashboard-host=127.0.0.1 --dashboard-port=8265
    --autoscaling-config=~/ray_bootstrap_config.yaml --disable-usage-stats

# `ray down` runs `ray stop` on the head only (the local provider cannot stop a machine), so a
# worker stops its Ray on its own once the head is gone: `ray start --block` stays, watching the
# node's Ray processes, and ends them when one exits; the raylet exits 20 s after it lost the
# head's GCS (RAY_gcs_rpc_server_reconnect_timeout_s; Ray's default of 60 s buys nothing here:
# without GCS fault tolerance a worker cannot rejoin a restarted head); the `ray stop --force`
# after it ends the agents the raylet started (they would wait a minute for the lost GCS).
# Without this a worker's log monitor runs on forever after `ray down`. ~/ray-watch.pid lets
# the next `ray up` end that watcher before it restarts Ray; the loop waits for the node to be
# up and shows its `ray start` output (~/ray-start.log) in the autoscaler's log.
worker_start_ray_commands:
  - kill $(cat ~/ray-watch.pid 2>/dev/null) 2>/dev/null; ~/poaql-venv/bin/ray stop
  - >-
    ulimit -n 65536;
    RAY_AUTH_MODE=token RAY_gcs_rpc_server_reconnect_timeout_s=20 PYTHONUNBUFFERED=1
    nohup sh -c '~/poaql-venv/bin/ray start --address=$RAY_HEAD_IP:6379 --disable-usage-stats
    --block; ~/poaql-venv/bin/ray stop --force' > ~/ray-start.log 2>&1 < /dev/null &
    echo $! > ~/ray-watch.pid;
    for i in $(seq 90); do grep -q "Ray runtime started" ~/ray-start.log && break;
    kill -0 $! || break; sleep 1; done;
    cat ~/ray-start.log; grep -q "Ray runtime started" ~/ray-start.log
