"""Faults of the driver's machine (docs/distributed.md, "What each fault costs"): the driver
SIGKILLed mid-run and resumed (counters, weights, Adam, epsilon, replay and random streams
continue; at most one checkpoint interval of env steps lost), a corrupt newest checkpoint
(resume falls back with one warning line; none readable: one error line, exit 2), and a full
disk (ENOSPC) under checkpoints, replay snapshots and metrics.parquet: one line each, the
previous checkpoint intact, no temporary file left, the run goes on and says so on the status
page, and `MAX_FAILED_CHECKPOINTS` failed writes in a row stop it cleanly."""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from poaql_dist.cli import main
from poaql_dist.config import Config, load_config
from poaql_dist.learning.replay import Replay
from poaql_dist.learning.rollout import epsilon_at
from poaql_dist.runtime.driver import (
    MAX_FAILED_CHECKPOINTS,
    CheckpointWriteError,
    Counters,
    SerialParts,
    Trainer,
)
from poaql_dist.storage import load_checkpoint, load_latest

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
# configs/debug.yaml collects chunks of 4 envs x 8 steps = 32 env steps.
CHUNK = 32
SMALL = [
    "model.conv_channels=8",
    "model.feature_dim=32",
    "model.gru_hidden=32",
    "model.head_hidden=64",
    "train.eval_every=0",
    "train.learning_starts=100",
]


def _cfg(name: str, *extra: str) -> Config:
    return load_config(ROOT / "configs" / "debug.yaml", [*SMALL, f"name={name}", *extra])


class Recorded(SerialParts):
    """SerialParts that keep what they would show on the status page, and can run a hook
    before each step (to fill a disk at a chosen moment)."""

    before_step: Any = None

    def __init__(self, cfg: Config, counters: Counters, run_dir: Path | None = None) -> None:
        super().__init__(cfg, counters, run_dir)
        self.published: list[dict[str, Any]] = []

    def step(self, epsilon: float) -> Any:
        if Recorded.before_step is not None:
            Recorded.before_step(self.counters.env_steps)
        return super().step(epsilon)

    def publish_row(self, row: dict[str, Any]) -> None:
        self.published.append(row)


@pytest.fixture(autouse=True)
def _no_hook() -> Iterator[None]:
    yield
    Recorded.before_step = None


def _warnings(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("warning:")]


# ---- a killed driver ------------------------------------------------------------------------
def _train_then_kill(
    runs: Path,
    kill_after: int,
    pause_s: float,
    checkpoint_every: int = 320,
    sig: signal.Signals = signal.SIGKILL,
) -> tuple[int, str]:
    """`poaql train --serial` on configs/debug.yaml in a child process, sent `sig` `pause_s`
    after its log line for `kill_after` env steps: (the last env steps it logged, stderr)."""
    argv = [sys.executable, "-m", "poaql_dist.cli", "train", "--serial",
            "--config", str(ROOT / "configs" / "debug.yaml"), "--runs", str(runs),
            *(f"--set={s}" for s in [*SMALL, "name=killed", "train.total_env_steps=100000",
                                      f"train.log_every={CHUNK}", f"train.checkpoint_every={checkpoint_every}"])]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    child = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    assert child.stderr is not None
    lines, logged = [], 0
    try:
        for line in child.stderr:
            lines.append(line)
            if "] steps " in line:
                logged = int(line.split("] steps ")[1].split("|")[0].replace(",", ""))
                if logged >= kill_after:
                    time.sleep(pause_s)
                    break
        child.send_signal(sig)
        rest = child.stderr.read()  # what it wrote before it died
        child.wait(60)
    finally:
        child.kill()
        child.wait(30)
    assert child.returncode == (-sig if sig == signal.SIGKILL else 0), "".join(lines) + rest
    lines.append(rest)
    for line in rest.splitlines():
        if "] steps " in line:
            logged = int(line.split("] steps ")[1].split("|")[0].replace(",", ""))
    return logged, "".join(lines)


