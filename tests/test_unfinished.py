"""Why tasks stay incomplete (evaluation/unfinished.py): hand-drawn traps with exact rows, the
position trail's window, and `poaql eval --diagnose`."""

from __future__ import annotations

import argparse
from types import SimpleNamespace

import numpy as np
import pyarrow.parquet as pq
import pytest

from poaql_dist.cli.eval import add_eval_parser
from poaql_dist.env.config import EnvConfig
from poaql_dist.evaluation.runner import _run_chunk
from poaql_dist.evaluation.unfinished import (
    PositionTrail,
    kind_of,
    summarize_unfinished,
    unfinished_rows,
)
from poaql_dist.policies.reference import make_policy
from tests.drawing import instance

# A's goal a is two cells away behind a wall: every move raises the Manhattan distance, so the
# heuristic alone (greedy) stops in front of the wall until truncation at 10 x 5 = 50 steps.
# B walks two cells left to b and then stands idle in A's view.
POCKET = """
. . . . .
. . # . .
. A # a .
. . # . .
. . b . B
"""


def _play(picture: str, policy: str = "greedy", window: int = 100):
    inst = instance(picture)
    h, w = inst.obstacles.shape
    config = EnvConfig(height=h, width=w, density=0.0, num_agents=len(inst.starts))
    stats, _, env, trail = _run_chunk(make_policy(policy), config, [inst], [7], window)
    assert trail is not None
    return stats, env, trail


def test_greedy_in_a_pocket_is_a_detour_near_goal() -> None:
    stats, env, trail = _play(POCKET)
    assert stats[0].length == 50 and not stats[0].terminated
    rows = unfinished_rows(env, trail, policy="greedy", case="pocket", first_episode=3)
    assert rows == [
        {
            "policy": "greedy",
            "case": "pocket",
            "episode": 3,
            "agent": 0,
            "row": 2,
            "col": 1,
            "goal_row": 2,
            "goal_col": 3,
            "manhattan": 2,
            "distance": 6,  # up, up, right, right, down, down
            "cells_in_window": 1,
            "window": 100,
            "others_in_view": 1,  # B, idle on (4, 2)
            "kind": "detour, goal in view",
        }
    ]
    summary = summarize_unfinished(rows, episodes=1, agents=2)
    assert summary["unfinished"] == 1 and summary["unfinished_share"] == 0.5
    assert summary["kinds"] == {
        "detour, goal in view": 1,
        "detour, goal beyond view": 0,
        "straight, goal in view": 0,
        "straight, goal beyond view": 0,
        "loading": 0,
    }
    assert summary["alone in view"] == 0 and summary["circling (<= 6 cells)"] == 1


# A and B must swap ends of a one-wide dead end, which no sequence of legal steps allows.
CORRIDOR = """
# # # # # #
# A . . B #
# # # # # #
"""


def test_agents_that_cannot_pass_in_a_corridor_are_near_goal() -> None:
    inst = instance(CORRIDOR, goals={"A": (1, 4), "B": (1, 1)})
    config = EnvConfig(height=3, width=6, density=0.0, num_agents=2)
    stats, _, env, trail = _run_chunk(make_policy("greedy"), config, [inst], [7], 100)
    assert trail is not None and stats[0].length == 60 and not stats[0].terminated
    rows = unfinished_rows(env, trail, policy="greedy", case="corridor")
    assert [r["agent"] for r in rows] == [0, 1]
    for r in rows:
        assert r["kind"] == "straight, goal in view"  # only the other agent is in the way
        assert r["distance"] == r["manhattan"] <= 3
        assert r["others_in_view"] == 1 and 1 <= r["cells_in_window"] <= 4


@pytest.mark.parametrize(
    ("offset", "distance", "kind"),
    [((0, 2), 2, "straight, goal in view"), ((0, 2), 6, "detour, goal in view"),
     ((-4, 4), 10, "detour, goal in view"), ((4, -4), 8, "straight, goal in view"),
     ((5, 0), 5, "straight, goal beyond view"), ((0, -5), 9, "detour, goal beyond view"),
     ((1, 5), 6, "straight, goal beyond view")],
)  # fmt: skip
def test_kinds(offset: tuple[int, int], distance: int, kind: str) -> None:
    # radius 4: the 9 x 9 view reaches 4 cells in each direction, diagonals included
    assert kind_of(offset, distance, radius=4) == kind


