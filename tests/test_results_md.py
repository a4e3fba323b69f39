"""RESULTS.md can be proved from committed files: its tables are rebuilt, character for
character, from docs/results/*.parquet; the report regenerates them where the runs behind them
are gone (`--stage carry-over`, which reads the committed parquet files and refuses to start
without them); a method trained anew replaces its carried rows; and the report refuses a git
tree with uncommitted changes unless told otherwise."""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import shutil
import subprocess
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from poaql_dist.cli import main
from poaql_dist.cli.experiment import add_experiment_parser
from poaql_dist.errors import UserError
from poaql_dist.evaluation.cases import paper_name, table3_cases, train_case
from poaql_dist.evaluation.runner import read_episodes, summarize
from poaql_dist.report import carry, tables
from poaql_dist.report.experiment import METHODS, EvalJob, Plan, eval_jobs, run_eval_job
from poaql_dist.report.results import (
    load_summary,
    report_policies,
    training_rows,
    write_results,
)
from poaql_dist.report.story import load_story, paper_story
from poaql_dist.storage import run_dir_of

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
    "beyond",
)
TRAINING = tables.TRAINING_HEADING
# The inputs of the tables beside episodes.parquet: the training and the why-undone rows.
ROW_FILES = ("training.parquet", "unfinished.parquet")


def _names(value: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in value.split(",") if v.strip())


def _committed_plan(tmp_path: Path) -> tuple[Plan, list[str], argparse.Namespace]:
    """The plan of the command that wrote the committed RESULTS.md ("(this report)"), with an
    empty experiment folder; that command's arguments, and them parsed.

    The command is read with the experiment CLI's own parser, and the fields the tables need
    are built from it directly, not by plan_from_args, so that no stage's checks apply
    (rendering needs only the extras' names)."""
    command = carry.report_command(RESULTS.read_text())
    assert command is not None, "RESULTS.md names no '(this report)' command"
    argv = shlex.split(command)[1:]  # without `poaql`
    parser = argparse.ArgumentParser(prog="poaql")
    add_experiment_parser(parser.add_subparsers())
    args = parser.parse_args(argv)
    extra = []
    for item in args.extra:
        name, _, path = item.partition("=")
        extra.append((name, path))
    plan = Plan(
        root=tmp_path / "paper",
        results=Path(args.results),
        artifacts=Path(args.artifacts),
        methods=METHODS if args.methods == "all" else _names(args.methods),
        generalize=_names(args.generalize),
        extra=tuple(extra),
        beyond=_names(args.beyond),
        story=load_story(args.story) if args.story else paper_story(),
    )
    return plan, argv, args


def _committed_rows() -> tuple[list[dict], dict]:
    """The committed training and why-undone rows (docs/results/)."""
    training = pq.read_table(ARTIFACTS / "training.parquet").to_pylist()
    rows = pq.read_table(ARTIFACTS / "unfinished.parquet").to_pylist()
    return training, {(r["policy"], r["case"]): r for r in rows}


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
    name: str, committed_summary: dict, tmp_path: Path
) -> None:
    """The committed report against the committed inputs: the refactored report changes no
    figure."""
    lines = RESULTS.read_text().splitlines()
    plan, _, args = _committed_plan(tmp_path)
    if name == "beyond" and plan.story.beyond.heading not in lines:
        pytest.skip("RESULTS.md has no beyond-the-paper section (made without --beyond)")
    training, undone = _committed_rows()
    extras = [n for n, _ in plan.extra]
    # training.parquet also keeps carried rows of policies the report does not show.
    training = [t for t in training if t["method"] in (*plan.methods, *extras)]
    present = {p for p, _ in committed_summary} | {t["method"] for t in training}
    report = Path(args.results).parent  # the report's links are relative to its folder
    blocks = dict(
        tables.table_blocks(
            committed_summary,
            training,
            undone,
            report_policies(plan, present),
            plan.generalize,
            extras,
            os.path.relpath(args.artifacts, report),
            beyond=plan.beyond,
            links=os.path.relpath(".", report),
            story=plan.story,
        )
    )
    assert name in blocks, f"the inputs give no {name!r} table"
    assert _block_at(lines, blocks[name]) == blocks[name]