@pytest.mark.skipif(sys.platform != "linux", reason="SIGKILL of a child process")
def test_a_killed_driver_resumes_where_its_last_checkpoint_stands(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logged, err = _train_then_kill(tmp_path, kill_after=800, pause_s=0.2)
    run_dir = tmp_path / "killed"
    saved = load_latest(run_dir)
    c0 = saved["counters"]
    # What the kill cost: the env steps logged since the newest checkpoint, at most one
    # checkpoint interval (a checkpoint follows the log line of the chunk that crosses it).
    lost = logged - c0["env_steps"]
    assert 0 <= lost <= 320, (logged, c0, err[-2000:])
    assert c0["env_steps"] >= 640 and c0["env_steps"] % CHUNK == 0
    assert not list((run_dir / "checkpoints").glob(".*.tmp"))  # or the next save clears it

    cfg = load_config(run_dir / "config.yaml", ["train.total_env_steps=1600"])
    trainer = Trainer(cfg, run_dir, resume=True)
    parts = trainer.parts
    assert isinstance(parts, SerialParts)
    assert vars(trainer.counters) == c0
    learner = parts.learner
    assert learner.updates == c0["updates"] > 0
    for name, value in saved["learner"]["online"].items():
        assert torch.equal(learner.online.state_dict()[name], value), name
    for name, value in saved["learner"]["target"].items():
        assert torch.equal(learner.target.state_dict()[name], value), name
    opt, saved_opt = learner.optimizer.state_dict()["state"], saved["learner"]["optimizer"]["state"]
    assert opt.keys() == saved_opt.keys() and opt
    for k in opt:
        assert torch.equal(opt[k]["exp_avg_sq"], saved_opt[k]["exp_avg_sq"])
    # The replay from its last snapshot (written right after the checkpoint, or the one
    # before it if the kill fell between the two).
    snapshot = Replay(cfg.train.replay_capacity)
    snapshot.load(run_dir / "replay")
    assert (parts.replay.ego.size, parts.replay.alt.size) == (
        snapshot.ego.size,
        snapshot.alt.size,
    )
    assert parts.replay.ego.size > 0
    # The random streams continue: exploration, replay sampling and torch as saved; the envs
    # start new episodes from their saved streams, not the instances the run began with.
    rng = saved["rng"]
    assert parts.rollout.policy.rng.bit_generator.state == rng["policy"]
    assert parts.replay.rng.bit_generator.state == rng["replay"]
    assert torch.equal(torch.get_rng_state(), rng["torch"])
    fresh = SerialParts(cfg, Counters())
    resumed_starts = [i.starts.tolist() for i in parts.rollout.env.instances]
    assert resumed_starts != [i.starts.tolist() for i in fresh.rollout.env.instances]
    again = Trainer(cfg, run_dir, resume=True).parts
    assert isinstance(again, SerialParts)  # the same checkpoint: the same continuation
    assert [i.starts.tolist() for i in again.rollout.env.instances] == resumed_starts
    again.close()
    eps = epsilon_at(cfg.train, c0["env_steps"])
    assert eps < cfg.train.epsilon_start

    trainer.run()
    c1 = vars(trainer.counters)
    assert c1["env_steps"] >= 1600 and c1["updates"] > c0["updates"]
    rows = pq.read_table(run_dir / "metrics.parquet").to_pylist()
    after = [r for r in rows if r["env_steps"] > c0["env_steps"]]
    assert after and all(
        r["epsilon"] == pytest.approx(epsilon_at(cfg.train, r["env_steps"])) for r in after
    )
    assert load_latest(run_dir)["counters"] == c1


@pytest.mark.skipif(sys.platform != "linux", reason="signals to a child process")
def test_ctrl_c_loses_nothing(tmp_path: Path) -> None:
    logged, err = _train_then_kill(tmp_path, kill_after=500, pause_s=0.1, sig=signal.SIGINT)
    assert "stopping: writing a final checkpoint" in err and "final checkpoint" in err
    saved = load_latest(tmp_path / "killed")
    # The final checkpoint holds every env step the run logged, and its final row.
    assert saved["counters"]["env_steps"] == logged >= 500
    rows = pq.read_table(tmp_path / "killed" / "metrics.parquet").to_pylist()
    assert rows[-1]["env_steps"] == logged


def _three_checkpoints(run_dir: Path) -> list[Path]:
    cfg = _cfg(run_dir.name, "train.total_env_steps=320", "train.checkpoint_every=96")
    Trainer(cfg, run_dir).run()
    checkpoints = sorted((run_dir / "checkpoints").glob("ckpt-*.pt"))
    assert len(checkpoints) == 3
    return checkpoints


def test_a_corrupt_newest_checkpoint_resumes_from_the_previous_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = tmp_path / "corrupt"
    _, previous, newest = _three_checkpoints(run_dir)
    expected = load_checkpoint(previous)["counters"]
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 3])  # truncated
    capsys.readouterr()
    more = ["train", "--resume", str(run_dir), "--set=train.total_env_steps=352"]
    assert main(more) == 0
    err = capsys.readouterr().err
    warnings = _warnings(err)
    assert len(warnings) == 1, err
    assert newest.name in warnings[0] and "corrupt or truncated" in warnings[0]
    assert f"using the previous checkpoint {previous.name}" in warnings[0]
    assert f"resuming from {previous}" in err and "Traceback" not in err
    resumed = load_latest(run_dir)
    assert resumed["counters"]["env_steps"] >= 352
    assert resumed["counters"]["updates"] > expected["updates"]


