"""The committed POAQL checkpoint still loads and still beats greedy on fixed instances."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from poaql_dist.evaluation.cases import train_case
from poaql_dist.evaluation.runner import evaluate_case
from poaql_dist.policies.learned import load_policy
from poaql_dist.policies.reference import make_policy

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "poaql-10x10"


def test_committed_checkpoint_beats_greedy():
    policy = load_policy(CHECKPOINT)
    learned = evaluate_case(policy, train_case(), 20)
    greedy = evaluate_case(make_policy("greedy"), train_case(), 20)

    def mean(rows, key):
        return float(np.mean([r[key] for r in rows]))

    # Measured at commit time on these 20 instances: 104.8 / 0.99 / 0.95 vs greedy ~420 / 0.63.
    assert mean(learned, "complete_rate") > mean(greedy, "complete_rate") + 0.2
    assert mean(learned, "soc") < mean(greedy, "soc") / 2
    assert mean(learned, "success") > mean(greedy, "success")


def test_committed_checkpoint_renders(tmp_path: Path) -> None:
    """`poaql render --checkpoint checkpoints/poaql-10x10` works on a fresh clone."""
    from PIL import Image

    from poaql_dist.cli import main

    out = tmp_path / "frame.png"
    argv = ["render", "--checkpoint", str(CHECKPOINT), "--size", "10", "--density", "0.2"]
    assert main([*argv, "--agents", "10", "--seed", "0", "--out", str(out)]) == 0
    assert Image.open(out).size[0] > 100
