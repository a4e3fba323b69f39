"""The report's story (report/story.py, configs/report/paper.yaml): the names of the paper
report's choices beyond the paper's tables come from the file, every key is required, and a
bad file is one line."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pytest

from poaql_dist.cli.experiment import add_experiment_parser, plan_from_args
from poaql_dist.errors import UserError
from poaql_dist.report.beyond import beyond_groups, beyond_rows
from poaql_dist.report.plan import Plan
from poaql_dist.report.story import PAPER_STORY, load_story, paper_story

REPO = Path(__file__).resolve().parents[1]


def test_the_paper_story_names_files_that_exist() -> None:
    story = paper_story()
    assert PAPER_STORY == REPO / "configs" / "report" / "paper.yaml"
    assert Plan().story == story == load_story(PAPER_STORY)
    beyond = story.beyond
    assert (REPO / beyond.recipe).is_file() and (REPO / beyond.doc.partition("#")[0]).is_file()
    assert beyond.heading == f"## {beyond.title}"
    assert "{doc}" in beyond.about and "{recipe}" in beyond.about
    assert [s.experiment for s in story.sections] == ["crowds", "lifelong", "pogema", "fleet"]
    for section in story.sections:
        assert (REPO / section.report).is_file()
        # The fleet's rows are one record per run (report/fleet.py), the others' episodes.
        rows = "cells.json" if section.experiment == "fleet" else "episodes.parquet"
        assert (REPO / "docs" / "results" / section.rows / rows).is_file()


def _story_file(tmp_path: Path, edit: str, to: str) -> Path:
    text = PAPER_STORY.read_text()
    assert edit in text
    path = tmp_path / "story.yaml"
    path.write_text(text.replace(edit, to))
    return path


@pytest.mark.parametrize(
    ("edit", "to", "says"),
    [
        ("  recipe: configs/ctg.yaml\n", "", "beyond: missing key 'recipe'"),
        ("    dense: 0.3\n", "    dense: 0.3\n    denser: 0.4\n", "goals: unknown key 'denser'"),
        ("compare: [poaql-w2, greedy, pibt]", "compare: poaql-w2", "compare: expected a list"),
        ("train_soc: 101.0", "train_soc: lots", "train_soc: expected float"),
        ("experiment: lifelong", "experiment: soak", "experiment must be one of crowds, lifelong"),
    ],
)
def test_a_bad_story_is_one_line_naming_the_file_and_key(
    tmp_path: Path, edit: str, to: str, says: str
) -> None:
    path = _story_file(tmp_path, edit, to)
    with pytest.raises(UserError) as refused:
        load_story(path)
    message = str(refused.value)
    assert message.startswith(str(path)) and says in message and "\n" not in message


def test_the_section_compares_with_whom_the_story_says(tmp_path: Path) -> None:
    story = paper_story().beyond
    policies = ["poaql-w2", "poaql-ctg", "greedy", "pibt"]
    assert beyond_rows(story, policies, ["poaql-ctg"]) == [
        "poaql-ctg",
        "poaql-w2",
        "greedy",
        "pibt",
    ]
    other = dataclasses.replace(story, compare=("pibt",), maps=())
    assert beyond_rows(other, policies, ["poaql-ctg"]) == ["poaql-ctg", "pibt"]
    assert beyond_groups(other, {}, ["poaql-ctg"])[-1][0] == (
        "Real maps (MovingAI, random starts and goals)"
    )
    # `poaql experiment paper --story FILE` reads another story into the plan.
    path = _story_file(tmp_path, "compare: [poaql-w2, greedy, pibt]", "compare: [pibt]")
    parser = argparse.ArgumentParser(prog="poaql")
    add_experiment_parser(parser.add_subparsers())
    argv = ["experiment", "paper", "--no-maps"]
    assert plan_from_args(parser.parse_args(argv)).story == paper_story()
    plan = plan_from_args(parser.parse_args([*argv, "--story", str(path)]))
    assert plan.story.beyond.compare == ("pibt",)
    with pytest.raises(UserError, match="cannot read the report's story"):
        plan_from_args(parser.parse_args([*argv, "--story", str(tmp_path / "none.yaml")]))
