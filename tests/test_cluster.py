"""deploy/ and configs/cluster*.yaml: Ray's own validation of the cluster-launcher YAMLs and the
job runtime env, and a real two-node Ray cluster on this machine.

The cluster tests start a head (`ray start --head`) and a second node (`ray start --address`),
each in its own network namespace with its own address (10.77.0.1 / 10.77.0.2 over a veth pair)
when this process may create namespaces (root, `ip netns`), else both on loopback with distinct
node resources (`head`, `node2`), each with its own `--temp-dir` and free ports so that other Ray
instances on the machine are never touched. Token authentication stays on (a token made for
the test). Then:
- a warm-up job: each node unpacks the working dir and compiles the numba kernels into it;
- the job API answers 401 without the token, and (namespaces) is not reachable from node2;
- `ray job submit --working-dir <copy of the repo> --runtime-env deploy/runtime_env.yaml` of a
  30-second training: the job succeeds, a checkpoint and metrics.parquet are written, and
  workers.json shows rollout workers on both nodes;
- `ray job stop` of a running job: STOPPED, with a final checkpoint (SIGINT, runtime_env.yaml);
- deploy/train.py, the script `ray submit` runs on the head node (`ray submit` itself needs SSH
  to the nodes, see deploy/README.md), run on the head node the way `ray submit` runs it.
The fixture tears the cluster down whatever happens: it kills exactly the processes it started
(those in its namespaces, its process sessions, or carrying its marker variable) and deletes its
namespaces. `POAQL_CLUSTER_NETNS=0` forces the loopback variant.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

ray = pytest.importorskip("ray")

from poaql_dist.config import load_config  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
BIN = Path(sys.executable).parent  # the venv's python, ray
PLACEHOLDER = re.compile(r"<([A-Z][A-Z0-9_]*)>")

ONPREM_VALUES = {
    "HEAD_IP": "10.0.0.1",
    "WORKER_IP_1": "10.0.0.2",
    "WORKER_IP_2": "10.0.0.3",
    "SSH_USER": "ray",
    "REPO_URL": "https://example.org/poaql-dist.git",
    "REV": "0123456789abcdef0123456789abcdef01234567",
}
AWS_VALUES = {
    "UBUNTU_AMI": "ami-0123456789abcdef0",
    "GPU_AMI": "ami-0fedcba9876543210",
    "SECURITY_GROUP_ID": "sg-0123456789abcdef0",
    "REPO_URL": "https://example.org/poaql-dist.git",
    "REV": "0123456789abcdef0123456789abcdef01234567",
}


def _filled(path: Path, values: dict[str, str]) -> dict[str, Any]:
    text = path.read_text()
    assert set(PLACEHOLDER.findall(text)) == set(values), "placeholders changed: update the test"
    for key, value in values.items():
        text = text.replace(f"<{key}>", value)
    data = yaml.safe_load(text)
    assert isinstance(data, dict)
    return data


# ------------------------------------------------------------------------------ static checks
def test_onprem_cluster_yaml_passes_ray_validation() -> None:
    from ray.autoscaler._private.commands import _bootstrap_config

    cfg = _filled(DEPLOY / "cluster.yaml", ONPREM_VALUES)
    # What `ray up` does before it opens SSH: merge defaults, prepare the local provider's
    # node type, validate against ray-schema.json, bootstrap the provider config.
    resolved = _bootstrap_config(cfg, no_config_cache=True)
    assert resolved["provider"]["type"] == "local"
    assert resolved["provider"]["worker_ips"] == ["10.0.0.2", "10.0.0.3"]
    assert resolved["max_workers"] == 2
    start = " ".join(resolved["head_start_ray_commands"] + resolved["worker_start_ray_commands"])
    assert start.count("RAY_AUTH_MODE=token") == 2
    assert "--dashboard-host=127.0.0.1" in " ".join(resolved["head_start_ray_commands"])
    assert "0.0.0.0" not in start
    mounts = resolved["file_mounts"]
    assert mounts["~/poaql/configs"] == "./configs" and "~/.ray/auth_token" in mounts
    setup = " ".join(resolved["setup_commands"])
    assert "git+https://example.org/poaql-dist.git@0123456789abcdef" in setup


def test_aws_cluster_yaml_passes_ray_validation_and_fits_the_actors() -> None:
    from ray.autoscaler._private.util import prepare_config, validate_config

    cfg = _filled(DEPLOY / "cluster-aws.yaml", AWS_VALUES)
    prepared = prepare_config(cfg)  # merge with Ray's AWS defaults (no AWS call)
    validate_config(prepared)
    types = prepared["available_node_types"]
    head = types[prepared["head_node_type"]]["resources"]
    cpu_cfg = load_config(REPO / "configs" / "cluster.yaml")
    gpu_cfg = load_config(REPO / "configs" / "cluster-gpu.yaml")
    rt = cpu_cfg.runtime
    head_needs = rt.learner_cpus + rt.replay_shards * rt.replay_cpus
    assert head["CPU"] >= head_needs
    worker = types["ray.worker.cpu"]
    spare_on_head = head["CPU"] - head_needs
    assert worker["min_workers"] * worker["resources"]["CPU"] + spare_on_head >= (
        rt.workers * rt.worker_cpus
    ), "the minimum cluster cannot hold configs/cluster.yaml's rollout workers"
    gpu_head = types["ray.head.gpu"]["resources"]
    assert gpu_head["GPU"] >= gpu_cfg.runtime.learner_num_gpus
    assert gpu_head["CPU"] >= head_needs
    assert types["ray.head.gpu"]["max_workers"] == 0  # a head type only
    start = " ".join(prepared["head_start_ray_commands"])
    assert "--dashboard-host=127.0.0.1" in start and "RAY_AUTH_MODE=token" in start
    # Our own security group on every node type: the launcher's default one admits SSH from
    # anywhere.
    for node_type in types.values():
        assert node_type["node_config"]["SecurityGroupIds"] == ["sg-0123456789abcdef0"]


def test_runtime_env_yaml_is_accepted_by_ray() -> None:
    from ray.dashboard.modules.dashboard_sdk import parse_runtime_env_args
    from ray.runtime_env import RuntimeEnv

    path = DEPLOY / "runtime_env.yaml"
    # Exactly what `ray job submit --working-dir . --runtime-env deploy/runtime_env.yaml` builds.
    env = parse_runtime_env_args(runtime_env=str(path), working_dir=".")
    assert env["working_dir"] == "."
    # RuntimeEnv keeps unknown keys as plugin fields, so check the names as well.
    assert set(env) <= {"working_dir", "excludes", "env_vars", "config"}
    parsed = RuntimeEnv(**env)
    assert parsed["env_vars"]["OMP_NUM_THREADS"] == "1"
    assert all(isinstance(v, str) for v in parsed["env_vars"].values())
    assert parsed["config"]["setup_timeout_seconds"] > 0


def test_runtime_env_ships_the_package_and_not_the_venv(tmp_path: Path) -> None:
    """The working-dir upload of this checkout: poaql_dist and configs in, .venv and runs out."""
    from zipfile import ZipFile

    from ray._private.runtime_env.packaging import _zip_files

    env = yaml.safe_load((DEPLOY / "runtime_env.yaml").read_text())
    out = tmp_path / "pkg.zip"
    _zip_files(str(REPO), env["excludes"], str(out), include_gitignore=True)
    names = ZipFile(out).namelist()
    assert "poaql_dist/cli.py" in names and "configs/cluster.yaml" in names
    assert "pyproject.toml" in names
    for bad in (".venv/", "runs/", ".git/"):
        assert not any(n.startswith(bad) for n in names), bad
    assert [n for n in names if "__pycache__" in n or n.endswith(".pyc")] == []
    assert out.stat().st_size < 20 * 2**20


def test_cluster_configs() -> None:
    cpu = load_config(REPO / "configs" / "cluster.yaml")
    gpu = load_config(REPO / "configs" / "cluster-gpu.yaml")
    assert (cpu.runtime.workers, cpu.runtime.replay_shards) == (64, 4)
    assert cpu.runtime.learner_num_gpus == 0  # never hangs on a CPU-only cluster
    assert gpu.runtime.learner_num_gpus == 1
    assert gpu.runtime.workers == 64 and gpu.name == "cluster-gpu"
    for cfg in (cpu, gpu):
        assert cfg.runtime.dashboard_host == "127.0.0.1"
        assert (cfg.env.height, cfg.env.num_agents) == (10, 10)  # the paper's training case


# ---------------------------------------------------------------------- a two-node cluster
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pids_with_marker(marker: str) -> set[int]:
    out = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            environ = (entry / "environ").read_bytes()
        except OSError:
            continue
        if f"POAQL_TEST_CLUSTER={marker}".encode() in environ.split(b"\0"):
            out.add(int(entry.name))
    return out


def _pids_in_sessions(sids: set[int]) -> set[int]:
    out = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2 :].split()  # after "pid (comm) "
        if int(fields[3]) in sids:  # state ppid pgrp session
            out.add(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return state[state.rfind(")") + 2] != "Z"


class TwoNodeCluster:
    """A head and a second node on this machine, started and stopped by this test only."""

    NETNS_PREFIX = "pqc"

    def __init__(self) -> None:
        self.tag = f"{os.getpid()}x{secrets.token_hex(2)}"
        self.marker = secrets.token_hex(8)
        self.base = Path(tempfile.mkdtemp(prefix="pqc-", dir="/tmp"))  # short socket paths
        token = secrets.token_hex(32)
        self.env = {
            k: v for k, v in os.environ.items() if not k.startswith("RAY_") and k != "VIRTUAL_ENV"
        }
        self.env.update(
            RAY_AUTH_MODE="token",
            RAY_AUTH_TOKEN=token,
            RAY_USAGE_STATS_ENABLED="0",
            POAQL_TEST_CLUSTER=self.marker,
            OMP_NUM_THREADS="1",
            PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
        )
        self.namespaces: list[str] = []
        self.sessions: set[int] = set()
        self.mode = "loopback"
        self.note = ""
        self.head_ip = self.node2_ip = "127.0.0.1"
        self.gcs_port = _free_port()
        self.dashboard_port = _free_port()
        self.node_ids: dict[str, str] = {}
        self._torn_down = False

    # -- where commands run
    def _prefix(self, node: str) -> list[str]:
        if self.mode != "netns":
            return []
        return ["ip", "netns", "exec", self.namespaces[0 if node == "head" else 1]]

    def run(
        self, node: str, args: list[str], timeout: float, cwd: Path | None = None
    ) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            self._prefix(node) + args,
            env=self.env,
            cwd=cwd or self.base,
            capture_output=True,
            text=True,
            timeout=timeout,
        )

    @property
    def gcs_address(self) -> str:
        return f"{self.head_ip}:{self.gcs_port}"

    @property
    def dashboard_url(self) -> str:
        # Run from the head node: the dashboard binds the head's loopback only.
        return f"http://127.0.0.1:{self.dashboard_port}"

    # -- network namespaces
    @classmethod
    def sweep_stale(cls) -> None:
        """Remove namespaces a killed earlier run of this test left (its pid is gone)."""
        if not shutil.which("ip"):
            return
        listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
        for line in listed.stdout.splitlines():
            name = line.split()[0] if line.split() else ""
            m = re.fullmatch(rf"{cls.NETNS_PREFIX}(\d+)x[0-9a-f]{{4}}[hn]", name)
            if m and not Path(f"/proc/{m.group(1)}").exists():
                cls._delete_namespace(name)

    @staticmethod
    def _delete_namespace(name: str) -> None:
        pids = subprocess.run(["ip", "netns", "pids", name], capture_output=True, text=True)
        for pid in (int(p) for p in pids.stdout.split()):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        subprocess.run(["ip", "netns", "del", name], capture_output=True)

    def _try_netns(self) -> bool:
        if os.environ.get("POAQL_CLUSTER_NETNS", "1") == "0":
            self.note = "network namespaces disabled by POAQL_CLUSTER_NETNS=0"
            return False
        if os.geteuid() != 0 or not shutil.which("ip"):
            self.note = "network namespaces need root and iproute2's `ip`"
            return False
        h, n = f"{self.NETNS_PREFIX}{self.tag}h", f"{self.NETNS_PREFIX}{self.tag}n"
        vh, vn = f"pqv{secrets.token_hex(3)}", f"pqv{secrets.token_hex(3)}"
        steps = [
            ["ip", "netns", "add", h],
            ["ip", "netns", "add", n],
            ["ip", "link", "add", vh, "type", "veth", "peer", "name", vn],
            ["ip", "link", "set", vh, "netns", h],
            ["ip", "link", "set", vn, "netns", n],
            ["ip", "-n", h, "addr", "add", "10.77.0.1/24", "dev", vh],
            ["ip", "-n", n, "addr", "add", "10.77.0.2/24", "dev", vn],
            ["ip", "-n", h, "link", "set", "lo", "up"],
            ["ip", "-n", n, "link", "set", "lo", "up"],
            ["ip", "-n", h, "link", "set", vh, "up"],
            ["ip", "-n", n, "link", "set", vn, "up"],
        ]
        for step in steps:
            done = subprocess.run(step, capture_output=True, text=True)
            if step[:3] == ["ip", "netns", "add"] and done.returncode == 0:
                self.namespaces.append(step[3])
            if done.returncode != 0:
                self.note = f"`{' '.join(step)}` failed: {done.stderr.strip()}"
                for ns in self.namespaces:  # the veth pair goes with its namespace
                    self._delete_namespace(ns)
                subprocess.run(["ip", "link", "del", vh], capture_output=True)
                self.namespaces = []
                return False
        self.mode = "netns"
        self.head_ip, self.node2_ip = "10.77.0.1", "10.77.0.2"
        return True

    # -- the Ray nodes
    def _ray_start(self, node: str, args: list[str]) -> None:
        temp = self.base / ("h" if node == "head" else "n")
        temp.mkdir()
        ip = self.head_ip if node == "head" else self.node2_ip
        ports = [
            f"--node-manager-port={_free_port()}",
            f"--object-manager-port={_free_port()}",
            f"--dashboard-agent-listen-port={_free_port()}",
            f"--dashboard-agent-grpc-port={_free_port()}",
            f"--runtime-env-agent-port={_free_port()}",
            f"--metrics-export-port={_free_port()}",
        ]
        cmd = [
            *self._prefix(node),
            str(BIN / "ray"),
            "start",
            *args,
            f"--node-ip-address={ip}",
            "--num-cpus=2",
            f"--temp-dir={temp}",
            "--object-store-memory=200000000",
            "--disable-usage-stats",
            *ports,
        ]
        log = (self.base / f"ray-start-{node}.log").open("w")
        # A session of its own: every daemon it leaves behind keeps this session id.
        proc = subprocess.Popen(
            cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        self.sessions.add(proc.pid)
        try:
            rc = proc.wait(timeout=90)
        except subprocess.TimeoutExpired:
            rc = -1
        if rc != 0:
            tail = (self.base / f"ray-start-{node}.log").read_text()[-3000:]
            raise RuntimeError(f"ray start ({node}) failed with {rc}:\n{tail}")

    def start(self) -> None:
        self.sweep_stale()
        if not self._try_netns():
            message = f"two-node cluster on loopback with distinct node resources ({self.note})"
            warnings.warn(message, stacklevel=2)
        self._ray_start(
            "head",
            [
                "--head",
                f"--port={self.gcs_port}",
                '--resources={"head": 1}',
                "--include-dashboard=true",
                "--dashboard-host=127.0.0.1",
                f"--dashboard-port={self.dashboard_port}",
                f"--ray-client-server-port={_free_port()}",
            ],
        )
        self._ray_start("node2", [f"--address={self.gcs_address}", '--resources={"node2": 1}'])
        # Both nodes registered; map node ids to "head" / "node2" by their custom resource.
        probe = (
            "import json, time, ray\n"
            f"ray.init(address={self.gcs_address!r}, log_to_driver=False)\n"
            "deadline = time.time() + 60\n"
            "while True:\n"
            "    nodes = [n for n in ray.nodes() if n['Alive']]\n"
            "    if len(nodes) >= 2 or time.time() > deadline: break\n"
            "    time.sleep(0.5)\n"
            "print(json.dumps({n['NodeID']: sorted(n['Resources']) for n in nodes}))\n"
        )
        done = self.run("head", [sys.executable, "-c", probe], timeout=120)
        assert done.returncode == 0, done.stderr[-3000:]
        nodes = json.loads(done.stdout.strip().splitlines()[-1])
        for node_id, resources in nodes.items():
            for name in ("head", "node2"):
                if name in resources:
                    self.node_ids[name] = node_id
        assert set(self.node_ids) == {"head", "node2"}, f"cluster did not form: {nodes}"

    def teardown(self) -> None:
        if self._torn_down:
            return
        self._torn_down = True
        pids: set[int] = set()
        for ns in self.namespaces:
            listed = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True)
            pids |= {int(p) for p in listed.stdout.split()}
        pids |= _pids_in_sessions(self.sessions)
        pids |= _pids_with_marker(self.marker)
        pids -= {os.getpid(), os.getppid()}
        for sig, wait in ((signal.SIGTERM, 8.0), (signal.SIGKILL, 5.0)):
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.kill(pid, sig)
            deadline = time.time() + wait
            while time.time() < deadline and any(_alive(p) for p in pids):
                time.sleep(0.2)
            pids = {p for p in pids if _alive(p)}
            if not pids:
                break
        for ns in self.namespaces:
            self._delete_namespace(ns)
        shutil.rmtree(self.base, ignore_errors=True)


@pytest.fixture(scope="module")
def two_node_cluster() -> Iterator[TwoNodeCluster]:
    if not (BIN / "ray").is_file():
        pytest.skip(f"no `ray` next to {sys.executable}")
    cluster = TwoNodeCluster()
    atexit.register(cluster.teardown)  # also when the session ends abnormally

    def on_sigterm(signum: int, frame: Any) -> None:  # e.g. `timeout` stopping pytest
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        cluster.start()
        print(f"\ntwo-node cluster: {cluster.mode} {cluster.note}".rstrip(), file=sys.stderr)
        _copy_of_repo(cluster.base / "wd")
        _warm_up(cluster)
        yield cluster
    finally:
        cluster.teardown()
        signal.signal(signal.SIGTERM, previous)
        atexit.unregister(cluster.teardown)


def _copy_of_repo(dest: Path) -> Path:
    """The working dir a user submits (`--working-dir .`), frozen for this test."""
    ignore = shutil.ignore_patterns(
        ".git", ".venv", "runs", "__pycache__", "*.egg-info", ".*_cache", ".hypothesis", "out"
    )
    shutil.copytree(REPO, dest, ignore=ignore)
    return dest


SHORT = [
    "runtime.workers=2",
    "runtime.worker_cpus=1",
    "runtime.learner_cpus=0.5",
    "runtime.replay_cpus=0.25",
    "runtime.dashboard_port=0",
]


def _sets(items: list[str]) -> list[str]:
    return [arg for item in items for arg in ("--set", item)]


def _assert_run_dir(run_dir: Path, logs: str) -> list[dict[str, Any]]:
    """A checkpoint, readable metrics and the worker table; returns the workers that reported."""
    import pyarrow.parquet as pq

    assert sorted((run_dir / "checkpoints").glob("ckpt-*.pt")), f"no checkpoint\n{logs}"
    metrics = pq.read_table(run_dir / "metrics.parquet")
    assert metrics.num_rows >= 1 and "env_steps" in metrics.column_names
    workers: list[dict[str, Any]] = json.loads((run_dir / "workers.json").read_text())
    assert workers, f"no rollout worker reported\n{logs}"
    return workers


_WAIT = """
import json, sys, time
from ray.job_submission import JobStatus, JobSubmissionClient
url, job, until, timeout = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
client = JobSubmissionClient(url)
deadline = time.time() + timeout
while time.time() < deadline:
    status = client.get_job_status(job)
    if status.is_terminal() or (until and until in client.get_job_logs(job)):
        break
    time.sleep(1)