@pytest.mark.slow
def test_results_md_is_regenerated_from_the_committed_files(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    committed_summary: dict,
) -> None:
    """Where runs/paper is gone: --stage carry-over seeds an empty experiment folder from the
    committed RESULTS.md and docs/results/, and the report stage, run with the committed
    report's own flags, writes every table again as committed, and the same episodes. An
    --extra whose checkpoint is not here (the one-mover runs of the committed report live in
    runs/ only) is named in one warning line per stage and its rows are the carried ones."""
    plan, argv, _ = _committed_plan(tmp_path)
    monkeypatch.chdir(REPO)  # its --extra checkpoints and --notes are relative paths
    missing = [(n, p) for n, p in plan.extra if not Path(p).exists()]
    committed_training, committed_undone = _committed_rows()
    evals = len(committed_summary)  # (policy, case) pairs of episodes.parquet
    art = tmp_path / "docs" / "results"  # as far from the report as the committed one
    art.mkdir(parents=True)
    shutil.copy(RESULTS, tmp_path / "RESULTS.md")
    for f in ARTIFACTS.glob("*.parquet"):
        if f.name in ("episodes.parquet", *ROW_FILES):
            shutil.copy(f, art / f.name)
    for section in plan.story.sections:  # the crowd and lifelong sections' rows
        shutil.copytree(ARTIFACTS / section.rows, art / section.rows)
    stages = [a for k, a in enumerate(argv) if a != "--stage" and argv[k - 1 : k] != ["--stage"]]
    where = ["--root", str(tmp_path / "paper"), "--results", str(tmp_path / "RESULTS.md")]
    where += ["--artifacts", str(art), "--no-maps"]
    assert main([*stages, *where, "--stage", "carry-over"]) == 0
    err = capsys.readouterr().err
    for name, path in missing:
        assert f"experiment: --extra {name}: {path} is not here; its rows are the " in err
    log = (tmp_path / "paper" / "commands.txt").read_text()
    assert carry.HISTORY_MARK in log and "--stage carry-over" in log
    assert f"carried over {evals} of {evals} (policy, case) evaluations from" in log
    # Training and why-undone rows from docs/results/.
    for name, what in zip(ROW_FILES, ("training rows", "why-undone rows"), strict=True):
        assert f" {what} from {art / name} at revision" in log
    assert main([*stages, *where, "--stage", "report", "--allow-dirty"]) == 0

    new = (tmp_path / "RESULTS.md").read_text().splitlines()
    old = RESULTS.read_text().splitlines()
    # Every table, from the training table to the goal checks (and the beyond-the-paper
    # section where the report has one), as committed.
    tables_of = [(x.index(TRAINING), x.index("## Notes")) for x in (old, new)]
    (a, b), (c, d) = tables_of
    # Links to repository files are relative to the report, which lives in tmp_path here.
    rel = os.path.relpath(REPO, tmp_path)
    assert [line.replace(f"]({rel}/", "](") for line in new[c:d]] == old[a:b]
    # The commands: the committed ones (without their report), then the carry-over.
    start = old.index("```", old.index("## Commands")) + 1
    history = old[start : old.index("```", start)][:-2]
    got = new[new.index("```", new.index("## Commands")) + 1 :]
    assert got[0].startswith("# carried over from ") and got[0].endswith(carry.HISTORY_MARK)
    assert got[1 : 1 + len(history)] == history
    assert f": carried over {evals} of {evals} (policy, case) evaluations" in got[1 + len(history)]
    assert got[2 + len(history)].endswith("--stage carry-over")
    assert got[3 + len(history)].endswith("(this report)")
    # An extra's row comes from its checkpoint's metrics where that is here, else it is
    # carried over; the methods' (no run of their own in the new folder) are carried over.
    fresh = {n for n, p in plan.extra if (run_dir_of(p) / "metrics.parquet").is_file()}
    shown = [t["method"] for t in committed_training if t["method"] in plan.methods]
    trained = {t["method"] for t in committed_training}
    shown += [n for n, _ in plan.extra if n in trained]  # the table's order: methods, extras
    carried = [line for line in new[: new.index("## Commands")] if "**Carried over:**" in line]
    names = ", ".join(paper_name(m) for m in shown if m not in fresh)
    assert len(carried) == 1 and f"the training rows of {names} from" in carried[0]
    assert not any(line.startswith("**Incomplete:**") for line in new)
    # The regenerated inputs: the same episodes, and every training and why-undone row.
    assert pq.read_table(art / "episodes.parquet").equals(read_episodes([EPISODES]))
    training = pq.read_table(art / "training.parquet").to_pylist()
    assert [t["method"] for t in training] == [t["method"] for t in committed_training]
    assert {t["method"] for t in training if t["carried_over"] is None} == fresh
    undone = pq.read_table(art / "unfinished.parquet").to_pylist()
    assert {(r["policy"], r["case"]) for r in undone} == set(committed_undone)
    assert len(undone) == len(committed_undone) and all(r["carried_over"] for r in undone)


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
    # Its metrics alone (no checkpoint yet) do not make it fresh: no row of it is replaced.
    run = plan.run_dir("poaql")
    run.mkdir(parents=True)
    row = {"env_steps": 5000, "updates": 500, "wall_s": 7200.0, "eval_complete_rate": None}
    pq.write_table(pa.Table.from_pylist([row]), run / "metrics.parquet")
    assert training_rows(plan)[0]["carried_over"] is not None
    assert ("poaql", case) in load_summary(plan)
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "ckpt-000000001000.pt").write_bytes(b"")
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


