"""Acting evaluates the altruistic head over neighbour pairs with its first layers split
(`AltruisticNet.gathered_pair_values`, issue 32): the values of `pair_values` over the
gathered rows up to float rounding, and the same moves on a fleet trajectory."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from poaql_dist.env.batched import WarehouseEnv
from poaql_dist.env.config import LIFELONG
from poaql_dist.env.sources import resolve_env
from poaql_dist.policies.learned import load_policy_and_env
from poaql_dist.policies.networks import AltruisticNet

WINDOW = "configs/maps/lorr/warehouse_large-win-0-0-48x64.map"


def _reference(
    self: AltruisticNet,
    features: torch.Tensor,
    j_of_pair: torch.Tensor,
    offset_of_pair: torch.Tensor,
    h_self: torch.Tensor,
    radius: int,
) -> torch.Tensor:
    """The head over the gathered rows, as acting computed it before the split."""
    side = 2 * radius + 1
    rel = torch.stack([offset_of_pair // side, offset_of_pair % side], -1) - radius
    return self.pair_values(features[j_of_pair], rel.float() / radius, h_self[j_of_pair])


@torch.no_grad()
def test_split_head_equals_the_pair_head_at_every_offset() -> None:
    policy, _ = load_policy_and_env("checkpoints/poaql-lifelong")
    alt = policy.model.alt
    assert alt is not None
    radius = policy.model.radius
    torch.manual_seed(0)
    features = torch.relu(torch.randn(7, alt.head.value[0].in_features - 64) * 3)
    h_self = -torch.randint(0, 300, (7, 1)).float()
    side = 2 * radius + 1
    offsets = torch.arange(side * side).repeat(7)  # every offset of the view, each agent
    j = torch.arange(7).repeat_interleave(side * side)
    got = alt.gathered_pair_values(features, j, offsets, h_self, radius)
    want = _reference(alt, features, j, offsets, h_self, radius)
    assert got.shape == (7 * side * side, 6)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-4)
    assert not torch.equal(got[0], got[1])  # the offset matters


def _fleet_window_trajectory(steps: int) -> tuple[list[np.ndarray], list[np.ndarray], int]:
    """Positions and values of each step, and the tasks done."""
    policy, trained = load_policy_and_env("checkpoints/poaql-lifelong")
    cfg = resolve_env(
        dataclasses.replace(
            trained,
            map_file=WINDOW,
            instances=None,
            height=10,
            width=10,
            num_agents=500,
            tasks=LIFELONG,
            goal_rule="stay",
            max_steps=steps,
        )
    )
    env = WarehouseEnv(cfg, batch=1, autoreset=False)
    obs = env.reset(seed=7)
    positions, values = [], []
    for _ in range(steps):
        values.append(policy.values(obs))
        obs = env.step(*policy.act(env, obs)).obs
        positions.append(obs.position.copy())
    return positions, values, int(env.tasks_done.sum())


def test_a_fleet_window_makes_the_same_moves_as_the_unsplit_head(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """500 agents on a 48 x 64 window of warehouse_large (about the density of 10,000 robots
    on the whole map), lifelong under `stay`: every step's positions equal, values to 1e-5."""
    split = _fleet_window_trajectory(20)
    monkeypatch.setattr(AltruisticNet, "gathered_pair_values", _reference)
    whole = _fleet_window_trajectory(20)
    for step, (a, b) in enumerate(zip(split[0], whole[0], strict=True)):
        assert np.array_equal(a, b), step
    for a, b in zip(split[1], whole[1], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-3)
    assert split[2] == whole[2] > 0
    moved = (split[0][0] != split[0][-1]).any(-1).mean()
    assert moved > 0.5  # the agents did move: the trajectory tests something