def test_the_trail_keeps_each_envs_own_last_window_steps() -> None:
    trail = PositionTrail(batch=2, agents=1, window=3)
    env = SimpleNamespace(t=np.zeros(2, dtype=np.int64), pos=np.zeros((2, 1, 2), dtype=np.int64))
    # env 0 walks (0,1) (0,2) (0,3) (0,4) (0,4) in five steps; env 1 stands on (5,0) for two
    # steps and ends: what it shows later, while env 0 goes on, must stay out of its trail.
    walk = [(0, 1), (0, 2), (0, 3), (0, 4), (0, 4)]
    for step, cell in enumerate(walk):
        active = np.array([True, step < 2])
        env.t[active] += 1
        env.pos[0, 0] = cell
        env.pos[1, 0] = (5, 0) if active[1] else (9, 9)
        trail.record(env, active)  # type: ignore[arg-type]
    # Step t lands in slot (t - 1) mod 3: steps 4, 5, 3 of env 0; steps 1, 2 of env 1.
    assert trail.cells[0, :, 0].tolist() == [[0, 4], [0, 4], [0, 3]]
    assert trail.cells[1, :, 0].tolist() == [[5, 0], [5, 0], [0, 0]]
    assert trail.distinct(0, 0, length=5) == 2
    assert trail.distinct(1, 0, length=2) == 1


def test_an_agent_still_loading_at_the_horizon_is_listed_as_loading() -> None:
    # A reaches a after 3 moves and loads on steps 4 and 5 of 5: its task is not done.
    inst = instance(". A . . a")
    config = EnvConfig(height=1, width=5, density=0.0, num_agents=1, max_steps=5)
    stats, _, env, trail = _run_chunk(make_policy("greedy"), config, [inst], [0], 100)
    assert trail is not None and stats[0].complete_rate == 0.0 and not stats[0].terminated
    rows = unfinished_rows(env, trail, policy="greedy", case="row")
    assert [(r["kind"], r["manhattan"], r["distance"], r["cells_in_window"]) for r in rows] == [
        ("loading", 0, 0, 3)  # (0,2) (0,3) (0,4) (0,4) (0,4)
    ]


def test_eval_diagnose_writes_unfinished_rows(tmp_path) -> None:
    p = argparse.ArgumentParser()
    add_eval_parser(p.add_subparsers(dest="command", required=True))
    out = tmp_path / "eval"
    args = p.parse_args(
        ["eval", "--policy", "greedy", "--cases", "train", "--episodes", "6", "--out", str(out),
         "--diagnose"]
    )  # fmt: skip
    assert args.func(args) == 0
    episodes = pq.read_table(out / "episodes.parquet").to_pylist()
    left = pq.read_table(out / "unfinished.parquet").to_pylist()
    undone = sum(round((1 - e["complete_rate"]) * e["agents"]) for e in episodes)
    assert undone > 0 and len(left) == undone  # greedy leaves tasks undone on this case
    by_episode = {e["episode"]: e for e in episodes}
    for r in left:
        assert not by_episode[r["episode"]]["terminated"]
        assert r["distance"] >= r["manhattan"] >= 1
        offset = (r["goal_row"] - r["row"], r["goal_col"] - r["col"])
        assert r["manhattan"] == abs(offset[0]) + abs(offset[1])
        assert r["kind"] == kind_of(offset, r["distance"], 4)


def test_under_one_shot_stay_the_rows_are_the_agents_off_their_goal() -> None:
    # Nobody is ever idle under `stay`: B is on b after one step and stays, A is one cell
    # short of a at the horizon (2 steps). Only A is listed.
    inst = instance("b B . A . . a")
    config = EnvConfig(height=1, width=7, density=0.0, num_agents=2, max_steps=2, goal_rule="stay")
    stats, _, env, trail = _run_chunk(make_policy("greedy"), config, [inst], [0], 100)
    assert trail is not None and stats[0].isr == 0.5 and not stats[0].terminated
    rows = unfinished_rows(env, trail, policy="greedy", case="row")
    assert [(r["agent"], r["col"], r["kind"], r["manhattan"], r["distance"]) for r in rows] == [
        (0, 5, "straight, goal in view", 1, 1)
    ]
