"""Machines for tests/test_cluster.py, made on this one: network namespaces, SSH servers, and the
bookkeeping that finds every process the test started so that it can end exactly those.

Topology (root with iproute2): three network namespaces on one Ethernet segment, a bridge that
lives in the laptop's namespace:

    head  10.77.0.1 --veth--+
    node2 10.77.0.2 --veth--+-- bridge 10.77.0.3  laptop (where `ray up` / `ray submit` run)

The two cluster nodes route by default via the laptop, as a machine on a LAN has a default
route: Ray's node-IP detection then picks the node's own address. Each node can also run an
sshd (`SshNode`) in a PID and mount namespace of its own, with a /tmp and a home directory of
its own: the node's Ray (`/tmp/ray`), its `ray stop` (which stops every Ray process it can see)
and its files touch nothing outside the node.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

ADDRESSES = {"head": "10.77.0.1", "node2": "10.77.0.2", "laptop": "10.77.0.3"}
PREFIX = "pqc"  # namespaces pqc<pid>x<hex>{h,n,l}, folders /var/tmp/pqc-<pid>x<hex>


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --------------------------------------------------------------------------- processes
def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return state[state.rfind(")") + 2] != "Z"


def pids_with_marker(marker: str) -> set[int]:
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


def pids_in_sessions(sids: set[int]) -> set[int]:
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


def pids_in_netns(name: str) -> set[int]:
    listed = subprocess.run(["ip", "netns", "pids", name], capture_output=True, text=True)
    return {int(p) for p in listed.stdout.split()}


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
    except OSError:
        return ""


def kill_all(pids: set[int]) -> None:
    """SIGTERM, then SIGKILL what is left after a few seconds."""
    pids = pids - {os.getpid(), os.getppid()}
    for sig, wait in ((signal.SIGTERM, 8.0), (signal.SIGKILL, 5.0)):
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, sig)
        deadline = time.time() + wait
        while time.time() < deadline and any(alive(p) for p in pids):
            time.sleep(0.2)
        pids = {p for p in pids if alive(p)}
        if not pids:
            return


# --------------------------------------------------------------------------- namespaces
def netns_supported() -> str:
    """'' where this process may make network namespaces, else why not."""
    if os.environ.get("POAQL_CLUSTER_NETNS", "1") == "0":
        return "network namespaces disabled by POAQL_CLUSTER_NETNS=0"
    if os.geteuid() != 0 or not shutil.which("ip"):
        return "network namespaces need root and iproute2's `ip`"
    return ""


def delete_namespace(name: str) -> None:
    for pid in pids_in_netns(name):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    subprocess.run(["ip", "netns", "del", name], capture_output=True)


def sweep_stale() -> None:
    """Remove the namespaces and folders a killed earlier run of this test left (its pid gone)."""
    if shutil.which("ip"):
        listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
        for line in listed.stdout.splitlines():
            name = line.split()[0] if line.split() else ""
            m = re.fullmatch(rf"{PREFIX}(\d+)x[0-9a-f]{{4}}[hnl]", name)
            if m and not Path(f"/proc/{m.group(1)}").exists():
                delete_namespace(name)
    for folder in Path("/var/tmp").glob(f"{PREFIX}-*x*"):
        m = re.fullmatch(rf"{PREFIX}-(\d+)x[0-9a-f]{{4}}", folder.name)
        if m and not Path(f"/proc/{m.group(1)}").exists():
            shutil.rmtree(folder, ignore_errors=True)


def make_namespaces(tag: str) -> tuple[dict[str, str], str]:
    """({"head": ns, "node2": ns, "laptop": ns}, "") or ({}, why it failed), nothing left."""
    names = {node: f"{PREFIX}{tag}{node[0]}" for node in ADDRESSES}
    laptop, bridge = names["laptop"], f"pqb{secrets.token_hex(3)}"
    steps = [["ip", "netns", "add", ns] for ns in names.values()]
    steps += [
        ["ip", "-n", laptop, "link", "add", bridge, "type", "bridge"],
        ["ip", "-n", laptop, "addr", "add", f"{ADDRESSES['laptop']}/24", "dev", bridge],
        ["ip", "-n", laptop, "link", "set", bridge, "up"],
    ]
    for node in ("head", "node2"):
        ns, inner, outer = names[node], f"pqv{secrets.token_hex(3)}", f"pqv{secrets.token_hex(3)}"
        steps += [
            ["ip", "link", "add", inner, "type", "veth", "peer", "name", outer],
            ["ip", "link", "set", inner, "netns", ns],
            ["ip", "link", "set", outer, "netns", laptop],
            ["ip", "-n", laptop, "link", "set", outer, "master", bridge],
            ["ip", "-n", laptop, "link", "set", outer, "up"],
            ["ip", "-n", ns, "addr", "add", f"{ADDRESSES[node]}/24", "dev", inner],
            ["ip", "-n", ns, "link", "set", inner, "up"],
            ["ip", "-n", ns, "route", "add", "default", "via", ADDRESSES["laptop"]],
        ]
    steps += [["ip", "-n", ns, "link", "set", "lo", "up"] for ns in names.values()]
    made: list[str] = []
    for step in steps:
        done = subprocess.run(step, capture_output=True, text=True)
        if step[:3] == ["ip", "netns", "add"] and done.returncode == 0:
            made.append(step[3])
        if done.returncode != 0:
            for ns in made:  # a veth pair goes with its namespace
                delete_namespace(ns)
            if step[:3] == ["ip", "link", "set"]:  # a veth still in this namespace
                subprocess.run(["ip", "link", "del", step[3]], capture_output=True)
            return {}, f"`{' '.join(step)}` failed: {done.stderr.strip()}"
    return names, ""


# --------------------------------------------------------------------------- SSH
def ssh_tools() -> str:
    """'' when sshd, ssh, ssh-keygen and rsync are here, else why not. As root, installs
    Debian's openssh-server and rsync first when they are missing."""

    def missing() -> list[str]:
        tools = {"sshd": "/usr/sbin/sshd", "ssh": "ssh", "ssh-keygen": "ssh-keygen"}
        tools["rsync"] = "rsync"
        return [name for name, path in tools.items() if not shutil.which(path)]

    if not missing():
        return ""
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        return f"{', '.join(missing())} not installed (installing them needs root and apt-get)"
    # Debian starts (and enables) a package's service on install unless policy-rc.d says no:
    # this test runs its own sshds, never the system one.
    policy = Path("/usr/sbin/policy-rc.d")
    ours = not policy.exists()
    if ours:
        policy.write_text("#!/bin/sh\n# tests/cluster_nodes.py: no service starts\nexit 101\n")
        policy.chmod(0o755)
    try:
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        for cmd in (
            ["apt-get", "update", "-qq"],
            [
                "apt-get",
                "install",
                "-y",
                "-qq",
                "--no-install-recommends",
                "openssh-server",
                "rsync",
            ],
        ):
            done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
            if done.returncode != 0:
                return f"`{' '.join(cmd)}` failed: {done.stderr.strip()[-500:]}"
    except subprocess.TimeoutExpired as exc:
        return f"`{' '.join(exc.cmd)}` took over {exc.timeout:.0f} s"
    finally:
        if ours:
            policy.unlink()
    return f"{', '.join(missing())} still missing after apt-get install" if missing() else ""