print(json.dumps({"status": str(status.value), "logs": client.get_job_logs(job)[-6000:]}))
"""


_WARM = """
import ray
ray.init()


@ray.remote(num_cpus=0)
def warm() -> str:
    from poaql_dist.config import load_config
    from poaql_dist.learning.rollout import Rollout

    Rollout(load_config("configs/debug.yaml")).collect(2, 0.5)
    return ray.get_runtime_context().get_node_id()


print(sorted(ray.get([warm.options(resources={r: 0.01}).remote() for r in ("head", "node2")])))
"""


def _warm_up(c: TwoNodeCluster) -> None:
    """A first job with the same working dir: each node unpacks it once and compiles the numba
    kernels into it (the cache lives beside the code), as the first job on a fresh cluster does.
    Without it the node2 worker of a short run can still be compiling when the run ends."""
    job_id = f"poaql-warm-{secrets.token_hex(4)}"
    args = ["job", "submit", "--address", c.dashboard_url, "--submission-id", job_id]
    args += ["--working-dir", str(c.base / "wd"), "--runtime-env", str(DEPLOY / "runtime_env.yaml")]
    entry = [sys.executable, "-c", _WARM]
    done = c.run("head", [str(BIN / "ray"), *args, "--no-wait", "--", *entry], timeout=120)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    status, logs = _wait(c, job_id, timeout=240)
    assert status == "SUCCEEDED", f"warm-up job: {status}\n{logs}"
    assert str(sorted(c.node_ids.values())) in logs, logs


def _submit(c: TwoNodeCluster, job_id: str, runs: Path, sets: list[str]) -> None:
    """`ray job submit` of a debug-config training, the way deploy/README.md submits one."""
    wd = c.base / "wd"
    entry = [
        sys.executable,  # the venv's python (ray start ran from this venv)
        "-m",
        "poaql_dist.cli",
        "train",
        "--config",
        "configs/debug.yaml",
        *_sets([*SHORT, *sets]),
        "--runs",
        str(runs),
    ]
    args = ["job", "submit", "--address", c.dashboard_url, "--submission-id", job_id]
    args += ["--working-dir", str(wd), "--runtime-env", str(DEPLOY / "runtime_env.yaml")]
    done = c.run("head", [str(BIN / "ray"), *args, "--no-wait", "--", *entry], timeout=120)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]


def _wait(c: TwoNodeCluster, job_id: str, until: str = "", timeout: float = 180) -> tuple[str, str]:
    """(status, log tail) once the job ends or its log shows `until`: one polling process on
    the head node (a `ray job status` per poll would cost a CPU-second each)."""
    args = [sys.executable, "-c", _WAIT, c.dashboard_url, job_id, until, str(timeout)]
    done = c.run("head", args, timeout=timeout + 60)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    return result["status"], result["logs"]


def _ray_job(c: TwoNodeCluster, *args: str) -> str:
    done = c.run("head", [str(BIN / "ray"), "job", *args, "--address", c.dashboard_url], 90)
    return done.stdout + done.stderr


_HTTP = """
import sys, urllib.error, urllib.request
url, token = sys.argv[1], sys.argv[2]
for headers in ({}, {"x-ray-authorization": f"Bearer {token}"}):
    try:
        code = urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=20).status
    except urllib.error.HTTPError as exc:
        code = exc.code
    print(code)
