"""Agent slots: a per-episode agent count (`agents: [low, high]` in env.instances), the env's
`num_agents` slots above an episode's count left empty (docs/env.md, "Agent slots")."""

from __future__ import annotations

import numpy as np
import pytest

from poaql_dist.config import ConfigError, load_config
from poaql_dist.env.batched import WarehouseEnv, fixed_source
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.rules import CELL_MOVING, IDLE, LOAD, MOVING, RIGHT, STOP
from poaql_dist.env.sources import resolve_env
from poaql_dist.learning.emitter import EmitterSpec, SampleEmitter
from poaql_dist.pettingzoo_env import WarehouseParallelEnv
from poaql_dist.policies.pibt import PIBTPolicy
from poaql_dist.policies.selection import rank_actions
from tests.drawing import instance
from tests.test_env_properties import MODES

# Two agents in a 1 x 5 corridor, played by an env with three slots.
TWO = instance(". A . B .", {"A": (0, 2), "B": (0, 4)})


def test_an_empty_slot_has_no_cell_no_view_no_reward_and_stops():
    cfg = EnvConfig(height=1, width=5, num_agents=3, max_steps=10, loading_steps=1)
    env = WarehouseEnv(cfg, batch=1, source=fixed_source([TWO]), autoreset=False)
    obs = env.reset(0)
    assert env.count.tolist() == [2]
    assert env.pos[0].tolist() == [[0, 1], [0, 3], [-1, -1]]
    assert env.status[0].tolist() == [MOVING, MOVING, IDLE]
    assert obs.valid[0, 2].tolist() == [False, False, False, False, True, False]  # stop only
    assert not obs.view[0, 2].any() and not obs.obstacle_history[0, 2].any()
    assert obs.neighbors[0, 2].tolist() == [-1, -1]
    # The two agents see each other (and only each other): A's view shows B two cells right.
    assert obs.neighbors[0, 0].tolist() == [1, -1] and obs.neighbors[0, 1].tolist() == [0, -1]
    assert obs.view[0, 0, 4, 6] == CELL_MOVING
    right = np.array([[RIGHT, RIGHT, STOP]])
    res = env.step(right)  # both step onto their goals: -1 each, the empty slot 0
    assert env.pos[0].tolist() == [[0, 2], [0, 4], [-1, -1]]
    assert res.rewards[0].tolist() == [-1.0, -1.0, 0.0]
    assert res.actions[0].tolist() == [RIGHT, RIGHT, STOP]
    res = env.step(np.array([[LOAD, LOAD, STOP]]))
    # loading_steps=1: the load that starts loading completes it; then all present are idle.
    assert res.terminated.tolist() == [True]
    (ep,) = res.episodes
    assert (ep.agents, ep.soc, ep.complete_rate, ep.success, ep.makespan) == (2, 2, 1.0, True, 1)


def test_an_unfinished_episode_counts_its_own_agents_only():
    cfg = EnvConfig(height=1, width=5, num_agents=4, max_steps=1, loading_steps=1)
    env = WarehouseEnv(cfg, batch=1, source=fixed_source([TWO]), autoreset=False)
    env.reset(0)
    res = env.step(np.array([[RIGHT, STOP, STOP, STOP]]))
    (ep,) = res.episodes  # truncated: A is on its goal (still moving), B one cell short
    assert res.truncated.tolist() == [True]
    assert (ep.agents, ep.complete_rate, ep.success, ep.soc) == (2, 0.0, False, 2)


def _trajectory(cfg: EnvConfig, insts, steps: int, k: int):
    env = WarehouseEnv(cfg, batch=len(insts), source=fixed_source(insts), autoreset=False)
    obs = env.reset(seed=[5, 6, 7])
    rng = np.random.default_rng(1)
    out = []
    for _ in range(steps):
        values = rng.random((obs.valid.shape[0], k, 6))  # the same draws for any slot count
        full = np.zeros((*obs.valid.shape[:2], 6))
        full[:, :k] = values
        res = env.step(*rank_actions(full, obs.valid))
        out.append((env.pos[:, :k].copy(), res.rewards[:, :k].copy(), res.actions[:, :k].copy()))
        obs = res.obs
    return out


@pytest.mark.parametrize(("mode", "rule", "pibt_flags"), MODES)
def test_empty_slots_do_not_change_the_episode(mode, rule, pibt_flags):
    # The same instances with 3 agents, in envs of 3 and of 6 slots, the same rankings for
    # the 3: positions, rewards and executed actions are equal at every step.
    from poaql_dist.env.instances import random_instance

    insts = [random_instance(7, 7, 0.2, 3, np.random.default_rng(s)) for s in range(3)]
    base = dict(height=7, width=7, conflict_mode=mode, penalty_rule=rule, max_steps=30)
    a = _trajectory(EnvConfig(num_agents=3, **base, **pibt_flags), insts, 30, 3)
    b = _trajectory(EnvConfig(num_agents=6, **base, **pibt_flags), insts, 30, 3)
    for (pa, ra, aa), (pb, rb, ab) in zip(a, b, strict=True):
        assert np.array_equal(pa, pb) and np.array_equal(ra, rb) and np.array_equal(aa, ab)


def _mix(agents) -> EnvConfig:
    return resolve_env(
        EnvConfig(
            num_agents=6,
            instances=({"size": [6, 8], "density": 0.1, "agents": agents},),
        )
    )


def test_a_source_draws_its_agent_count_per_episode():
    env = WarehouseEnv(_mix([2, 6]), batch=40)
    env.reset(seed=0)
    counts = env.count.tolist()
    assert set(counts) == {2, 3, 4, 5, 6}
    for b, k in enumerate(counts):
        assert env.instances[b].num_agents == k
        assert (env.pos[b, k:] == -1).all() and (env.status[b, k:] == IDLE).all()
        assert (env.status[b, :k] == MOVING).all()
    fixed = WarehouseEnv(_mix(4), batch=5)
    fixed.reset(seed=0)
    assert fixed.count.tolist() == [4] * 5


