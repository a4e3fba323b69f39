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


def test_time_to_quality_is_recorded_once_and_survives_a_resume(tmp_path):
    """The first periodic evaluation that meets train.quality_target sets quality_* in every
    later metric row, in summary.json and on the status page; a resumed run keeps it."""
    import json

    import pyarrow.parquet as pq

    quick = [
        "train.total_env_steps=1280",  # chunks of 16 steps x 8 envs = 128 env steps
        "train.eval_every=512",
        "train.eval_episodes=4",
        "train.log_every=512",
        "train.learning_starts=200",
    ]
    # complete >= 0 is met by any evaluation: the first one, at 512 env steps.
    cfg = load_config(None, [*TINY, *quick, "train.quality_target=complete=0"])
    Trainer(cfg, tmp_path / "q").run()
    rows = pq.read_table(tmp_path / "q" / "metrics.parquet").to_pylist()
    met = [r for r in rows if r["quality_env_steps"] is not None]
    assert met and met[0]["env_steps"] == 512 and met[0]["quality_env_steps"] == 512.0
    assert all(r["quality_env_steps"] == 512.0 for r in rows[rows.index(met[0]) :])
    first_minute = met[0]["quality_minute"]
    assert 0 < first_minute <= met[0]["wall_s"] / 60
    summary = json.loads((tmp_path / "q" / "summary.json").read_text())
    assert summary["time_to_quality"]["quality_env_steps"] == 512.0
    assert summary["quality_target"] == "complete >= 0"

    more = load_config(tmp_path / "q" / "config.yaml", ["train.total_env_steps=2000"])
    Trainer(more, tmp_path / "q", resume=True).run()
    rows = pq.read_table(tmp_path / "q" / "metrics.parquet").to_pylist()
    assert rows[-1]["env_steps"] >= 2000
    assert rows[-1]["quality_env_steps"] == 512.0 and rows[-1]["quality_minute"] == first_minute

    # An unreachable target is never met: null in the rows and in the summary.
    never = load_config(None, [*TINY, *quick, "train.quality_target=soc=0", "name=never"])
    Trainer(never, tmp_path / "never").run()
    rows = pq.read_table(tmp_path / "never" / "metrics.parquet").to_pylist()
    assert all(r["quality_minute"] is None for r in rows)
    assert json.loads((tmp_path / "never" / "summary.json").read_text())["time_to_quality"] is None


def test_quality_target_strings() -> None:
    from poaql_dist.config import ConfigError, QualityTarget, parse_quality_target

    assert parse_quality_target("paper", "poaql") == QualityTarget(137.2, 0.98, 0.84)
    assert parse_quality_target("paper", "vdn") == QualityTarget(287.2, 0.95, 0.58)
    assert parse_quality_target("none", "poaql") is None
    target = parse_quality_target("soc=100,success=0.5", "poaql")
    assert target == QualityTarget(soc=100.0, success=0.5)
    assert target.met(100.0, 0.0, 0.5) and not target.met(100.1, 1.0, 1.0)
    # Three episodes completing 0.97, 1 and 1 average to 0.98999999999999999: that is 0.99.
    assert np.mean([0.97, 1.0, 1.0]) < 0.99
    assert QualityTarget(complete=0.99).met(0, float(np.mean([0.97, 1.0, 1.0])), 0)
    assert not QualityTarget(complete=0.99).met(0, 0.98995, 0)  # no rounding to 4 decimals
    assert QualityTarget(soc=100.0).met(100.0 + 1e-12, 1, 1)
    for bad in ("fast", "soc=x", "soc=1,soc=2", "speed=3"):
        with pytest.raises(ConfigError, match=r"train\.quality_target"):
            load_config(None, [f"train.quality_target={bad}"])


def test_resume_refuses_another_conflict_resolution(tmp_path):
    """Values learned under one conflict mode or penalty rule do not continue under another."""
    from poaql_dist.config import ConfigError

    quick = ["train.total_env_steps=256", "train.eval_every=0", "train.learning_starts=100",
             "env.conflict_mode=penalty", "train.method=poaql-penalty"]  # fmt: skip
    Trainer(load_config(None, [*TINY, *quick]), tmp_path / "r").run()
    other = load_config(tmp_path / "r" / "config.yaml", ["env.penalty_rule=one_mover"])
    with pytest.raises(ConfigError, match=r"penalty_rule must match .*\(penalty, all_stop\)"):
        Trainer(other, tmp_path / "r", resume=True)
    # (A penalty method under bans is already refused by the config itself.)