def test_no_readable_checkpoint_is_one_error_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = tmp_path / "allbad"
    checkpoints = _three_checkpoints(run_dir)
    for k, path in enumerate(checkpoints):  # truncated, garbage, empty
        data = path.read_bytes()
        path.write_bytes([data[:100], b"\x00garbage" * 50, b""][k])
    before = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    capsys.readouterr()
    assert main(["train", "--resume", str(run_dir), "--set=train.total_env_steps=640"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("poaql train: error: no readable checkpoint in ")
    assert "all 3 are unreadable" in err[0] and checkpoints[-1].name in err[0]
    # Not a silent fresh start: nothing was written.
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == before


# ---- a full disk ----------------------------------------------------------------------------
def _enospc(path: str | None = None) -> OSError:
    """What write(2) on a full disk raises (no file name: the kernel's error is the fd's)."""
    if path is None:
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)


class FullDisk:
    """`open` for poaql_dist.storage whose checkpoint files take `room` bytes, then fail as a
    full disk does (ENOSPC from the write), while `full` says so; a real file on disk."""

    def __init__(self, room: int = 4096) -> None:
        self.room = room
        self.full = False
        self.opened: list[Path] = []

    def __call__(self, path: Any, mode: str = "r", *args: Any, **kw: Any) -> Any:
        f = open(path, mode, *args, **kw)  # the caller closes it
        self.opened.append(Path(path))
        if not self.full:
            return f
        room, real_write = self.room, f.write

        def write(data: Any) -> int:
            nonlocal room
            data = bytes(data)
            taken = real_write(data[:room])
            room -= taken
            if taken < len(data):
                raise _enospc()
            return taken

        f.write = write
        return f


def test_a_checkpoint_that_hits_enospc_costs_that_checkpoint_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Injected at the write: the checkpoint file takes 4 KiB, then write() fails with ENOSPC,
    for the second and third checkpoints (of five)."""
    import poaql_dist.storage as storage

    disk = FullDisk()
    monkeypatch.setattr(storage, "open", disk, raising=False)
    Recorded.before_step = lambda steps: setattr(disk, "full", 160 <= steps < 352)
    run_dir = tmp_path / "full"
    cfg = _cfg("full", "train.total_env_steps=480", "train.checkpoint_every=96",
               "train.log_every=96")  # fmt: skip
    trainer = Trainer(cfg, run_dir, parts_factory=Recorded)
    final = trainer.run()
    err = capsys.readouterr().err
    warnings = _warnings(err)
    # Checkpoints at 96 (written), 192 and 288 (ENOSPC), 384 and the final one at 480.
    assert len(warnings) == 2, err
    assert warnings[0].startswith("warning: checkpoint at 192 env steps not written: [Errno 28]")
    assert "the run goes on (last checkpoint at 96 env steps; 1 of 3" in warnings[0]
    assert "288 env steps" in warnings[1] and "2 of 3" in warnings[1]
    names = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert names == ["ckpt-000000000096.pt", "ckpt-000000000384.pt", "ckpt-000000000480.pt"]
    assert final.name == "ckpt-000000000480.pt" and trainer.counters.env_steps == 480
    parts = trainer.parts
    assert isinstance(parts, Recorded)
    # A row is logged just before the checkpoint of the same env steps: each row shows the
    # checkpoints up to the previous one.
    rows = {r["env_steps"]: r for r in parts.published}
    assert rows[192]["failed_checkpoints"] == 0 and rows[192]["last_checkpoint"] == 96
    assert rows[288]["failed_checkpoints"] == 1 and rows[384]["failed_checkpoints"] == 2
    assert rows[384]["last_checkpoint"] == 96
    assert rows[384]["last_checkpoint_error"] == (
        "checkpoint at 288 env steps not written: [Errno 28] No space left on device"
    )
    assert [p.name for p in disk.opened[1:3]] == [
        ".ckpt-000000000192.pt.tmp",
        ".ckpt-000000000288.pt.tmp",
    ]
    assert rows[480]["last_checkpoint_error"] is None
    assert rows[480]["last_checkpoint"] == 384 and rows[480]["failed_checkpoints"] == 0
    # The status columns stay off metrics.parquet.
    assert "last_checkpoint_error" not in pq.read_table(run_dir / "metrics.parquet").column_names


def test_three_failed_checkpoints_in_a_row_stop_the_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import poaql_dist.storage as storage

    disk = FullDisk()
    monkeypatch.setattr(storage, "open", disk, raising=False)
    Recorded.before_step = lambda steps: setattr(disk, "full", steps >= 96)
    run_dir = tmp_path / "stops"
    base = ["train", "--serial", "--config", str(ROOT / "configs" / "debug.yaml"),
            "--runs", str(tmp_path)]  # fmt: skip
    sets = [*SMALL, "name=stops", "train.total_env_steps=2000", "train.checkpoint_every=96"]
    capsys.readouterr()
    # (the command line's SerialParts: the disk fills once the first checkpoint is written)
    monkeypatch.setattr("poaql_dist.runtime.driver.SerialParts", Recorded)
    assert main([*base, *(f"--set={s}" for s in sets)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(_warnings("\n".join(err))) == MAX_FAILED_CHECKPOINTS == 3
    assert err[-1] == (
        "poaql train: error: stopped at 384 env steps: 3 checkpoint writes in a row failed "
        "(the last: checkpoint at 384 env steps not written: [Errno 28] No space left on "
        f"device); --resume {run_dir} continues from ckpt-000000000096.pt"
    ), err[-1]
    assert not any("Traceback" in line for line in err)
    names = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert names == ["ckpt-000000000096.pt"]  # intact, and no temporary file
    assert load_latest(run_dir)["counters"]["env_steps"] == 96
    Recorded.before_step = None  # space again: the run resumes
    disk.full = False
    assert main(["train", "--resume", str(run_dir), "--set=train.total_env_steps=192"]) == 0
    assert load_latest(run_dir)["counters"]["env_steps"] == 192
    disk.full = True  # full from the start: not even the final checkpoint
    never = Trainer(_cfg("never", "train.total_env_steps=64"), tmp_path / "never")
    with pytest.raises(CheckpointWriteError, match=r"^no checkpoint written: checkpoint at 64"):
        never.run()


def test_a_replay_snapshot_that_hits_enospc_leaves_no_temporary_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Injected at the fsync of the snapshot's first temporary file (written whole), at the
    second checkpoint: the checkpoint stands, the replay keeps its older snapshot."""
    import poaql_dist.learning.replay as replay_module

    real_fsync = replay_module.fsync_file
    calls: list[str] = []

    def fsync(path: Any) -> None:
        calls.append(str(path))
        if len(calls) == 3:  # the second snapshot's ego file
            raise _enospc(str(path))
        real_fsync(path)

    monkeypatch.setattr(replay_module, "fsync_file", fsync)
    run_dir = tmp_path / "snap"
    cfg = _cfg("snap", "train.total_env_steps=288", "train.checkpoint_every=96",
               "train.log_every=96")  # fmt: skip
    trainer = Trainer(cfg, run_dir, parts_factory=Recorded)
    trainer.run()
    warnings = _warnings(capsys.readouterr().err)
    assert len(warnings) == 1
    assert warnings[0].startswith("warning: replay snapshot at 192 env steps not written")
    assert "last checkpoint at 192 env steps; 1 of 3" in warnings[0]
    assert sorted(p.name for p in (run_dir / "replay").iterdir()) == ["alt.arrow", "ego.arrow"]
    assert [p.name for p in sorted((run_dir / "checkpoints").iterdir())] == [
        f"ckpt-{k:012d}.pt" for k in (96, 192, 288)
    ]
    parts = trainer.parts
    assert isinstance(parts, Recorded)
    rows = {r["env_steps"]: r for r in parts.published}
    assert rows[192]["last_checkpoint_error"] is None
    assert rows[288]["last_checkpoint_error"].startswith("replay snapshot at 192 env steps")
    assert rows[288]["failed_checkpoints"] == 1
    assert trainer.last_checkpoint_error is None and trainer.failed_checkpoints == 0


def test_metrics_writes_that_hit_enospc_do_not_stop_the_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import poaql_dist.runtime.metrics as metrics_module

    real_write = metrics_module.write_parquet
    failing = {"on": True}

    def write(table: Any, path: Any, **kw: Any) -> Any:
        if failing["on"]:
            raise _enospc(str(path))
        return real_write(table, path, **kw)

    def clear_at(env_steps: int) -> None:
        if env_steps >= 256:
            failing["on"] = False

    monkeypatch.setattr(metrics_module, "write_parquet", write)
    Recorded.before_step = clear_at
    run_dir = tmp_path / "metrics"
    cfg = _cfg("metrics", "train.total_env_steps=384", "train.log_every=64")
    trainer = Trainer(cfg, run_dir, parts_factory=Recorded)
    trainer.run()
    warnings = _warnings(capsys.readouterr().err)
    assert len(warnings) == 1  # once per run of failures, not per row
    assert warnings[0].startswith("warning: metrics.parquet not written ([Errno 28]")
    rows = pq.read_table(run_dir / "metrics.parquet").to_pylist()
    assert [r["env_steps"] for r in rows] == [64, 128, 192, 256, 320, 384]  # none lost
    parts = trainer.parts
    assert isinstance(parts, Recorded)
    assert parts.published[0]["metrics_error"] and parts.published[-1]["metrics_error"] is None


def _mount_tmpfs(where: Path, size: str) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    where.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                          capture_output=True)  # fmt: skip
    return done.returncode == 0


