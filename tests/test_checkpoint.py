"""Checkpoints (atomic, newest 3 kept, weights-only loading, fallback past a corrupt newest
one) and a whole serial run on the debug config: its outputs, `--resume`, and `poaql eval` on
its checkpoint."""

from __future__ import annotations

import itertools
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from poaql_dist.cli import main
from poaql_dist.config import load_config
from poaql_dist.learning.rollout import epsilon_at
from poaql_dist.runtime.driver import Trainer
from poaql_dist.storage import (
    FORMAT_VERSION,
    CheckpointError,
    load_checkpoint,
    load_latest,
    save_checkpoint,
)
from tests.crashing import run_killed

torch.set_num_threads(1)  # a shared machine: extra threads only slow these tests down

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
RUN = [
    "train.total_env_steps=600",
    "train.log_every=200",
    "train.checkpoint_every=250",
    "train.eval_every=300",
    "train.eval_episodes=2",
    "train.learning_starts=100",
    # Smaller networks than the defaults: the run only has to exercise the plumbing.
    "model.conv_channels=8",
    "model.feature_dim=32",
    "model.gru_hidden=32",
    "model.head_hidden=64",
]
COLUMNS = {
    "env_steps",
    "env_steps_per_s",
    "updates_per_s",
    "loss",
    "epsilon",
    "replay_ego",
    "replay_alt",
    "eval_complete_rate",
}


def _payload(k: int) -> dict[str, Any]:
    return {"weights": {"w": torch.full((3,), float(k))}, "counters": {"env_steps": k}}


def test_save_is_atomic_and_keeps_the_newest_three(tmp_path: Path) -> None:
    directory = tmp_path / "checkpoints"
    for k in (100, 2_000, 300, 40_000, 5_000):
        path = save_checkpoint(directory, k, _payload(k))
        assert path.is_file() and path.name == f"ckpt-{k:012d}.pt"
        assert not [p for p in directory.iterdir() if p.name.endswith(".tmp")]
    names = sorted(p.name for p in directory.iterdir())
    assert names == [f"ckpt-{k:012d}.pt" for k in (2_000, 5_000, 40_000)]
    data = load_latest(directory)
    assert data["counters"]["env_steps"] == 40_000 and data["format_version"] == FORMAT_VERSION
    assert torch.equal(data["weights"]["w"], torch.full((3,), 40_000.0))
    assert Path(data["path"]).name == "ckpt-000000040000.pt"
    # A run directory works as well as its checkpoints/ folder.
    assert load_latest(tmp_path)["counters"]["env_steps"] == 40_000
    assert load_checkpoint(tmp_path)["counters"]["env_steps"] == 40_000


