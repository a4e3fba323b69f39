"""Why tasks stay incomplete: one row per agent whose task was not done when its episode was
truncated (still moving, or still loading on its goal).

The complete rate says how many tasks a policy leaves undone, not why. For each such agent this
records where it ended, how far it is from its goal by Manhattan distance (what the egoistic
heuristic H_e sees) and by BFS distance around obstacles (what it would have to walk), how many
distinct cells it visited in the last `window` steps of its episode, and how many other agents
stood inside its field of view at the end. `kind` crosses two questions:

- `detour` or `straight`: is the way to the goal longer than the Manhattan distance (BFS >
  Manhattan)? On a detour the agent has to walk where H_e's distance first grows, out of the
  heuristic's local minimum behind obstacles; on a straight way nothing but other agents stands
  in the way;
- `goal in view` or `goal beyond view`: is the goal inside the agent's fov x fov square?

An agent caught loading by the horizon is of kind `loading`: on its goal, a few steps short.
Under one-shot `stay` nobody is ever idle: the rows are the agents not standing on their goal
at the end (ISR's misses).

`poaql eval --diagnose` writes these rows to `unfinished.parquet` beside `episodes.parquet`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np
import pyarrow as pa

from poaql_dist.env.batched import WarehouseEnv
from poaql_dist.env.config import ONE_SHOT, STAY_RULE
from poaql_dist.env.distances import bfs_distances
from poaql_dist.env.rules import IDLE, LOADING

# Distinct cells in the last `window` steps at or below which an agent counts as circling.
CIRCLING_CELLS = 6

UNFINISHED_SCHEMA = pa.schema(
    [
        ("policy", pa.string()),
        ("case", pa.string()),
        ("episode", pa.int32()),
        ("agent", pa.int32()),
        ("row", pa.int32()),
        ("col", pa.int32()),
        ("goal_row", pa.int32()),
        ("goal_col", pa.int32()),
        ("manhattan", pa.int32()),
        ("distance", pa.int32()),
        ("cells_in_window", pa.int32()),
        ("window", pa.int32()),
        ("others_in_view", pa.int32()),
        ("kind", pa.string()),
    ]
)


class PositionTrail:
    """The last `window` positions of every agent of every env, per env's own clock.

    Envs that ended stand still without autoreset; recording only envs that were active before
    the step keeps their trail the episode's own last steps.
    """

    def __init__(self, batch: int, agents: int, window: int) -> None:
        self.window = window
        self.cells = np.zeros((batch, window, agents, 2), dtype=np.int32)

    def record(self, env: WarehouseEnv, was_active: np.ndarray) -> None:
        """Store the positions after a step at slot (t - 1) mod window of each env that moved."""
        b = np.flatnonzero(was_active)
        self.cells[b, (env.t[b] - 1) % self.window] = env.pos[b]

    def distinct(self, env_index: int, agent: int, length: int) -> int:
        """Distinct cells of `agent` over the env's last min(length, window) steps."""
        seen = self.cells[env_index, : min(length, self.window), agent]
        return len({(int(r), int(c)) for r, c in seen})


KINDS = (
    *(f"{way}, goal {where} view" for way in ("detour", "straight") for where in ("in", "beyond")),
    "loading",
)


def kind_of(offset: tuple[int, int], distance: int, radius: int) -> str:
    """The kind (module doc) of an agent at `offset` = goal - position, `distance` BFS steps."""
    manhattan = abs(offset[0]) + abs(offset[1])
    way = "detour" if distance > manhattan else "straight"
    where = "in" if max(abs(offset[0]), abs(offset[1])) <= radius else "beyond"
    return f"{way}, goal {where} view"


def unfinished_rows(
    env: WarehouseEnv,
    trail: PositionTrail,
    *,
    policy: str,
    case: str,
    first_episode: int = 0,
) -> list[dict[str, Any]]:
    """Rows for the agents still moving in the finished envs of `env` (one-shot `stay`: off
    their goal; see module doc)."""
    radius = env.config.radius
    stay = env.config.goal_rule == STAY_RULE and env.config.tasks == ONE_SHOT
    rows: list[dict[str, Any]] = []
    for b in range(env.batch):
        if stay:
            k = int(env.count[b])
            undone = np.flatnonzero((env.pos[b, :k] != env.goals[b, :k]).any(-1))
        else:
            undone = np.flatnonzero(env.status[b] != IDLE)
        for i in undone:
            pos, goal = env.pos[b, i], env.goals[b, i]
            manhattan = int(np.abs(pos - goal).sum())
            distance = int(bfs_distances(env.obstacles[b], (int(goal[0]), int(goal[1])))[
                int(pos[0]), int(pos[1])
            ])  # fmt: skip
            cheb = np.abs(env.pos[b, : env.count[b]] - pos).max(axis=1)  # present agents
            rows.append(
                {
                    "policy": policy,
                    "case": case,
                    "episode": first_episode + b,
                    "agent": int(i),
                    "row": int(pos[0]),
                    "col": int(pos[1]),
                    "goal_row": int(goal[0]),
                    "goal_col": int(goal[1]),
                    "manhattan": manhattan,
                    "distance": distance,
                    "cells_in_window": trail.distinct(b, int(i), int(env.t[b])),
                    "window": trail.window,
                    "others_in_view": int((cheb <= radius).sum() - 1),
                    "kind": "loading"
                    if env.status[b, i] == LOADING
                    else kind_of((int(goal[0] - pos[0]), int(goal[1] - pos[1])), distance, radius),
                }
            )
    return rows


def summarize_unfinished(
    rows: Sequence[dict[str, Any]], episodes: int, agents: int
) -> dict[str, Any]:
    """Counts per kind, circling and crowded agents, as shares of all tasks of the case."""
    tasks = max(episodes * agents, 1)
    kinds = Counter(r["kind"] for r in rows)
    circling = sum(1 for r in rows if r["cells_in_window"] <= CIRCLING_CELLS)
    alone = sum(1 for r in rows if r["others_in_view"] == 0)
    return {
        "tasks": episodes * agents,
        "unfinished": len(rows),
        "unfinished_share": len(rows) / tasks,
        "kinds": {k: kinds.get(k, 0) for k in KINDS},
        f"circling (<= {CIRCLING_CELLS} cells)": circling,
        "alone in view": alone,
    }
