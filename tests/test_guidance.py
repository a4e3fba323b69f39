"""Guidance (env.guidance, env/guidance.py, issue 32): move costs of the crisscross pattern,
the guided goal distances on hand-drawn maps, what the env and the PIBT policy read of them,
and nothing changed without guidance."""

from __future__ import annotations

import heapq

import numpy as np
import pytest

from poaql_dist.env.batched import WarehouseEnv, fixed_source
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.distance_cache import DistanceCache
from poaql_dist.env.guidance import move_costs
from poaql_dist.env.rules import DOWN, RIGHT
from poaql_dist.policies.pibt import PIBTPolicy
from tests.drawing import instance

UP_, DOWN_, LEFT_, RIGHT_ = range(4)


def test_crisscross_costs_are_one_way_streets() -> None:
    costs = move_costs(np.zeros((2, 3), dtype=bool), "crisscross", 3)
    # Row 0 runs east, row 1 west; columns 0 and 2 run south, column 1 north.
    assert costs[..., RIGHT_].tolist() == [[1, 1, 1], [3, 3, 3]]
    assert costs[..., LEFT_].tolist() == [[3, 3, 3], [1, 1, 1]]
    assert costs[..., DOWN_].tolist() == [[1, 3, 1], [1, 3, 1]]
    assert costs[..., UP_].tolist() == [[3, 1, 3], [3, 1, 3]]
    assert (move_costs(np.zeros((2, 3), dtype=bool), "none", 3) == 1).all()
    # Period 2: bands of two lines, rows 0-1 east and 2-3 west, columns 0-1 south, 2 north.
    banded = move_costs(np.zeros((4, 3), dtype=bool), "crisscross", 2, period=2)
    assert banded[:, 0, RIGHT_].tolist() == [1, 1, 2, 2]
    assert banded[0, :, DOWN_].tolist() == [1, 1, 2]
    # Rows in bands of 3, columns in bands of 2 (column_period): rows 0-2 east, 3 west;
    # columns 0-1 south, 2-3 north, 4 south.
    mixed = move_costs(np.zeros((4, 5), dtype=bool), "crisscross", 4, period=3, column_period=2)
    assert mixed[:, 0, RIGHT_].tolist() == [1, 1, 1, 4]
    assert mixed[0, :, DOWN_].tolist() == [1, 1, 4, 4, 1]
    assert mixed[0, :, UP_].tolist() == [4, 4, 1, 1, 4]
    # column_period 0 is the rows' period.
    same = move_costs(np.zeros((4, 5), dtype=bool), "crisscross", 4, period=3, column_period=0)
    assert (same == move_costs(np.zeros((4, 5), dtype=bool), "crisscross", 4, period=3)).all()
    assert same[0, :, DOWN_].tolist() == [1, 1, 1, 4, 4]
    with pytest.raises(ValueError, match=r"env\.guidance"):
        move_costs(np.zeros((2, 3), dtype=bool), "spiral", 3)


def _guided_map(obstacles: np.ndarray, goal: tuple[int, int], weight: int) -> np.ndarray:
    cache = DistanceCache(*obstacles.shape, budget_bytes=1 << 20, guidance="crisscross",
                          guidance_weight=weight)  # fmt: skip
    m = cache.attach(obstacles)
    row = int(cache.acquire(m, np.array([goal[0] * obstacles.shape[1] + goal[1]]))[0])
    cells = cache.cell_index(m)
    return np.where(cells >= 0, cache.table[row, np.maximum(cells, 0)], -9).reshape(obstacles.shape)


def test_guided_distances_on_hand_drawn_maps() -> None:
    # A corridor on row 0 (eastbound): west costs 2 a move, east 1.
    corridor = np.zeros((1, 4), dtype=bool)
    assert _guided_map(corridor, (0, 0), 2).tolist() == [[0, 2, 4, 6]]
    assert _guided_map(corridor, (0, 3), 2).tolist() == [[3, 2, 1, 0]]
    # A 2 x 2 block, goal bottom right: row 1 runs west and column 1 north, so both of the
    # goal's neighbours reach it against the flow (2); the far corner goes with it, then
    # against (1 + 2), where BFS counts 2, 1, 1.
    assert _guided_map(np.zeros((2, 2), dtype=bool), (1, 1), 2).tolist() == [[3, 2], [2, 0]]
    # An obstacle and a walled-off cell: -1 there, as for BFS.
    walled = np.array([[0, 0, 1, 0], [0, 0, 1, 1]], dtype=bool)
    got = _guided_map(walled, (0, 0), 3)
    assert got.tolist() == [[0, 3, -9, -1], [3, 4, -9, -9]]