def test_a_failed_write_leaves_the_previous_checkpoints_intact(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    save_checkpoint(tmp_path, 100, _payload(100))

    def crash(obj: Any, f: Any) -> None:
        f.write(b"PK\x03\x04 half a file")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(tmp_path, 200, _payload(200))
    assert [p.name for p in tmp_path.glob("ckpt-*.pt")] == ["ckpt-000000000100.pt"]
    assert load_latest(tmp_path)["counters"]["env_steps"] == 100
    monkeypatch.undo()
    save_checkpoint(tmp_path, 300, _payload(300))  # the next save clears the half-written file
    assert not list(tmp_path.glob(".*.tmp"))


# ---- torn writes: SIGKILL during a save leaves the previous checkpoint loadable ---------------


def _big(k: int) -> dict[str, Any]:
    """A few MB, so that a kill at a random time often lands inside the write."""
    return {"weights": {"w": torch.full((1_000_000,), float(k))}, "counters": {"env_steps": k}}


def _all_loadable(directory: Path) -> list[int]:
    """env_steps of every checkpoint under its final name: none may be torn."""
    steps = []
    for path in sorted(directory.glob("ckpt-*.pt")):
        data = load_checkpoint(path)
        k = data["counters"]["env_steps"]
        assert torch.equal(data["weights"]["w"], torch.full_like(data["weights"]["w"], k))
        steps.append(k)
    return steps


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_kill_at_any_step_of_a_save_leaves_the_previous_checkpoint(tmp_path: Path) -> None:
    save_checkpoint(tmp_path, 100, _payload(100))
    save_checkpoint(tmp_path, 200, _payload(200))
    save_checkpoint(tmp_path, 300, _payload(300))
    outcomes = []
    for step in itertools.count():
        died = run_killed(lambda: save_checkpoint(tmp_path, 400, _payload(400)), at_call=step)
        newest = load_latest(tmp_path)["counters"]["env_steps"]
        steps = _all_loadable(tmp_path)
        assert newest in (300, 400) and steps[-1] == newest and len(steps) in (3, 4)
        if not died:
            assert newest == 400 and steps == [200, 300, 400]
            break
        outcomes.append(newest)
        for path in tmp_path.glob("ckpt-000000000400.pt"):  # back to the three old ones
            path.unlink()
    assert outcomes[0] == 300 and 400 in outcomes and outcomes == sorted(outcomes)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_kill_at_random_times_during_saves_leaves_loadable_checkpoints(tmp_path: Path) -> None:
    save_checkpoint(tmp_path, 1, _big(1))
    rng = np.random.default_rng(0)
    first = itertools.count(2)
    newest = []
    for _ in range(8):
        start = next(first) * 1000

        def save_forever(start: int = start) -> None:
            for k in itertools.count(start):
                save_checkpoint(tmp_path, k, _big(k))

        assert run_killed(save_forever, after_s=float(rng.uniform(0.0, 0.15)))
        steps = _all_loadable(tmp_path)
        assert steps and load_latest(tmp_path)["counters"]["env_steps"] == steps[-1]
        newest.append(steps[-1])
    assert newest == sorted(newest)


UNPICKLED: list[str] = []


def _record_unpickling() -> Evil:
    UNPICKLED.append("ran")
    return Evil()


class Evil:
    """A custom object: unpickling it would run `_record_unpickling`."""

    def __reduce__(self) -> tuple[Any, tuple[()]]:
        return _record_unpickling, ()


def test_loading_is_weights_only(tmp_path: Path) -> None:
    path = tmp_path / "ckpt-000000000001.pt"
    torch.save({"format_version": FORMAT_VERSION, "extra": Evil()}, path)
    with pytest.raises(CheckpointError, match="ckpt-000000000001") as info:
        load_checkpoint(path)
    assert "\n" not in str(info.value)
    assert UNPICKLED == []  # the custom code never ran


def test_a_truncated_newest_checkpoint_falls_back(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    save_checkpoint(tmp_path, 100, _payload(100))
    newest = save_checkpoint(tmp_path, 200, _payload(200))
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(newest)
    capsys.readouterr()
    loaded = load_latest(tmp_path)
    assert loaded["counters"]["env_steps"] == 100
    assert Path(loaded["path"]).name == "ckpt-000000000100.pt"
    err = capsys.readouterr().err
    assert "warning" in err and newest.name in err and "previous" in err


def test_garbage_and_missing_checkpoints_are_one_line_errors(tmp_path: Path) -> None:
    garbage = tmp_path / "ckpt-000000000007.pt"
    garbage.write_bytes(b"this is not\na checkpoint\x00\xff\nat all\n" * 20)
    for target in (garbage, tmp_path):
        with pytest.raises(CheckpointError) as info:
            load_checkpoint(target)
        assert "\n" not in str(info.value) and str(info.value)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)  # readable, but not ours
    with pytest.raises(CheckpointError, match="not a poaql-dist checkpoint"):
        load_checkpoint(other)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "absent.pt")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_latest(tmp_path / "empty")


# ---- a whole run ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    run_dir = tmp_path_factory.mktemp("runs") / "debug"
    cfg = load_config(CONFIGS / "debug.yaml", RUN)
    trainer = Trainer(cfg, run_dir)
    final = trainer.run()
    return {
        "dir": run_dir,
        "cfg": cfg,
        "final": final,
        "counters": vars(trainer.counters).copy(),
        "replay": (trainer.parts.replay.ego.size, trainer.parts.replay.alt.size),
        "rows": pq.read_table(run_dir / "metrics.parquet").to_pylist(),
    }


