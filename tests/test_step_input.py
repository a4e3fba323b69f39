"""The step's guard against a policy's bad input (env/kernels.py: `first_invalid_action`,
`rankings_are_permutations`, read from the masks `valid_masks` wrote) and the step kernel's
state structure, which numba must keep caching."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from poaql_dist.env import kernels
from poaql_dist.env.batched import WarehouseEnv, fixed_source
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.rules import DOWN, LEFT, LOAD, NUM_ACTIONS, RIGHT, STOP, UP
from tests.drawing import instance


def two_envs(autoreset: bool = False) -> WarehouseEnv:
    # Env 0: "A . a" (agent 0 at (0, 0), goal (0, 2)); env 1 the same map, mirrored.
    insts = [instance("A . a"), instance("a . A")]
    cfg = EnvConfig(height=1, width=3, num_agents=1, density=0.0, loading_steps=1)
    env = WarehouseEnv(cfg, batch=2, source=fixed_source(insts), autoreset=autoreset)
    env.reset(seed=0)
    return env


def test_out_of_range_is_reported_before_an_invalid_action():
    env = two_envs()
    for bad in (-1, NUM_ACTIONS):
        with pytest.raises(ValueError, match=r"actions must lie in \[0, 6\)"):
            env.step(np.array([[UP], [bad]]))  # env 0's UP is invalid, env 1's is out of range


def test_the_first_invalid_action_is_named_in_row_major_order():
    env = two_envs()
    with pytest.raises(ValueError) as err:
        env.step(np.array([[LEFT], [RIGHT]]))  # both off the map
    assert str(err.value) == "invalid action 2 for agent 0 of env 0 (valid: [3, 4])"
    with pytest.raises(ValueError) as err:
        env.step(np.array([[RIGHT], [LOAD]]))
    assert str(err.value) == "invalid action 5 for agent 0 of env 1 (valid: [2, 4])"


def test_an_ended_env_takes_any_proposal_in_range():
    env = two_envs()
    env.step(np.array([[RIGHT], [LEFT]]))
    env.step(np.array([[RIGHT], [LEFT]]))
    res = env.step(np.array([[LOAD], [LOAD]]))
    assert res.terminated.tolist() == [True, True] and env.done.tolist() == [True, True]
    res = env.step(np.array([[UP], [DOWN]]))  # invalid, but the envs have ended
    assert res.actions.tolist() == [[STOP], [STOP]]


@pytest.mark.parametrize(
    "row", [[0, 1, 2, 3, 4, 4], [0, 1, 2, 3, 4, 6], [-1, 1, 2, 3, 4, 5], [5, 5, 5, 5, 5, 5]]
)
def test_a_ranking_that_is_not_a_permutation_is_refused(row):
    env = two_envs()
    ranking = np.tile(np.arange(NUM_ACTIONS), (2, 1, 1))
    ranking[1, 0] = row
    with pytest.raises(ValueError, match="each rankings row must be a permutation"):
        env.step(np.array([[RIGHT], [LEFT]]), ranking)


def test_the_guard_reads_the_kernel_masks_as_numpy_would():
    rng = np.random.default_rng(0)
    for _ in range(200):
        b, n = rng.integers(1, 5), rng.integers(1, 6)
        valid = rng.random((b, n, NUM_ACTIONS)) < 0.7
        active = rng.random(b) < 0.7
        proposed = rng.integers(0, NUM_ACTIONS, (b, n))
        ok = np.take_along_axis(valid, proposed[..., None], axis=2)[..., 0]
        bad = np.argwhere(~ok & active[:, None])
        expected = -1 if bad.size == 0 else int(bad[0, 0] * n + bad[0, 1])
        assert kernels.first_invalid_action(valid, active, proposed) == expected
        ranking = np.argsort(rng.random((b, n, NUM_ACTIONS)), axis=2)
        if rng.random() < 0.5:
            ranking[rng.integers(b), rng.integers(n), rng.integers(NUM_ACTIONS)] = rng.integers(
                -1, NUM_ACTIONS + 1
            )
        permutations = bool((np.sort(ranking, axis=-1) == np.arange(NUM_ACTIONS)).all())
        assert kernels.rankings_are_permutations(ranking) == permutations


def test_the_step_kernel_loads_from_numba_cache_in_a_new_process():
    # This process compiles (or loads) the kernel once, which writes the on-disk cache; a
    # fresh interpreter must then load the NamedTuple-typed signature without compiling.
    env = two_envs()
    env.step(np.array([[RIGHT], [LEFT]]))
    code = textwrap.dedent(
        """
        import numpy as np
        from poaql_dist.env import kernels
        from tests.test_step_input import two_envs
        two_envs().step(np.array([[3], [2]]))  # right, left
        stats = kernels.step_kernel.stats
        print(len(stats.cache_hits), len(stats.cache_misses))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert out.stdout.split() == ["1", "0"]


def test_the_step_state_follows_the_arrays_that_grow():
    # The distance cache's table is reallocated as lifelong goals add rows: the structure the
    # kernel takes is rebuilt then, and kept while nothing was replaced.
    cfg = EnvConfig(height=8, width=8, density=0.0, num_agents=4, tasks="lifelong")
    env = WarehouseEnv(cfg, batch=2)
    obs = env.reset(seed=0)
    state = env._step_state()
    assert env._step_state() is state
    tables = {id(env.distance_cache.table)}
    rng = np.random.default_rng(0)
    for _ in range(60):
        valid = obs.valid.astype(bool)
        actions = np.array(
            [[rng.choice(np.flatnonzero(v)) for v in env_valid] for env_valid in valid]
        )
        obs = env.step(actions).obs
        tables.add(id(env.distance_cache.table))
        assert env._step_state().goal_table is env.distance_cache.table
        assert env._step_state().task_list is env._task_list
    assert len(tables) > 1  # the table did grow
