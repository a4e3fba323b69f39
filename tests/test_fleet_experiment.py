"""`poaql experiment fleet` (issue 32; docs/fleet.md): one fleet run counted exactly on a
hand-drawn corridor (tasks done on arrival, throughput, waits per cell), the cells' files,
resumption and collection, the report's tables and pictures from hand-made rows, the RESULTS.md
section, and the command's one-line errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from poaql_dist.cli import main
from poaql_dist.errors import UserError
from poaql_dist.evaluation import fleet_jobs
from poaql_dist.evaluation.fleet_play import play_problem
from poaql_dist.evaluation.jobs import Play
from poaql_dist.report import fleet as report

UP, DOWN, LEFT, RIGHT, STOP, LOAD = range(6)


def write_problem(tmp: Path, grid: str, starts: list[int], tasks: list[int]) -> Path:
    """A LoRR problem in `tmp` (round robin over `tasks`)."""
    (tmp / "m.map").write_text(grid)
    (tmp / "a.agents").write_text("\n".join(map(str, [len(starts), *starts])) + "\n")
    (tmp / "t.tasks").write_text("\n".join(map(str, [len(tasks), *tasks])) + "\n")
    doc = {"mapFile": "m.map", "agentFile": "a.agents", "taskFile": "t.tasks",
           "teamSize": len(starts), "numTasksReveal": 1, "taskAssignmentStrategy": "roundrobin"}  # fmt: skip
    path = tmp / "p.json"
    path.write_text(json.dumps(doc))
    return path


class Scripted:
    """Plays the given joint actions, one row per step."""

    reads_views = False

    def __init__(self, script: list[list[int]]) -> None:
        self.script = script
        self.t = 0

    def act(self, env, obs):
        actions = np.asarray([self.script[self.t]], dtype=np.int64)
        self.t += 1
        return actions, None


def scripted(script: list[list[int]]):
    chosen = fleet_jobs._chosen(Play("pibt", policy="pibt"))
    return dataclasses.replace(chosen, policy=Scripted(script), name="scripted")


# --------------------------------------------------------------------------------------------
# A 1 x 6 corridor, cells 0-5. Agent 0 starts at 0, agent 1 at 5. Round robin over
# [2, 0, 3, 0, 4, 0]: agent 0's stream is cells 2, 3, 4 (then 2 again), agent 1's is 0, 0, 0.
# Agent 0 moves right four times, then stops; agent 1 stops throughout: agent 0 completes a task
# on arrival at steps 2, 3 and 4 (its next goal comes in the same step), then waits on cell 4
# with goal 2 for steps 5 and 6; agent 1 waits on cell 5 for all six steps.
CORRIDOR = "type octile\nheight 1\nwidth 6\nmap\n......\n"
SCRIPT = [[RIGHT, STOP]] * 4 + [[STOP, STOP]] * 2


def test_a_fleet_run_counts_tasks_on_arrival_and_waits_per_cell(tmp_path):
    problem = write_problem(tmp_path, CORRIDOR, [0, 5], [2, 0, 3, 0, 4, 0])
    run = play_problem(scripted(SCRIPT), problem, horizon=6)
    assert (run.agents, run.free_cells, run.horizon, run.steps) == (2, 6, 6, 6)
    assert (run.tasks, run.throughput) == (3, 0.5)
    assert run.tasks_per_window == [3]
    assert run.heat.tolist() == [[0, 0, 0, 0, 2, 6]]
    assert run.waits == 8
    assert run.play == "scripted" and run.map == "m"
    record = run.record()
    assert "heat" not in record and record["tasks"] == 3
    json.dumps(record)  # JSON-ready


def test_a_task_completed_where_the_agent_stood_still_is_not_a_wait(tmp_path):
    # Agent 0 starts on cell 1 with the stream 2, 2, ...: it arrives on 2 at step 1 (a task),
    # and its next goal is the cell it stands on, so each step it stops there completes one.
    problem = write_problem(tmp_path, CORRIDOR, [1, 5], [2, 0, 2, 0])
    run = play_problem(scripted([[RIGHT, STOP], [STOP, STOP], [STOP, STOP]]), problem, 3)
    assert (run.tasks, run.tasks_per_window) == (3, [3])
    assert run.heat.tolist() == [[0, 0, 0, 0, 0, 3]]


def test_a_fleet_run_is_lifelong_under_the_stay_rule_only(tmp_path):
    problem = write_problem(tmp_path, CORRIDOR, [0, 5], [2, 0])
    chosen = scripted(SCRIPT)
    loading = dataclasses.replace(chosen, overrides={**chosen.overrides, "goal_rule": "load"})
    with pytest.raises(ValueError, match="goal_rule stay"):
        play_problem(loading, problem, 6)
    one_shot = dataclasses.replace(chosen, overrides={**chosen.overrides, "tasks": "one_shot"})
    with pytest.raises(ValueError, match="lifelong tasks"):
        play_problem(one_shot, problem, 6)
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        play_problem(chosen, problem, 0)


# --------------------------------------------------------------------------------------------
OPEN = "type octile\nheight 8\nwidth 8\nmap\n" + "........\n" * 3 + "..@@@@..\n" + "........\n" * 4


def test_cells_write_their_files_resume_and_are_collected(tmp_path):
    (tmp_path / "open.map").write_text(OPEN)
    plays = fleet_jobs.default_plays([], lifelong=False)
    names = ["pibt", "greedy", "pibt-guided", "pibt-tuned", "pibt-tuned-shield"]
    assert [p.name for p in plays] == names
    assert plays[2].policy == "pibt" and plays[2].overrides == fleet_jobs.GUIDANCE
    assert plays[3].policy == "pibt" and plays[3].overrides == fleet_jobs.TUNED_GUIDANCE
    # PIBT's ranking in poaql-fleet2's env: its guidance and its shield, as its config says.
    assert plays[4].policy == "pibt"
    fleet2 = yaml.safe_load((REPO / "checkpoints/poaql-fleet2/config.yaml").read_text())["env"]
    assert dict(plays[4].overrides) == {
        k: fleet2[k] for k in ("guidance", "guidance_weight", "guidance_period",
                               "guidance_column_period", "conflict_mode", "pibt_lead",
                               "pibt_swap")
    }  # fmt: skip
    shipped = [(p.name, p.checkpoint, p.overrides) for p in fleet_jobs.default_plays([])[5:]]
    assert shipped == [
        ("poaql-lifelong", "checkpoints/poaql-lifelong", ()),
        ("poaql-fleet", "checkpoints/poaql-fleet", fleet_jobs.GUIDANCE),
        ("poaql-fleet-tuned", "checkpoints/poaql-fleet", fleet_jobs.TUNED_GUIDANCE),
        ("poaql-fleet2", "checkpoints/poaql-fleet2", fleet_jobs.TUNED_GUIDANCE),
        (
            "poaql-fleet2-plain",
            "checkpoints/poaql-fleet2",
            (*fleet_jobs.TUNED_GUIDANCE, ("pibt_lead", False), ("pibt_swap", False)),
        ),
    ]
    plays = plays[:2]
    maps = (str(tmp_path / "open.map"),)
    cells = fleet_jobs.plan_cells(plays, tmp_path / "root", maps, (4, 6), 5)
    keys = ["pibt open 4", "pibt open 6", "greedy open 4", "greedy open 6"]
    assert [c.key for c in cells] == keys
    cell, other_play = cells[1], cells[3]
    assert not fleet_jobs.done(cell)
    line, _ = fleet_jobs.run_cell(cell)
    assert line.startswith("pibt open 6: ") and "over 5 steps" in line
    assert fleet_jobs.done(cell)
    # Every play of a count plays the same problem, written once (the warm-up of a cell of
    # fewer than 16 agents plays it too).
    problems = tmp_path / "root" / "problems"
    assert sorted(p.name for p in problems.glob("*.json")) == ["open-n6-s0.json"]
    written = (problems / "open-n6-s0.json").stat().st_mtime_ns
    fleet_jobs.run_cell(other_play)
    assert (problems / "open-n6-s0.json").stat().st_mtime_ns == written
    row = json.loads(cell.out.read_text())
    assert (row["play"], row["agents"], row["steps"], row["label"]) == ("pibt", 6, 5, "pibt")
    assert (row["planner"], row["guidance"]) == ("pibt", "none")
    assert np.load(cell.out.with_suffix(".npy")).shape == (8, 8)
    assert not list(cell.out.parent.glob(".*.tmp"))  # written atomically, nothing left over
    # Another horizon or thread count is not done, nor is a record that cannot be read.
    assert not fleet_jobs.done(dataclasses.replace(cell, horizon=7))
    assert not fleet_jobs.done(dataclasses.replace(cell, threads=2))
    # A cell done is not played again.
    stamp = cell.out.stat().st_mtime_ns
    assert fleet_jobs.run_all([cell], 1) == 0
    assert cell.out.stat().st_mtime_ns == stamp
    # A record without its wait map (restored from a cells.json) is collected without one.
    (tmp_path / "root" / "x").mkdir()
    (tmp_path / "root" / "x" / "open-6.json").write_text(json.dumps({**row, "play": "x"}))
    rows = fleet_jobs.collect(tmp_path / "root")
    assert [(r["play"], r["agents"]) for r in rows] == [("greedy", 6), ("pibt", 6), ("x", 6)]
    assert rows[1]["heat_file"] == str(cell.out.with_suffix(".npy"))
    assert rows[2]["heat_file"] is None
    assert not fleet_jobs.done(dataclasses.replace(cell, play=Play("x", policy="pibt")))
    cell.out.write_text('{"horizon": 5, "thr')  # torn by hand
    assert not fleet_jobs.done(cell)


def test_a_small_cell_warms_up_with_its_own_count(tmp_path):
    (tmp_path / "tiny.map").write_text("type octile\nheight 2\nwidth 5\nmap\n.....\n..@..\n")
    (cell,) = fleet_jobs.plan_cells(
        fleet_jobs.default_plays([], lifelong=False, references=("pibt",))[:1],
        tmp_path / "root",
        (str(tmp_path / "tiny.map"),),
        (3,),
        4,
    )
    fleet_jobs.run_cell(cell)  # 9 free cells: a 16-agent warm-up could not be placed
    assert fleet_jobs.done(cell)
    assert sorted(p.name for p in (tmp_path / "root" / "problems").glob("*.json")) == [
        "tiny-n3-s0.json"
    ]


# --------------------------------------------------------------------------------------------
def row(play: str, agents: int, throughput: float, waits: int, **more: object) -> dict:
    base = {
        "map": "warehouse_large", "free_cells": 38586, "agents": agents, "play": play,
        "label": play, "horizon": 100, "steps": 100, "tasks": int(throughput * 100),
        "throughput": throughput, "reset_s": 1.25, "ms_per_step_median": 12.34,
        "ms_per_step_p95": 20.0, "cpu_ms_per_step_median": 11.0, "rss_mib": 812.4,
        "waits": waits,
    }  # fmt: skip
    return {**base, **more}


ROWS = [
    row("poaql-lifelong", 1000, 9.0, 25_000),
    row("greedy", 1000, 1.5, 80_000),
    row("pibt", 1000, 6.0, 50_000),
    row("pibt", 2000, 8.0, 100_000),
]


def test_tables_put_every_play_beside_pibt_on_the_same_problem() -> None:
    text = report.tables_markdown(ROWS)
    lines = text.splitlines()
    assert lines[0] == "### warehouse_large"
    assert "38,586 free cells" in lines[2] and "horizon 100 steps" in lines[2]
    body = [ln for ln in lines if ln.startswith("| 1,000") or ln.startswith("| 2,000")]
    assert body == [
        "| 1,000 | pibt | 6.00 | 1.00 | 0.50 | 12.3 (20.0) | 11.0 | 1.2 | 812 |",
        "| 1,000 | greedy | 1.50 | 0.25 | 0.80 | 12.3 (20.0) | 11.0 | 1.2 | 812 |",
        "| 1,000 | poaql-lifelong | 9.00 | 1.50 | 0.25 | 12.3 (20.0) | 11.0 | 1.2 | 812 |",
        "| 2,000 | pibt | 8.00 | 1.00 | 0.50 | 12.3 (20.0) | 11.0 | 1.2 | 812 |",
    ]
    assert "WPPL 42.83; SILLM 42.24 tasks per step" in text
    # LoRR's maps come in the order, each with its own anchors.
    sortation = row("pibt", 1000, 1.0, 0, map="sortation_large", free_cells=54320)
    both = report.tables_markdown([sortation, ROWS[2]])
    assert both.index("### warehouse_large") < both.index("### sortation_large")
    assert "54,320 free cells" in both and "WPPL 44.28; SILLM 43.98" in both
    # Without PIBT on a count the ratio is a dash.
    alone = report.tables_markdown([row("greedy", 5000, 2.0, 0)])
    assert "| 5,000 | greedy | 2.00 | - | 0.00 |" in alone
    # A guided play is set against PIBT under the same guidance, not plain PIBT.
    g = "guidance=crisscross"
    guided = [
        *ROWS[2:3],
        row("pibt-guided", 1000, 12.0, 0, planner="pibt", guidance=g, label="pibt-guided (g)"),
        row("poaql-fleet", 1000, 15.0, 0, planner=None, guidance=g, label="poaql-fleet (g)"),
        row("poaql-lifelong", 1000, 9.0, 0, planner=None, guidance="none"),
    ]
    lines = report.tables_markdown(guided).splitlines()
    assert [ln.split(" | ")[1:4] for ln in lines if ln.startswith("| 1,000")] == [
        ["pibt", "6.00", "1.00"],
        ["pibt-guided (g)", "12.00", "1.00"],
        ["poaql-lifelong", "9.00", "1.50"],
        ["poaql-fleet (g)", "15.00", "1.25"],
    ]
    # PIBT's ranking under the shield is a play beside the others, never their base (it
    # sorts after PIBT's own moves under the same guidance, so it would replace them).
    shield_play = Play(
        fleet_jobs.SHIELD_PIBT, "pibt", overrides=fleet_jobs.GUIDANCE + fleet_jobs.SHIELD
    )
    shield = row(shield_play.name, 1000, 10.0, 0, planner="pibt", guidance=g,
                 label=shield_play.label)  # fmt: skip
    lines = report.tables_markdown([*guided, shield]).splitlines()
    assert [ln.split(" | ")[1:4] for ln in lines if ln.startswith("| 1,000")] == [
        ["pibt", "6.00", "1.00"],
        ["pibt-guided (g)", "12.00", "1.00"],
        [shield_play.label, "10.00", "0.83"],
        ["poaql-lifelong", "9.00", "1.50"],
        ["poaql-fleet (g)", "15.00", "1.25"],
    ]


def test_every_play_has_its_own_colour_past_ten_plays() -> None:
    shipped = [n for n, _, _ in (fleet_jobs.LIFELONG_PLAY, *fleet_jobs.FLEET_PLAYS)]
    names = [*report.REFERENCES, *shipped, "mine", "theirs"]
    colours = report._colours([row(n, 1000, 1.0, 0) for n in names])
    assert len(names) > 10 and len(set(colours.values())) == len(names)
    assert colours["mine"] != colours["pibt"]


def test_the_wait_pictures_take_the_largest_count_both_played() -> None:
    rows = [{**r, "heat_file": f"{r['play']}.npy"} for r in ROWS]
    pairs = report.heat_pairs(rows)
    assert list(pairs) == ["warehouse_large"]
    assert [(r["play"], r["agents"]) for r in pairs["warehouse_large"]] == [
        ("pibt", 1000),
        ("poaql-lifelong", 1000),
    ]
    assert report.heat_pairs(rows[1:]) == {}  # no learned play: no picture
    # Cells without a wait map (restored ones) are left out; cells.json's rows say which had.
    assert report.heat_pairs([{**rows[0], "heat_file": None}, *rows[1:]]) == {}
    kept = [{**r, "wait_map": True} for r in ROWS]
    assert list(report.heat_pairs(kept)) == ["warehouse_large"]


def test_the_wait_pictures_show_pibt_the_newest_learned_play_and_its_guided_pibt() -> None:
    tuned, first = "guidance=crisscross, guidance_weight=4", "guidance=crisscross"
    plays = [
        ("pibt", "none"),
        ("greedy", "none"),
        ("pibt-guided", first),
        ("pibt-tuned", tuned),
        ("pibt-tuned-shield", tuned),  # a planner: never the learned panel
        ("poaql-lifelong", "none"),
        ("poaql-fleet", first),
        ("poaql-fleet-tuned", tuned),
        ("poaql-fleet2", tuned),
        ("poaql-fleet2-plain", tuned),
        ("mine", "none"),  # a --checkpoint play
    ]
    cells = [row(p, 10000, 1.0, 0, guidance=g, heat_file="x.npy") for p, g in plays]
    picked = report.heat_pairs(cells)["warehouse_large"]
    assert [r["play"] for r in picked] == ["pibt", "pibt-tuned", "poaql-fleet2-plain", "mine"]
    picked = report.pictured([c for c in cells if c["play"] != "poaql-fleet2-plain"])
    assert [r["play"] for r in picked] == ["pibt", "pibt-tuned", "poaql-fleet2", "mine"]
    # Without poaql-fleet2 the newest shipped play is poaql-fleet-tuned, under the same
    # guidance; without the fleet plays, poaql-lifelong (no guided PIBT then).
    picked = report.pictured([c for c in cells if not c["play"].startswith("poaql-fleet2")])
    assert [r["play"] for r in picked] == ["pibt", "pibt-tuned", "poaql-fleet-tuned", "mine"]
    older = [c for c in cells if not c["play"].startswith("poaql-fleet")]
    assert [r["play"] for r in report.pictured(older)] == ["pibt", "poaql-lifelong", "mine"]


def test_the_report_and_the_results_section_from_cells(tmp_path):
    (tmp_path / "open.map").write_text(OPEN)
    root = tmp_path / "root"
    cells = fleet_jobs.plan_cells(
        fleet_jobs.default_plays([], references=("pibt",)),
        root,
        (str(tmp_path / "open.map"),),
        (6,),
        4,
    )
    for cell in cells:
        fleet_jobs.run_cell(cell)
    results = tmp_path / "RESULTS.md"
    results.write_text("# Results\n\ntext\n\n## Notes\n\nnotes\n")
    out = report.write_report(root, tmp_path / "fleet.md", tmp_path / "art")
    assert out == tmp_path / "fleet.md"
    for name in (
        "cells.json",
        "fleet-throughput.png",
        "fleet-over-time.png",
        "fleet-waits-open.png",
    ):
        assert (tmp_path / "art" / name).stat().st_size > 0
    tables = report.report_tables(out)
    assert "| 6 | pibt |" in tables and "| 6 | poaql-lifelong |" in tables
    assert "![where agents wait on open](art/fleet-waits-open.png)" in tables
    assert report.write_results_section(tmp_path / "art", out, results)
    text = results.read_text()
    assert text.index("## Warehouse fleets") < text.index("## Notes")
    assert "`art/cells.json`" in text and "| 6 | pibt |" in text
    # Written again, the section is replaced, not repeated.
    assert report.write_results_section(tmp_path / "art", out, results)
    assert results.read_text() == text
    assert report.write_report(tmp_path / "empty", tmp_path / "x.md", tmp_path / "y") is None

    # On a fresh clone the wait maps beside the records (runs/, not committed) are gone:
    # records restored from cells.json keep their `wait_map`, and the picture is drawn again
    # from the committed archive of the pictured cells' maps.
    waits = tmp_path / "art" / "fleet-waits-open.png"
    archive = tmp_path / "art" / report.WAITS_FILE
    drawn, rows = waits.read_bytes(), report.read_rows(tmp_path / "art")
    with np.load(archive) as npz:
        pictured = report.heat_pairs([{**r, "heat_file": None} for r in rows or []])["open"]
        assert sorted(npz.files) == sorted(map(report.wait_key, pictured))
        for r in pictured:
            npy = root / r["play"] / "open-6.npy"
            assert np.array_equal(npz[report.wait_key(r)], np.load(npy))
    for npy in root.glob("*/*.npy"):
        npy.unlink()
    for row in report.read_rows(tmp_path / "art") or []:  # restored as a fresh clone would
        assert row["wait_map"] == (row["play"] != "greedy")
        (root / row["play"] / f"{row['map']}-{row['agents']}.json").write_text(json.dumps(row))
    waits.write_bytes(b"stale")
    assert report.write_report(root, tmp_path / "fleet.md", tmp_path / "art") == out
    assert waits.read_bytes() == drawn  # drawn again, the same picture
    assert report.report_tables(out) == tables
    assert report.read_rows(tmp_path / "art") == rows
    # Without the archive the earlier picture stays as it was drawn (the bytes say so).
    archive.unlink()
    waits.write_bytes(drawn + b"kept")
    assert report.write_report(root, tmp_path / "fleet.md", tmp_path / "art") == out
    assert waits.read_bytes() == drawn + b"kept"
    assert not archive.exists()
    waits.unlink()  # and without the earlier picture: one line that says what to play again
    with pytest.raises(UserError, match=r"^the wait maps of open \(pibt 6, .*play those cells"):
        report.write_report(root, tmp_path / "fleet.md", tmp_path / "art")


# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--fleet-maps", "nope.map"], "--fleet-maps: nope.map: no such map file"),
        (["--fleet-maps", ","], "--fleet-maps: give at least one map file"),
        (
            [
                "--fleet-maps",
                "configs/maps/lorr/warehouse_large.map,configs/maps/lorr/warehouse_large.map",
            ],
            "--fleet-maps: two maps named 'warehouse_large'",
        ),
        (
            [
                "--checkpoint",
                "a=checkpoints/poaql-crowd",
                "--checkpoint",
                "a=checkpoints/poaql-ctg",
            ],
            "--checkpoint: name 'a' is taken",
        ),
        (["--agents", "1k"], "--agents expects counts, e.g. 1000,10000: '1k'"),
        (["--agents", "0"], "--agents must be >= 1, got 0"),
        (["--horizon", "0"], "--parallel, --horizon and --threads must be >= 1"),
        (
            ["--only", "lacam"],
            "--only: no play 'lacam' (plays: pibt, greedy, pibt-guided, pibt-tuned, "
            "pibt-tuned-shield, poaql-lifelong, poaql-fleet, poaql-fleet-tuned, poaql-fleet2, "
            "poaql-fleet2-plain)",
        ),
        (["--stage", "train"], "poaql experiment fleet has the stages eval and report, not train"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, message) -> None:
    assert main(["experiment", "fleet", "--root", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err
    assert err == f"poaql experiment: error: {message}\n"
    assert not (tmp_path / "commands.txt").exists()


REPO = Path(__file__).resolve().parents[1]


def test_the_committed_report_is_rebuilt_from_its_cells() -> None:
    """docs/fleet.md's tables and picture links are what its committed cells give."""
    rows = report.read_rows(REPO / "docs" / "results" / "fleet")
    assert rows, "docs/results/fleet/cells.json is missing"
    page = REPO / "docs" / "fleet.md"
    assert report.report_tables(page) == report.pictures(rows, "results/fleet")
    for name in [
        report.THROUGHPUT_PNG,
        report.OVER_TIME_PNG,
        *map(report.heat_png, report.heat_pairs(rows)),
    ]:
        assert (REPO / "docs" / "results" / "fleet" / name).is_file()
    # The committed wait maps are the pictured cells', each summing to its record's waits, so
    # a re-render on a fresh clone draws the pictures again.
    with np.load(REPO / "docs" / "results" / "fleet" / report.WAITS_FILE) as npz:
        pictured = [r for cells in report.heat_pairs(rows).values() for r in cells]
        assert sorted(npz.files) == sorted(map(report.wait_key, pictured))
        for r in pictured:
            assert int(npz[report.wait_key(r)].sum()) == r["waits"]


