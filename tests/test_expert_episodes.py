"""Expert episodes (`train.expert_envs`, issue 19): the first k envs of a rollout are played by
PIBT on the very env the policy plays, and their transitions reach the replay like the
others."""

from __future__ import annotations

import numpy as np
import pytest

from poaql_dist.config import ConfigError
from poaql_dist.env.batched import WarehouseEnv
from poaql_dist.learning.rollout import Rollout
from poaql_dist.policies.pibt import PIBTPolicy
from tests.conftest import tiny_config


def _pibt_trail(cfg, seed: int, steps: int) -> list[np.ndarray]:
    """Positions of every env after each step when PIBT plays all of them."""
    env = WarehouseEnv(cfg.env, batch=cfg.train.num_envs)
    obs = env.reset(seed=seed)
    planner = PIBTPolicy(seed=seed)
    trail = []
    for _ in range(steps):
        obs = env.step(*planner.act(env, obs)).obs
        trail.append(env.pos.copy())
    return trail


def _rollout_trail(cfg, steps: int) -> tuple[list[np.ndarray], int]:
    rollout = Rollout(cfg)
    trail, samples = [], 0
    for _ in range(steps):
        chunk = rollout.collect(1, epsilon=1.0)  # the policy explores at random
        trail.append(rollout.env.pos.copy())
        samples += 0 if chunk.ego is None else len(chunk.ego.ret)
    return trail, samples


@pytest.mark.parametrize("mode", ["bans", "pibt"])
def test_expert_envs_follow_pibt_and_their_samples_are_stored(mode: str) -> None:
    # Every env an expert: the rollout's envs move exactly as PIBT moves them, episodes
    # (and auto-resets) included. (With fewer experts PIBT's seeded tie-breaks are drawn for
    # all envs at each new episode, so the expert envs' trails depend on when the others end.)
    base = ("env.max_steps=12", f"env.conflict_mode={mode}")
    cfg = tiny_config("train.expert_envs=2", *base)
    seed = cfg.train.seed * 1_000_003  # the rollout's seed (worker 0)
    want = _pibt_trail(cfg, seed, 30)
    got, samples = _rollout_trail(cfg, 30)
    assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
    assert samples > 0
    # No experts: the same seed, the policy's (random) moves, another trail.
    off, _ = _rollout_trail(tiny_config("train.expert_envs=0", *base), 30)
    assert not all(np.array_equal(g, w) for g, w in zip(off, want, strict=True))


def test_expert_envs_must_fit_the_rollout() -> None:
    with pytest.raises(ConfigError, match=r"train.expert_envs must be in \[0, train.num_envs=2\]"):
        tiny_config("train.expert_envs=3")
