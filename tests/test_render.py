"""Rendering writes readable images (the pictures themselves are checked by eye)."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from PIL import Image

from poaql_dist.env.batched import AgentObs, WarehouseEnv, fixed_source
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.rules import IDLE, MOVING
from poaql_dist.policies.reference import GreedyPolicy
from poaql_dist.render import _rollout, draw_frame, render_episode, render_rollout
from tests.drawing import instance

SMALL = EnvConfig(height=6, width=6, density=0.1, num_agents=4)


def test_render_episode_gif_and_png(tmp_path: Path) -> None:
    gif = render_episode(SMALL, "pibt", seed=0, out_path=tmp_path / "episode.gif")
    png = render_episode(SMALL, "pibt", seed=0, out_path=tmp_path / "frame.png")
    with Image.open(gif) as im:
        assert im.format == "GIF"
        assert getattr(im, "n_frames", 1) > 1
        assert min(im.size) > 100
    with Image.open(png) as im:
        assert im.format == "PNG"
        assert min(im.size) > 100


def test_render_rollout_takes_any_act_function(tmp_path: Path) -> None:
    env = WarehouseEnv(SMALL, batch=1)  # auto-reset: the first episode is drawn to its end
    calls: list[int] = []
    policy = GreedyPolicy()

    def act(env_: WarehouseEnv, obs: AgentObs) -> tuple[np.ndarray, np.ndarray]:
        calls.append(1)
        return policy.act(env_, obs)

    out = render_rollout(env, act, tmp_path / "sub" / "greedy.gif", "mine", seed=2, max_frames=5)
    with Image.open(out) as im:
        assert 1 < getattr(im, "n_frames", 1) <= 5
    assert len(calls) >= 1


def test_draw_frame_on_a_caller_axis() -> None:
    fig, ax = plt.subplots()
    obstacles = np.zeros((4, 4), dtype=bool)
    obstacles[1, 1] = True
    pos = np.array([[0, 0], [3, 3]])
    goals = np.array([[2, 2], [0, 3]])
    draw_frame(ax, obstacles, pos, goals, np.array([0, 2]), step=7, title="learned")
    assert ax.get_title() == "learned | step 7 | complete 1/2"
    plt.close(fig)


def test_under_one_shot_stay_agents_on_their_goal_are_drawn_done() -> None:
    # B is on b after step 1, A on a after step 3, which ends the episode (all on goal).
    inst = instance("b B . A . . a")
    config = EnvConfig(height=1, width=7, density=0.0, num_agents=2, goal_rule="stay")
    env = WarehouseEnv(config, batch=1, source=fixed_source([inst]), autoreset=False)
    frames = _rollout(env, GreedyPolicy().act, seed=0)
    assert [f.status.tolist() for f in frames] == [
        [MOVING, MOVING], [MOVING, IDLE], [MOVING, IDLE], [IDLE, IDLE]
    ]  # fmt: skip
    assert {f.done_label for f in frames} == {"on goal"}
    fig, ax = plt.subplots()
    last = frames[-1]
    draw_frame(ax, inst.obstacles, last.pos, last.goals, last.status, last.step, "pibt",
               done_label=last.done_label)  # fmt: skip
    assert ax.get_title() == "pibt | step 3 | on goal 2/2"
    plt.close(fig)
