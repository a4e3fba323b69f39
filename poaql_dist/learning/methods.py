"""What a method (poaql_dist/methods.py) asks of the sample stream: its `EmitterSpec`."""

from __future__ import annotations

from poaql_dist.config import Config
from poaql_dist.env.config import LIFELONG, PENALTY_MODE
from poaql_dist.learning.emitter import EmitterSpec


def emitter_spec(cfg: Config) -> EmitterSpec:
    m, t = cfg.train.descriptor, cfg.train
    return EmitterSpec(
        n_step=t.n_step,
        gamma=t.gamma,
        radius=cfg.env.radius,
        team_reward=m.team_reward,
        all_statuses=m.all_statuses,
        altruistic=m.altruistic,
        joint=m.joint,
        bootstrap_greedy=t.bootstrap == "greedy",
        learn_proposed=cfg.env.conflict_mode == PENALTY_MODE,
        lifelong=cfg.env.tasks == LIFELONG,
        returns_end_on_goal=t.returns_end_on_goal,
    )