def test_a_run_writes_its_outputs(run: dict[str, Any]) -> None:
    run_dir, c = run["dir"], run["counters"]
    assert c["env_steps"] >= 600 and c["updates"] > 0 and c["episodes"] > 0
    assert load_config(run_dir / "config.yaml") == run["cfg"]  # the resolved config, reloadable
    table = pq.read_table(run_dir / "metrics.parquet")
    assert COLUMNS <= set(table.column_names), set(table.column_names)
    rows = run["rows"]
    assert len(rows) >= 2
    steps = [r["env_steps"] for r in rows]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)
    assert any(r["eval_complete_rate"] is not None for r in rows)  # an evaluation ran
    assert all(0 <= r["epsilon"] <= 0.8 for r in rows)
    checkpoints = sorted((run_dir / "checkpoints").glob("ckpt-*.pt"))
    assert 1 <= len(checkpoints) <= 3 and run["final"] == checkpoints[-1]
    data = load_checkpoint(checkpoints[-1])
    assert data["counters"] == c
    assert data["config"] == run["cfg"].to_dict()
    assert {"online", "target", "optimizer", "updates"} <= data["learner"].keys()
    assert sorted(p.name for p in (run_dir / "replay").iterdir()) == ["alt.arrow", "ego.arrow"]
    assert run["replay"][0] > 0 and run["replay"][1] > 0


def test_resume_continues_where_the_run_stopped(run: dict[str, Any], tmp_path: Path) -> None:
    run_dir = tmp_path / "debug"
    shutil.copytree(run["dir"], run_dir)
    saved = load_latest(run_dir)
    c0 = run["counters"]
    cfg = load_config(run_dir / "config.yaml", ["train.total_env_steps=1000"])
    trainer = Trainer(cfg, run_dir, resume=True)
    assert trainer.cfg.train.total_env_steps == 1000  # the raised limit is honoured
    # Right after the resume: counters, learner, optimizer, replay and epsilon as saved.
    assert vars(trainer.counters) == c0
    learner = trainer.parts.learner
    assert learner.updates == c0["updates"]
    opt = learner.optimizer.state_dict()["state"]
    saved_opt = saved["learner"]["optimizer"]["state"]
    assert opt.keys() == saved_opt.keys() and opt
    for k in opt:
        assert int(opt[k]["step"]) == c0["updates"]
        assert torch.equal(opt[k]["exp_avg"], saved_opt[k]["exp_avg"])
        assert torch.equal(opt[k]["exp_avg_sq"], saved_opt[k]["exp_avg_sq"])
    for name, value in saved["learner"]["online"].items():
        assert torch.equal(learner.online.state_dict()[name], value), name
    assert trainer.parts.rollout.version == c0["updates"]
    assert (trainer.parts.replay.ego.size, trainer.parts.replay.alt.size) == run["replay"]
    eps0 = epsilon_at(cfg.train, c0["env_steps"])
    assert eps0 < cfg.train.epsilon_start

    trainer.run()
    c1 = vars(trainer.counters)
    assert c1["env_steps"] >= 1000 > c0["env_steps"]
    assert c1["updates"] > c0["updates"] and c1["samples_inserted"] > c0["samples_inserted"]
    assert trainer.parts.learner.updates == c1["updates"]
    rows = pq.read_table(run_dir / "metrics.parquet").to_pylist()
    old = run["rows"]
    assert len(rows) > len(old)
    assert rows[: len(old)] == old  # appended, not replaced
    new = rows[len(old) :]
    assert all(r["env_steps"] > c0["env_steps"] for r in new)
    assert all(r["epsilon"] == pytest.approx(epsilon_at(cfg.train, r["env_steps"])) for r in new)
    assert all(r["epsilon"] < eps0 for r in new)  # exploration was not reset
    assert load_latest(run_dir)["counters"] == c1

    # The command line resumes too, and its --set reaches the resumed run.
    code = main(["train", "--resume", str(run_dir), "--set", "train.total_env_steps=1100"])
    assert code == 0
    assert load_latest(run_dir)["counters"]["env_steps"] >= 1100


