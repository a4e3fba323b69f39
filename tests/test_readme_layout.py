"""README's layout table names every part of the package (issue 20: it had drifted)."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_every_package_part_is_in_the_layout_table() -> None:
    text = (REPO / "README.md").read_text()
    table = text.split("## Layout", 1)[1].split("\n## ", 1)[0]
    named = set(re.findall(r"`(?:poaql_dist/)?([a-z_]+)(?:/|\.py)`", table))
    parts = {
        p.stem if p.suffix == ".py" else p.name
        for p in (REPO / "poaql_dist").iterdir()
        if (p.suffix == ".py" and p.stem != "__init__") or (p.is_dir() and p.name != "__pycache__")
    }
    assert parts, "no package found"
    assert sorted(parts - named) == []
