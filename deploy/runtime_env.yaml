# Runtime environment of a training job submitted from the repository root:
#
#   ray job submit --address http://127.0.0.1:8265 --working-dir . \
#       --runtime-env deploy/runtime_env.yaml -- \
#       poaql train --config configs/cluster.yaml --runs /home/ubuntu/poaql-runs
#
# --working-dir . ships this checkout (what .gitignore and `excludes` below leave out stays
# home). Ray unpacks it on every node and puts it first on PYTHONPATH, so the driver and every
# actor import `poaql_dist` from the submitted checkout, over the dependencies (torch, ray,
# numba, ...) that the cluster's setup commands installed with the package. There is no `pip:`
# field on purpose: reinstalling torch into a per-job environment takes minutes and gigabytes.
#
# Give `--runs` an absolute path on the head node: the job's working directory is a temporary
# copy that Ray deletes, and the learner and replay shards (on the head) write checkpoints and
# replay snapshots under the run directory.

excludes:
  - .git/
  - .venv/
  # Anchored, no trailing slash: "runs/" keeps an empty runs/ folder's own entry in the upload.
  - /runs
  # Without a trailing slash: gitwildmatch's "dir/" form does not match the directory itself
  # when Ray tests the bare path, so bytecode caches could slip into the upload.
  - "__pycache__"
  - "*.pyc"
  - "*.egg-info"

env_vars:
  # One thread per process: each rollout worker and the learner ask Ray for one CPU.
  OMP_NUM_THREADS: "1"
  MKL_NUM_THREADS: "1"
  OPENBLAS_NUM_THREADS: "1"
  NUMBA_NUM_THREADS: "1"
  PYTHONUNBUFFERED: "1"
  # `ray job stop` sends SIGINT (Ctrl-C) instead of SIGTERM and waits up to 2 minutes: the
  # trainer then stops its actors and writes a final checkpoint, as on Ctrl-C in a terminal.
  RAY_JOB_STOP_SIGNAL: SIGINT
  RAY_JOB_STOP_WAIT_TIME_S: "120"

config:
  # The first job on a fresh node unpacks the working dir and JIT-compiles the numba kernels.
  setup_timeout_seconds: 600