def test_eval_command_on_the_run(
    run: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "eval"
    argv = ["eval", "--checkpoint", str(run["dir"]), "--cases", "train", "--episodes", "3"]
    assert main([*argv, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "wrote" in printed
    episodes = pq.read_table(out / "episodes.parquet")
    assert episodes.num_rows == 3
    assert (out / "summary.md").is_file()
    summary = json.loads((out / "summary.json").read_text())
    assert summary


def test_export_keeps_only_what_evaluation_needs(run: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "exported"
    assert main(["export", str(run["dir"]), "--out", str(out)]) == 0
    files = sorted(p.name for p in out.iterdir())
    steps = run["counters"]["env_steps"]
    assert files == sorted([f"ckpt-{steps:012d}.pt", "README.md", "config.yaml", "metrics.parquet"])
    full, slim = load_latest(run["dir"]), load_checkpoint(out)
    # README.md from the counters and the metrics (tests/test_export_readme.py has the rest):
    # the final checkpoint's numbers are the last metric row's.
    readme = " ".join((out / "README.md").read_text().split())
    last, c = pq.read_table(out / "metrics.parquet").to_pylist()[-1], full["counters"]
    assert (last["env_steps"], last["updates"], last["episodes"]) == (
        c["env_steps"],
        c["updates"],
        c["episodes"],
    )
    assert (
        f"Training: {c['env_steps']:,} env steps, {c['updates']:,} updates, "
        f"{c['episodes']:,} episodes in {last['wall_s'] / 60:.1f} minutes" in readme
    ), readme
    assert "Method `poaql` (POAQL)" in readme and "no `learning_curves.png`" in readme
    assert set(slim["learner"]) == {"online", "updates"}
    assert slim["counters"] == full["counters"] and slim["config"] == full["config"]
    for name, value in full["learner"]["online"].items():
        assert torch.equal(slim["learner"]["online"][name], value), name
    size = lambda p: p.stat().st_size  # noqa: E731
    assert size(out / files[0]) < 0.5 * size(Path(full["path"]))
    # What it is for: evaluation from the copy gives the run's own numbers.
    a, b = tmp_path / "a", tmp_path / "b"
    for src, dst in ((run["dir"], a), (out, b)):
        argv = ["eval", "--checkpoint", str(src), "--cases", "train", "--episodes", "2"]
        assert main([*argv, "--out", str(dst), "--name", "x"]) == 0
    cols = ["soc", "complete_rate", "success"]
    assert pq.read_table(a / "episodes.parquet").select(cols) == pq.read_table(
        b / "episodes.parquet"
    ).select(cols)
    assert main(["export", str(tmp_path / "nothing"), "--out", str(tmp_path / "new")]) == 2
    # Refused: over an earlier export, and into the run itself (the slim copy would replace
    # the run's newest checkpoint and prune the rest).
    assert main(["export", str(run["dir"]), "--out", str(out)]) == 2
    before = sorted((run["dir"] / "checkpoints").iterdir())
    for into in (run["dir"], run["dir"] / "checkpoints"):
        assert main(["export", str(run["dir"]), "--out", str(into)]) == 2
    assert sorted((run["dir"] / "checkpoints").iterdir()) == before
    assert load_latest(run["dir"])["learner"].keys() == full["learner"].keys()


def test_resume_refuses_a_map_file_whose_contents_changed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 21: a checkpoint records the sha256 of its map files; the same name with other
    contents is refused at resume with one line (exit 2), the unchanged map resumes."""
    from poaql_dist.cli import main
    from poaql_dist.env.warehouse import WarehouseLayout, map_text

    grid = tmp_path / "w.map"
    grid.write_text(map_text(WarehouseLayout(2, 2, 1, 1, 2, 1).obstacles()))  # 6 x 6
    sets = ["env.num_agents=3", "train.num_envs=2", "train.total_env_steps=32",
            "train.learning_starts=8", "train.eval_every=0", f"env.map_file={grid}", "name=m"]  # fmt: skip
    base = ["train", "--serial", "--config", "configs/debug.yaml", "--runs", str(tmp_path)]
    assert main([*base, *(f"--set={s}" for s in sets)]) == 0
    more = ["train", "--serial", "--resume", str(tmp_path / "m")]
    assert main([*more, "--set=train.total_env_steps=64"]) == 0
    grid.write_text(map_text(WarehouseLayout(1, 1, 2, 2, 1, 2).obstacles()))  # 6 x 6 too
    capsys.readouterr()
    assert main([*more, "--set=train.total_env_steps=96"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"the map {grid} changed since the checkpoint" in err[0]
