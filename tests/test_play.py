"""The episode-chunk player (`evaluation.play.play`) on two hand-drawn instances whose greedy
episodes are worked out below by hand, its users (the runner and the trainer's periodic
evaluation), and `policy_from`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from poaql_dist.env.batched import EpisodeStats, WarehouseEnv, fixed_source
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.rules import IDLE, LOADING, MOVING
from poaql_dist.errors import UserError
from poaql_dist.evaluation.play import play, policy_from
from poaql_dist.policies.reference import GreedyPolicy, PIBTPolicy, make_policy
from tests.drawing import instance

REPO = Path(__file__).resolve().parents[1]

# Env 0: A walks right 3 steps and loads (steps 4-6); B steps onto its goal and loads (2-4).
# Every agent idle after step 6: terminated, SoC 3 + 1, LB 3 + 1.
FINISHES = instance(
    """
    A . . a
    . # # .
    B b . .
    """
)
# Env 1: greedy is blind to the wall: A's move toward its goal (right) is blocked, and down
# looks worse than stop (H_e -4 against -3), so it stops on every step and never arrives
# (cost 8 of 8 steps; its BFS distance is 4, around the wall);
# B walks right 3 steps and loads (4-6). Truncated at max_steps 8: SoC 8 + 3, LB 4 + 3.
STUCK = instance(
    """
    A # a .
    . . . .
    B . . b
    """
)
DRAWN = EnvConfig(height=3, width=4, density=0.0, num_agents=2, max_steps=8)
EXPECTED = [
    EpisodeStats(env_index=0, length=6, soc=4, complete_rate=1.0, success=True, makespan=3,
                 lower_bound=4, terminated=True, agents=2, tasks=2),
    EpisodeStats(env_index=1, length=8, soc=11, complete_rate=0.5, success=False, makespan=8,
                 lower_bound=7, terminated=False, agents=2, tasks=1),
]  # fmt: skip
# Positions [env][agent] after each step 1..8 (env 0 stays put once it ended after step 6).
POSITIONS = [
    [[(0, 1), (2, 1)], [(0, 0), (2, 1)]],
    [[(0, 2), (2, 1)], [(0, 0), (2, 2)]],
    *[[[(0, 3), (2, 1)], [(0, 0), (2, 3)]]] * 6,
]
# Statuses after each step: A loads in env 0 at steps 4, 5, 6; B at 2, 3, 4 (env 0) and at
# 4, 5, 6 (env 1); env 1's A moves to the end.
M, L, D = MOVING, LOADING, IDLE  # D: idle, done
STATUSES = [
    [[M, M], [M, M]],
    [[M, L], [M, M]],
    [[M, L], [M, M]],
    [[L, D], [M, L]],
    [[L, D], [M, L]],
    [[D, D], [M, D]],
    [[D, D], [M, D]],
    [[D, D], [M, D]],
]


def _drawn_env() -> WarehouseEnv:
    return WarehouseEnv(DRAWN, 2, fixed_source([FINISHES, STUCK]), autoreset=False)


def test_play_plays_the_greedy_episodes_worked_out_by_hand() -> None:
    seen: list[tuple[np.ndarray, list, list]] = []

    def on_step(env: WarehouseEnv, was_active: np.ndarray) -> None:
        seen.append((was_active.copy(), env.pos.tolist(), env.status.tolist()))

    played = play(_drawn_env(), GreedyPolicy(), seed=[5, 6], on_step=on_step)
    assert played.episodes == EXPECTED  # in the order they ended: env 0 after 6 steps
    assert played.env_steps == 6 * 2 + 2 * 1  # both envs for 6 steps, then env 1 alone
    assert played.wall_s > 0
    assert [w.tolist() for w, _, _ in seen] == [[True, True]] * 6 + [[False, True]] * 2
    assert [[[tuple(p) for p in env] for env in pos] for _, pos, _ in seen] == POSITIONS
    assert [status for _, _, status in seen] == STATUSES


def test_play_refuses_an_auto_resetting_env() -> None:
    with pytest.raises(ValueError, match="auto-reset"):
        play(WarehouseEnv(DRAWN, 1), GreedyPolicy())


def test_greedy_evaluation_of_zero_weights_plays_the_greedy_heuristic() -> None:
    """All-zero weights leave the dueling residual at 0, so the greedy values are the
    heuristics (H_e, plus H_a of a moving neighbour, the same for every action): the episodes
    are the greedy policy's above, and the means follow from them."""
    from poaql_dist.config import load_config
    from poaql_dist.policies.qmodel import QModel
    from poaql_dist.runtime.driver import greedy_evaluation

    env = ["env.height=3", "env.width=4", "env.density=0.0", "env.num_agents=2",
           "env.max_steps=8"]  # fmt: skip
    small = ["model.feature_dim=16", "model.conv_channels=4", "model.gru_hidden=16"]
    cfg = load_config(None, [*env, *small, "model.head_hidden=16"])
    zeros = {k: np.zeros_like(v.detach().numpy()) for k, v in QModel(cfg).state_dict().items()}
    got = greedy_evaluation(cfg, zeros, [FINISHES, STUCK])
    assert got == pytest.approx(
        {
            "eval_soc": (4 + 11) / 2,
            "eval_complete_rate": (1.0 + 0.5) / 2,
            "eval_success_rate": 0.5,
            "eval_throughput": (2 / 6 + 1 / 8) / 2,  # tasks per step
        },
        rel=1e-12,
    )


def test_policy_from_a_reference_policy() -> None:
    chosen = policy_from("pibt", seed=3)
    assert isinstance(chosen.policy, PIBTPolicy) and chosen.checkpoint is None
    default = EnvConfig()
    assert (chosen.name, chosen.label) == ("pibt", "pibt")
    assert (chosen.conflict_mode, chosen.penalty_rule) == (
        default.conflict_mode,
        default.penalty_rule,
    )
    named = policy_from("greedy", name="mine", conflict_mode="penalty")
    assert (named.name, named.conflict_mode) == ("mine", "penalty")
    for bad in ({}, {"policy": "pibt", "checkpoint": "x"}):
        with pytest.raises(UserError, match="not both"):
            policy_from(**bad)  # type: ignore[arg-type]
    with pytest.raises(UserError, match="unknown policy 'dqn'"):
        policy_from("dqn")


def test_policy_from_a_checkpoint_takes_its_conflict_settings(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import poaql_dist.policies.learned as learned

    trained = EnvConfig(conflict_mode="penalty", penalty_rule="one_mover")
    policy = make_policy("greedy")
    monkeypatch.setattr(learned, "load_policy_and_env", lambda path: (policy, trained))
    chosen = policy_from(checkpoint="runs/x/checkpoints/ckpt-000000000100.pt")
    assert chosen.policy is policy and chosen.name == "ckpt-000000000100"
    assert (chosen.conflict_mode, chosen.penalty_rule) == ("penalty", "one_mover")
    assert chosen.label == "checkpoint ckpt-000000000100.pt"
    # --conflict-mode overrides the mode; the rule stays the checkpoint's.
    chosen = policy_from(checkpoint="c", name="mine", conflict_mode="bans")
    assert (chosen.name, chosen.conflict_mode, chosen.penalty_rule) == (
        "mine",
        "bans",
        "one_mover",
    )


def test_policy_from_the_committed_checkpoint() -> None:
    chosen = policy_from(checkpoint=REPO / "checkpoints" / "poaql-10x10", name="poaql-60min")
    assert chosen.name == "poaql-60min" and chosen.conflict_mode == "bans"
    with pytest.raises(UserError):
        policy_from(checkpoint=REPO / "no-such-checkpoint")
