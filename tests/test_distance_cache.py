"""Distance maps shared by goal cell (env/distance_cache.py, docs/env.md "Distance maps"): the
rows hold the BFS maps the env kept per agent before, shared by agents and envs on one map,
cached within a byte budget, evicted past it (never while an agent uses them), and the env's
trajectories do not depend on the budget."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from poaql_dist.env.batched import WarehouseEnv
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.distance_cache import DistanceCache
from poaql_dist.env.distances import distance_maps
from poaql_dist.env.sources import resolve_env
from poaql_dist.policies.pibt import PIBTPolicy
from poaql_dist.policies.reference import GreedyPolicy
from poaql_dist.policies.selection import _TIE_ORDER, rank_actions
from tests.drawing import instance

# Two components: the room, and the cell (0, 3) walled off.
ROOM = instance(
    """
    A . # .
    . a # #
    . . B b
    """
)
WAREHOUSE = "configs/maps/warehouse-4-3-2x6-2-1.map"


def _cells(*positions: tuple[int, int], width: int = 4) -> np.ndarray:
    return np.array([r * width + c for r, c in positions], dtype=np.int64)


def _map_of(cache: DistanceCache, map_id: int, row: int) -> np.ndarray:
    """Row `row` spread back over the grid: int [H, W], -1 on obstacles."""
    cells = cache.cell_index(map_id)
    out = np.where(cells >= 0, cache.table[row, np.maximum(cells, 0)], -1)
    return out.reshape(cache.height, cache.width)


def test_rows_hold_the_bfs_maps_over_the_free_cells() -> None:
    cache = DistanceCache(3, 4, budget_bytes=1 << 20)
    m = cache.attach(ROOM.obstacles)
    assert (cache.cell_index(m) < 0).tolist() == ROOM.obstacles.reshape(-1).tolist()
    free = np.argwhere(~ROOM.obstacles)
    rows = cache.acquire(m, _cells(*map(tuple, free)))
    expected = distance_maps(ROOM.obstacles, free)
    for row, want in zip(rows, expected, strict=True):
        assert _map_of(cache, m, int(row)).tolist() == want.tolist()
    # The walled-off cell reads -1 from the room's goals, and the room reads -1 from its own.
    assert _map_of(cache, m, int(rows[0]))[0, 3] == -1
    walled = [tuple(f) for f in free].index((0, 3))
    assert (_map_of(cache, m, int(rows[walled])) >= 0).sum() == 1
    assert cache.table.shape[1] == free.shape[0]  # one column per free cell, none per obstacle


def test_a_large_batch_of_maps_computed_on_several_threads_is_the_same(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from poaql_dist.env import distance_cache

    obstacles = np.random.default_rng(0).random((24, 24)) < 0.2
    free = np.argwhere(~obstacles)
    assert free.shape[0] >= 3 * 64
    monkeypatch.setattr(distance_cache.os, "cpu_count", lambda: 3)  # 3 threads of >= 64 maps
    cache = DistanceCache(24, 24, budget_bytes=1 << 20)
    m = cache.attach(obstacles)
    rows = cache.acquire(m, free[:, 0] * 24 + free[:, 1])
    expected = np.minimum(distance_maps(obstacles, free), 32767)
    for row, want in zip(rows, expected, strict=True):
        assert _map_of(cache, m, int(row)).tolist() == want.tolist()


def test_a_table_in_small_pages_holds_the_same_maps_and_grows_with_its_rows(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Large tables live in an anonymous mapping (`_empty_table`, 4 KiB pages): the same maps,
    and a table that grows keeps its earlier rows."""
    from poaql_dist.env import distance_cache

    monkeypatch.setattr(distance_cache, "_SMALL_PAGES_FROM", 0)  # every table mapped
    cache = DistanceCache(3, 4, budget_bytes=1 << 20)
    m = cache.attach(ROOM.obstacles)
    free = np.argwhere(~ROOM.obstacles)
    first = cache.acquire(m, _cells(*map(tuple, free[:2])))
    held = cache.table
    rows = cache.acquire(m, _cells(*map(tuple, free)))  # more rows than the table had
    assert cache.table is not held and cache.table.flags.writeable
    assert isinstance(cache.table.base, np.ndarray) and cache.table.base.base is not None
    assert rows[:2].tolist() == first.tolist()
    for row, want in zip(rows, distance_maps(ROOM.obstacles, free), strict=True):
        assert _map_of(cache, m, int(row)).tolist() == want.tolist()


