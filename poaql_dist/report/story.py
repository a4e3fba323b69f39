"""The story RESULTS.md tells beyond the paper's own tables: which checkpoints the
beyond-the-paper section compares with, its recipe, notes and goals, and which sections of the
other experiments (crowds, lifelong, pogema) the report includes.

These are this repository's choices, not the report's code, so they live in a YAML file:
configs/report/paper.yaml (`PAPER_STORY`, the default of `Plan.story`; `poaql experiment paper
--story FILE` reads another). Every key is required and an unknown key is an error, each a
one-line `UserError`: a story has no defaults to fall back on.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import yaml

from poaql_dist.errors import UserError

PAPER_STORY = Path(__file__).resolve().parents[2] / "configs" / "report" / "paper.yaml"
"""The story of this repository's RESULTS.md."""
SECTION_EXPERIMENTS = ("crowds", "lifelong", "pogema", "fleet")
"""The experiments whose section RESULTS.md can include (report/crowds.py, lifelong.py,
pogema.py)."""


@dataclass(frozen=True)
class BeyondGoals:
    """The goals of a policy beyond the paper, each threshold in one place
    (goals.beyond_goal_lines checks them)."""

    train_reference: str
    """Whom the training-case goal names (its figures are shown beside, when evaluated)."""
    train_soc: float
    train_complete: float
    train_success: float
    """On the training case: SoC at most, complete and success at least these."""
    maps: tuple[str, ...]
    maps_complete: float
    """Complete rate at least this on these maps (by file stem), at every agent count
    evaluated."""
    dense: float
    dense_complete: float
    """Complete rate at least this on every case of the 27 with density `dense`."""
    sparse: float
    soc_over_pibt: float
    """SoC at most this times PIBT's (same instances) on every case of the 27 with density at
    most `sparse`."""


@dataclass(frozen=True)
class Beyond:
    """The section of the `--beyond` checkpoints, after the paper's tables."""

    title: str
    """Its heading, without the `## `."""
    about: str
    """What the beyond checkpoints are, continuing "NAME is ...", in markdown: `{doc}` and
    `{recipe}` stand for the links to `doc` and `recipe` (relative to the report)."""
    recipe: str
    """Their training recipe, a path in the repository."""
    doc: str
    """The notes on their method, a path in the repository with an optional `#anchor`."""
    compare: tuple[str, ...]
    """The policies they are compared with in the section; those of them that are
    --generalize policies also play `maps`."""
    maps: tuple[str, ...]
    """Real maps (file names) evaluated only for the beyond policies and `compare`: the
    paper's real-map table leaves them out; the section shows them."""
    goals: BeyondGoals

    @property
    def heading(self) -> str:
        return f"## {self.title}"

    def is_own_map(self, map_file: str | Path | None) -> bool:
        """Whether a case's map file (None for a random map) is one of `maps`."""
        return map_file is not None and Path(map_file).name in self.maps


@dataclass(frozen=True)
class Section:
    """A section of RESULTS.md that another experiment's rows make."""

    experiment: str
    """One of SECTION_EXPERIMENTS."""
    report: Path
    """That experiment's own report (linked from the section)."""
    rows: Path
    """The folder of its rows, under the paper report's artifacts (`Plan.artifacts`)."""

    def __post_init__(self) -> None:
        if self.experiment not in SECTION_EXPERIMENTS:
            valid = ", ".join(SECTION_EXPERIMENTS)
            raise ValueError(f"experiment must be one of {valid}, got {self.experiment!r}")


@dataclass(frozen=True)
class Story:
    beyond: Beyond
    sections: tuple[Section, ...]
    """In the order RESULTS.md shows them, after the beyond-the-paper section."""


def _build(cls: type, data: Any, where: str) -> Any:
    """A `cls` from a YAML mapping: every field, nothing else, each of its type."""
    if not isinstance(data, dict):
        raise UserError(f"{where}: expected a mapping, got {data!r:.60}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in data if k not in names]
    missing = [n for n in names if n not in data]
    if unknown or missing:
        what = f"unknown key {unknown[0]!r}" if unknown else f"missing key {missing[0]!r}"
        raise UserError(f"{where}: {what} (keys: {', '.join(names)})")
    hints = typing.get_type_hints(cls)
    values = {n: _value(hints[n], data[n], f"{where}.{n}") for n in names}
    try:
        return cls(**values)
    except ValueError as exc:
        raise UserError(f"{where}: {exc}") from None


def _value(hint: Any, value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(hint):
        return _build(typing.cast(type, hint), value, where)
    if typing.get_origin(hint) is tuple:
        item = typing.get_args(hint)[0]
        if not isinstance(value, list):
            raise UserError(f"{where}: expected a list, got {value!r:.60}")
        return tuple(_value(item, v, f"{where}[{k}]") for k, v in enumerate(value))
    if hint is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if hint in (str, Path) and isinstance(value, str):
        return hint(value)
    raise UserError(f"{where}: expected {getattr(hint, '__name__', hint)}, got {value!r:.60}")


def load_story(path: str | Path) -> Story:
    """The story of a YAML file; any defect is a one-line UserError naming the file."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise UserError(f"{path}: cannot read the report's story: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise UserError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    story: Story = _build(Story, data, str(path))
    return story


@cache
def paper_story() -> Story:
    """The story of this repository's RESULTS.md (PAPER_STORY), read once."""
    return load_story(PAPER_STORY)
