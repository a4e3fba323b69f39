"""report/sections.py: where the crowd, lifelong and POGEMA reports write their tables (between
markers of their docs pages) and their RESULTS.md sections, on hand-written pages."""

from __future__ import annotations

from pathlib import Path

from poaql_dist.report import crowds, lifelong, pogema, sections

PLACE = sections.Place("demo", "Demo", "## Demo (beyond the paper)")


def test_the_markers_of_each_report() -> None:
    assert PLACE.tables == ("<!-- demo tables: begin -->", "<!-- demo tables: end -->")
    assert PLACE.section == ("<!-- demo section: begin -->", "<!-- demo section: end -->")
    assert crowds.BEGIN == "<!-- crowds tables: begin -->"
    assert lifelong.RESULTS_END == "<!-- lifelong section: end -->"
    assert pogema.RESULTS_HEADING == "## Under POGEMA's rules"


def test_put_tables_makes_a_page_adds_missing_markers_and_keeps_the_text_around(
    tmp_path: Path,
) -> None:
    page = tmp_path / "demo.md"
    sections.put_tables(page, PLACE, "| a |\n")
    assert page.read_text() == (
        "# Demo\n\n<!-- demo tables: begin -->\n| a |\n<!-- demo tables: end -->\n"
    )
    page.write_text(
        "# Mine\n\nwords\n\n<!-- demo tables: begin -->\nold\n<!-- demo tables: end -->\ntail\n"
    )
    sections.put_tables(page, PLACE, "| b |\n")
    assert page.read_text() == (
        "# Mine\n\nwords\n\n<!-- demo tables: begin -->\n| b |\n<!-- demo tables: end -->\ntail\n"
    )
    assert sections.report_tables(page, PLACE) == "| b |\n"
    page.write_text("# No markers\n\n\n")
    sections.put_tables(page, PLACE, "| c |\n")
    assert page.read_text() == (
        "# No markers\n\n<!-- demo tables: begin -->\n| c |\n<!-- demo tables: end -->\n"
    )


def test_results_block_and_put_section_in_place_before_the_notes_or_at_the_end(
    tmp_path: Path,
) -> None:
    block = sections.results_block(PLACE, "Made by a test.", "| t |\n|---|\n")
    assert block == [
        "<!-- demo section: begin -->",
        "## Demo (beyond the paper)",
        "",
        "Made by a test.",
        "",
        "| t |",
        "|---|",
        "<!-- demo section: end -->",
    ]
    results = tmp_path / "RESULTS.md"
    assert not sections.put_section(results, block)  # no file
    results.write_text("# R\n\n## Table\n\nx\n\n## Notes\n\nn\n")
    assert not sections.put_section(results, [])  # no rows
    assert sections.put_section(results, block)
    section = "\n".join(block) + "\n"
    assert results.read_text() == f"# R\n\n## Table\n\nx\n\n{section}\n## Notes\n\nn\n"
    again = sections.results_block(PLACE, "Made again.", "| u |\n")
    assert sections.put_section(results, again)
    assert results.read_text() == (
        "# R\n\n## Table\n\nx\n\n" + "\n".join(again) + "\n\n## Notes\n\nn\n"
    )
    results.write_text("# R\n\nno notes\n\n")
    assert sections.put_section(results, block)
    assert results.read_text() == f"# R\n\nno notes\n\n{section}"


def test_links_are_relative_to_the_folder_of_results_md(tmp_path: Path) -> None:
    report, rows = tmp_path / "docs" / "demo.md", tmp_path / "docs" / "results" / "demo"
    assert sections.links(report, rows, tmp_path / "RESULTS.md") == (
        "docs/demo.md",
        "docs/results/demo",
    )
    assert sections.links(report, rows, tmp_path / "docs" / "x" / "R.md") == (
        "../demo.md",
        "../results/demo",
    )
    assert sections.read_episodes(rows) is None