"""

_CONNECT = """
import socket, sys
try:
    socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=5).close()
    print("open")
except OSError as exc:
    print(type(exc).__name__)
"""


@pytest.mark.cluster
@pytest.mark.slow
def test_the_job_api_needs_the_token_and_stays_on_loopback(
    two_node_cluster: TwoNodeCluster,
) -> None:
    c = two_node_cluster
    url = f"{c.dashboard_url}/api/jobs/"
    done = c.run("head", [sys.executable, "-c", _HTTP, url, c.env["RAY_AUTH_TOKEN"]], 60)
    assert done.stdout.split() == ["401", "200"], done.stdout + done.stderr
    if c.mode == "netns":  # from the other node, the head's dashboard port is not there
        probe = [sys.executable, "-c", _CONNECT, c.head_ip, str(c.dashboard_port)]
        done = c.run("node2", probe, 30)
        assert done.stdout.strip() == "ConnectionRefusedError", done.stdout + done.stderr


@pytest.mark.cluster
@pytest.mark.slow
def test_job_submit_trains_on_both_nodes(two_node_cluster: TwoNodeCluster) -> None:
    c = two_node_cluster
    runs = c.base / "runs-job"
    job_id = f"poaql-test-{secrets.token_hex(4)}"
    # A run of fixed wall time rather than steps: a worker that starts late (busy machine) still
    # gets to report before the end.
    _submit(c, job_id, runs, ["train.total_env_steps=100000000", "train.max_minutes=0.5"])
    status, logs = _wait(c, job_id)
    assert status == "SUCCEEDED", f"job {job_id}: {status}\n{logs}"
    assert f"Job '{job_id}' succeeded" in _ray_job(c, "status", job_id)
    workers = _assert_run_dir(runs / "debug", logs)
    assert len(workers) == 2, f"{workers}\n{logs}"
    nodes = {w["node"] for w in workers}
    assert nodes == {c.node_ids["head"], c.node_ids["node2"]}, (
        f"rollout workers ran on {nodes}, cluster nodes {c.node_ids} ({c.mode})"
    )
    assert all(w["env_steps"] > 0 for w in workers)


@pytest.mark.cluster
@pytest.mark.slow
def test_job_stop_writes_a_final_checkpoint(two_node_cluster: TwoNodeCluster) -> None:
    """deploy/runtime_env.yaml makes `ray job stop` a Ctrl-C: the run stops cleanly."""
    c = two_node_cluster
    runs = c.base / "runs-stop"
    job_id = f"poaql-stop-{secrets.token_hex(4)}"
    _submit(c, job_id, runs, ["train.total_env_steps=100000000", "train.eval_every=0"])
    status, logs = _wait(c, job_id, until="s] steps ")  # the first progress line
    assert status == "RUNNING", f"job {job_id}: {status}\n{logs}"
    _ray_job(c, "stop", job_id)
    status, logs = _wait(c, job_id, timeout=150)
    assert status == "STOPPED", f"job {job_id}: {status}\n{logs}"
    assert "final checkpoint" in logs, logs
    _assert_run_dir(runs / "debug", logs)


@pytest.mark.cluster
@pytest.mark.slow
def test_ray_submit_script_on_the_head_node(two_node_cluster: TwoNodeCluster) -> None:
    """deploy/train.py as `ray submit` runs it: `python ~/train.py ...` on the head node, in a
    home directory, importing the installed package, with no RAY_ADDRESS in its environment."""
    c = two_node_cluster
    home = c.base / "home"
    home.mkdir()
    script = str(shutil.copy(DEPLOY / "train.py", home / "train.py"))
    config = str(REPO / "configs" / "debug.yaml")
    # The resource check refuses a config the cluster could never schedule (Ray would wait).
    refused = c.run(
        "head",
        [sys.executable, script, "--address", c.gcs_address, "--config", config,
         "--set", "runtime.workers=64"],
        timeout=90,
        cwd=home,
    )  # fmt: skip
    assert refused.returncode == 2, refused.stderr[-3000:]
    assert "would wait for them forever" in refused.stderr
    runs = c.base / "runs-submit"
    done = c.run(
        "head",
        [sys.executable, script, "--address", c.gcs_address, "--config", config,
         "--runs", str(runs), *_sets([*SHORT, "train.total_env_steps=800"])],
        timeout=170,
        cwd=home,
    )  # fmt: skip
    logs = done.stdout[-3000:] + done.stderr[-3000:]
    assert done.returncode == 0, logs
    assert "cluster: 2 node(s), 4 CPU" in done.stderr
    workers = _assert_run_dir(runs / "debug", logs)
    assert {w["node"] for w in workers} <= set(c.node_ids.values())
