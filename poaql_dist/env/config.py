"""The environment's configuration: every number of SPEC sections 1-4 is a field here."""

from __future__ import annotations

from dataclasses import dataclass

from poaql_dist.env.rules import CONFLICT_MODES

# Readings of the penalty rule for several movers into one free cell (docs/env.md).
PENALTY_RULES = ("all_stop", "one_mover")


@dataclass(frozen=True)
class EnvConfig:
    """Warehouse MAPF environment settings (defaults: the paper's training case, Table I)."""

    height: int = 10
    """Grid rows."""
    width: int = 10
    """Grid columns."""
    density: float = 0.2
    """Obstacle probability per cell for random instances, in [0, 1)."""
    num_agents: int = 10
    """Agents per env, each with one task."""
    fov: int = 9
    """Side of the square local view (odd)."""
    history: int = 10
    """Length of the view-difference and action histories."""
    loading_steps: int = 3
    """Consecutive load actions that complete a task."""
    max_steps: int = 0
    """Truncation horizon; 0 means 10 x width (the paper's episode length)."""
    conflict_mode: str = "bans"
    """`bans` (the paper's coordination loop) or `penalty` (PRIMAL-style forced stop)."""
    penalty: float = -5.0
    """Reward added once per step to an agent forced to stop in `penalty` mode."""
    penalty_rule: str = "all_stop"
    """How `penalty` mode treats several movers that want the same free cell: `all_stop` (the
    paper's text: all of them stop) or `one_mover` (one, drawn by the env's seeded generator,
    goes; the others stop, as in PRIMAL and DHC). Swaps and moves into the cell of an agent
    that stays stop the movers under both. Ignored under `bans`."""
    max_neighbors: int = 0
    """Neighbours kept per agent (nearest first); 0 keeps all inside the field of view."""

    def __post_init__(self) -> None:
        if self.height < 1 or self.width < 1:
            raise ValueError(f"env: grid must be at least 1x1, got {self.height}x{self.width}")
        if not 0.0 <= self.density < 1.0:
            raise ValueError(f"env.density must be in [0, 1), got {self.density}")
        if self.num_agents < 1:
            raise ValueError(f"env.num_agents must be >= 1, got {self.num_agents}")
        if self.fov < 1 or self.fov % 2 == 0:
            raise ValueError(f"env.fov must be a positive odd number, got {self.fov}")
        if self.history < 1:
            raise ValueError(f"env.history must be >= 1, got {self.history}")
        if self.loading_steps < 1:
            raise ValueError(f"env.loading_steps must be >= 1, got {self.loading_steps}")
        if self.max_steps < 0:
            raise ValueError(f"env.max_steps must be >= 0, got {self.max_steps}")
        if self.conflict_mode not in CONFLICT_MODES:
            raise ValueError(
                f"env.conflict_mode must be one of {CONFLICT_MODES}, got {self.conflict_mode!r}"
            )
        if self.penalty_rule not in PENALTY_RULES:
            raise ValueError(
                f"env.penalty_rule must be one of {PENALTY_RULES}, got {self.penalty_rule!r}"
            )
        if self.max_neighbors < 0:
            raise ValueError(f"env.max_neighbors must be >= 0, got {self.max_neighbors}")

    @property
    def horizon(self) -> int:
        """Steps after which an episode is truncated."""
        return self.max_steps or 10 * self.width

    @property
    def radius(self) -> int:
        return self.fov // 2

    @property
    def neighbor_slots(self) -> int:
        """K: the fixed width of the padded neighbour lists."""
        k = min(self.num_agents - 1, self.fov * self.fov - 1)
        return min(k, self.max_neighbors) if self.max_neighbors else k
