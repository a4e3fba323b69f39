# Ray cluster launcher config for AWS: a head node that holds the driver, the replay shards and
# the coordinator, CPU worker nodes for the rollout workers and learner ranks, and (on demand) a
# GPU node for GPU learner ranks. From the repository
# root on your laptop (with AWS credentials, `pip install boto3`, and Ray 2.60 like the cluster):
#
#   ray get-auth-token --generate              # once: ~/.ray/auth_token, copied to every node
#   export RAY_AUTH_MODE=token
#   ray up deploy/cluster-aws.yaml             # after filling in the placeholders
#   ray dashboard deploy/cluster-aws.yaml &    # SSH tunnel to Ray's dashboard / job API
#   ray job submit --address http://127.0.0.1:8265 --working-dir . \
#       --runtime-env deploy/runtime_env.yaml -- \
#       poaql train --config configs/cluster.yaml --runs /home/ubuntu/poaql-runs
#   ray down deploy/cluster-aws.yaml
#
# Placeholders (tests/test_cluster.py fills them and runs Ray's own validation):
#   <UBUNTU_AMI>       an Ubuntu 22.04/24.04 x86_64 AMI in the region (Python comes from uv)
#   <GPU_AMI>          an Ubuntu GPU AMI with NVIDIA drivers (only for ray.head.gpu)
#   <SECURITY_GROUP_ID> a security group you create first (deploy/README.md): SSH from your address
#                      only, all traffic between its own members. Without SecurityGroupIds the
#                      launcher makes its own group, which always admits SSH from 0.0.0.0/0.
#   <REPO_URL>, <REV>  where to pip install poaql-dist from, and the commit to install
#
# Resources match what the actors ask for (docs/scaling.md sizes the configs):
#   configs/cluster.yaml      10 workers x 1 CPU + 52 learner ranks x 1 CPU (SPREAD) + 2 replay
#                             shards x 0.5 CPU = 63 CPUs;
#   configs/cluster-gpu.yaml  64 workers x 1 CPU + 4 replay shards x 0.5 CPU + 4 learner ranks
#                             x (1 CPU + 1 GPU) = 70 CPUs, 4 GPUs.
#   ray.head.cpu   m6i.2xlarge, 8 vCPU, advertised as CPU 4: the shards (1-2) + spare; the
#                  other cores stay free for the GCS, the dashboard and the driver.
#   ray.head.gpu   g5.2xlarge, 8 vCPU + 1 A10G, advertised as CPU 4 + GPU 1: a GPU head for a
#                  one-rank GPU learner (set head_node_type to it and runtime.learners=1).
#   ray.worker.cpu c6i.8xlarge, 32 vCPU, CPU 32: two of them (64 CPUs) hold either config's
#                  CPU actors.
#   ray.worker.gpu g5.12xlarge, 48 vCPU + 4 A10G, advertised as CPU 44 + GPU 4: launched by the
#                  autoscaler when configs/cluster-gpu.yaml's placement group asks for 4 GPUs.

cluster_name: poaql
max_workers: 5
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false # `ray down` terminates: no stopped instances left to pay for

auth:
  ssh_user: ubuntu

available_node_types:
  ray.head.cpu:
    resources: {CPU: 4}
    node_config:
      InstanceType: m6i.2xlarge
      ImageId: <UBUNTU_AMI>
      SecurityGroupIds: [<SECURITY_GROUP_ID>]
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 100}
  ray.head.gpu:
    resources: {CPU: 4, GPU: 1}
    min_workers: 0
    max_workers: 0 # never launched as a worker; a head type only
    node_config:
      InstanceType: g5.2xlarge
      ImageId: <GPU_AMI>
      SecurityGroupIds: [<SECURITY_GROUP_ID>]
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 150}
  ray.worker.cpu:
    resources: {CPU: 32}
    min_workers: 2
    max_workers: 4
    node_config:
      InstanceType: c6i.8xlarge
      ImageId: <UBUNTU_AMI>
      SecurityGroupIds: [<SECURITY_GROUP_ID>]
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 60}

  ray.worker.gpu:
    resources: {CPU: 44, GPU: 4}
    min_workers: 0
    max_workers: 1
    node_config:
      InstanceType: g5.12xlarge
      ImageId: <GPU_AMI>
      SecurityGroupIds: [<SECURITY_GROUP_ID>]
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 150}

head_node_type: ray.head.cpu

file_mounts:
  ~/poaql/configs: ./configs
  # The cluster's shared secret for Ray token authentication.
  ~/.ray/auth_token: ~/.ray/auth_token

rsync_exclude:
  - "**/__pycache__"

# Every node: Python 3.11 from uv, a venv with this package at <REV>.
setup_commands:
  - test -x ~/.local/bin/uv || curl -LsSf https://astral.sh/uv/install.sh | sh
  - test -x ~/poaql-venv/bin/python || ~/.local/bin/uv venv --python 3.11 ~/poaql-venv
  - >-
    grep -q poaql-venv ~/.bashrc ||
    echo 'source ~/poaql-venv/bin/activate; export RAY_AUTH_MODE=token OMP_NUM_THREADS=1' >> ~/.bashrc

# The head gets torch's default (CUDA) wheel so that ray.head.gpu works, plus boto3 for the
# autoscaler; CPU workers get the much smaller CPU wheel.
head_setup_commands:
  - ~/.local/bin/uv pip install --python ~/poaql-venv/bin/python "poaql-dist @ git+<REPO_URL>@<REV>" "boto3>=1.26"
worker_setup_commands:
  - ~/.local/bin/uv pip install --python ~/poaql-venv/bin/python --index-url https://download.pytorch.org/whl/cpu torch==2.13.0
  - ~/.local/bin/uv pip install --python ~/poaql-venv/bin/python "poaql-dist @ git+<REPO_URL>@<REV>"

# --dashboard-host=127.0.0.1 (Ray's AWS default is 0.0.0.0): Ray's dashboard and job API are
# reached only through an SSH tunnel (`ray dashboard deploy/cluster-aws.yaml`).
head_start_ray_commands:
  - ~/poaql-venv/bin/ray stop
  - >-
    ulimit -n 65536;
    RAY_AUTH_MODE=token ~/poaql-venv/bin/ray start --head --port=6379 --object-manager-port=8076
    --dashboard-host=127.0.0.1 --dashboard-port=8265
    --autoscaling-config=~/ray_bootstrap_config.yaml --disable-usage-stats

worker_start_ray_commands:
  - ~/poaql-venv/bin/ray stop
  - >-
    ulimit -n 65536;
    RAY_AUTH_MODE=token ~/poaql-venv/bin/ray start --address=$RAY_HEAD_IP:6379
    --object-manager-port=8076 --disable-usage-stats