def keygen(path: Path) -> Path:
    subprocess.run(
        ["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-C", "poaql-test", "-f", str(path)],
        check=True,
        capture_output=True,
    )
    return path


SSHD_CONFIG = """\
# One node of tests/test_cluster.py: its own address only, public keys only.
ListenAddress {ip}:22
HostKey {host_key}
AllowUsers {user}
PermitRootLogin prohibit-password
AuthenticationMethods publickey
PubkeyAuthentication yes
PasswordAuthentication no
KbdInteractiveAuthentication no
AuthorizedKeysFile .ssh/authorized_keys
UsePAM no
PidFile none
PrintMotd no
"""


def _tmp_tops() -> list[Path]:
    """The top folders under /tmp that hold this checkout or its venv (none normally)."""
    import sys

    repo = Path(__file__).resolve().parents[1]
    tops = set()
    for path in (repo, Path(sys.prefix).resolve()):
        if path.is_relative_to("/tmp") and len(path.parts) > 2:
            tops.add(Path("/tmp") / path.parts[2])
    return sorted(tops)


class SshNode:
    """One cluster machine: an sshd in network namespace `netns`, bound to `ip`, in a PID and
    mount namespace of its own, where /tmp is `folder`/tmp and the user's home `folder`/home
    (an /etc/passwd of the node's own says so: the rest of the file system, this venv's Python
    included, stays as it is)."""

    def __init__(self, name: str, netns: str, ip: str, folder: Path, user: str) -> None:
        self.name, self.netns, self.ip, self.folder, self.user = name, netns, ip, folder, user
        self.home = folder / "home"
        self.proc: subprocess.Popen[bytes] | None = None
        self.init_pid = 0  # the node's PID 1 (the sshd), as this machine numbers it

    def start(self, authorized_key: Path, timeout: float = 20) -> None:
        home, tmp = self.home, self.folder / "tmp"
        self.folder.mkdir()
        passwd = self.folder / "passwd"
        lines = Path("/etc/passwd").read_text().splitlines()
        for i, line in enumerate(lines):
            fields = line.split(":")
            if fields[0] == self.user:
                fields[5] = str(home)
                lines[i] = ":".join(fields)
        passwd.write_text("\n".join(lines) + "\n")
        passwd.chmod(0o644)
        (home / ".ssh").mkdir(parents=True)
        tmp.mkdir()
        home.chmod(0o700)
        (home / ".ssh").chmod(0o700)
        tmp.chmod(0o1777)
        keys = home / ".ssh" / "authorized_keys"
        shutil.copy(authorized_key, keys)
        keys.chmod(0o600)
        config = self.folder / "sshd_config"
        host_key = keygen(self.folder / "ssh_host_ed25519_key")
        config.write_text(SSHD_CONFIG.format(ip=self.ip, host_key=host_key, user=self.user))
        Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)  # sshd's privilege separation dir
        check = subprocess.run(["/usr/sbin/sshd", "-t", "-f", str(config)], capture_output=True)
        assert check.returncode == 0, check.stderr.decode()
        # The node gets its own /tmp; a checkout or venv that lives under this machine's /tmp
        # (a CI clone in /tmp/...) stays visible at the same path inside it.
        keep = ""
        for top in _tmp_tops():
            (tmp / top.name).mkdir(exist_ok=True)
            keep += f'mount --bind "{top}" "$2/{top.name}" && '
        boot = (
            f'mount --bind "$1" /etc/passwd && {keep}mount --rbind "$2" /tmp && '
            'exec /usr/sbin/sshd -D -e -f "$3"'
        )
        cmd = ["ip", "netns", "exec", self.netns]
        # --kill-child: if unshare dies, so does the node's PID 1, and with it the whole node.
        cmd += ["unshare", "--pid", "--fork", "--kill-child", "--mount-proc", "--"]
        cmd += ["sh", "-c", boot, "sh", str(passwd), str(tmp), str(config)]
        log = (self.folder / "sshd.log").open("wb")
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
        deadline = time.time() + timeout
        while b"Server listening" not in (self.folder / "sshd.log").read_bytes():
            if self.proc.poll() is not None or time.time() > deadline:
                raise RuntimeError(f"sshd on {self.name}: {(self.folder / 'sshd.log').read_text()}")
            time.sleep(0.1)
        children = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text()
        self.init_pid = int(children.split()[0])

    def enter(self) -> list[str]:
        """The prefix that runs a command on this node (its network, mounts and processes)."""
        return ["nsenter", f"--target={self.init_pid}", "--net", "--mount", "--pid", "--"]

    def processes(self) -> dict[int, str]:
        """pid -> command line of every live process of this node, the sshd included."""
        try:
            ns = os.readlink(f"/proc/{self.init_pid}/ns/pid")
        except OSError:
            return {}
        out = {}
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit():
                with contextlib.suppress(OSError):
                    if os.readlink(entry / "ns/pid") == ns and alive(int(entry.name)):
                        out[int(entry.name)] = cmdline(int(entry.name))
        return out

    def stop(self) -> None:
        """Ends the node: its PID 1 goes, and the kernel ends every process of the node."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        deadline = time.time() + 10
        while self.init_pid and alive(self.init_pid) and time.time() < deadline:
            time.sleep(0.1)
