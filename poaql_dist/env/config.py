"""The environment's configuration: every number of docs/semantics.md §1-4 is a field here."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final, Literal, get_args

# The rule names of the env's string keys, typed once. They stay plain strings (Literal
# types, not enums) so that saved configs, checkpoints, wire metadata and parquet rows hold
# the same bytes as before; compare with the constants, never with a spelled-out string.

TaskMode = Literal["one_shot", "lifelong"]
"""env.tasks: `one_shot` (the paper: one task per agent) or `lifelong` (a new task on each
completion; docs/env.md "Lifelong tasks")."""
ONE_SHOT: Final = "one_shot"
LIFELONG: Final = "lifelong"
TASK_MODES: tuple[TaskMode, ...] = get_args(TaskMode)

GoalRule = Literal["load", "stay"]
"""env.goal_rule, what reaching the goal does (docs/env.md "Goal rules: load and stay"): `load`
(the paper: `loading_steps` loads on the goal complete the task, then the agent is idle) or
`stay` (POGEMA's rules: no loading; one-shot, an agent keeps its goal and the episode succeeds
when all stand on theirs at once; lifelong, a task is done on arrival)."""
LOAD_RULE: Final = "load"
STAY_RULE: Final = "stay"
GOAL_RULES: tuple[GoalRule, ...] = get_args(GoalRule)

ConflictMode = Literal["bans", "penalty", "pibt"]
"""env.conflict_mode: the paper's bans, the PRIMAL-style penalty or the CS-PIBT shield."""
BANS_MODE: Final = "bans"
PENALTY_MODE: Final = "penalty"
PIBT_MODE: Final = "pibt"
CONFLICT_MODES: tuple[ConflictMode, ...] = get_args(ConflictMode)

Guidance = Literal["none", "crisscross"]
"""env.guidance: move costs that follow traffic (env/guidance.py, docs/env.md "Guidance")."""
NO_GUIDANCE: Final = "none"
CRISSCROSS: Final = "crisscross"
GUIDANCES: tuple[Guidance, ...] = get_args(Guidance)
MAX_GUIDANCE_WEIGHT: Final = 16
"""The dearest move a guidance may cost: the guided search keeps weight + 1 buckets of four
cells' worth each, and a move dearer than that is no longer a detour but a wall."""

PenaltyRule = Literal["all_stop", "one_mover"]
"""env.penalty_rule: readings of the penalty rule for several movers into one free cell
(docs/env.md)."""
ALL_STOP: Final = "all_stop"
ONE_MOVER: Final = "one_mover"
PENALTY_RULES: tuple[PenaltyRule, ...] = get_args(PenaltyRule)

SwapTest = Literal["distance", "ranking"]
"""env.pibt_swap_test: how PIBT with swap decides that a moving agent ahead wants to come the
pusher's way (docs/env.md, PIBT mode)."""
SWAP_BY_DISTANCE: Final = "distance"
SWAP_BY_RANKING: Final = "ranking"
SWAP_TESTS: tuple[SwapTest, ...] = get_args(SwapTest)

# The keys of one `env.instances` entry.
SOURCE_KEYS = ("weight", "map_file", "size", "density", "agents", "problem")


@dataclass(frozen=True)
class SourceSpec:
    """One entry of `env.instances`, checked and normalised (poaql_dist/env/sources.py draws
    from it): a MovingAI map file, or random square grids whose side and density are drawn
    uniformly from the (inclusive) ranges each episode."""

    weight: float = 1.0
    """Relative frequency of this source (> 0)."""
    map_file: str | None = None
    """A `.map` file (`movingai:NAME` = the benchmark folder); None for a random source."""
    size: tuple[int, int] | None = None
    """Random source: range of the square side (an integer side is drawn uniformly)."""
    density: tuple[float, float] | None = None
    """Random source: range of the obstacle density; None uses `env.density`."""
    agents: tuple[int, int] | None = None
    """Agents per episode: a range [low, high] drawn uniformly (inclusive) each episode, with
    high <= env.num_agents (the env's agent slots; the rest stay empty); None: env.num_agents."""
    problem: str | None = None
    """A LoRR problem JSON (env/lorr.py): every episode plays its starts and task streams
    (needs env.tasks=lifelong and its teamSize <= env.num_agents; docs/lifelong.md)."""