def test_carried_rows_of_policies_left_out_stay_in_the_artifacts(tmp_path: Path) -> None:
    """A report whose plan leaves out a carried policy (here poaql: its training row and its
    why-undone row) shows none of its rows, yet keeps them in training.parquet and unfinished.parquet, so a
    later carry-over restores them."""
    old, _ = _tiny_report(tmp_path)
    plan = dataclasses.replace(old, root=tmp_path / "new", methods=("vdn",))
    carry.carry_over(plan)
    write_results(plan, ["carry"])
    text = plan.results.read_text()
    assert "| VDN |" in text and "| POAQL |" not in text
    training = pq.read_table(plan.artifacts / "training.parquet").to_pylist()
    assert [t["method"] for t in training] == ["vdn", "poaql"]
    assert all(t["carried_over"] for t in training)
    undone = pq.read_table(plan.artifacts / "unfinished.parquet").to_pylist()
    assert len(undone) == 3 and all(r["carried_over"] for r in undone)
    assert undone[-1]["policy"] == "poaql"  # after the shown ones
    # Carried over again, into a plan of both: every row is back.
    again = dataclasses.replace(old, root=tmp_path / "again")
    notes = carry.carry_over(again)
    assert [n.split(" from ")[0] for n in notes[1:]] == ["2 training rows", "3 why-undone rows"]
    assert [t["method"] for t in training_rows(again)] == ["poaql", "vdn"]


def test_carry_over_refuses_a_report_without_its_row_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The training and why-undone rows come from their parquet files only (never read back
    from RESULTS.md's tables): without one, carry-over stops before it writes anything, with
    one line that names the missing file."""
    old, _ = _tiny_report(tmp_path)
    for name in ROW_FILES:
        path = old.artifacts / name
        kept = path.read_bytes()
        path.unlink()
        plan = dataclasses.replace(old, root=tmp_path / f"new-{name}")
        with pytest.raises(UserError) as refused:
            carry.carry_over(plan)
        message = str(refused.value)
        assert message.startswith(f"carry-over: {path} is missing") and "\n" not in message
        assert not plan.root.exists()
        path.write_bytes(kept)
    (old.artifacts / "unfinished.parquet").unlink()
    command = ["experiment", "paper", "--methods", "", "--no-maps", "--stage", "carry-over"]
    command += ["--root", str(tmp_path / "cli"), "--results", str(old.results)]
    assert main([*command, "--artifacts", str(old.artifacts)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{old.artifacts / 'unfinished.parquet'} is missing" in err[0]
    assert not (tmp_path / "cli").exists()


def test_results_md_notes_are_the_notes_files_of_its_command(tmp_path: Path) -> None:
    """RESULTS.md's Notes are the --notes files of the command that wrote it, as committed: a
    notes file edited without the report (or the report by hand) fails here."""
    _, _, args = _committed_plan(tmp_path)
    notes = "\n\n".join((REPO / n).read_text().strip() for n in args.notes)
    assert RESULTS.read_text().endswith(f"\n## Notes\n\n{notes}\n")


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