def test_agents_and_envs_on_one_map_share_rows() -> None:
    cache = DistanceCache(3, 4, budget_bytes=1 << 20)
    m = cache.attach(ROOM.obstacles)
    assert cache.attach(ROOM.obstacles.copy()) == m  # equal maps are one map
    rows = cache.acquire(m, _cells((1, 1), (1, 1), (2, 3)))
    assert rows[0] == rows[1] != rows[2]
    again = cache.acquire(m, _cells((2, 3)))  # another env's agent with the same goal
    assert again[0] == rows[2] and cache.num_maps == 2 and cache.misses == 2
    other = cache.attach(np.zeros((3, 4), dtype=bool))
    assert other != m
    assert cache.acquire(other, _cells((1, 1)))[0] not in rows.tolist()  # keyed by map too
    with pytest.raises(Exception, match="obstacle"):
        cache.acquire(m, _cells((0, 2)))


def test_released_rows_stay_within_the_budget_and_the_oldest_goes_past_it() -> None:
    row_bytes = 2 * int((~ROOM.obstacles).sum())
    cache = DistanceCache(3, 4, budget_bytes=2 * row_bytes)
    m = cache.attach(ROOM.obstacles)
    c1, c2, c3 = _cells((0, 0)), _cells((1, 1)), _cells((2, 3))
    cache.release(cache.acquire(m, c1))
    cache.release(cache.acquire(m, c2))
    assert cache.num_maps == 2 and cache.misses == 2
    cache.release(cache.acquire(m, c1))  # a hit: cached, not computed again
    assert cache.misses == 2
    held = cache.acquire(m, c3)  # a third row would pass the budget: c2, released first, goes
    assert cache.num_maps == 2 and cache.misses == 3
    cache.acquire(m, c1)
    assert cache.misses == 3  # c1 stayed
    cache.acquire(m, c2)  # computed again, and kept although past the budget: all are in use
    assert cache.misses == 4 and cache.num_maps == 3
    assert (
        _map_of(cache, m, int(held[0])).tolist()
        == distance_maps(ROOM.obstacles, np.array([[2, 3]]))[0].tolist()
    )


def test_memory_grows_with_distinct_goals_not_agents() -> None:
    cache = DistanceCache(3, 4, budget_bytes=0)
    m = cache.attach(ROOM.obstacles)
    rows = cache.acquire(m, np.resize(_cells((0, 0), (1, 1), (2, 3)), 3000))
    assert cache.num_maps == 3 and np.unique(rows).size == 3
    assert cache.nbytes <= 2 * 3 * cache.table.shape[1] * 2  # 3 rows (at most twice, grown)


def test_the_last_env_to_leave_a_map_drops_its_rows() -> None:
    cache = DistanceCache(3, 4, budget_bytes=1 << 20)
    m = cache.attach(ROOM.obstacles)
    cache.attach(ROOM.obstacles)
    cache.release(cache.acquire(m, _cells((0, 0), (1, 1))))
    cache.detach(m)
    assert cache.num_maps == 2  # one env is still on it
    cache.detach(m)
    assert cache.num_maps == 0
    m2 = cache.attach(ROOM.obstacles)
    cache.acquire(m2, _cells((0, 0)))
    assert cache.misses == 3


def _lifelong(budget_mb: int, **kw: object) -> EnvConfig:
    cfg = EnvConfig(
        map_file=WAREHOUSE,
        num_agents=40,
        tasks="lifelong",
        loading_steps=1,
        max_steps=60,
        distance_cache_mb=budget_mb,
    )
    return resolve_env(dataclasses.replace(cfg, **kw))


