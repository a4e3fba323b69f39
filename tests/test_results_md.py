"""RESULTS.md can be proved from committed files: its tables are rebuilt, character for
character, from docs/results/*.parquet; the report regenerates them where the runs behind them
are gone (`--stage carry-over`); a method trained anew replaces its carried rows; and the
report refuses a git tree with uncommitted changes unless told otherwise."""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import shutil
import subprocess
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from poaql_dist.cli import main
from poaql_dist.cli.experiment import add_experiment_parser, plan_from_args
from poaql_dist.errors import UserError
from poaql_dist.evaluation import carry, tables
from poaql_dist.evaluation.cases import table3_cases, train_case
from poaql_dist.evaluation.experiment import EvalJob, Plan, eval_jobs, run_eval_job
from poaql_dist.evaluation.results import (
    load_summary,
    report_policies,
    training_rows,
    write_results,
)
from poaql_dist.evaluation.runner import read_episodes, summarize
from poaql_dist.methods import METHOD_NAMES

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "RESULTS.md"
ARTIFACTS = REPO / "docs" / "results"
EPISODES = ARTIFACTS / "episodes.parquet"
TABLES = (
    "training",
    "table2",
    "table3",
    *(f"table3 {c.name}" for c in table3_cases()),
    "unfinished",
    "generalization",
    "real maps",
    "goals",
)
TRAINING = carry.TRAINING_HEADING
# The tables whose inputs are not in episodes.parquet, and the file that holds them.
OWN_FILE = {"training": "training.parquet", "unfinished": "unfinished.parquet"}


def _committed_plan(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Plan, list[str]]:
    """The plan of the command that wrote the committed RESULTS.md ("(this report)"), with an
    empty experiment folder; and that command's arguments."""
    monkeypatch.chdir(REPO)  # its --extra checkpoints and --notes are relative paths
    command = carry.report_command(RESULTS.read_text())
    assert command is not None, "RESULTS.md names no '(this report)' command"
    argv = shlex.split(command)[1:]  # without `poaql`
    parser = argparse.ArgumentParser(prog="poaql")
    add_experiment_parser(parser.add_subparsers())
    plan = plan_from_args(parser.parse_args(argv))
    return dataclasses.replace(plan, root=tmp_path / "paper"), argv


def _block_at(lines: list[str], block: list[str]) -> list[str]:
    """The lines of the report where `block` should stand: from its heading on, as long."""
    assert block[0] in lines, f"RESULTS.md has no line {block[0]!r}"
    k = lines.index(block[0])
    assert k + len(block) == len(lines) or lines[k + len(block)] == "", "the table goes on"
    return lines[k : k + len(block)]


@pytest.fixture(scope="module")
def committed_summary() -> dict:
    return {(r["policy"], r["case"]): r for r in summarize(read_episodes([EPISODES]))}


