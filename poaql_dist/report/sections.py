"""Where the reports of the experiments beyond the paper write (crowds.py, lifelong.py,
pogema.py): each one's tables between a pair of markers in its own docs page, and its section
of RESULTS.md between another pair. The IO is here once; what each report says is its own.

`poaql experiment paper` writes RESULTS.md whole, with each section's block in it
(results.section_block), and `poaql experiment crowds|lifelong|pogema` replaces only its own
section in place (`put_section`): both write the same lines.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from poaql_dist.report.markdown import Block


@dataclass(frozen=True)
class Place:
    """Where one experiment's report writes: its tables between `<!-- NAME tables: begin -->`
    and `<!-- NAME tables: end -->` of its docs page (a new page is `# TITLE` and the
    markers), and its RESULTS.md section, under HEADING, between `<!-- NAME section: begin
    -->` and `<!-- NAME section: end -->`."""

    name: str
    title: str
    heading: str

    @property
    def tables(self) -> tuple[str, str]:
        """The markers of the tables in the docs page."""
        return f"<!-- {self.name} tables: begin -->", f"<!-- {self.name} tables: end -->"

    @property
    def section(self) -> tuple[str, str]:
        """The markers of the section in RESULTS.md."""
        return f"<!-- {self.name} section: begin -->", f"<!-- {self.name} section: end -->"


def put_tables(report: Path, place: Place, tables: str) -> None:
    """Write `tables` between the markers of `report`, keeping the text around them (a new
    report is `# title` and the markers; markers missing are added at its end)."""
    begin, end = place.tables
    text = report.read_text() if report.is_file() else f"# {place.title}\n\n{begin}\n{end}\n"
    if begin not in text or end not in text:
        text = text.rstrip() + f"\n\n{begin}\n{end}\n"
    report.write_text(replace_marked(text, begin, end, f"\n{tables}"))


def report_tables(report: Path, place: Place) -> str:
    """What stands between the tables' markers of `report` (what `put_tables` wrote)."""
    begin, end = place.tables
    return report.read_text().split(begin, 1)[1].split(end, 1)[0].lstrip("\n")


def replace_marked(text: str, begin: str, end: str, inner: str) -> str:
    """`text` with what stands between the markers `begin` and `end` replaced by `inner`."""
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{begin}{inner}{end}{tail}"


def links(report: Path, artifacts: Path, results: Path) -> tuple[str, str]:
    """(the docs page, the rows' folder) relative to the folder of `results` (RESULTS.md)."""
    return os.path.relpath(report, results.parent), os.path.relpath(artifacts, results.parent)


def results_block(place: Place, made_by: str, tables: str) -> Block:
    """RESULTS.md's section: its markers around the heading, the paragraph saying what made
    it and where the rows are, and the tables."""
    begin, end = place.section
    return [begin, place.heading, "", made_by, "", *tables.rstrip("\n").splitlines(), end]


def put_section(results: Path, block: Block) -> bool:
    """Put `block` (its first and last lines are its markers) into `results`: in place of the
    section between the same markers, else before the notes, else at the end. False when
    `results` does not exist or the block is empty."""
    if not block or not results.is_file():
        return False
    begin, end = block[0], block[-1]
    text = results.read_text()
    section = "\n".join(block) + "\n"
    if begin in text and end in text:
        inner = "\n" + "\n".join(block[1:-1]) + "\n"  # the block without its markers
        text = replace_marked(text, begin, end, inner)
    elif "\n## Notes\n" in text:
        head, tail = text.split("\n## Notes\n", 1)
        text = head + "\n" + section + "\n## Notes\n" + tail
    else:
        text = text.rstrip("\n") + "\n\n" + section
    results.write_text(text)
    return True


def read_episodes(artifacts: Path) -> Any | None:
    """artifacts/episodes.parquet in the episode schema (evaluation.runner), None without it."""
    import pyarrow.parquet as pq

    from poaql_dist.evaluation.runner import in_episode_schema

    path = artifacts / "episodes.parquet"
    return in_episode_schema(pq.read_table(path)) if path.is_file() else None
