"""`--help` of the commands that take `--set` keys lists every config field, generated from the
config dataclasses' field docstrings (poaql_dist/cli/config_help.py)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import typing
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest

from poaql_dist import cli
from poaql_dist.cli.config_help import field_docs, show_default
from poaql_dist.config import Config, ModelConfig, RuntimeConfig, TrainConfig
from poaql_dist.env.config import EnvConfig

SECTIONS: dict[str, type] = {
    "env": EnvConfig,
    "model": ModelConfig,
    "train": TrainConfig,
    "runtime": RuntimeConfig,
}


def _leaves() -> Iterator[tuple[str, type, dataclasses.Field[Any]]]:
    """(key, owning dataclass, field) of every `--set` key, read off the dataclasses here."""
    for f in dataclasses.fields(Config):
        if f.name in SECTIONS:
            for g in dataclasses.fields(SECTIONS[f.name]):
                yield f"{f.name}.{g.name}", SECTIONS[f.name], g
        else:
            yield f.name, Config, f


def _default(f: dataclasses.Field[Any]) -> Any:
    return f.default if f.default_factory is dataclasses.MISSING else f.default_factory()


def _undocumented(cls: type) -> list[str]:
    """The fields of `cls` with no docstring under them."""
    docs = field_docs(cls)
    return [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)]


def _help(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """`poaql ARGV` (a --help) on a 120-column terminal: its output."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("COLUMNS", "120")
        with pytest.raises(SystemExit) as exit_info:
            cli.main(argv)
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def test_sections_are_the_known_ones() -> None:
    nested = {f.name for f in dataclasses.fields(Config) if dataclasses.is_dataclass(_default(f))}
    assert nested == set(SECTIONS), "a new config section: add it to SECTIONS"


@pytest.mark.parametrize("cls", [Config, *SECTIONS.values()], ids=lambda c: c.__name__)
def test_every_config_field_has_a_docstring(cls: type) -> None:
    assert _undocumented(cls) == [], f"{cls.__name__}: fields without a docstring"


def test_undocumented_field_is_caught() -> None:
    @dataclass(frozen=True)
    class Fake:
        documented: int = 1
        """Says what it is."""
        bare: float = 2.0

    assert _undocumented(Fake) == ["bare"]
    assert field_docs(Fake) == {"documented": "Says what it is."}


def test_train_help_lists_every_key_with_type_default_and_doc(capsys) -> None:
    out = _help(["train", "--help"], capsys)
    flat = " ".join(out.split())  # the epilog is wrapped; words are never split
    for key, cls, f in _leaves():
        doc = field_docs(cls).get(f.name)
        assert doc, f"{key}: no docstring in {cls.__name__}"
        # env/config.py's rule names (Literal types) are listed as the type of their values.
        literal = typing.get_origin(typing.get_type_hints(cls)[f.name]) is typing.Literal
        entry = f"{key} ({'str' if literal else f.type}, {show_default(_default(f))}): {doc}"
        assert entry in flat, f"{key} missing from `poaql train --help`: {entry}"
    assert "train.lr (float, 0.0001): Adam learning rate." in flat
    assert "env.conflict_mode (str, bans): `bans`" in flat
    assert "runtime.dashboard_host (str, 127.0.0.1): Interface" in flat
    # Wrapped to the help width (capped at 100 columns), continuations indented under the key.
    epilog = out[out.index("config keys of --set") :].splitlines()
    assert max(len(line) for line in epilog) <= 100
    assert "\n      " in out


@pytest.mark.parametrize("command", ["info", "bench"])
def test_other_set_commands_list_the_keys(command: str, capsys) -> None:
    flat = " ".join(_help([command, "--help"], capsys).split())
    assert "config keys of --set KEY=VALUE" in flat
    assert "runtime.workers (int, 0): Rollout worker actors" in flat


def test_parsing_does_not_import_the_config() -> None:
    """The keys are read when --help asks for them: building the parser stays light."""
    code = (
        "import sys; from poaql_dist.cli import build_parser; build_parser(); "
        "print(sorted(m for m in ('numpy', 'poaql_dist.config') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
