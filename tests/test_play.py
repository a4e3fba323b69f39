"""The episode-chunk player (`evaluation.play.play`) against a hand-run loop, its users (the
runner and the trainer's periodic evaluation), and `policy_from`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from poaql_dist.env.batched import WarehouseEnv, fixed_source
from poaql_dist.env.config import EnvConfig
from poaql_dist.errors import UserError
from poaql_dist.evaluation.cases import case_instances, episode_seeds, random_case
from poaql_dist.evaluation.play import play, policy_from
from poaql_dist.policies.reference import GreedyPolicy, PIBTPolicy, make_policy

TINY = random_case(6, 6, 0.1, 4)
CONFIG = EnvConfig(height=6, width=6, density=0.1, num_agents=4)
REPO = Path(__file__).resolve().parents[1]


def _env(n: int) -> WarehouseEnv:
    return WarehouseEnv(CONFIG, n, fixed_source(case_instances(TINY, n)), autoreset=False)


def test_play_is_the_hand_run_loop() -> None:
    seeds = episode_seeds(TINY, 3)
    env = _env(3)
    obs = env.reset(seed=seeds)
    stats, live = [], 0
    policy = GreedyPolicy()
    while not env.done.all():
        live += int(env.active.sum())
        res = env.step(*policy.act(env, obs))
        obs = res.obs
        stats += res.episodes
    calls: list[np.ndarray] = []
    played = play(_env(3), GreedyPolicy(), seeds, lambda e, was: calls.append(was.copy()))
    assert played.episodes == stats and played.env_steps == live and played.wall_s > 0
    assert len(calls) == max(s.length for s in stats)
    assert calls[0].all() and sum(int(c.sum()) for c in calls) == live


def test_play_refuses_an_auto_resetting_env() -> None:
    with pytest.raises(ValueError, match="auto-reset"):
        play(WarehouseEnv(CONFIG, 1), GreedyPolicy())


def test_greedy_evaluation_plays_the_learned_policy_to_the_end() -> None:
    from poaql_dist.config import load_config
    from poaql_dist.policies.qmodel import LearnedPolicy, QModel
    from poaql_dist.runtime.driver import greedy_evaluation

    env = ["env.height=6", "env.width=6", "env.density=0.1", "env.num_agents=4"]
    small = ["model.feature_dim=16", "model.conv_channels=4", "model.gru_hidden=16"]
    cfg = load_config(None, [*env, *small, "model.head_hidden=16"])
    model = QModel(cfg)
    weights = {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}
    instances = case_instances(TINY, 3)
    got = greedy_evaluation(cfg, weights, instances)
    env = WarehouseEnv(cfg.env, 3, fixed_source(instances), autoreset=False)
    stats = play(env, LearnedPolicy(model, epsilon=0.0), seed=0).episodes
    assert len(stats) == 3
    assert got == {
        "eval_soc": float(np.mean([s.soc for s in stats])),
        "eval_complete_rate": float(np.mean([s.complete_rate for s in stats])),
        "eval_success_rate": float(np.mean([s.success for s in stats])),
        "eval_throughput": float(np.mean([s.tasks / s.length for s in stats])),
    }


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
