"""What the driver loop (`driver.Trainer`) runs against: `Parts`, and the `Progress` they report.

Two implementations: `driver.SerialParts` (rollout, replay and learner in this process) and
`distributed.RayParts` (the same plain classes as Ray actors, polled). The driver decides
when to evaluate, log and checkpoint; the parts decide where acting and learning happen.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from poaql_dist.env.batched import EpisodeStats


@dataclass
class Progress:
    """What the parts did since the previous `step` call."""

    env_steps: int = 0
    episodes: list[EpisodeStats] = field(default_factory=list)
    samples_inserted: int = 0
    samples_drawn: float = 0
    """A count, but a float on Ray: the learner ranks report draws as floats (`LearnerDrain`)."""
    updates: int = 0
    metrics: list[dict[str, float]] = field(default_factory=list)


class Parts(Protocol):
    """Rollout, replay and learner as the driver sees them."""

    def restore(self, learner_state: dict[str, Any], replay_dir: Path) -> None:
        """Start the learner from `learner_state` and the replay from `replay_dir` (a resumed
        run), or the learner only (`--init`: the folder does not exist)."""
        ...

    def step(self, epsilon: float) -> Progress:
        """Act and learn for a while at exploration rate `epsilon`: serially one chunk and the
        updates the replay ratio admits; on Ray one poll interval of the running actors."""
        ...

    def weights(self) -> tuple[int, dict[str, np.ndarray]]:
        """(policy version, online network weights) of the learner (rank 0)."""
        ...

    def learner_state(self) -> dict[str, Any]:
        """The learner's state for a checkpoint (networks, optimiser, counters)."""
        ...

    def save_replay(self, directory: Path) -> None:
        """Snapshot the replay (one folder per shard when there are several)."""
        ...

    def memory_estimate(self) -> str | None:
        """The replay's memory estimate line, once it holds samples (printed once)."""
        ...

    def replay_sizes(self) -> tuple[int, int]:
        """Egoistic and altruistic samples held, over all shards."""
        ...

    def extra_metrics(self) -> dict[str, float]:
        """Mode-specific columns of a metrics row (serial: act and learn seconds; Ray: policy
        lag, learner idle, restarts, rejected chunks)."""
        ...

    def publish_row(self, row: dict[str, Any]) -> None:
        """Show a metrics row on the status page (serial mode has none)."""
        ...

    def publish_evaluation(self, table: list[dict[str, Any]]) -> None:
        """Show the latest periodic evaluation on the status page."""
        ...

    def publish_quality(self, quality: dict[str, Any]) -> None:
        """Show when the quality target was met on the status page."""
        ...

    def close(self) -> None:
        """Stop and release everything (the final checkpoint is already written)."""
        ...
