"""`poaql experiment paper`: stage bookkeeping (what is done, what to resume, what to
evaluate), evaluation jobs against the runner, RESULTS.md against the numbers it reports, and
one real subprocess training on a tiny recipe."""

from __future__ import annotations

import dataclasses
import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from poaql_dist.cli import main
from poaql_dist.evaluation.cases import paper_cases, train_case
from poaql_dist.evaluation.runner import evaluate_case
from poaql_dist.policies.reference import make_policy
from poaql_dist.report.experiment import (
    EvalJob,
    Plan,
    eval_all,
    eval_jobs,
    run_eval_job,
    table3_cases,
    train_all,
    train_command,
    training_state,
)
from poaql_dist.report.results import load_summary, training_rows, write_results

REPO = Path(__file__).resolve().parents[1]


def _fake_run(run_dir: Path, wall_s: float) -> None:
    """A run folder as the trainer leaves it: a checkpoint and a metrics row with wall_s."""
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "ckpt-000000001000.pt").write_bytes(b"")
    pq.write_table(
        pa.table({"env_steps": [500, 1000], "wall_s": [wall_s / 2, wall_s]}),
        run_dir / "metrics.parquet",
    )


def test_training_rows_cover_methods_and_extra_runs(tmp_path: Path) -> None:
    def metrics(run_dir: Path, wall: float, steps: int) -> None:
        run_dir.mkdir(parents=True, exist_ok=True)
        row = {"env_steps": steps, "updates": steps // 10, "wall_s": wall}
        row |= {"eval_soc": 120.0, "eval_complete_rate": 0.98, "eval_success_rate": 0.8}
        pq.write_table(pa.Table.from_pylist([row]), run_dir / "metrics.parquet")

    plan = Plan(
        root=tmp_path,
        methods=("poaql", "vdn"),
        extra=(
            ("mine", str(tmp_path / "mine")),
            ("file", str(tmp_path / "f" / "checkpoints" / "c.pt")),
        ),
    )
    metrics(plan.run_dir("poaql"), 600.0, 6000)  # vdn has no run: no row
    metrics(tmp_path / "mine", 1200.0, 24000)  # an extra run folder
    metrics(tmp_path / "f", 60.0, 100)  # an extra checkpoint file inside a run's checkpoints/
    rows = {r["method"]: r for r in training_rows(plan)}
    assert set(rows) == {"poaql", "mine", "file"}
    assert rows["mine"]["minutes"] == 20.0 and rows["mine"]["env_steps_per_s"] == 20.0
    assert rows["poaql"]["updates_per_s"] == 1.0 and rows["file"]["env_steps"] == 100


def test_train_command_follows_the_run_state(tmp_path: Path) -> None:
    plan = Plan(root=tmp_path, budget=0.25)  # 30 minutes
    assert training_state(plan, "vdn") == "missing"
    cmd = train_command(plan, "vdn")
    assert cmd[:4] == [sys.executable, "-m", "poaql_dist.cli", "train"]
    assert cmd[4:6] == ["--config", "configs/paper/vdn.yaml"]
    assert ["--runs", str(tmp_path / "train")] == cmd[6:8]
    assert "name=vdn" in cmd and "train.max_minutes=30" in cmd and cmd[-1] == "--serial"

    _fake_run(plan.run_dir("vdn"), wall_s=600.0)  # 10 of 30 minutes
    assert training_state(plan, "vdn") == "partial"
    cmd = train_command(plan, "vdn")
    assert cmd[4:6] == ["--resume", str(plan.run_dir("vdn"))]
    assert "train.max_minutes=30" in cmd and "--config" not in cmd

    pq.write_table(pa.table({"wall_s": [1790.0]}), plan.run_dir("vdn") / "metrics.parquet")
    assert training_state(plan, "vdn") == "done"  # 29.8 min >= 99 % of the budget
    assert Plan(root=tmp_path, budget=0.25, workers=2).run_dir("vdn") == plan.run_dir("vdn")
    assert train_command(Plan(root=tmp_path, workers=2), "iql-team")[-2:] == ["--workers", "2"]


def test_eval_jobs_cover_the_protocol_once_and_skip_written_ones(tmp_path: Path) -> None:
    plan = Plan(
        root=tmp_path,
        methods=("poaql", "vdn"),
        generalize=("greedy",),
        episodes=7,
        episodes_100=3,
    )
    _fake_run(plan.run_dir("poaql"), 7200.0)
    _fake_run(plan.run_dir("vdn"), 600.0)  # vdn has not finished: nothing of it is evaluated
    jobs = eval_jobs(plan)
    by_policy: dict[str, list[EvalJob]] = {}
    for j in jobs:
        by_policy.setdefault(j.policy, []).append(j)
    assert set(by_policy) == {"poaql", "greedy", "pibt"}
    # The training case is Table III's first case: 3 distinct cases, not 4.
    assert [j.case for j in by_policy["poaql"]] == [table3_cases()[i] for i in (0, 2, 1)]
    assert table3_cases()[0] == train_case()
    assert sorted(j.case.name for j in by_policy["greedy"]) == sorted(c.name for c in paper_cases())
    assert len(by_policy["pibt"]) == 3
    assert all(j.checkpoint == str(plan.run_dir("poaql")) for j in by_policy["poaql"])
    assert all(j.checkpoint is None for j in by_policy["greedy"] + by_policy["pibt"])
    big = [j for j in jobs if j.case.height == 100]
    assert {j.episodes for j in big if j.case not in table3_cases()} == {3}
    assert {j.episodes for j in big if j.case in table3_cases()} == {7}  # a goal: full count
    assert {j.episodes for j in jobs if j.case.height < 100} == {7}
    order = [(j.tier, -j.cost) for j in jobs]
    assert order == sorted(order)
    assert [j.tier for j in jobs if j.case == train_case()] == [0, 0, 0]
    assert {j.tier for j in by_policy["greedy"] if j.case not in table3_cases()} == {2}

    only = eval_jobs(dataclasses.replace(plan, only=("pibt", "poaql")))
    assert only == [j for j in jobs if j.policy in ("pibt", "poaql")]

    done = by_policy["pibt"][0]
    done.out.parent.mkdir(parents=True)
    done.out.write_bytes(b"")
    assert done not in eval_jobs(plan) and len(eval_jobs(plan)) == len(jobs) - 1


def test_eval_jobs_and_report_agree_with_the_runner(tmp_path: Path) -> None:
    plan = Plan(
        root=tmp_path,
        results=tmp_path / "RESULTS.md",
        artifacts=tmp_path / "art",
        methods=(),
        generalize=("greedy", "pibt"),
        episodes=4,
    )
    case = train_case()
    jobs = [
        EvalJob(p, case, 4, None, tmp_path / "eval" / p / f"{case.name}.parquet")
        for p in ("greedy", "pibt")
    ]
    assert eval_all(plan, jobs) == 0
    for job in jobs:
        rows = pq.read_table(job.out).to_pylist()
        direct = evaluate_case(make_policy(job.policy), case, 4, policy_name=job.policy)
        assert rows == [{**r, "wall_s_per_step": rows[i]["wall_s_per_step"]}
                        for i, r in enumerate(direct)]  # fmt: skip
    # A job whose file appeared meanwhile (a split eval stage) is not redone; one claimed by a
    # live process is left to it; a claim left by a dead process is taken over.
    assert run_eval_job(jobs[0]) == ("greedy 10x10-d0.2-n10: already written", 0.0)
    fresh = EvalJob("random", case, 1, None, tmp_path / "elsewhere" / f"{case.name}.parquet")
    fresh.out.parent.mkdir(parents=True)
    lock = fresh.out.with_suffix(".lock")
    lock.write_text(f"{socket.gethostname()} {os.getppid()}")
    assert run_eval_job(fresh) == ("random 10x10-d0.2-n10: taken by another process", 0.0)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock.write_text(f"{socket.gethostname()} {dead.pid}")
    assert run_eval_job(fresh)[0].startswith("random 10x10-d0.2-n10: complete ")
    assert fresh.out.is_file() and not lock.exists()

    results = write_results(plan, ["poaql experiment paper --test"], notes="A note.")
    text = results.read_text()
    summary = load_summary(plan)
    pibt = summary[("pibt", case.name)]
    assert set(summary) == {("greedy", case.name), ("pibt", case.name)}
    assert pibt["episodes"] == 4
    row = (
        f"| pibt | 4 | {pibt['soc']:.1f} | {pibt['complete_rate']:.3f} | "
        f"{pibt['success_rate']:.2f} | {pibt['soc_over_lb']:.3f} |"
    )
    assert row in text
    assert "poaql experiment paper --test" in text and "A note." in text
    assert "POAQL at or beyond Table II: **not measured**" in text
    assert "**Incomplete:**" in text  # the other 26 cases of greedy and pibt have not run
    for key in ("soc", "complete_rate", "success_rate"):
        assert (tmp_path / "art" / f"fig4-{key}.png").stat().st_size > 10_000
    assert "](art/fig4-soc.png)" in text
    episodes = pq.read_table(tmp_path / "art" / "episodes.parquet")
    assert episodes.num_rows == 8 and set(episodes.column("policy").to_pylist()) == {
        "greedy",
        "pibt",
    }
    # Beside episodes.parquet, the other tables' inputs (tests/test_results_md.py).
    undone_rows = pq.read_table(tmp_path / "art" / "unfinished.parquet").to_pylist()
    assert [(r["policy"], r["carried_over"]) for r in undone_rows] == [
        ("greedy", None),
        ("pibt", None),
    ]
    assert pq.read_table(tmp_path / "art" / "training.parquet").num_rows == 0  # no training
    greedy = summary[("greedy", case.name)]
    gap = greedy["soc"] / pibt["soc"]
    assert f"x{gap:.2f}PIBT" in text and not math.isnan(gap)

    # Each job also wrote its unfinished agents, one row per task left undone, and the report
    # counts them: greedy leaves tasks undone on these 4 instances.
    left = pq.read_table(jobs[0].unfinished_out).to_pylist()
    assert jobs[0].unfinished_out == tmp_path / "unfinished" / "greedy" / f"{case.name}.parquet"
    undone = round(4 * 10 * (1 - greedy["complete_rate"]))
    assert undone > 0 and len(left) == undone
    assert "### Why tasks stay undone" in text
    assert f"| greedy | {case.name} | 4 | {undone} of 40 |" in text


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--budget", "0"], "--budget must be in (0, 10]"),
        (["--methods", "poaql,dqn"], "--methods: unknown dqn"),
        (["--extra", "nonsense"], "--extra expects NAME=CHECKPOINT"),
        (["--extra", "x=/nope"], "/nope: no such checkpoint"),
        (["--extra", "pibt=checkpoints/poaql-10x10"], "is taken by a method or planner"),
        (["--episodes", "0"], "--episodes must be >= 1"),
    ],
)
def test_bad_arguments_are_one_line_errors(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["experiment", "paper", "--root", str(tmp_path), *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and len(err.splitlines()) == 1


TINY_RECIPE = """\
name: poaql
env: {height: 6, width: 6, density: 0.2, num_agents: 4}
model: {feature_dim: 32, conv_channels: 8, gru_hidden: 32, head_hidden: 64}
train:
  method: poaql
  num_envs: 4
  replay_capacity: 5000
  learning_starts: 200
  eval_every: 0
  log_every: 500
  checkpoint_every: 100000
"""


@pytest.mark.slow
def test_train_stage_trains_to_the_budget_then_skips(tmp_path: Path) -> None:
    """A real `poaql train` subprocess on a tiny recipe, stopped by the wall-clock budget."""
    configs = tmp_path / "recipes"
    configs.mkdir()
    (configs / "poaql.yaml").write_text(TINY_RECIPE)
    plan = Plan(root=tmp_path / "exp", budget=0.1 / 120, methods=("poaql",), configs=configs)
    assert train_all(plan) == {"poaql": 0}
    assert training_state(plan, "poaql") == "done"
    log = (plan.root / "logs" / "train-poaql.log").read_text()
    assert "final checkpoint" in log
    assert train_all(plan) == {}  # done: nothing is started again


def test_report_only_invocations_are_listed_but_not_logged(tmp_path: Path) -> None:
    common = ["experiment", "paper", "--root", str(tmp_path / "exp"), "--no-maps"]
    out = ["--results", str(tmp_path / "R.md"), "--artifacts", str(tmp_path / "art")]
    out.append("--allow-dirty")  # this checkout may have uncommitted changes (test_results_md)
    assert main([*common, "--stage", "eval", "--only", "nobody", "--methods", ""]) == 0
    log = (tmp_path / "exp" / "commands.txt").read_text()
    assert log.count("poaql experiment paper") == 1 and "--only nobody" in log
    for _ in range(2):
        assert main([*common, "--stage", "report", *out]) == 0
    assert (tmp_path / "exp" / "commands.txt").read_text() == log
    text = (tmp_path / "R.md").read_text()
    assert text.count("(this report)") == 1 and "--only nobody" in text


def test_goal_checks_count_a_rate_of_exactly_the_threshold_as_met() -> None:
    from poaql_dist.report.goals import goal_lines

    # 3,960 of 4,000 tasks complete is the goal's 0.99; the mean of the per-episode rates
    # (here 60 episodes of 40/40 and 40 of 39/40, as one 40x40 evaluation had) is 0.98999...
    rates = [1.0] * 60 + [39 / 40] * 40
    mean = sum(rates) / len(rates)
    assert mean < 0.99
    big = {"soc": 1514.1, "complete_rate": mean, "success_rate": 0.69, "episodes": 100}
    train = {"soc": 137.2, "complete_rate": 0.98, "success_rate": 0.84, "episodes": 100}
    summary = {("poaql", "10x10-d0.2-n10"): train, ("poaql", "40x40-d0.2-n40"): big}
    lines = goal_lines(summary)
    assert any("Table II" in line and "**met**" in line for line in lines)
    assert any("complete rate >= 0.99 on 40x40-d0.2-n40: **met** (0.990" in line for line in lines)
    summary[("poaql", "40x40-d0.2-n40")] = {**big, "complete_rate": 3959 / 4000}
    lines = goal_lines(summary)
    assert any("40x40-d0.2-n40: **NOT met**" in line for line in lines)


def test_goal_thresholds_are_the_papers_figures(monkeypatch: pytest.MonkeyPatch) -> None:
    """The goal checks type no number: they read the paper's figures (cases.PAPER_FIGURES)."""
    from poaql_dist.evaluation import cases
    from poaql_dist.report.goals import goal_lines

    figures = dict(cases.PAPER_FIGURES)
    figures[(10, 0.2, 10, "POAQL")] = (150.0, 0.9, 0.5)
    figures[(40, 0.2, 40, "POAQL")] = (1511.0, 0.95, 0.64)
    del figures[(100, 0.2, 100, "POAQL")]
    monkeypatch.setattr(cases, "PAPER_FIGURES", figures)
    train = {"soc": 140.0, "complete_rate": 0.91, "success_rate": 0.6, "episodes": 100}
    big = {"soc": 1600.0, "complete_rate": 0.96, "success_rate": 0.1, "episodes": 100}
    summary = {
        ("poaql", "10x10-d0.2-n10"): train,
        ("poaql", "40x40-d0.2-n40"): big,
        ("poaql", "100x100-d0.2-n100"): big,
    }
    lines = goal_lines(summary)
    assert "(SoC <= 150, complete >= 0.9, success >= 0.5): **met**" in lines[0]
    assert [line for line in lines if "complete rate >=" in line] == [
        "- POAQL complete rate >= 0.95 on 40x40-d0.2-n40: **met** (0.9600 over 100 episodes; "
        "success 0.10 (paper 0.64))"
    ]