def test_batched_mixed_counts_equal_single_envs():
    cfg = _mix([1, 6])
    seeds = [3, 4, 5, 6]
    batched = WarehouseEnv(cfg, batch=4)
    obs_b = batched.reset(seed=seeds)
    singles = [WarehouseEnv(cfg, batch=1) for _ in seeds]
    obs_s = [s.reset(seed=[sd]) for s, sd in zip(singles, seeds, strict=True)]
    rng = np.random.default_rng(0)
    for _ in range(40):  # spans resets with new counts
        values = rng.random(obs_b.valid.shape)
        res = batched.step(*rank_actions(values, obs_b.valid))
        for b, env in enumerate(singles):
            r = env.step(*rank_actions(values[b : b + 1], obs_s[b].valid))
            assert np.array_equal(r.obs.view[0], res.obs.view[b])
            assert np.array_equal(r.rewards[0], res.rewards[b])
            assert env.count[0] == batched.count[b]
            obs_s[b] = r.obs
        obs_b = res.obs


@pytest.mark.parametrize("agents", ["[0, 3]", "[3, 7]", "[4, 2]", "x", "true", "[1, 2, 3]", "2.5"])
def test_bad_agent_ranges(agents: str):
    with pytest.raises(ConfigError, match=r"agents must be a count or a range"):
        load_config(None, ["env.num_agents=6", f"env.instances=[{{size: 8, agents: {agents}}}]"])


def test_a_range_checks_the_grid_against_its_largest_count():
    with pytest.raises(ConfigError, match="30 agents need"):
        load_config(None, ["env.num_agents=30", "env.instances=[{size: 5, agents: [2, 30]}]"])


def test_vdn_refuses_a_varying_agent_count():
    with pytest.raises(ConfigError, match="joint samples"):
        load_config(
            None,
            ["train.method=vdn", "env.num_agents=6", "env.instances=[{size: 8, agents: [2, 6]}]"],
        )
    load_config(None, ["train.method=vdn", "env.num_agents=6", "env.instances=[{size: 8}]"])


def test_iql_samples_skip_empty_slots_poaql_never_sees_them():
    cfg = EnvConfig(height=1, width=5, num_agents=3, max_steps=10)
    env = WarehouseEnv(cfg, batch=1, source=fixed_source([TWO]), autoreset=False)
    obs = env.reset(0)
    iql = SampleEmitter(EmitterSpec(n_step=1, gamma=1.0, radius=4, all_statuses=True), obs)
    poaql = SampleEmitter(EmitterSpec(n_step=1, gamma=1.0, radius=4), obs)
    stop = np.array([[STOP, STOP, STOP]])
    greedy = np.full((1, 3), STOP)
    for _ in range(2):  # the sample of step 0 is complete once step 1 is executed
        res = env.step(stop)
        ego_iql, _ = iql.add(res, greedy, None)
        ego_poaql, alt = poaql.add(res, greedy, None)
    assert ego_iql is not None and ego_iql.action.shape[0] == 2  # the two agents, no slot
    assert ego_poaql is not None and ego_poaql.action.shape[0] == 2
    assert alt is not None and alt.action.shape[0] == 2  # A about B and B about A


def test_pibt_plays_a_mix_of_counts_to_the_end():
    env = WarehouseEnv(_mix([1, 6]), batch=8, autoreset=False)
    obs = env.reset(seed=0)
    policy = PIBTPolicy(seed=0)
    for _ in range(200):
        if env.done.all():
            break
        proposed, ranking = policy.act(env, obs)
        for b in range(env.batch):
            assert (proposed[b, env.count[b] :] == STOP).all()
        obs = env.step(proposed, ranking).obs
    assert env.done.all()
    for b in range(env.batch):
        assert (env.status[b, : env.count[b]] == IDLE).all()


def test_pettingzoo_lists_the_episode_agents():
    pz = WarehouseParallelEnv(
        EnvConfig(height=1, width=5, num_agents=3), source=fixed_source([TWO])
    )
    observations, _ = pz.reset(seed=0)
    assert pz.agents == ["agent_0", "agent_1"] and sorted(observations) == pz.agents
    assert len(pz.possible_agents) == 3


@pytest.mark.parametrize("method", ["poaql", "iql-team"])
def test_a_run_trains_and_evaluates_on_a_mix_of_counts(tmp_path, method):
    import pyarrow.parquet as pq

    from poaql_dist.runtime.driver import Trainer
    from tests.test_training import TINY

    sized = [t for t in TINY if not t.startswith(("env.height", "env.width"))]
    cfg = load_config(
        None,
        [
            *sized,
            f"train.method={method}",
            "env.num_agents=5",
            "env.instances=[{size: [6, 8], density: 0.1, agents: [1, 5]}]",
            "train.total_env_steps=640",
            "train.eval_every=320",
            "train.eval_episodes=6",
            "train.log_every=320",
            "train.learning_starts=100",
        ],
    )
    Trainer(cfg, tmp_path / "mix").run()
    rows = pq.read_table(tmp_path / "mix" / "metrics.parquet").to_pylist()
    assert rows[-1]["env_steps"] >= 640 and rows[-1]["updates"] > 0
    # The periodic evaluation plays the mix (6 fixed episodes of 1-5 agents): a complete rate
    # that is a mean of per-episode rates over different counts, within [0, 1].
    assert all(0.0 <= r["eval_complete_rate"] <= 1.0 for r in rows if r["eval_soc"] is not None)
