"""A MAPF instance: a grid of obstacles, and one start and one goal per agent."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class InstanceError(ValueError):
    """An instance that cannot exist: bad map, bad positions, too many agents."""


@dataclass(frozen=True)
class Instance:
    """One warehouse MAPF instance.

    Attributes:
        obstacles: bool [H, W], True where a cell is blocked.
        starts: int64 [N, 2], (row, col) of each agent's start; pairwise distinct.
        goals: int64 [N, 2], (row, col) of each agent's task goal; pairwise distinct,
            goal i != start i, goal i reachable from start i.
        name: a human-readable label (map file, or the random-generation parameters).
    """

    obstacles: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    name: str = ""

    @property
    def height(self) -> int:
        return int(self.obstacles.shape[0])

    @property
    def width(self) -> int:
        return int(self.obstacles.shape[1])

    @property
    def num_agents(self) -> int:
        return int(self.starts.shape[0])
