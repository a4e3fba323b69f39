"""The step rules of SPEC section 3 on hand-drawn maps: exact positions, statuses, rewards."""

from __future__ import annotations

import numpy as np
import pytest

from poaql_dist.env.batched import WarehouseEnv, fixed_source
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.rules import DOWN, IDLE, LEFT, LOAD, LOADING, MOVING, RIGHT, STOP, UP
from tests.drawing import instance


def make(picture: str, goals=None, **overrides) -> WarehouseEnv:
    inst = instance(picture, goals)
    cfg = EnvConfig(
        height=inst.height,
        width=inst.width,
        num_agents=inst.num_agents,
        density=0.0,
        **overrides,
    )
    env = WarehouseEnv(cfg, batch=1, source=fixed_source([inst]), autoreset=False)
    env.reset(seed=0)
    return env


def step(env: WarehouseEnv, *actions: int):
    return env.step(np.array([actions]))


def test_single_agent_walks_loads_and_finishes():
    env = make("A . . a")
    rewards = []
    for a in (RIGHT, RIGHT, RIGHT):
        res = step(env, a)
        rewards.append(res.rewards[0, 0])
    assert env.pos[0, 0].tolist() == [0, 3]
    assert rewards == [-1, -1, -1]  # still moving after the step onto the goal
    assert env.status[0, 0] == MOVING
    assert env.valid_actions()[0, 0].tolist() == [False, False, True, False, True, True]
    res = step(env, LOAD)
    assert env.status[0, 0] == LOADING and res.rewards[0, 0] == 0
    assert env.valid_actions()[0, 0].tolist() == [False] * 5 + [True]
    res = step(env, LOAD)
    assert env.status[0, 0] == LOADING and not res.terminated[0]
    res = step(env, LOAD)
    assert env.status[0, 0] == IDLE and res.terminated[0] and not res.truncated[0]
    (ep,) = res.episodes
    assert (ep.length, ep.soc, ep.lower_bound, ep.makespan) == (6, 3, 3, 3)
    assert ep.success and ep.complete_rate == 1.0 and ep.soc_over_lb == 1.0
    assert env.done[0]


def test_loading_steps_is_a_config_value():
    env = make("A a", loading_steps=1)
    step(env, RIGHT)
    res = step(env, LOAD)
    assert env.status[0, 0] == IDLE and res.terminated[0]


def test_idle_agents_can_move_but_not_load():
    env = make("A a . B b", loading_steps=1)
    step(env, RIGHT, RIGHT)
    step(env, LOAD, STOP)
    assert env.status[0].tolist() == [IDLE, MOVING]
    assert env.valid_actions()[0, 0].tolist() == [False, False, True, True, True, False]
    res = step(env, RIGHT, STOP)  # the idle agent steps aside: reward 0, still on the grid
    assert env.pos[0, 0].tolist() == [0, 2] and res.rewards[0].tolist() == [0, -1]


def test_validity_at_walls_and_obstacles():
    env = make("# A\n. a")
    assert env.valid_actions()[0, 0].tolist() == [False, True, False, False, True, False]


def test_truncation_costs_every_unfinished_step():
    # Goal reachable but far: a 1x6 corridor with max_steps=3.
    env = make("A . . . . a", max_steps=3)
    for k in range(3):
        res = step(env, STOP)
        assert res.truncated[0] == (k == 2) and not res.terminated[0]
    (ep,) = res.episodes
    assert (ep.soc, ep.complete_rate, ep.success, ep.makespan) == (3, 0.0, False, 3)


def test_default_horizon_is_ten_times_width():
    assert EnvConfig(width=40, height=40).horizon == 400
    assert EnvConfig(max_steps=7).horizon == 7


def test_penalty_mode_rewards():
    env = make("A . B\na . b", conflict_mode="penalty")
    res = step(env, RIGHT, LEFT)
    assert res.actions[0].tolist() == [STOP, STOP]
    assert res.proposed[0].tolist() == [RIGHT, LEFT]
    assert res.rewards[0].tolist() == [-6.0, -6.0]


def test_bans_mode_has_no_penalty():
    env = make("A . B a b")
    res = step(env, RIGHT, LEFT)
    assert sorted(res.actions[0].tolist()) in ([LEFT, STOP], [RIGHT, STOP])
    assert res.rewards[0].tolist() == [-1.0, -1.0]


def test_invalid_proposal_is_an_error():
    env = make("A a")
    with pytest.raises(ValueError, match="invalid action 0 for agent 0"):
        step(env, UP)


def test_ended_env_stands_still_without_autoreset():
    env = make("A a", loading_steps=1)
    step(env, RIGHT)
    step(env, LOAD)
    res = step(env, STOP)
    assert res.rewards[0, 0] == 0 and not res.terminated[0] and res.episodes == []


def test_autoreset_keeps_final_observation():
    inst = instance("A . a")
    cfg = EnvConfig(height=1, width=3, num_agents=1, density=0.0, loading_steps=1)
    env = WarehouseEnv(cfg, batch=1, source=fixed_source([inst]))
    env.reset(seed=0)
    env.step(np.array([[RIGHT]]))
    env.step(np.array([[RIGHT]]))
    res = env.step(np.array([[LOAD]]))
    assert res.terminated[0]
    assert res.final_obs is not None
    assert res.final_obs.status[0, 0] == IDLE and res.final_obs.position[0, 0].tolist() == [0, 2]
    assert res.obs.status[0, 0] == MOVING and res.obs.position[0, 0].tolist() == [0, 0]
    assert res.obs.action_history[0, 0].tolist() == [-1] * 10
    assert res.final_obs.action_history[0, 0, :3].tolist() == [LOAD, RIGHT, RIGHT]
    assert env.t[0] == 0


def test_step_with_rankings_uses_the_fallback():
    env = make(". A L\n. . .\n. a l", goals={"L": (0, 2)})
    step(env, STOP, LOAD)  # L is on its goal: it starts loading
    assert env.status[0].tolist() == [MOVING, LOADING]
    assert env.pos[0, 0].tolist() == [0, 1]
    ranking = np.array([[[RIGHT, DOWN, STOP, UP, LEFT, LOAD], [LOAD, 0, 1, 2, 3, 4]]])
    res = env.step(np.array([[RIGHT, LOAD]]), ranking)
    assert res.actions[0].tolist() == [DOWN, LOAD]
    assert env.pos[0, 0].tolist() == [1, 1]
