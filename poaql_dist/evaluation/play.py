"""What an evaluation plays: the policy (`policy_from`) and the episode-chunk player (`play`).

`play` is the one loop that steps a batched env without auto-reset with a policy until every
env's episode has ended; the evaluation runner (`runner.evaluate_case`), the trainer's periodic
greedy evaluation (`runtime.driver.greedy_evaluation`) and the tests use it.

`policy_from` is the one reading of "--policy NAME or --checkpoint PATH" (`poaql eval`,
`poaql render`, the experiment's eval jobs): a reference policy plays under the default
conflict settings, a checkpoint under its own env's `conflict_mode` and `penalty_rule` (the
resolution its values were learned for), unless the caller names a conflict mode.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from poaql_dist.errors import UserError

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy as np

    from poaql_dist.env.batched import EpisodeStats, WarehouseEnv
    from poaql_dist.policies.reference import Policy


class Played(NamedTuple):
    """What `play` returns."""

    episodes: list[EpisodeStats]
    """One per env, in the order the episodes ended (sort by `env_index` for env order)."""
    env_steps: int
    """Live env-steps played: the sum over steps of the envs still running before the step."""
    wall_s: float
    """Wall time of the loop (after the reset)."""


def play(
    env: WarehouseEnv,
    policy: Policy,
    seed: int | Sequence[int] = 0,
    on_step: Callable[[WarehouseEnv, np.ndarray], None] | None = None,
) -> Played:
    """Reset `env` (no auto-reset) with `seed` and step it with `policy.act` until every env's
    episode has ended. `on_step(env, was_active)` is called after each step with the envs that
    were running before it (e.g. `unfinished.PositionTrail.record`)."""
    if env.autoreset:
        raise ValueError("play: the env must not auto-reset (its episodes would never end)")
    obs = env.reset(seed=seed)
    episodes: list[EpisodeStats] = []
    env_steps = 0
    start = time.perf_counter()
    while not env.done.all():
        was_active = env.active.copy()
        env_steps += int(was_active.sum())
        res = env.step(*policy.act(env, obs))
        if on_step is not None:
            on_step(env, was_active)
        obs = res.obs
        episodes.extend(res.episodes)
    return Played(episodes, env_steps, time.perf_counter() - start)


@dataclass(frozen=True)
class ChosenPolicy:
    """A policy to evaluate or render, and what its callers need besides it."""

    policy: Policy
    name: str
    """Its name in tables and file names."""
    conflict_mode: str
    """The env's conflict resolution to play it under (`EnvConfig.conflict_mode`)."""
    penalty_rule: str
    """The env's penalty rule to play it under (`EnvConfig.penalty_rule`)."""
    checkpoint: str | None = None
    """The checkpoint it was loaded from; None for a reference policy."""

    @property
    def label(self) -> str:
        """A title for pictures: the reference policy's name, or `checkpoint <file name>`."""
        return self.name if self.checkpoint is None else f"checkpoint {Path(self.checkpoint).name}"


def policy_from(
    policy: str | None = None,
    checkpoint: str | Path | None = None,
    *,
    name: str | None = None,
    seed: int = 0,
    conflict_mode: str | None = None,
) -> ChosenPolicy:
    """The reference policy `policy` (`random`, `greedy`, `pibt`, seeded with `seed`) or the
    checkpoint `checkpoint`, exactly one of them, named `name` (default: the policy's name, or
    the checkpoint's file stem). A checkpoint plays under its own env's conflict mode and
    penalty rule, a reference policy under `EnvConfig`'s defaults; `conflict_mode` overrides
    the mode (the rule stays). Bad input raises `UserError`."""
    if (policy is None) == (checkpoint is None):
        raise UserError("give a reference policy or a checkpoint, not both and not neither")
    if checkpoint is not None:
        from poaql_dist.storage import CheckpointError

        try:
            from poaql_dist.policies.learned import load_policy_and_env
        except ImportError as exc:
            raise UserError(f"--checkpoint: cannot import the learned policies: {exc}") from None
        try:
            learned, env = load_policy_and_env(checkpoint)
        except CheckpointError as exc:
            raise UserError(str(exc)) from None
        return ChosenPolicy(
            learned,
            name or Path(checkpoint).stem or "learned",
            conflict_mode or env.conflict_mode,
            env.penalty_rule,
            str(checkpoint),
        )
    from poaql_dist.env.config import EnvConfig
    from poaql_dist.policies.reference import make_policy

    assert policy is not None
    try:
        reference = make_policy(policy, seed=seed)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    default = EnvConfig()
    return ChosenPolicy(
        reference, name or policy, conflict_mode or default.conflict_mode, default.penalty_rule
    )
