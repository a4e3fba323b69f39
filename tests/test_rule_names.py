"""The env's rule names are typed once (poaql_dist/env/config.py): plain strings on disk, the
same bytes as ever, and no module compares a task mode, goal rule or penalty rule spelled out."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import yaml

from poaql_dist.config import config_from_dict, load_config, save_config
from poaql_dist.env import config as env_config
from poaql_dist.env.config import EnvConfig

PACKAGE = Path(__file__).resolve().parents[1] / "poaql_dist"


def test_the_names_are_the_strings_configs_and_checkpoints_hold() -> None:
    assert env_config.TASK_MODES == (env_config.ONE_SHOT, env_config.LIFELONG)
    assert env_config.TASK_MODES == ("one_shot", "lifelong")
    assert env_config.GOAL_RULES == (env_config.LOAD_RULE, env_config.STAY_RULE) == ("load", "stay")
    assert env_config.CONFLICT_MODES == ("bans", "penalty", "pibt")
    assert env_config.PENALTY_RULES == (env_config.ALL_STOP, env_config.ONE_MOVER)
    assert env_config.PENALTY_RULES == ("all_stop", "one_mover")
    e = EnvConfig()
    assert (e.tasks, e.goal_rule, e.conflict_mode, e.penalty_rule) == (
        "one_shot", "load", "bans", "all_stop",
    )  # fmt: skip


def test_a_saved_config_holds_plain_strings(tmp_path: Path) -> None:
    sets = ["env.tasks=lifelong", "env.goal_rule=stay", "env.conflict_mode=pibt"]
    cfg = load_config(None, sets)
    assert type(cfg.env.tasks) is str and type(cfg.env.goal_rule) is str
    save_config(cfg, tmp_path / "config.yaml")
    text = (tmp_path / "config.yaml").read_text()
    assert "\n  tasks: lifelong\n" in text and "\n  goal_rule: stay\n" in text
    assert "\n  conflict_mode: pibt\n" in text
    assert yaml.safe_load(text)["env"]["tasks"] == "lifelong"
    assert config_from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    ("key", "value", "valid"),
    [
        ("tasks", "forever", "('one_shot', 'lifelong')"),
        ("goal_rule", "sit", "('load', 'stay')"),
        ("conflict_mode", "vote", "('bans', 'penalty', 'pibt')"),
        ("penalty_rule", "some", "('all_stop', 'one_mover')"),
    ],
)
def test_an_unknown_rule_name_is_one_line(key: str, value: str, valid: str) -> None:
    with pytest.raises(ValueError) as err:
        EnvConfig(**{key: value})  # type: ignore[arg-type]
    assert str(err.value) == f"env.{key} must be one of {valid}, got {value!r}"


def _literals(operand: ast.expr) -> list[ast.expr]:
    return operand.elts if isinstance(operand, ast.Tuple | ast.List | ast.Set) else [operand]


def _spelled_comparisons(path: Path, names: set[str]) -> list[int]:
    """Lines where a comparison (==, !=, in) has one of `names` as a string literal operand
    (or in a tuple/list/set operand). `args.which` is `poaql experiment`'s name (`lifelong`
    is one): not a rule."""
    lines = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if not isinstance(node, ast.Compare):
            continue
        operands = [node.left, *node.comparators]
        if any(isinstance(o, ast.Attribute) and o.attr == "which" for o in operands):
            continue
        items = [i for o in operands for i in _literals(o)]
        if any(isinstance(i, ast.Constant) and i.value in names for i in items):
            lines.append(node.lineno)
    return lines


def test_no_module_compares_a_rule_name_spelled_out() -> None:
    names = {*env_config.TASK_MODES, *env_config.GOAL_RULES, *env_config.PENALTY_RULES}
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        if rel == "env/config.py":
            continue
        if lines := _spelled_comparisons(path, names):
            found[rel] = lines
    assert found == {}
