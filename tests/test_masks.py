"""env/masks.py: the env's valid-action rule (kernels.valid_masks) applied to the 3 x 3 cells
around agents, as the replay's chunk validation sees them: exact masks on hand-drawn
neighbourhoods, and the masks of real episodes read back from their views."""

from __future__ import annotations

import numpy as np
import pytest

from poaql_dist.env.batched import WarehouseEnv
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.masks import valid_masks_around
from poaql_dist.env.rules import CELL_OBSTACLE, IDLE, LOADING, MOVING

# Four agents, each at the centre of its own 3 x 3 neighbourhood (# obstacle or off the map).
AROUND = [
    ["...", "...", "..."],  # 0: moving, on its goal
    ["#..", "#..", "###"],  # 1: moving, at the corner of the map, goal one row up
    ["...", "...", "..."],  # 2: loading (on its goal)
    [".#.", "#.#", ".#."],  # 3: idle, walled in
]
STATUS = np.array([MOVING, MOVING, LOADING, IDLE], dtype=np.int8)
GOAL_OFFSET = np.array([[0, 0], [-1, 0], [0, 0], [0, 0]], dtype=np.int16)


def _blocked(rows: list[list[str]]) -> np.ndarray:
    return np.array([[[c == "#" for c in row] for row in agent] for agent in rows])


@pytest.mark.parametrize(
    ("stay", "load_on_goal"), [(False, True), (True, False)], ids=["load", "stay"]
)
def test_masks_of_hand_drawn_neighbourhoods(stay: bool, load_on_goal: bool) -> None:
    masks = valid_masks_around(_blocked(AROUND), STATUS, GOAL_OFFSET, stay)
    #           up     down   left   right  stop   load
    expected = [
        [True, True, True, True, True, load_on_goal],
        [True, False, False, True, True, False],  # not on its goal: no load
        [False, False, False, False, False, True],  # loading: load only
        [False, False, False, False, True, False],  # idle: stop only here, never load
    ]
    assert masks.dtype == np.bool_ and masks.tolist() == expected


@pytest.mark.parametrize("goal_rule", ["load", "stay"])
def test_real_masks_are_the_rule_on_the_views(goal_rule: str) -> None:
    """Every agent's mask, along random episodes, is the rule applied to its view's centre."""
    cfg = EnvConfig(
        height=7, width=9, num_agents=6, density=0.25, max_steps=40, fov=5, goal_rule=goal_rule
    )
    env = WarehouseEnv(cfg, batch=4)
    obs = env.reset(seed=11)
    rng = np.random.default_rng(0)
    r = cfg.fov // 2
    seen_load = 0
    for _ in range(60):
        view = obs.view.reshape(-1, cfg.fov, cfg.fov)
        around = view[:, r - 1 : r + 2, r - 1 : r + 2] == CELL_OBSTACLE
        masks = valid_masks_around(
            around, obs.status.reshape(-1), obs.goal_offset.reshape(-1, 2), goal_rule == "stay"
        )
        assert np.array_equal(masks, obs.valid.reshape(-1, 6))
        seen_load += int(obs.valid[..., 5].sum())
        # Random valid actions (load whenever it is valid, so that agents load and idle).
        pick = rng.random(obs.valid.shape) + 2.0 * obs.valid
        pick[..., 5] += 2.0 * obs.valid[..., 5]
        obs = env.step(pick.argmax(-1)).obs
    assert (seen_load > 0) == (goal_rule == "load")