def _number(value: Any) -> float | None:
    """A real number (YAML 1.1 reads `1e-9` as a string: accepted), else None."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return None
    return None


def _range(value: Any) -> tuple[Any, Any] | None:
    """(low, high) of a scalar or a two-element list, else None."""
    if isinstance(value, list | tuple):
        return (value[0], value[1]) if len(value) == 2 else None
    return (value, value)


def parse_source(entry: Any, where: str, num_agents: int) -> SourceSpec:
    """Check one `env.instances` entry (a mapping, or a `SourceSpec`) and normalise it.

    Raises a one-line ValueError naming the entry (`where`) for unknown keys, a bad weight,
    a map file together with size/density, neither of them, bad ranges, or a random grid
    whose smallest size has fewer cells than the agents need (it could never hold them).
    """
    if isinstance(entry, SourceSpec):
        entry = dataclasses.asdict(entry)
    if not isinstance(entry, Mapping):
        raise ValueError(
            f"{where}: expected a mapping like {{weight: 1, map_file: a.map}} or "
            f"{{weight: 1, size: [10, 20], density: [0.1, 0.3]}}, got {entry!r}"
        )
    unknown = [str(k) for k in entry if k not in SOURCE_KEYS]
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r} (valid: {', '.join(SOURCE_KEYS)})")
    raw_weight = entry.get("weight", 1.0)
    weight = _number(raw_weight)
    if weight is None or not 0.0 < weight < math.inf:  # NaN fails too
        raise ValueError(f"{where}.weight must be a number > 0, got {raw_weight!r}")
    map_file, size, density = (entry.get(k) for k in ("map_file", "size", "density"))
    problem = entry.get("problem")
    if problem is not None:
        others = [k for k in ("map_file", "size", "density", "agents") if entry.get(k) is not None]
        if others:
            raise ValueError(
                f"{where}: problem cannot be combined with {others[0]} (the problem gives the "
                f"map, the agents and their tasks)"
            )
        if not isinstance(problem, str) or not problem:
            raise ValueError(f"{where}.problem must be a LoRR problem JSON file, got {problem!r}")
        return SourceSpec(weight=weight, problem=problem)
    agents = _agent_range(entry.get("agents"), where, num_agents)
    if map_file is not None:
        if size is not None or density is not None:
            raise ValueError(
                f"{where}: map_file cannot be combined with size or density (one source each)"
            )
        if not isinstance(map_file, str) or not map_file:
            raise ValueError(f"{where}.map_file must be a file name, got {map_file!r}")
        return SourceSpec(weight=weight, map_file=map_file, agents=agents)
    if size is None:
        raise ValueError(f"{where}: give map_file (a .map file) or size (a random grid)")
    sides = _range(size)
    if (
        sides is None
        or not all(isinstance(s, int) and not isinstance(s, bool) for s in sides)
        or not 1 <= sides[0] <= sides[1]
    ):
        raise ValueError(
            f"{where}.size must be a side >= 1 or a range [low, high] of sides with "
            f"1 <= low <= high, got {size!r}"
        )
    lo_side, hi_side = int(sides[0]), int(sides[1])
    from poaql_dist.env.instances import cells_needed  # here: it imports numba, this module not

    most = agents[1] if agents else num_agents
    need = cells_needed(most)
    if lo_side * lo_side < need:
        who = "1 agent needs" if most == 1 else f"{most} agents need"
        raise ValueError(
            f"{where}: a {lo_side}x{lo_side} grid (the smallest of size {size!r}) has "
            f"{lo_side * lo_side} cells, fewer than the {need} that {who}"
        )
    densities: tuple[float, float] | None = None
    if density is not None:
        pair = _range(density)
        nums = (_number(pair[0]), _number(pair[1])) if pair is not None else (None, None)
        lo, hi = nums
        if lo is None or hi is None or not 0.0 <= lo <= hi < 1.0:
            raise ValueError(
                f"{where}.density must be a number or a range [low, high] with "
                f"0 <= low <= high < 1, got {density!r}"
            )
        densities = (lo, hi)
    return SourceSpec(weight=weight, size=(lo_side, hi_side), density=densities, agents=agents)


def _agent_range(value: Any, where: str, num_agents: int) -> tuple[int, int] | None:
    """A source's `agents`: None, a count or [low, high] with 1 <= low <= high <= the env's
    agent slots (env.num_agents)."""
    if value is None:
        return None
    pair = _range(value)
    if (
        pair is None
        or not all(isinstance(a, int) and not isinstance(a, bool) for a in pair)
        or not 1 <= pair[0] <= pair[1] <= num_agents
    ):
        raise ValueError(
            f"{where}.agents must be a count or a range [low, high] with 1 <= low <= high <= "
            f"env.num_agents ({num_agents}, the env's agent slots), got {value!r}"
        )
    return (int(pair[0]), int(pair[1]))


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
    """Agents per env, each with one task. With `agents` ranges in env.instances: the agent
    slots, the largest count (an episode with fewer leaves the last slots empty)."""
    fov: int = 9
    """Side of the square local view (odd)."""
    history: int = 10
    """Length of the view-difference and action histories."""
    loading_steps: int = 3
    """Consecutive load actions that complete a task (unused under goal_rule `stay`)."""
    max_steps: int = 0
    """Truncation horizon; 0 means 10 x width (the paper's episode length)."""
    conflict_mode: ConflictMode = BANS_MODE
    """`bans` (the paper's coordination loop), `penalty` (PRIMAL-style forced stop) or `pibt`
    (the CS-PIBT shield: PIBT over each agent's ranking, docs/env.md)."""
    penalty: float = -5.0
    """Reward added once per step to an agent forced to stop in `penalty` mode."""
    penalty_rule: PenaltyRule = ALL_STOP
    """How `penalty` mode treats several movers that want the same free cell: `all_stop` (the
    paper's text: all of them stop) or `one_mover` (one, drawn by the env's seeded generator,
    goes; the others stop, as in PRIMAL and DHC). Swaps and moves into the cell of an agent
    that stays stop the movers under both. Ignored under `bans`."""
    pibt_lead: bool = False
    """Under `pibt`: the moving agent of highest priority takes its cells in order of the
    BFS distance to its goal instead of its ranking's (PIBT's guarantee that the first agent
    gets closer every step, so stragglers finish one after another; docs/env.md). Ignored by
    the other modes."""
    pibt_swap: bool = False
    """Under `pibt`: PIBT with swap (after LaCAM*'s engineering): where pushing an agent ahead
    would trap it in a dead end, the pusher steps back and pulls it out instead, and an idle
    agent pushed by a moving one steps out of that agent's way (docs/env.md). Ignored by the
    other modes."""
    pibt_swap_test: SwapTest = SWAP_BY_DISTANCE
    """Under `pibt_swap`: when a swap with a moving agent j ahead is required. `distance` (the
    rule every shipped checkpoint was trained and played under): j is closer to its goal from
    the pusher's cell than from its own, by the distance maps. `ranking`: also j's own
    ranking puts the pusher's cell first, so the swap answers a head-on meeting only, not an
    agent that its ranking (a learned one, a guided one, a plan) sends the other way; the
    distance test alone pulled such agents back into 2-step loops that jammed
    warehouse_large (docs/env.md, PIBT mode)."""
    tasks: TaskMode = ONE_SHOT
    """`one_shot` (the paper: one task per agent, then idle; the episode ends when all are
    done) or `lifelong` (an agent that completes its task gets the next at once, a goal drawn
    uniformly over the free cells of its component; the episode ends at the horizon only, and
    throughput, tasks completed per step, is the figure; docs/env.md)."""
    goal_rule: GoalRule = LOAD_RULE
    """What reaching the goal does: `load` (the paper: `loading_steps` loads on the goal
    complete the task, then the agent is idle) or `stay` (POGEMA's rules: no loading; one-shot,
    an agent keeps its goal, may be pushed off and must come back, and the episode succeeds
    and ends at the first step where every agent stands on its goal, scored by POGEMA's
    CSR / ISR / SoC / makespan; lifelong, a task is done on arrival, as LoRR counts it;
    docs/env.md "Goal rules: load and stay")."""
    guidance: Guidance = NO_GUIDANCE
    """Move costs that follow traffic (docs/env.md "Guidance"): `none` (every move costs 1:
    goal distances are BFS step counts) or `crisscross` (one-way streets: east on even rows,
    west on odd rows, south on even columns, north on odd columns; a move against them costs
    env.guidance_weight). Goal distances become the cheapest cost sums: the PIBT policy and
    the observation's cost-to-go read them."""
    guidance_weight: int = 2
    """Cost of a move against the guidance's traffic (an integer from 2 to
    MAX_GUIDANCE_WEIGHT = 16)."""
    guidance_period: int = 1
    """Lines per band of the crisscross: row r runs east when r // period is even, column c
    south when c // period is even (1: every other line)."""
    guidance_column_period: int = 0
    """Lines per band of the crisscross's columns where they differ from its rows (a map
    whose aisle rows and aisle columns repeat with other strides): column c runs south when
    c // guidance_column_period is even; 0 (the default) takes env.guidance_period."""
    max_neighbors: int = 0
    """Neighbours kept per agent (nearest first); 0 keeps all inside the field of view."""
    distance_cache_mb: int = 256
    """MiB of BFS distance maps an env keeps (one per goal cell, shared by the agents and envs
    on a map, docs/env.md "Distance maps"): maps of goals no agent has any more are evicted
    past it, least recently used first; the maps of current goals are always kept, so a
    fleet's may exceed it. Memory only: results do not depend on it."""
    map_file: str = ""
    """A MovingAI `.map` file to train on (`movingai:NAME` = the benchmark maps folder, other
    relative paths from the current directory); each episode draws env.num_agents random starts
    and goals in its largest free component. height/width become the map's (docs/env.md)."""
    instances: tuple[SourceSpec, ...] | None = None
    """A weighted mix of sources, a list of mappings, one drawn per episode from the env's
    generator: `[{weight: 2, size: [10, 20], density: [0.1, 0.3]}, {weight: 1, map_file: a.map}]`
    (weight defaults to 1; random square grids take size and density, uniform in the ranges, a
    scalar allowed, density defaulting to env.density; or a map file as in env.map_file).
    height/width become the largest source's, smaller instances are padded with obstacles,
    every source has env.num_agents agents. None: random grids of height x width."""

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
        if self.tasks not in TASK_MODES:
            raise ValueError(f"env.tasks must be one of {TASK_MODES}, got {self.tasks!r}")
        if self.goal_rule not in GOAL_RULES:
            raise ValueError(f"env.goal_rule must be one of {GOAL_RULES}, got {self.goal_rule!r}")
        if self.penalty_rule not in PENALTY_RULES:
            raise ValueError(
                f"env.penalty_rule must be one of {PENALTY_RULES}, got {self.penalty_rule!r}"
            )
        if self.pibt_swap_test not in SWAP_TESTS:
            raise ValueError(
                f"env.pibt_swap_test must be one of {SWAP_TESTS}, got {self.pibt_swap_test!r}"
            )
        if self.guidance not in GUIDANCES:
            raise ValueError(f"env.guidance must be one of {GUIDANCES}, got {self.guidance!r}")
        if not 2 <= self.guidance_weight <= MAX_GUIDANCE_WEIGHT:
            raise ValueError(
                f"env.guidance_weight must be an integer from 2 to {MAX_GUIDANCE_WEIGHT}, "
                f"got {self.guidance_weight}"
            )
        if self.guidance_period < 1:
            raise ValueError(f"env.guidance_period must be >= 1, got {self.guidance_period}")
        if self.guidance_column_period < 0:
            raise ValueError(
                "env.guidance_column_period must be >= 1 (or 0: env.guidance_period), "
                f"got {self.guidance_column_period}"
            )
        if self.max_neighbors < 0:
            raise ValueError(f"env.max_neighbors must be >= 0, got {self.max_neighbors}")
        if self.distance_cache_mb < 0:
            raise ValueError(f"env.distance_cache_mb must be >= 0, got {self.distance_cache_mb}")
        if not isinstance(self.map_file, str):
            raise ValueError(f"env.map_file must be a file name, got {self.map_file!r}")
        if self.instances is not None:
            if self.map_file:
                raise ValueError(
                    "env.map_file and env.instances are both set: give one (a map file in a "
                    "mix is an entry {map_file: ...} of env.instances)"
                )
            entries: Any = self.instances
            if not isinstance(entries, list | tuple) or not entries:
                raise ValueError(
                    f"env.instances must be a non-empty list of sources, got {entries!r}"
                )
            specs = tuple(
                parse_source(e, f"env.instances[{i}]", self.num_agents)
                for i, e in enumerate(entries)
            )
            # Normalised in place (frozen: hence object.__setattr__) so that YAML lists of
            # mappings, saved configs and SourceSpec tuples all end as one hashable value.
            object.__setattr__(self, "instances", specs)

    @property
    def varies_agents(self) -> bool:
        """Whether episodes may have fewer agents than env.num_agents (a source's `agents`)."""
        return any(
            s.agents is not None and s.agents != (self.num_agents, self.num_agents)
            for s in self.instances or ()
        )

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


# The fields an evaluation case (or a PettingZoo env, or a render) gives; the rest of a play's
# env is the policy's training env (docs/evaluation.md, "Which env a checkpoint plays in").
CASE_FIELDS = ("height", "width", "density", "num_agents", "map_file", "instances", "max_steps")


def play_config(
    trained: EnvConfig,
    *,
    height: int,
    width: int,
    density: float,
    num_agents: int,
    max_steps: int = 0,
    overrides: Mapping[str, Any] | None = None,
) -> EnvConfig:
    """The env a policy plays a case in: its training env (`trained`: a checkpoint's saved
    env, or `EnvConfig()` for a reference policy) with the case's size, density, agents and
    horizon put in (its instances come from the case, so no map file or mix), then the
    explicit `overrides` (EnvConfig fields, e.g. `{"max_neighbors": 4}`, `{"conflict_mode":
    "pibt"}`, `{"max_steps": 128}`), which win. So `fov`, `history`, `loading_steps`,
    `max_neighbors`, the conflict rules and `penalty` are the training env's unless
    overridden, and so is the goal rule. ValueError for an unknown field or a bad value."""
    extra = dict(overrides or {})
    unknown = [k for k in extra if k not in {f.name for f in dataclasses.fields(EnvConfig)}]
    if unknown:
        raise ValueError(f"unknown env key {unknown[0]!r}")
    case = {
        "height": height,
        "width": width,
        "density": density,
        "num_agents": num_agents,
        "map_file": "",
        "instances": None,
        "max_steps": max_steps,
    }
    return dataclasses.replace(trained, **{**case, **extra})