def _dijkstra(obstacles: np.ndarray, costs: np.ndarray, goal: tuple[int, int]) -> np.ndarray:
    """Reference: cheapest cost from every cell to `goal`, d(v) = min c(v -> u) + d(u)."""
    h, w = obstacles.shape
    dist = np.full((h, w), -1)
    dist[goal] = 0
    heap = [(0, goal)]
    moves = [(-1, 0), (1, 0), (0, -1), (0, 1)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > dist[r, c]:
            continue
        for k, (dr, dc) in enumerate(moves):
            vr, vc = r - dr, c - dc  # v reaches u = (r, c) by move k
            if 0 <= vr < h and 0 <= vc < w and not obstacles[vr, vc]:
                nd = d + int(costs[vr, vc, k])
                if dist[vr, vc] < 0 or nd < dist[vr, vc]:
                    dist[vr, vc] = nd
                    heapq.heappush(heap, (nd, (vr, vc)))
    return np.where(obstacles, -9, dist)


@pytest.mark.parametrize("weight", [2, 5, 16])
def test_guided_distances_equal_dijkstra_on_a_random_map(weight: int) -> None:
    rng = np.random.default_rng(weight)
    obstacles = rng.random((13, 17)) < 0.25
    costs = move_costs(obstacles, "crisscross", weight)
    for goal in map(tuple, np.argwhere(~obstacles)[::23]):
        assert (
            _guided_map(obstacles, goal, weight).tolist()
            == _dijkstra(obstacles, costs, goal).tolist()
        )


OPEN = instance(
    """
    . . .
    A . a
    . . .
    """
)


def _env(guidance: str, weight: int = 5) -> WarehouseEnv:
    cfg = EnvConfig(height=3, width=3, num_agents=1, max_steps=20, conflict_mode="pibt",
                    guidance=guidance, guidance_weight=weight)  # fmt: skip
    return WarehouseEnv(cfg, batch=1, source=fixed_source([OPEN]), autoreset=False)


def test_the_observation_and_pibt_follow_the_guidance() -> None:
    """Row 1 runs west, so east along it costs 5 a move; from A the cheapest way is down,
    east on row 2, north twice up column 1, east on row 0 and south down column 2 to the goal:
    six moves with the flow, cost 6, where BFS takes two moves east."""
    guided, plain = _env("crisscross"), _env("none")
    g_obs, p_obs = guided.reset(0), plain.reset(0)
    # goal_dist: up, down, left, right, here; a move's entry is its cost - 1 + d(target).
    assert p_obs.goal_dist[0, 0].tolist() == [3, 3, -1, 1, 2]
    # d: (0, 0) 3, (2, 0) 5, (1, 1) 3, A's cell 6; up and right cost 5, down 1.
    assert g_obs.goal_dist[0, 0].tolist() == [5 - 1 + 3, 1 - 1 + 5, -1, 5 - 1 + 3, 6]
    assert guided.episode_lower_bound(0) == plain.episode_lower_bound(0) == 2  # BFS either way
    assert PIBTPolicy().act(plain, p_obs)[0][0, 0] == RIGHT
    assert PIBTPolicy().act(guided, g_obs)[0][0, 0] == DOWN
    assert (plain.move_costs == 1).all() and guided.move_costs[0, 3, RIGHT_] == 5


def test_guidance_is_checked() -> None:
    with pytest.raises(ValueError, match=r"env\.guidance must be one of"):
        EnvConfig(guidance="spiral")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"env\.guidance_weight must be an integer from 2 to 16"):
        EnvConfig(guidance="crisscross", guidance_weight=1)
    with pytest.raises(ValueError, match=r"env\.guidance_weight must be an integer from 2 to 16"):
        EnvConfig(guidance="crisscross", guidance_weight=17)
    with pytest.raises(ValueError, match=r"env\.guidance_column_period must be >= 1"):
        EnvConfig(guidance="crisscross", guidance_column_period=-1)


def test_the_env_takes_the_columns_period_from_its_config() -> None:
    """env.guidance_column_period reaches the env's move costs and its distance maps. Rows
    run east, west, east; with columns in bands of 2, columns 0-1 run south and column 2
    north. From A (1, 0) to a (1, 2): down column 0, east along row 2 and up column 2, four
    moves with the flow, cost 4 (east along row 1 against it costs 10). With period 1 for the
    columns too (column 1 north, column 2 south) the cheapest is six moves with the flow,
    cost 6: down, east, up column 1 twice, east on row 0 and down column 2."""
    cfg = EnvConfig(height=3, width=3, num_agents=1, max_steps=20, conflict_mode="pibt",
                    guidance="crisscross", guidance_weight=5,
                    guidance_column_period=2)  # fmt: skip
    env = WarehouseEnv(cfg, batch=1, source=fixed_source([OPEN]), autoreset=False)
    obs = env.reset(0)
    want = move_costs(np.zeros((3, 3), dtype=bool), "crisscross", 5, period=1, column_period=2)
    assert env.move_costs[0].tolist() == want.reshape(9, 4).tolist()
    assert want[0, :, DOWN_].tolist() == [1, 1, 5]
    assert obs.goal_dist[0, 0, 4] == 4  # the own cell's entry: d(A)
    assert _env("crisscross").reset(0).goal_dist[0, 0, 4] == 6  # period 1
