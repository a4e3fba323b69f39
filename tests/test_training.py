"""End to end: a tiny case trained serially for a few thousand env steps beats `random`
clearly and does not fall below `greedy` (the heuristic it starts from)."""

from __future__ import annotations

import numpy as np
import pytest

from poaql_dist.config import load_config
from poaql_dist.evaluation.cases import EvalCase
from poaql_dist.evaluation.runner import evaluate_case
from poaql_dist.policies.qmodel import LearnedPolicy
from poaql_dist.policies.reference import make_policy
from poaql_dist.runtime.driver import Trainer

TINY = [
    "env.height=6",
    "env.width=6",
    "env.density=0.2",
    "env.num_agents=4",
    "model.feature_dim=32",
    "model.conv_channels=8",
    "model.gru_hidden=32",
    "model.head_hidden=64",
    "train.num_envs=8",
    "train.replay_capacity=20000",
    "train.learning_starts=500",
    "train.total_env_steps=4000",
    "train.epsilon_decay=2e-4",
    "train.target_update=200",
    "train.lr=5e-4",
    "train.eval_every=0",
    "train.log_every=2000",
    "train.checkpoint_every=100000",
    "name=tiny",
]


def complete_rate(policy, case: EvalCase) -> float:
    return float(np.mean([r["complete_rate"] for r in evaluate_case(policy, case, 100)]))


@pytest.mark.slow
def test_tiny_case_learns(tmp_path):
    cfg = load_config(None, TINY)
    trainer = Trainer(cfg, tmp_path / "tiny")
    trainer.run()
    case = EvalCase(name="tiny", height=6, width=6, density=0.2, agents=4)
    learned = complete_rate(LearnedPolicy(trainer.parts.learner.online), case)
    random = complete_rate(make_policy("random"), case)
    greedy = complete_rate(make_policy("greedy"), case)
    # Measured on the development machine: random 0.27, greedy 0.76, learned 0.83.
    assert learned >= random + 0.4, (learned, random)
    assert learned >= greedy - 0.02, (learned, greedy)