class Recording:
    """Forwards to `policy`, keeping the env's positions before each step."""

    def __init__(self, policy) -> None:
        self.policy = policy
        self.reads_views = getattr(policy, "reads_views", True)
        self.positions: list[np.ndarray] = []

    def act(self, env, obs):
        self.positions.append(env.pos[0].copy())
        return self.policy.act(env, obs)


def test_pibt_under_the_shield_without_its_rules_replays_its_own_moves(tmp_path):
    """The shield over PIBT's ranking makes PIBT's own moves when the lead and the swap are
    off (a ranking whose first choices are a conflict-free joint move), so
    `pibt-tuned-shield` against `pibt-tuned` measures those two rules and nothing else."""
    from poaql_dist.env.lorr import uniform_problem
    from poaql_dist.env.lorr import write_problem as write_lorr
    from poaql_dist.env.sources import read_map

    window = read_map("configs/maps/lorr/warehouse_large.map", "map")[40:64, 100:140]
    rows = ["".join("@" if b else "." for b in line) for line in window]
    grid = f"type octile\nheight {len(rows)}\nwidth {len(rows[0])}\nmap\n" + "\n".join(rows)
    (tmp_path / "w.map").write_text(grid + "\n")
    starts, tasks = uniform_problem(window, 150, 3000, np.random.default_rng(3))
    problem = write_lorr(tmp_path, "w", tmp_path / "w.map", starts, tasks)
    runs = {}
    for name, rules in [
        ("own", ()),
        ("shield", (("conflict_mode", "pibt"), *fleet_jobs.PLAIN_SHIELD)),
    ]:
        chosen = fleet_jobs._chosen(Play(name, "pibt", overrides=fleet_jobs.TUNED_GUIDANCE + rules))
        recording = Recording(chosen.policy)
        runs[name] = (play_problem(dataclasses.replace(chosen, policy=recording), problem, 120),
                      recording.positions)  # fmt: skip
    (own, own_pos), (shield, shield_pos) = runs["own"], runs["shield"]
    assert own.tasks > 100 and own.waits > 0  # a crowd that works and waits
    assert len(own_pos) == len(shield_pos) == 120
    for t, (a, b) in enumerate(zip(own_pos, shield_pos, strict=True)):
        assert (a == b).all(), f"step {t}"
    assert (shield.tasks, shield.waits) == (own.tasks, own.waits)
    assert (shield.heat == own.heat).all()
