"""What each compared method (SPEC section 7) asks of the sample stream and the loss."""

from __future__ import annotations

from functools import partial

from poaql_dist.config import Config
from poaql_dist.learning.emitter import EmitterSpec


def emitter_spec(cfg: Config) -> EmitterSpec:
    m, t = cfg.train.method, cfg.train
    spec = partial(
        EmitterSpec,
        n_step=t.n_step,
        gamma=t.gamma,
        radius=cfg.env.radius,
        bootstrap_greedy=t.bootstrap == "greedy",
        learn_proposed=cfg.env.conflict_mode == "penalty",
    )
    if m in ("poaql", "poaql-penalty"):
        return spec(altruistic=True)
    if m == "iql-team":
        return spec(team_reward=True, all_statuses=True, altruistic=False)
    if m == "iql-penalty":
        return spec(all_statuses=True, altruistic=False)
    if m == "vdn":
        return spec(team_reward=True, altruistic=False, joint=True)
    raise ValueError(f"unknown method {m!r}")