@pytest.mark.parametrize("name", TABLES)
def test_every_table_of_results_md_is_rebuilt_from_docs_results(
    name: str, committed_summary: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The committed report against the committed inputs: the refactored report changes no
    figure. A table whose input file is not committed yet is skipped, only that one."""
    if name in OWN_FILE and not (ARTIFACTS / OWN_FILE[name]).is_file():
        pytest.skip(f"docs/results/{OWN_FILE[name]} is not committed yet")
    plan, _ = _committed_plan(tmp_path, monkeypatch)
    training, undone = [], {}
    if (ARTIFACTS / "training.parquet").is_file():
        training = pq.read_table(ARTIFACTS / "training.parquet").to_pylist()
    if (ARTIFACTS / "unfinished.parquet").is_file():
        rows = pq.read_table(ARTIFACTS / "unfinished.parquet").to_pylist()
        undone = {(r["policy"], r["case"]): r for r in rows}
    present = {p for p, _ in committed_summary} | {t["method"] for t in training}
    extras = [n for n, _ in plan.extra]
    blocks = dict(
        tables.table_blocks(
            committed_summary,
            training,
            undone,
            report_policies(plan, present),
            plan.generalize,
            extras,
            "docs/results",
        )
    )
    assert name in blocks, f"the inputs give no {name!r} table"
    assert _block_at(RESULTS.read_text().splitlines(), blocks[name]) == blocks[name]


@pytest.mark.slow
def test_results_md_is_regenerated_from_the_committed_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, committed_summary: dict
) -> None:
    """Where runs/paper is gone: --stage carry-over seeds an empty experiment folder from the
    committed RESULTS.md and docs/results/, and the report stage, run with the committed
    report's own flags, writes every table again as committed, and the same episodes."""
    _, argv = _committed_plan(tmp_path, monkeypatch)
    art = tmp_path / "docs" / "results"  # as far from the report as the committed one
    art.mkdir(parents=True)
    shutil.copy(RESULTS, tmp_path / "RESULTS.md")
    for f in ARTIFACTS.glob("*.parquet"):
        if f.name in ("episodes.parquet", *OWN_FILE.values()):
            shutil.copy(f, art / f.name)
    stages = [a for k, a in enumerate(argv) if a != "--stage" and argv[k - 1 : k] != ["--stage"]]
    where = ["--root", str(tmp_path / "paper"), "--results", str(tmp_path / "RESULTS.md")]
    where += ["--artifacts", str(art), "--no-maps"]
    assert main([*stages, *where, "--stage", "carry-over"]) == 0
    log = (tmp_path / "paper" / "commands.txt").read_text()
    assert carry.HISTORY_MARK in log and "--stage carry-over" in log
    assert "carried over 258 of 258 (policy, case) evaluations from" in log
    # Training and why-undone rows from docs/results/ where committed, else from RESULTS.md.
    for name, what in (("training.parquet", "training rows"), ("unfinished.parquet", "why-")):
        source = art / name if (art / name).is_file() else tmp_path / "RESULTS.md"
        assert f"{what}" in log and f" from {source} at revision" in log
    assert main([*stages, *where, "--stage", "report", "--allow-dirty"]) == 0

    new = (tmp_path / "RESULTS.md").read_text().splitlines()
    old = RESULTS.read_text().splitlines()
    # Every table, from the training table to the goal checks, as committed.
    tables_of = [(x.index(TRAINING), x.index("## Notes")) for x in (old, new)]
    (a, b), (c, d) = tables_of
    assert new[c:d] == old[a:b]
    # The commands: the committed ones (without their report), then the carry-over.
    start = old.index("```", old.index("## Commands")) + 1
    history = old[start : old.index("```", start)][:-2]
    got = new[new.index("```", new.index("## Commands")) + 1 :]
    assert got[0].startswith("# carried over from ") and got[0].endswith(carry.HISTORY_MARK)
    assert got[1 : 1 + len(history)] == history
    assert ": carried over 258 of 258 (policy, case) evaluations" in got[1 + len(history)]
    assert got[2 + len(history)].endswith("--stage carry-over")
    assert got[3 + len(history)].endswith("(this report)")
    carried = [line for line in new[: new.index("## Commands")] if "**Carried over:**" in line]
    assert len(carried) == 1 and "the training rows of POAQL, IQL-team, VDN" in carried[0]
    assert not any(line.startswith("**Incomplete:**") for line in new)
    # The regenerated inputs: the same episodes, and the training and why-undone rows.
    assert pq.read_table(art / "episodes.parquet").equals(read_episodes([EPISODES]))
    training = pq.read_table(art / "training.parquet").to_pylist()
    assert [t["method"] for t in training] == [*METHOD_NAMES, "poaql-60min", "poaql-w2"]
    # The extras' rows come from their committed checkpoints' metrics, not carried over.
    fresh = {t["method"] for t in training if t["carried_over"] is None}
    assert fresh == {"poaql-60min", "poaql-w2"}
    undone = pq.read_table(art / "unfinished.parquet").to_pylist()
    assert len(undone) == 19 and all(r["carried_over"] for r in undone)


def _tiny_report(root: Path) -> tuple[Plan, Path]:
    """An experiment folder as a committed report leaves it: greedy and a 'poaql' (played by
    greedy) on 2 episodes of the training case, a training row for poaql and vdn."""
    case = train_case()
    plan = Plan(
        root=root / "old",
        results=root / "R.md",
        artifacts=root / "art",
        methods=("poaql", "vdn"),
        generalize=(),
        episodes=2,
    )
    for policy in ("greedy", "pibt"):
        job = EvalJob(policy, case, 2, None, plan.root / "eval" / policy / f"{case.name}.parquet")
        run_eval_job(job)
    poaql = pq.read_table(plan.root / "eval" / "greedy" / f"{case.name}.parquet")
    out = plan.root / "eval" / "poaql" / f"{case.name}.parquet"
    out.parent.mkdir(parents=True)
    pq.write_table(poaql.set_column(0, "policy", pa.array(["poaql"] * 2)), out)
    undone = plan.root / "unfinished" / "poaql" / f"{case.name}.parquet"
    undone.parent.mkdir(parents=True)
    shutil.copy(plan.root / "unfinished" / "greedy" / f"{case.name}.parquet", undone)
    row = {"env_steps": 1000, "updates": 100, "wall_s": 60.0, "eval_complete_rate": None}
    for m in ("poaql", "vdn"):
        plan.run_dir(m).mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist([row]), plan.run_dir(m) / "metrics.parquet")
    write_results(plan, ["poaql experiment paper --tiny"])
    return plan, case.name


