"""The run configuration: Table I defaults, the shipped YAML files, `base:` inheritance, and
one-line ConfigErrors for unknown keys, wrong types and impossible values."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from poaql_dist.cli import main
from poaql_dist.config import METHODS, Config, ConfigError, load_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_defaults_are_the_papers_table_i() -> None:
    cfg = load_config()
    t, e = cfg.train, cfg.env
    assert t.method == "poaql"
    assert t.lr == 1e-4
    assert t.batch_size == 64
    assert (t.epsilon_start, t.epsilon_end, t.epsilon_decay) == (0.8, 0.0, 1e-5)
    assert t.n_step == 3
    assert t.gamma == 1.0
    assert t.target_update == 1000
    assert (e.fov, e.history, e.loading_steps) == (9, 10, 3)
    assert e.horizon == 10 * e.width
    assert load_config(None, ["env.width=12"]).env.horizon == 120
    assert e.conflict_mode == "bans" == t.conflict_mode
    assert cfg == Config()


CASE_LISTS = CONFIGS / "cases"  # evaluation case lists (poaql eval --cases), not configs
STORIES = CONFIGS / "report"  # the report's story (poaql experiment paper --story), not configs


@pytest.mark.parametrize(
    "path",
    sorted(p for p in CONFIGS.glob("**/*.yaml") if not {CASE_LISTS, STORIES} & set(p.parents)),
    ids=lambda p: p.name,
)
def test_every_shipped_config_loads(path: Path) -> None:
    cfg = load_config(path)
    assert cfg.name == path.stem
    assert cfg.train.method in METHODS
    # A bans method may also train under the PIBT shield (configs/crowd.yaml).
    modes = ("bans", "pibt") if cfg.train.conflict_mode == "bans" else (cfg.train.conflict_mode,)
    assert cfg.env.conflict_mode in modes


@pytest.mark.parametrize("path", sorted(CASE_LISTS.glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_case_list_loads(path: Path) -> None:
    from poaql_dist.env.movingai import benchmark_maps_dir
    from poaql_dist.evaluation.cases import load_cases

    assert benchmark_maps_dir().is_dir()  # the maps ship in the package
    cases = load_cases(path)
    assert cases and all(c.agents >= 1 for c in cases)


def test_local_config_is_the_training_case() -> None:
    cfg = load_config(CONFIGS / "local.yaml")
    assert (cfg.env.height, cfg.env.width, cfg.env.density, cfg.env.num_agents) == (10, 10, 0.2, 10)
    for method in METHODS:  # the paper's recipes: Table I, inherited from local.yaml
        derived = load_config(CONFIGS / "paper" / f"{method}.yaml")
        t = derived.train
        assert t.method == method and derived.env.num_agents == 10
        assert (t.n_step, t.gamma, t.lr, t.batch_size) == (3, 1.0, 1e-4, 64)
        assert (t.epsilon_start, t.epsilon_end, t.epsilon_decay) == (0.8, 0.0, 1e-5)
        e = derived.env
        assert (e.fov, e.history, e.loading_steps, e.horizon) == (9, 10, 3, 100)
        penalty = "penalty" if method.endswith("penalty") else "bans"
        assert derived.env.conflict_mode == penalty


def test_base_inheritance(tmp_path: Path) -> None:
    (tmp_path / "a.yaml").write_text(
        "name: a\nenv: {height: 12, width: 8}\ntrain: {lr: 2.0e-4, batch_size: 32}\n"
    )
    (tmp_path / "b.yaml").write_text("base: a.yaml\nenv: {width: 14}\ntrain: {batch_size: 16}\n")
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "c.yaml").write_text("base: ../b.yaml\ntrain: {seed: 7}\n")
    b = load_config(tmp_path / "b.yaml")
    assert b.name == "b"  # the base's name is not inherited
    assert (b.env.height, b.env.width) == (12, 14)
    assert (b.train.lr, b.train.batch_size) == (2e-4, 16)
    c = load_config(sub / "c.yaml", ["train.batch_size=8"])
    assert c.name == "c"
    assert (c.env.height, c.env.width, c.train.lr, c.train.seed) == (12, 14, 2e-4, 7)
    assert c.train.batch_size == 8  # --set beats the files


def test_missing_base_and_cycles_are_config_errors(tmp_path: Path) -> None:
    (tmp_path / "x.yaml").write_text("base: nowhere.yaml\n")
    with pytest.raises(ConfigError, match=r"base config not found.*nowhere\.yaml"):
        load_config(tmp_path / "x.yaml")
    (tmp_path / "p.yaml").write_text("base: q.yaml\n")
    (tmp_path / "q.yaml").write_text("base: p.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "p.yaml")
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "absent.yaml")


def test_bad_files_are_config_errors(tmp_path: Path) -> None:
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(tmp_path / "list.yaml")
    (tmp_path / "broken.yaml").write_text("env: {height: [\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "broken.yaml")
    (tmp_path / "child.yaml").write_text("base: broken.yaml\n")
    with pytest.raises(ConfigError, match=r"broken\.yaml: not valid YAML"):
        load_config(tmp_path / "child.yaml")
    (tmp_path / "section.yaml").write_text("env: 3\n")
    with pytest.raises(ConfigError, match="env"):
        load_config(tmp_path / "section.yaml")


def _one_line_error(path: Path | None, overrides: list[str]) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(path, overrides)
    message = str(info.value)
    assert message and "\n" not in message
    return message


def test_unknown_keys_name_the_key(tmp_path: Path) -> None:
    (tmp_path / "top.yaml").write_text("bogus_top: 1\n")
    assert "'bogus_top'" in _one_line_error(tmp_path / "top.yaml", [])
    (tmp_path / "nested.yaml").write_text("env: {height: 6, bogus_nested: 2}\n")
    assert "'env.bogus_nested'" in _one_line_error(tmp_path / "nested.yaml", [])
    assert "'train.bogus'" in _one_line_error(None, ["train.bogus=1"])
    assert "'nosection'" in _one_line_error(None, ["nosection.lr=1"])
    assert "key=value" in _one_line_error(None, ["train.lr"])


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("train.lr=abc", "train.lr"),
        ("env.num_agents=1.5", "env.num_agents"),
        ("env.num_agents=true", "env.num_agents"),
        ("train.method=3", "train.method"),
        ("train.batch_size=[64]", "train.batch_size"),
    ],
)
def test_wrong_types_are_config_errors(override: str, needle: str) -> None:
    assert needle in _one_line_error(None, [override])


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        (["env.density=1.0"], "density"),
        (["env.density=-0.1"], "density"),
        (["train.lr=-0.001"], "lr"),
        (["train.lr=0"], "lr"),
        (["train.lr=nan"], "lr"),
        (["train.lr=inf"], "lr"),
        (["train.replay_ratio=nan"], "replay_ratio"),
        (["train.method=bogus"], "bogus"),
        (["train.method=poaql-penalty", "env.conflict_mode=bans"], "conflict_mode"),
        (["train.method=iql-penalty", "env.conflict_mode=bans"], "conflict_mode"),
        (["train.method=poaql", "env.conflict_mode=penalty"], "conflict_mode"),
        (["env.fov=8"], "fov"),
        (["train.n_step=0"], "n_step"),
        (["train.epsilon_start=1.5"], "epsilon"),
        (["train.bootstrap=sometimes"], "bootstrap"),
        (["env.num_agents=0"], "num_agents"),
    ],
)
def test_impossible_values_are_config_errors(overrides: list[str], needle: str) -> None:
    assert needle in _one_line_error(None, overrides)


def test_set_values_are_typed() -> None:
    cfg = load_config(
        None, ["train.lr=3e-4", "train.gamma=1", "env.height=7", "name=x", "train.seed=5"]
    )
    assert cfg.train.lr == pytest.approx(3e-4) and isinstance(cfg.train.lr, float)
    assert cfg.train.gamma == 1.0 and isinstance(cfg.train.gamma, float)
    assert (cfg.env.height, cfg.name, cfg.train.seed) == (7, "x", 5)
    # A penalty method alone implies the penalty conflict mode.
    assert load_config(None, ["train.method=poaql-penalty"]).env.conflict_mode == "penalty"


def test_the_cli_exits_2_with_one_line_on_stderr(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--config", str(CONFIGS / "debug.yaml"), "--set", "train.bogus=1"]
    code = main([*argv, "--runs", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("poaql train: error:") and "'train.bogus'" in lines[0]
    assert not any(tmp_path.iterdir())  # nothing was started


@pytest.mark.parametrize(
    ("value", "problem"),
    [
        (
            "a\x1bb",  # YAML reads no control character, even in a plain scalar
            "unacceptable character #x001b: special characters are not allowed, line 1 column 2)"
            '; a control character can be written as an escape in double quotes ("\\x1b")',
        ),
        ("[a", "expected ',' or ']', but got '<stream end>', line 1 column 3)"),
    ],
)
def test_a_set_value_yaml_cannot_read_is_one_line_naming_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], value: str, problem: str
) -> None:
    argv = ["train", "--config", str(CONFIGS / "debug.yaml"), "--set", f"name={value}"]
    assert main([*argv, "--runs", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err == f"poaql train: error: --set 'name': not valid YAML ({problem}\n"
    assert not any(tmp_path.iterdir())
    # The escape the line suggests is read as the control character itself.
    assert load_config(None, ['name="a\\x1bb"']).name == "a\x1bb"


def test_a_config_file_with_a_control_character_or_bad_bytes_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "esc.yaml").write_text("name: x\ntrain:\n  lr: 1\x07\n")
    (tmp_path / "child.yaml").write_text("base: esc.yaml\n")
    (tmp_path / "latin1.yaml").write_bytes("name: caf\xe9\n".encode("latin-1"))
    for name, problem in [
        ("esc.yaml", "esc.yaml: not valid YAML (unacceptable character #x0007: special "
                     "characters are not allowed, line 3 column 8)"),
        ("child.yaml", "esc.yaml: not valid YAML (unacceptable character #x0007"),
        ("latin1.yaml", "latin1.yaml: not UTF-8 text (byte offset 9)"),
    ]:  # fmt: skip
        argv = ["train", "--config", str(tmp_path / name), "--runs", str(tmp_path / "runs")]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and err.startswith("poaql train: error: "), err
        assert problem in err, err
    assert not (tmp_path / "runs").exists()


def test_config_is_frozen() -> None:
    cfg = load_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.train.lr = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.env.num_agents = 3  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.name = "other"  # type: ignore[misc]