def test_a_real_full_tmpfs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A 24 MiB tmpfs filled up after the first checkpoint (real ENOSPC from the kernel),
    emptied again before the fourth: the run goes on, the first checkpoint intact."""
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "24m"):
        pytest.skip("needs root and mount -t tmpfs (the injected ENOSPC tests run anyway)")
    try:
        filler = disk / "filler"

        def fill(env_steps: int) -> None:
            if env_steps == 128 and not filler.exists():
                free = shutil.disk_usage(disk).free
                with open(filler, "wb") as f:  # leave 16 KiB: metrics fit, checkpoints not
                    f.write(b"\x00" * max(0, free - 16 * 1024))
            if env_steps == 320 and filler.exists():
                filler.unlink()

        Recorded.before_step = fill
        cfg = _cfg("tmpfs", "train.total_env_steps=480", "train.checkpoint_every=96",
                   "train.log_every=96")  # fmt: skip
        trainer = Trainer(cfg, disk / "tmpfs", parts_factory=Recorded)
        trainer.run()
        warnings = _warnings(capsys.readouterr().err)
        assert warnings and all("[Errno 28] No space left on device" in w for w in warnings)
        assert any(w.startswith("warning: checkpoint at 192 env steps") for w in warnings)
        ckpts = sorted(p.name for p in (disk / "tmpfs" / "checkpoints").iterdir())
        assert ckpts[0] == "ckpt-000000000096.pt" and ckpts[-1] == "ckpt-000000000480.pt"
        assert "ckpt-000000000192.pt" not in ckpts
        assert not [p for p in (disk / "tmpfs").rglob(".*.tmp")]
        assert (
            load_checkpoint(disk / "tmpfs" / "checkpoints" / ckpts[0])["counters"]["env_steps"]
            == 96
        )
        assert trainer.counters.env_steps == 480
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_rng_state_round_trips_through_a_checkpoint(tmp_path: Path) -> None:
    """What `SerialParts.rng_state` puts in a checkpoint loads back weights-only."""
    cfg = _cfg("rng", "train.total_env_steps=64")
    parts = SerialParts(cfg, Counters())
    parts.step(0.5)
    state = parts.rng_state()
    from poaql_dist.storage import save_checkpoint

    path = save_checkpoint(tmp_path, 64, {"rng": state})
    loaded = load_checkpoint(path)["rng"]
    assert loaded["policy"] == state["policy"] and loaded["envs"] == state["envs"]
    assert torch.equal(loaded["torch"], state["torch"])
    other = SerialParts(cfg, Counters())
    other.restore_rng(loaded)
    draws = [parts.rollout.policy.rng.random(), parts.replay.rng.integers(1 << 30)]
    assert draws == [other.rollout.policy.rng.random(), other.replay.rng.integers(1 << 30)]
    # The envs restart from their saved streams: each one's first draw seeds its new episode.
    streams = [np.random.default_rng() for _ in state["envs"]]
    for g, saved in zip(streams, state["envs"], strict=True):
        g.bit_generator.state = saved
    seeds = [int(g.integers(0, 2**63)) for g in streams]
    expected = [np.random.default_rng(s).bit_generator.state for s in seeds]
    assert len(other.rollout.env.generators) == cfg.train.num_envs == 4
    fresh = SerialParts(cfg, Counters())
    fresh.rollout.env.reset(seed=seeds)
    assert [i.starts.tolist() for i in other.rollout.env.instances] == [
        i.starts.tolist() for i in fresh.rollout.env.instances
    ]
    assert expected  # (the generators have moved on since: each episode start draws)


def test_a_shard_snapshot_error_from_ray_is_reported_by_its_cause(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """On Ray a shard's OSError reaches the driver as Ray's wrapper, a subclass of OSError
    whose text is the remote traceback; the warning line shows the OSError itself."""
    ray_exceptions = pytest.importorskip("ray.exceptions")
    wrapped = ray_exceptions.RayTaskError(
        "ReplayShard.snapshot", "Traceback (most recent call last):\n  File ...\n", _enospc()
    ).as_instanceof_cause()
    assert isinstance(wrapped, OSError)

    class FailingSnapshots(Recorded):
        def save_replay(self, directory: Path) -> None:
            raise wrapped

    cfg = _cfg("ray-error", "train.total_env_steps=64")
    trainer = Trainer(cfg, tmp_path / "ray-error", parts_factory=FailingSnapshots)
    trainer.run()
    warnings = _warnings(capsys.readouterr().err)
    assert warnings == [
        "warning: replay snapshot at 64 env steps not written: [Errno 28] No space left on "
        "device; the run goes on (last checkpoint at 64 env steps; 1 of 3 failed writes in a "
        "row stop it)"
    ]
