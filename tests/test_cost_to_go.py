"""The cost-to-go heuristic (model.heuristic = cost_to_go) on hand-drawn maps.

Each case states the exact H_e of every action and H_a, once with the paper's Manhattan
distance (which points into the wall) and once with the BFS distance around it. Action order:
up, down, left, right, stop, load. Blocked moves get d(pos) + 1 under cost_to_go (they are
masked; the value only has to stay finite).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from poaql_dist.env.batched import WarehouseEnv, fixed_source
from poaql_dist.env.config import EnvConfig
from poaql_dist.policies.features import AgentRecord, cost_to_go, decode
from tests.drawing import instance


def observe(picture: str):
    inst = instance(picture)
    h, w = inst.obstacles.shape
    env = WarehouseEnv(
        EnvConfig(height=h, width=w, num_agents=inst.num_agents, density=0.0),
        source=fixed_source([inst]),
        autoreset=False,
    )
    return env, env.reset(seed=0)


def inputs(obs, heuristic: str):
    return decode(AgentRecord.of(obs).reshape_flat(2), 9, 0.9, heuristic=heuristic)


BEHIND_WALL = """
. . . . .
. # # # .
. . A . .
. # # # .
. . a . .
"""
# A at (2, 2), goal (4, 2): Manhattan 2 straight down into the wall; the way round is
# (2,1)/(2,3) -> column 0/4 -> row 4 -> back: 6 moves.


def test_agent_behind_a_wall_exact_distances_and_heuristics() -> None:
    _, obs = observe(BEHIND_WALL)
    # up (1,2) wall, down (3,2) wall, left (2,1): 5, right (2,3): 5, own: 6.
    assert obs.goal_dist[0, 0].tolist() == [-1, -1, 5, 5, 6]
    man = inputs(obs, "manhattan")
    ctg = inputs(obs, "cost_to_go")
    # Manhattan: up -> |(4-1)|+0 = 3, down -> 1, left/right -> 2 + 1 = 3, stop -> 2.
    assert man.h_ego[0].tolist() == [-4.0, -2.0, -4.0, -4.0, -3.0, 0.0]
    assert man.h_self[0].tolist() == [-2.0]
    # Cost-to-go: blocked up/down -> 6 + 1 = 7; left/right 5; stop 6.
    assert ctg.h_ego[0].tolist() == [-8.0, -8.0, -6.0, -6.0, -7.0, 0.0]
    assert ctg.h_self[0].tolist() == [-6.0]
    # Manhattan's best move is into the wall (down); cost-to-go's is around it.
    valid = obs.valid[0, 0]
    assert int(np.argmax(man.h_ego[0, :5].numpy())) == 1 and not valid[1]
    best = np.flatnonzero(ctg.h_ego[0].numpy() == ctg.h_ego[0, :5].max()).tolist()
    assert best == [2, 3] and valid[2] and valid[3]
    # Goal input: (unit vector, straight distance / 9, shortest-step direction, BFS / 9):
    # both sideways steps are shortest, so their mean direction is zero.
    assert ctg.goal[0].tolist() == pytest.approx([1.0, 0.0, 2 / 9, 0.0, 0.0, 6 / 9])
    assert man.goal.shape == (1, 3)


U_TRAP = """
. . . . . . .
. # . . . # .
. # . A . # .
. # # # # # .
. . . a . . .
"""
# A inside a U open at the top, goal right below the U's floor.


def test_u_shaped_trap_points_out_of_the_trap() -> None:
    _, obs = observe(U_TRAP)
    # A (2,3), goal (4,3). The way out is over the top row and down a side column:
    # from (1,3): up 1, left 3 to (0,0), down 4, right 3 = 11; from (2,2): up 2, left 2,
    # down 4, right 3 = 11 (and (2,4) the same to the right); from (2,3) itself 12; down
    # (3,3) is the U's floor.
    assert obs.goal_dist[0, 0].tolist() == [11, -1, 11, 11, 12]
    ctg = inputs(obs, "cost_to_go")
    assert ctg.h_ego[0].tolist() == [-12.0, -14.0, -12.0, -12.0, -13.0, 0.0]
    # Up, left and right are all one step closer; their mean direction is up, out of the U.
    assert ctg.goal[0, 3:5].tolist() == [-1.0, 0.0]
    # Manhattan: down (3,3) -> 1; up -> 3; left/right -> 2 + 1; stop -> 2: into the floor.
    man = inputs(obs, "manhattan")
    assert man.h_ego[0].tolist() == [-4.0, -2.0, -4.0, -4.0, -3.0, 0.0]


ONE_DOOR = """
. . . # . . .
. A . # . a .
. . . . . . .
. . . # . . .
"""
# Two rooms joined by one door at (2, 3).


def test_goal_through_one_door() -> None:
    env, obs = observe(ONE_DOOR)
    # A (1,1) -> door (2,3) -> (1,5): down 1, right 2, right 1 more... BFS: (1,1)->(2,1)
    # ->(2,2)->(2,3)->(2,4)->(1,4)->(1,5) = 6; same length via (1,2)->(2,2): 6.
    assert obs.goal_dist[0, 0].tolist() == [7, 5, 7, 5, 6]
    ctg = inputs(obs, "cost_to_go")
    assert ctg.h_ego[0].tolist() == [-8.0, -6.0, -8.0, -6.0, -7.0, 0.0]
    # Down and right are both on a shortest path: their mean direction.
    s = 2**-0.5
    assert ctg.goal[0, 3:5].tolist() == pytest.approx([s, s])
    # Walking down the gradient reaches the goal in exactly d moves.
    moves = 0
    while obs.goal_dist[0, 0, 4] > 0:
        a = int(np.argmax(inputs(obs, "cost_to_go").h_ego[0, :4].numpy()))
        obs = env.step(np.array([[a]])).obs
        moves += 1
    assert moves == 6 and env.pos[0, 0].tolist() == [1, 5]


def test_on_the_goal_the_step_direction_is_zero_and_h_is_the_load_rule() -> None:
    h_ego, h_self, step = cost_to_go(torch.tensor([[1.0, -1.0, 1.0, 1.0, 0.0]]))
    assert h_ego.tolist() == [[-2.0, -2.0, -2.0, -2.0, -1.0, 0.0]]
    assert h_self.tolist() == [[0.0]] and step.tolist() == [[0.0, 0.0]]


def test_on_an_open_map_cost_to_go_equals_manhattan() -> None:
    cfg = EnvConfig(height=8, width=8, density=0.0, num_agents=4)
    env = WarehouseEnv(cfg, batch=3)
    obs = env.reset(seed=5)
    man, ctg = inputs(obs, "manhattan"), inputs(obs, "cost_to_go")
    # Off-map moves differ (masked): compare the moves that stay on the map.
    on_map = obs.goal_dist.reshape(-1, 5) >= 0
    assert torch.equal(
        man.h_ego[:, :5][torch.from_numpy(on_map)], ctg.h_ego[:, :5][torch.from_numpy(on_map)]
    )
    assert torch.equal(man.h_self, ctg.h_self)


def test_checkpoints_from_before_the_key_load_as_manhattan() -> None:
    """A saved config without model.heuristic (every checkpoint before it existed) is the
    paper's Manhattan model, whose goal input keeps its 3 features (so its weights fit)."""
    from poaql_dist.config import config_from_dict
    from poaql_dist.policies.learned import load_model
    from poaql_dist.storage import load_checkpoint

    data = load_checkpoint("checkpoints/poaql-10x10-w2")
    assert "heuristic" not in data["config"]["model"]
    assert config_from_dict(data["config"]).model.heuristic == "manhattan"
    model, cfg = load_model("checkpoints/poaql-10x10-w2")
    assert model.ego.goal.in_features == 3 and cfg.model.heuristic == "manhattan"


def test_a_cost_to_go_model_widens_only_the_goal_input() -> None:
    import dataclasses

    from poaql_dist.config import Config
    from poaql_dist.policies.qmodel import QModel

    base = Config()
    ctg = dataclasses.replace(base, model=dataclasses.replace(base.model, heuristic="cost_to_go"))
    a, b = QModel(base).state_dict(), QModel(ctg).state_dict()
    differ = sorted(k for k in a if a[k].shape != b[k].shape)
    assert differ == ["alt.goal.weight", "ego.goal.weight"]
    assert b["ego.goal.weight"].shape[1] == 6
