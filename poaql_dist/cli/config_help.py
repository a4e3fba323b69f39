"""The config keys of `--set`, for the `--help` of every command that takes them.

The text is generated from the config dataclasses (`config.Config` and the sections it
composes): each field's name, type and default from `dataclasses.fields`, its meaning from the
attribute docstring under it in the source (read once with `ast`). A key documented there is
documented in `--help`; tests/test_cli_help.py fails on a field without a docstring.

The epilog is built when `--help` is asked for, not when the parser is: it imports the config
(and so numpy), which `poaql --help` and the other commands' parsing do not need.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import itertools
import shutil
import textwrap
import typing
from collections.abc import Iterator, Sequence
from typing import Any, NamedTuple

MAX_WIDTH = 100
"""Help lines never grow wider than this, however wide the terminal."""


class ConfigKey(NamedTuple):
    """One `--set` key: `train.lr`, its type name, its default and its docstring."""

    key: str
    type: str
    default: Any
    doc: str


def help_width() -> int:
    """The width argparse would wrap to (the terminal's, less 2), capped at `MAX_WIDTH`."""
    return max(40, min(shutil.get_terminal_size().columns - 2, MAX_WIDTH))


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of a dataclass: the string literal right under each field,
    whitespace folded into one paragraph. Fields without one are absent."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = next(n for n in tree.body if isinstance(n, ast.ClassDef)).body
    docs: dict[str, str] = {}
    for node, after in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _type_name(annotation: Any) -> str:
    return annotation if isinstance(annotation, str) else getattr(annotation, "__name__", "?")


def config_keys(cls: type | None = None, prefix: str = "") -> Iterator[ConfigKey]:
    """Every `--set` key of `cls` (default: the whole `Config`), in field order; a field whose
    type is a dataclass is a section and yields its own keys as `section.name`."""
    if cls is None:
        from poaql_dist.config import Config

        cls = Config
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            yield from config_keys(typing.cast(type, hint), f"{prefix}{f.name}.")
            continue
        default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        # A rule name (env/config.py's Literal types) is shown as the type of its values.
        shown = (
            type(typing.get_args(hint)[0]) if typing.get_origin(hint) is typing.Literal else f.type
        )
        yield ConfigKey(f"{prefix}{f.name}", _type_name(shown), default, docs.get(f.name, ""))


def show_default(value: Any) -> str:
    """A default as one writes it after `--set key=` (strings bare, '' when empty)."""
    if isinstance(value, str):
        return value or "''"
    return repr(value)


def config_keys_epilog(width: int | None = None) -> str:
    """The `--help` epilog: one entry `section.name (type, default): docstring` per key,
    grouped by section under the section's own docstring, wrapped to `width`."""
    from poaql_dist.config import Config

    width = width or help_width()
    lines = textwrap.wrap(
        "config keys of --set KEY=VALUE (type, default): a --config file overrides the "
        "defaults, --set overrides both.",
        width,
    )
    section = ""  # the top-level keys (`name`) come first, under no heading
    hints = typing.get_type_hints(Config)
    for item in config_keys():
        head, _, _ = item.key.rpartition(".")
        if head != section:
            section = head
            summary = " ".join((inspect.getdoc(hints[head]) or "").split())
            lines += ["", *textwrap.wrap(f"{head}: {summary}", width, subsequent_indent="  ")]
        text = f"{item.key} ({item.type}, {show_default(item.default)}): {item.doc}"
        lines += textwrap.wrap(
            text, width, initial_indent="  ", subsequent_indent="      ", break_on_hyphens=False
        )
    return "\n".join(lines)


def wrap_description(text: str) -> str:
    """A one-paragraph description filled to the help width (the epilog's formatter keeps
    text as written, so the description is filled here)."""
    return textwrap.fill(" ".join(text.split()), help_width(), break_on_hyphens=False)


class ConfigKeysHelp(argparse.Action):
    """`-h/--help` that appends the config keys (`config_keys_epilog`) to the parser's help."""

    def __init__(
        self,
        option_strings: Sequence[str],
        dest: str = argparse.SUPPRESS,
        default: Any = argparse.SUPPRESS,
        help: str | None = "show this help message and the config keys, then exit",
    ) -> None:
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        parser.epilog = config_keys_epilog()
        parser.print_help()
        parser.exit()


def add_config_keys_help(subparsers: Any, name: str, description: str, **kwargs: Any) -> Any:
    """`subparsers.add_parser(name, ...)` for a command that takes `--set` keys: its
    description filled to the terminal, its `--help` listing the keys."""
    p = subparsers.add_parser(
        name,
        description=wrap_description(description),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        add_help=False,
        **kwargs,
    )
    p.add_argument("-h", "--help", action=ConfigKeysHelp)
    return p