@pytest.mark.parametrize("budget_mb", [0, 256])
def test_the_env_reads_the_maps_of_every_agents_current_goal(budget_mb: int) -> None:
    """What the per-agent maps [B, N, H*W] held (the BFS of each agent's current goal, int16),
    the kernels read through the cache, and the observations' goal distances are theirs."""
    cfg = _lifelong(budget_mb, conflict_mode="pibt", pibt_lead=True, pibt_swap=True)
    env = WarehouseEnv(cfg, batch=2, autoreset=False)
    policy = PIBTPolicy(seed=1)
    obs = env.reset(seed=3)
    h, w = cfg.height, cfg.width
    deltas = np.array([[-1, 0], [1, 0], [0, -1], [0, 1], [0, 0]])
    changed = 0
    for _ in range(cfg.max_steps):
        table, cells, rows = env.goal_maps
        for b in range(env.batch):
            k = int(env.count[b])
            old = np.minimum(distance_maps(env.obstacles[b], env.goals[b, :k]), 32767)
            old = old.reshape(k, h * w)
            got = np.where(cells[b] >= 0, table[rows[b, :k]][:, np.maximum(cells[b], 0)], -1)
            assert (got == old).all()
            r, c = (env.pos[b, :k, None, :] + deltas).transpose(2, 0, 1)
            inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            flat = np.where(inside, r * w + c, 0)
            want = np.where(inside, np.take_along_axis(old, flat, axis=1), -1)
            assert (obs.goal_dist[b, :k] == want).all()
        res = env.step(*policy.act(env, obs))
        changed += int(res.task_done.sum())
        obs = res.obs
    assert changed > 20  # goals changed: new maps were computed, or found cached


def _trajectory(cfg: EnvConfig, policy: object) -> tuple[list[bytes], int]:
    env = WarehouseEnv(cfg, batch=2, autoreset=True)
    obs = env.reset(seed=5)
    steps = []
    for _ in range(90):
        res = env.step(*policy.act(env, obs))  # type: ignore[attr-defined]
        obs = res.obs
        steps.append(b"".join(a.tobytes() for a in (res.actions, res.rewards, env.pos, *obs)))
    return steps, env.distance_cache.misses


@pytest.mark.parametrize(
    ("policy", "mode"), [(PIBTPolicy, "bans"), (PIBTPolicy, "pibt"), (GreedyPolicy, "pibt")]
)
def test_trajectories_do_not_depend_on_the_budget(policy: type, mode: str) -> None:
    kw = {"conflict_mode": mode, "pibt_lead": mode == "pibt", "pibt_swap": mode == "pibt"}
    small, small_misses = _trajectory(_lifelong(0, max_steps=40, **kw), policy())
    large, large_misses = _trajectory(_lifelong(256, max_steps=40, **kw), policy())
    assert small == large
    assert small_misses > large_misses  # the small budget evicted maps it then recomputed


def test_an_env_without_views_makes_the_same_moves_for_a_policy_that_reads_none() -> None:
    cfg = _lifelong(256, conflict_mode="pibt", pibt_swap=True)
    assert not PIBTPolicy.reads_views and not GreedyPolicy.reads_views
    runs = []
    for views in (True, False):
        env = WarehouseEnv(cfg, 2, None, False, views)
        policy, obs, trail = PIBTPolicy(seed=2), env.reset(seed=7), []
        for _ in range(30):
            res = env.step(*policy.act(env, obs))
            obs = res.obs
            trail.append((res.actions.tobytes(), res.rewards.tobytes(), env.pos.tobytes()))
        runs.append(trail)
        if not views:
            assert not obs.view.any() and (obs.neighbors == -1).all()
    assert runs[0] == runs[1]


def test_rank_actions_orders_as_lexsort_by_value_then_tie_order() -> None:
    rng = np.random.default_rng(0)
    for kind in range(3):
        values = (
            rng.integers(-2, 2, (5, 40, 6)).astype(np.float32) if kind else rng.random((200, 6))
        )
        if kind == 2:
            values[..., 1] = np.nan
        valid = rng.random(values.shape) < 0.6
        proposed, ranking = rank_actions(values, valid)
        masked = np.where(valid, values.astype(np.float64), -np.inf)
        want = np.lexsort((np.broadcast_to(_TIE_ORDER, masked.shape), -masked), axis=-1)
        assert (ranking == want).all() and (proposed == want[..., 0]).all()
