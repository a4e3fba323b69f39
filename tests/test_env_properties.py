"""Property tests over random instances and random proposals, and batched == single envs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from poaql_dist.env.batched import WarehouseEnv
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.rules import ACTION_DELTAS, LOADING, MOVING, NUM_ACTIONS, STOP
from poaql_dist.policies.selection import rank_actions


def random_proposals(valid: np.ndarray, rng: np.random.Generator):
    """Uniform valid proposals with random full rankings."""
    return rank_actions(rng.random(valid.shape), valid)


def check_step_invariants(env: WarehouseEnv, before_pos, before_status, res) -> None:
    b, n = env.status.shape
    act = res.actions.astype(np.int64)
    after = before_pos + ACTION_DELTAS[act]
    assert (env.pos == after).all(), "executed actions move agents by their deltas"
    for e in range(b):
        cells = {tuple(p) for p in after[e]}
        assert len(cells) == n, "no two agents share a cell"
        assert not env.obstacles[e][after[e, :, 0], after[e, :, 1]].any(), "obstacles entered"
        h, w = env.obstacles.shape[1:]
        assert ((after[e] >= 0) & (after[e] < (h, w))).all()
        index = {tuple(p): i for i, p in enumerate(before_pos[e])}
        for i in range(n):
            j = index.get(tuple(after[e, i]))
            if j is not None and j != i:
                assert tuple(after[e, j]) != tuple(before_pos[e, i]), "a swap executed"
    loading = before_status == LOADING
    assert (act[loading] == 5).all(), "loading agents keep loading"


def check_penalty_invariants(env: WarehouseEnv, live: np.ndarray, res) -> None:
    """Penalty mode (docs/semantics.md §3.2): only movers are changed, always to stop, and exactly
    the changed ones are penalised; staying agents (stop, load) are left alone."""
    act = res.actions.astype(np.int64)[live]
    prop = res.proposed.astype(np.int64)[live]
    changed = act != prop
    assert (act[changed] == STOP).all() and (prop[changed] < STOP).all(), "movers only stop"
    step_reward = np.where(env.status[live] == MOVING, -1.0, 0.0)
    expected = step_reward + env.config.penalty * changed
    assert np.array_equal(res.rewards[live], expected.astype(np.float32))


# (conflict_mode, penalty_rule, PIBT rules) settings the env supports; the rule only matters
# under penalty, the PIBT rules (EnvConfig flags) only under pibt.
MODES = [
    ("bans", "all_stop", {}),
    ("penalty", "all_stop", {}),
    ("penalty", "one_mover", {}),
    ("pibt", "all_stop", {}),
    ("pibt", "all_stop", {"pibt_lead": True}),
    ("pibt", "all_stop", {"pibt_swap": True}),
    ("pibt", "all_stop", {"pibt_lead": True, "pibt_swap": True}),
    ("pibt", "all_stop", {"pibt_lead": True, "pibt_swap": True, "pibt_swap_test": "ranking"}),
]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    size=st.integers(3, 12),
    density=st.sampled_from([0.0, 0.1, 0.2, 0.3]),
    agents_frac=st.floats(0.05, 0.6),
    mode_rule=st.sampled_from(MODES),
    seed=st.integers(0, 2**31 - 1),
)
def test_random_proposals_never_break_the_rules(size, density, agents_frac, mode_rule, seed):
    agents = max(1, int(size * size * (1 - density) * agents_frac * 0.5))
    mode, rule, pibt_flags = mode_rule
    cfg = EnvConfig(
        **pibt_flags,
        height=size,
        width=size,
        density=density,
        num_agents=agents,
        conflict_mode=mode,
        penalty_rule=rule,
        loading_steps=2,
        max_steps=25,
    )
    env = WarehouseEnv(cfg, batch=3, autoreset=False)
    try:
        obs = env.reset(seed=seed)
    except ValueError:
        return  # an impossible instance request is an error, tested elsewhere
    rng = np.random.default_rng(seed)
    for _ in range(25):
        if env.done.all():
            break
        before_pos, before_status, live = env.pos.copy(), env.status.copy(), ~env.done
        proposed, ranking = random_proposals(obs.valid, rng)
        res = env.step(proposed, ranking)
        check_step_invariants(env, before_pos, before_status, res)
        if mode == "bans":
            assert res.conflict_passes.max() <= agents * NUM_ACTIONS + agents
        elif mode == "pibt":  # PIBT's joint move is conflict-free: the bans safety net idles
            assert res.conflict_passes.max() == 0
        else:  # each penalty pass stops at least one mover
            assert res.conflict_passes.max() <= agents
            check_penalty_invariants(env, live, res)
        obs = res.obs


def run_batched(cfg: EnvConfig, seeds: list[int], steps: int, policy_seed: int):
    env = WarehouseEnv(cfg, batch=len(seeds))
    obs = env.reset(seed=seeds)
    rng = np.random.default_rng(policy_seed)
    trace = []
    for _ in range(steps):
        values = rng.random(obs.valid.shape)
        res = env.step(*rank_actions(values, obs.valid))
        trace.append(res)
        obs = res.obs
    return trace, values


@pytest.mark.parametrize(("mode", "rule", "pibt_flags"), MODES)
def test_batched_env_equals_a_loop_over_single_envs(mode, rule, pibt_flags):
    cfg = EnvConfig(
        **pibt_flags,
        height=8,
        width=8,
        density=0.2,
        num_agents=6,
        max_steps=20,
        conflict_mode=mode,
        penalty_rule=rule,
    )
    seeds = [11, 12, 13, 14]
    steps = 60  # spans auto-resets
    batched = WarehouseEnv(cfg, batch=4)
    singles = [WarehouseEnv(cfg, batch=1) for _ in seeds]
    obs_b = batched.reset(seed=seeds)
    obs_s = [s.reset(seed=[sd]) for s, sd in zip(singles, seeds, strict=True)]
    rng = np.random.default_rng(0)
    for _ in range(steps):
        values = rng.random(obs_b.valid.shape)
        prop, rank = rank_actions(values, obs_b.valid)
        res_b = batched.step(prop, rank)
        for e, env in enumerate(singles):
            res_s = env.step(prop[e : e + 1], rank[e : e + 1])
            for field_b, field_s in zip(res_b.obs, res_s.obs, strict=True):
                assert np.array_equal(field_b[e : e + 1], field_s)
            assert np.array_equal(res_b.rewards[e], res_s.rewards[0])
            assert res_b.terminated[e] == res_s.terminated[0]
            assert res_b.truncated[e] == res_s.truncated[0]
            assert np.array_equal(res_b.actions[e], res_s.actions[0])
            obs_s[e] = res_s.obs
        obs_b = res_b.obs


def test_same_seed_same_episode_bit_for_bit():
    cfg = EnvConfig(height=10, width=10, density=0.2, num_agents=10, max_steps=30)
    a, _ = run_batched(cfg, [5, 6], 70, policy_seed=3)
    b, _ = run_batched(cfg, [5, 6], 70, policy_seed=3)
    for ra, rb in zip(a, b, strict=True):
        for fa, fb in zip(ra.obs, rb.obs, strict=True):
            assert np.array_equal(fa, fb)
        assert np.array_equal(ra.rewards, rb.rewards)
    c, _ = run_batched(cfg, [7, 8], 5, policy_seed=3)
    assert not np.array_equal(a[0].obs.position, c[0].obs.position)