def test_a_method_trained_anew_replaces_its_carried_rows(tmp_path: Path) -> None:
    old, case = _tiny_report(tmp_path)
    plan = dataclasses.replace(old, root=tmp_path / "new")  # the runs are gone
    notes = carry.carry_over(plan)
    assert notes[0].startswith("3 of 3 (policy, case) evaluations from ")
    assert [n.split(" from ")[0] for n in notes[1:]] == ["2 training rows", "3 why-undone rows"]
    # greedy's and pibt's training case is written (carried), no method has a done run.
    assert not [j for j in eval_jobs(plan) if j.case.name == case]
    summary = load_summary(plan)
    assert set(summary) == {(p, case) for p in ("greedy", "pibt", "poaql")}
    assert [t["method"] for t in training_rows(plan)] == ["poaql", "vdn"]
    write_results(plan, ["carry"])
    text = plan.results.read_text()
    assert "**Carried over:**" in text and "the training rows of POAQL, VDN from" in text
    assert "the evaluations of POAQL (1 case), greedy (1 case), pibt (1 case) from" in text
    assert "the why-undone rows of POAQL (1 case), greedy (1 case), pibt (1 case)" in text
    assert "| POAQL | 2 |" in text and "| POAQL | 10x10-d0.2-n10 | 2 |" in text

    # POAQL is trained anew (a checkpoint in train/poaql): its carried rows no longer count,
    # the eval stage lists its jobs again, and its training row is the run's own.
    run = plan.run_dir("poaql")
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "ckpt-000000001000.pt").write_bytes(b"")
    row = {"env_steps": 5000, "updates": 500, "wall_s": 7200.0, "eval_complete_rate": None}
    pq.write_table(pa.Table.from_pylist([row]), run / "metrics.parquet")
    assert set(load_summary(plan)) == {("greedy", case), ("pibt", case)}
    rows = {t["method"]: t for t in training_rows(plan)}
    assert rows["poaql"]["env_steps"] == 5000 and rows["poaql"]["carried_over"] is None
    assert rows["vdn"]["carried_over"] is not None
    assert [j.policy for j in eval_jobs(plan) if j.case.name == case] == ["poaql"]
    write_results(plan, ["carry"])
    text = plan.results.read_text()
    assert "the training rows of VDN from" in text and "POAQL (1 case)" not in text
    assert "| POAQL | - |" in text  # not evaluated yet: no carried numbers beside a new run
    assert "| POAQL | 10x10-d0.2-n10 |" not in text

    # An eval job replaces a carried file of a policy trained anew (here greedy, "trained" by
    # a checkpoint in train/greedy): the file is then the job's own.
    greedy = plan.root / "eval" / "greedy" / f"{case}.parquet"
    assert carry.carried_note(greedy) is not None
    (plan.run_dir("greedy") / "checkpoints").mkdir(parents=True)
    (plan.run_dir("greedy") / "checkpoints" / "ckpt-000000000001.pt").write_bytes(b"")
    assert not carry.written(plan, greedy, "greedy")
    line, _ = run_eval_job(EvalJob("greedy", train_case(), 2, None, greedy))
    assert "complete" in line and carry.carried_note(greedy) is None
    assert carry.written(plan, greedy, "greedy")


def test_carried_rows_come_back_as_they_were_printed() -> None:
    """RESULTS.md's training and why-undone tables, parsed (the first carry-over, before
    training.parquet and unfinished.parquet exist) and printed again, are the same lines."""
    text = RESULTS.read_text()
    lines = text.splitlines()
    training = carry.parse_training(text)
    assert len(training) == 7 and training[0]["method"] == "poaql"
    block = tables.training_block(training)
    assert _block_at(lines, block) == block
    undone = {(r["policy"], r["case"]): r for r in carry.parse_unfinished(text)}
    policies = list(dict.fromkeys(p for p, _ in undone))
    block = tables.unfinished_block(undone, policies)
    assert len(undone) == 19 and _block_at(lines, block) == block
    for k in range(101):  # a share printed as k% is read as k/100, which prints as k%
        assert f"{k / 100:.0%}" == f"{k}%"
    assert carry.parse_unfinished("no table here") == []
    with pytest.raises(UserError, match=r"no .## Training"):
        carry.parse_training("nothing")


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(
        ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
        cwd=repo,
        check=True,
        capture_output=True,
        text=True,
    ).stdout


def test_the_report_refuses_a_dirty_tree_unless_allowed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "code.py").write_text("x = 1\n")
    _git(repo, "add", "code.py")
    _git(repo, "commit", "-q", "-m", "one")
    monkeypatch.chdir(repo)
    (repo / "code.py").write_text("x = 2\n")
    (repo / "new.py").write_text("")
    report = ["experiment", "paper", "--methods", "", "--no-maps", "--stage", "report"]
    report += ["--root", "exp", "--results", "R.md", "--artifacts", "art"]
    assert main(report) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "2 paths have uncommitted changes" in err
    assert "--allow-dirty" in err and not Path("R.md").exists()
    assert main([*report, "--allow-dirty"]) == 0
    head = _git(repo, "rev-parse", "--short", "HEAD").strip()
    assert f"at revision {head} (with uncommitted changes)." in Path("R.md").read_text()
    # Committed: clean, although the report's own outputs (R.md, art/) are new files.
    _git(repo, "add", "code.py", "new.py")
    _git(repo, "commit", "-q", "-m", "two")
    assert main(report) == 0
    head = _git(repo, "rev-parse", "--short", "HEAD").strip()
    assert f"at revision {head}." in Path("R.md").read_text()
