"""The batched warehouse MAPF environment: B envs x N agents stepped by one compiled call."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from poaql_dist.env import kernels, observation_spec
from poaql_dist.env.config import (
    LIFELONG,
    NO_GUIDANCE,
    ONE_SHOT,
    PIBT_MODE,
    STAY_RULE,
    SWAP_BY_RANKING,
    EnvConfig,
)
from poaql_dist.env.distance_cache import DistanceCache, goal_distances
from poaql_dist.env.distances import component_labels, lower_bound
from poaql_dist.env.instance import Instance, InstanceError
from poaql_dist.env.pibt_kernels import pibt_rules
from poaql_dist.env.rules import ACTION_DELTAS, IDLE, MOVING, NUM_ACTIONS

# InstanceSource (draws env `index`'s next instance from its generator) and random_source live
# in env/sources.py beside the map-file and mix sources; both are re-exported from here.
from poaql_dist.env.sources import InstanceSource, source_for
from poaql_dist.env.sources import random_source as random_source

_BOUND_PENDING = -1  # _lower_bounds entry of an env whose bound is computed with its stats


class AgentObs(NamedTuple):
    """Compact observations of every agent of a batch (docs/semantics.md §4).

    The network decodes these; nothing here is a float view. About 240 + 2K bytes per agent.
    One field per entry of `observation_spec.OBSERVATION`, in its order, each [B, N, *shape]
    in the field's dtype: that table gives every field's dtype, shape, range and meaning
    (view, obstacle_history, action_history, goal_offset, status, position, valid, goal_dist,
    neighbors), and tests/test_observation_spec.py holds the two to each other.
    """

    view: np.ndarray
    obstacle_history: np.ndarray
    action_history: np.ndarray
    goal_offset: np.ndarray
    status: np.ndarray
    position: np.ndarray
    valid: np.ndarray
    goal_dist: np.ndarray
    neighbors: np.ndarray

    def bytes_per_agent(self) -> float:
        b, n = self.status.shape
        return sum(a.nbytes for a in self) / (b * n)

    def copy(self) -> AgentObs:
        return AgentObs(*(a.copy() for a in self))


@dataclass(frozen=True)
class EpisodeStats:
    """Metrics of one finished episode (docs/semantics.md §3.7)."""

    env_index: int
    length: int
    soc: int
    complete_rate: float
    success: bool
    makespan: int
    lower_bound: int
    terminated: bool
    agents: int = 0
    """The episode's agent count (0 in records from before agent slots: the env's N)."""
    tasks: int = 0
    """Tasks completed in the episode (one-shot: the complete agents; lifelong: all of them)."""
    isr: float | None = None
    """One-shot `stay` only (docs/env.md, "Goal rules"), POGEMA's ISR: the share of agents on
    their goal at the end (= complete_rate there; soc and makespan are POGEMA's too). None
    under `load` and lifelong tasks."""
    csr: float | None = None
    """One-shot `stay` only, POGEMA's CSR: 1.0 if every agent stood on its goal at once (the
    episode terminated; = success), else 0.0. None under `load` and lifelong tasks."""

    @property
    def throughput(self) -> float:
        """Tasks completed per step (the lifelong figure)."""
        return self.tasks / self.length if self.length > 0 else 0.0

    @property
    def soc_over_lb(self) -> float:
        return self.soc / self.lower_bound if self.lower_bound > 0 else float("nan")


class StepResult(NamedTuple):
    """What one batched step returns.

    obs: observations to act on next (for auto-reset envs: the new episode's first ones).
    rewards: float32 [B, N]. terminated / truncated: bool [B], kept apart everywhere.
    actions: int8 [B, N] executed (resolved) actions. proposed: int8 [B, N] as proposed.
    final_obs: the observations at the step's end before any reset (for bootstrapping), or
        None when no env ended this step.
    episodes: stats of the episodes that ended this step.
    conflict_passes: int32 [B] passes of the conflict loop (diagnostic).
    task_done: bool [B, N] the agents whose task this step completed (the last load).
    """

    obs: AgentObs
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    actions: np.ndarray
    proposed: np.ndarray
    final_obs: AgentObs | None
    episodes: list[EpisodeStats]
    conflict_passes: np.ndarray
    task_done: np.ndarray | None = None


def fixed_source(instances: Sequence[Instance]) -> InstanceSource:
    """Env b always plays instances[b] (evaluation on fixed instances)."""

    def draw(index: int, rng: np.random.Generator) -> Instance:
        return instances[index]

    return draw


class WarehouseEnv:
    """B warehouse MAPF envs stepped together.

    With `autoreset` an env that ends starts its next episode (from its own generator) inside
    the same `step`, and the step's `final_obs` keeps the last observation. Without it, an env
    that ends stays ended (`done[b]`), its agents stand still and its rewards are 0.

    With `views=False` the local views, obstacle histories and neighbour lists are not
    computed (zeros; neighbours -1): for policies that read none of them (the reference
    policies' `reads_views`), whose moves are then the same at a fraction of a step's cost.
    """

    def __init__(
        self,
        config: EnvConfig,
        batch: int = 1,
        source: InstanceSource | None = None,
        autoreset: bool = True,
        views: bool = True,
    ) -> None:
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        self.config = config
        self.batch = batch
        # Random grids, or env.map_file / env.instances on the (resolved) canvas.
        self.source = source or source_for(config)
        self.autoreset = autoreset
        self.views = views
        b, n, h, w = batch, config.num_agents, config.height, config.width
        self._mode = kernels.conflict_mode_code(config.conflict_mode, config.penalty_rule)
        self.obstacles = np.zeros((b, h, w), dtype=np.bool_)
        self.pos = np.zeros((b, n, 2), dtype=np.int64)
        self.goals = np.zeros((b, n, 2), dtype=np.int64)
        self.status = np.zeros((b, n), dtype=np.int8)
        self.load_count = np.zeros((b, n), dtype=np.int8)
        self.t = np.zeros(b, dtype=np.int64)
        self.cost = np.zeros((b, n), dtype=np.int64)
        self._lower_bounds = np.zeros(b, dtype=np.int64)
        self.active = np.ones(b, dtype=np.bool_)
        # Agents of each env's episode: slots 0..count-1 hold them, the rest are empty
        # (docs/env.md, "Agent slots"): position and goal (-1, -1), idle, never stepped.
        self.count = np.full(b, n, dtype=np.int64)
        # Tasks completed by each agent in this episode (one-shot: 0 or 1), and the steps since
        # its current task began (PIBT's priority under `pibt`).
        self.tasks_done = np.zeros((b, n), dtype=np.int64)
        self.since = np.zeros((b, n), dtype=np.int64)
        self._task_done = np.zeros((b, n), dtype=np.bool_)
        # Lifelong tasks: each env's component labels and free cells, the goals' draw space.
        self._labels = np.full((b, h * w), -1, dtype=np.int32)
        self._free_cells = np.zeros((b, h * w), dtype=np.int64)
        self._num_free = np.ones(b, dtype=np.int64)
        self._task_rng = np.zeros(b * n, dtype=np.uint64)  # [B*N]: each agent's goal stream
        # Lifelong tasks from a list (Instance.task_list, a LoRR problem): env b's list as
        # flat cells [B, M] (grown to the longest list), its length (0: random goals), whether
        # it wraps, and the tasks each agent was given so far (round robin, kernels.py).
        self._task_list = np.zeros((b, 0), dtype=np.int64)
        self._task_total = np.zeros(b, dtype=np.int64)
        self._task_wrap = np.zeros(b, dtype=np.bool_)
        self._task_next = np.zeros((b, n), dtype=np.int64)
        self.rng_state = np.zeros(b, dtype=np.uint64)
        # Conflict mode pibt: each agent's priority tie-break in [0, 1), drawn per episode.
        self.tiebreak = np.zeros((b, n), dtype=np.float64)
        self.generators: list[np.random.Generator] = []
        self.instances: list[Instance] = []
        f, p = config.fov, config.history
        self._view = np.zeros((b, n, f, f), dtype=np.uint8)
        self._obst_hist = np.zeros((b, n, p + 1, (f * f + 7) // 8), dtype=np.uint8)
        self._act_hist = np.full((b, n, p), -1, dtype=np.int8)
        self._valid = np.zeros((b, n, NUM_ACTIONS), dtype=np.bool_)
        # BFS distance maps from each agent's goal, flat per env, computed once per episode.
        # BFS distance maps from the agents' goals, shared by goal cell (env/distance_cache.py):
        # agent i of env b reads row goal_slot[b, i] of the cache's table, at column
        # cell_index[b, cell] (-1: obstacle); computed when a goal is new to the cache.
        self.distance_cache = DistanceCache(
            h,
            w,
            config.distance_cache_mb << 20,
            config.guidance,
            config.guidance_weight,
            config.guidance_period,
            config.guidance_column_period,
        )
        # The guidance's cost of leaving each cell up, down, left, right (env/guidance.py).
        self._move_costs = np.ones((b, h * w, 4), dtype=np.int16)
        self._map_id = np.full(b, -1, dtype=np.int64)
        self._cell_index = np.full((b, h * w), -1, dtype=np.int32)
        self._goal_slot = np.full((b, n), -1, dtype=np.int32)
        self._cell_deltas = ACTION_DELTAS[:5]  # up, down, left, right, stay
        self._neighbors = np.full((b, n, max(config.neighbor_slots, 0)), -1, dtype=np.int16)
        self._num_neighbors = np.zeros((b, n), dtype=np.int64)
        self._grid_scratch = np.full((h, w), -1, dtype=np.int64)
        self._cell_scratch = np.full((2, h * w), -1, dtype=np.int64)
        self._act = np.zeros((b, n), dtype=np.int64)
        self._rew = np.zeros((b, n), dtype=np.float32)
        self._term = np.zeros(b, dtype=np.bool_)
        self._trunc = np.zeros(b, dtype=np.bool_)
        self._passes = np.zeros(b, dtype=np.int64)
        self._default_ranking = np.broadcast_to(
            np.arange(NUM_ACTIONS, dtype=np.int64), (b, n, NUM_ACTIONS)
        )
        self._all_envs = np.arange(b, dtype=np.int64)
        self._exact = np.zeros(b, dtype=np.bool_)  # step's `exact`, read by the kernel
        self._rules = kernels.StepRules(
            mode=self._mode,
            loading_steps=config.loading_steps,
            max_steps=config.horizon,
            penalty=float(config.penalty),
            pibt_rules=pibt_rules(
                config.pibt_lead, config.pibt_swap, config.pibt_swap_test == SWAP_BY_RANKING
            ),
            lifelong=config.tasks == LIFELONG,
            stay=config.goal_rule == STAY_RULE,
        )
        self._state: kernels.StepState | None = None  # built by _step_state

    # ----------------------------------------------------------------------------------------
    @property
    def done(self) -> np.ndarray:
        """bool [B]: envs that ended and were not reset (only without autoreset)."""
        return ~self.active

    def reset(self, seed: int | Sequence[int] = 0) -> AgentObs:
        """Start every env; env b is seeded with `seed + b` (or `seed[b]`), so a batched env
        equals single envs seeded one by one."""
        seeds = [seed + b for b in range(self.batch)] if isinstance(seed, int) else list(seed)
        if len(seeds) != self.batch:
            raise ValueError(f"reset: {len(seeds)} seeds for a batch of {self.batch}")
        self.generators = [np.random.default_rng(s) for s in seeds]
        self.instances = [None] * self.batch  # type: ignore[list-item]
        for b in range(self.batch):
            self._start_episode(b)
        self._refresh(self._all_envs, shift_history=False)
        return self._obs()

    def _start_episode(self, b: int) -> None:
        cfg = self.config
        inst = self.source(b, self.generators[b])
        k = inst.num_agents
        if inst.obstacles.shape != (cfg.height, cfg.width) or not 1 <= k <= cfg.num_agents:
            raise InstanceError(
                f"instance {inst.name!r} is {inst.height}x{inst.width} with {k} agents; this "
                f"env is {cfg.height}x{cfg.width} with {cfg.num_agents} agent slots"
            )
        self.instances[b] = inst
        self.obstacles[b] = inst.obstacles
        self.count[b] = k
        self.pos[b, :k] = inst.starts
        self.goals[b, :k] = inst.goals
        self.pos[b, k:] = -1
        self.goals[b, k:] = -1
        self.status[b, :k] = MOVING
        self.status[b, k:] = IDLE
        self.load_count[b] = 0
        self.tasks_done[b] = 0
        self.since[b] = 0
        self.t[b] = 0
        self.cost[b] = 0
        if cfg.tasks == LIFELONG:
            labels = component_labels(inst.obstacles).reshape(-1)
            free = np.flatnonzero(labels >= 0)
            self._labels[b] = labels
            self._free_cells[b, : free.size] = free
            self._num_free[b] = free.size
        self.active[b] = True
        self._attach_maps(b, inst)
        self.rng_state[b] = np.uint64(self.generators[b].integers(0, 2**63))
        if cfg.conflict_mode == PIBT_MODE:  # drawn only here: the other modes' streams unchanged
            self.tiebreak[b] = self.generators[b].random(cfg.num_agents)
        if cfg.tasks == LIFELONG:  # drawn last and only here: one-shot streams unchanged
            n = cfg.num_agents
            seeds = self.generators[b].integers(0, 2**63, size=n).astype(np.uint64)
            self._task_rng[b * n : (b + 1) * n] = seeds
        self._set_task_list(b, inst)
        self._act_hist[b] = -1

    def _set_task_list(self, b: int, inst: Instance) -> None:
        """Env b's task list for this episode (none unless lifelong with `task_list`)."""
        tasks = inst.task_list
        if tasks is None or self.config.tasks != LIFELONG:
            self._task_total[b] = 0
            return
        m = tasks.shape[0]
        if m > self._task_list.shape[1]:
            grown = np.zeros((self.batch, m), dtype=np.int64)
            grown[:, : self._task_list.shape[1]] = self._task_list
            self._task_list = grown
        self._task_list[b, :m] = tasks[:, 0] * self.config.width + tasks[:, 1]
        self._task_total[b] = m
        self._task_wrap[b] = inst.task_wrap
        self._task_next[b] = 1  # each agent's first task (n = 0) is its goal

    def _refresh(self, envs: np.ndarray, shift_history: bool) -> None:
        cfg = self.config
        if self.views:
            self._observe(envs, shift_history)
        kernels.valid_masks(
            self.obstacles,
            self.count,
            self.pos,
            self.goals,
            self.status,
            self._valid,
            cfg.goal_rule == STAY_RULE,
        )

    def _observe(self, envs: np.ndarray, shift_history: bool) -> None:
        kernels.observe_kernel(
            self.config.fov,
            self._neighbors.shape[2],
            envs,
            self.obstacles,
            self.count,
            self.pos,
            self.status,
            self._view,
            self._obst_hist,
            shift_history,
            self._neighbors,
            self._num_neighbors,
            self._grid_scratch,
        )

    def _obs(self) -> AgentObs:
        # `cast` copies each array into its field's dtype (observation_spec.OBSERVATION).
        arrays = observation_spec.cast({
            "view": self._view,
            "obstacle_history": self._obst_hist,
            "action_history": self._act_hist,
            "goal_offset": self.goals - self.pos,
            "status": self.status,
            "position": self.pos,
            "valid": self._valid,
            "goal_dist": self._goal_distances(),
            "neighbors": self._neighbors,
        })  # fmt: skip
        return AgentObs(**arrays)

    def _goal_distances(self) -> np.ndarray:
        """int16 [B, N, 5]: each agent's goal distance from its 4 neighbour cells and its own."""
        out = np.empty((*self.status.shape, 5), dtype=np.int16)
        table, cells, slots = self.goal_maps
        h, w = self.config.height, self.config.width
        goal_distances(
            h, w, self.pos, self.count, self._cell_deltas, table, cells, slots,
            self._move_costs, out,
        )  # fmt: skip
        return out

    @property
    def goal_maps(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The agents' distance maps (BFS, or guided under env.guidance) as the kernels read
        them: (table int16 [S, F], cells int32 [B, H*W], slots int32 [B, N]); agent i of env b
        is `table[slots[b, i], cells[b, v]]` steps from cell v to its goal, -1 where
        cells[b, v] is -1 (an obstacle) or the row holds -1 (another component); empty slots
        have row -1 (env/distance_cache.py)."""
        return self.distance_cache.table, self._cell_index, self._goal_slot

    @property
    def move_costs(self) -> np.ndarray:
        """int16 [B, H * W, 4]: the guidance's cost of leaving each cell up, down, left,
        right (env.guidance, env/guidance.py; all 1 without guidance), read-only."""
        v = self._move_costs.view()
        v.flags.writeable = False
        return v

    def _attach_maps(self, b: int, inst: Instance) -> None:
        """Env b starts `inst`: its map's cell index, its agents' goal rows (the old ones
        released, the old map detached after the new one is attached, so a map that stays
        keeps its rows) and the episode's lower bound, read from them."""
        cache, w = self.distance_cache, self.config.width
        k = inst.num_agents
        map_id = cache.attach(inst.obstacles)
        rows = cache.acquire(map_id, inst.goals[:, 0] * w + inst.goals[:, 1])
        cache.release(self._goal_slot[b])
        if self._map_id[b] >= 0:
            cache.detach(int(self._map_id[b]))
        self._map_id[b] = map_id
        self._cell_index[b] = cache.cell_index(map_id)
        self._move_costs[b] = cache.move_costs(map_id)
        self._goal_slot[b, :k] = rows
        self._goal_slot[b, k:] = -1
        # Sum of the start -> goal BFS distances: a lower bound on the sum of costs.
        starts = self._cell_index[b, inst.starts[:, 0] * w + inst.starts[:, 1]]
        if (starts < 0).any():
            i = int(np.flatnonzero(starts < 0)[0])
            r, c = int(inst.starts[i, 0]), int(inst.starts[i, 1])
            raise InstanceError(f"agent {i}: start ({r}, {c}) is an obstacle")
        dist = cache.table[rows, starts].astype(np.int64)
        if (dist < 0).any():
            i = int(np.flatnonzero(dist < 0)[0])
            raise InstanceError(
                f"agent {i}: goal ({inst.goals[i, 0]}, {inst.goals[i, 1]}) is unreachable from "
                f"start ({inst.starts[i, 0]}, {inst.starts[i, 1]})"
            )
        if self.config.guidance == NO_GUIDANCE:
            self._lower_bounds[b] = int(dist.sum())
        else:
            # Guided maps sum move costs, not moves: the bound takes BFS distances, one search
            # per agent (a second at 10,000 agents), so it is computed when the episode's
            # stats are, not in the reset.
            self._lower_bounds[b] = _BOUND_PENDING

    def _new_goal_maps(self, b: int, agents: np.ndarray) -> None:
        """Rows for the new goals of `agents` of env b (acquired before the old ones are
        released, so a goal that did not change keeps its row)."""
        w = self.config.width
        goals = self.goals[b, agents]
        rows = self.distance_cache.acquire(int(self._map_id[b]), goals[:, 0] * w + goals[:, 1])
        self.distance_cache.release(self._goal_slot[b, agents])
        self._goal_slot[b, agents] = rows

    def valid_actions(self) -> np.ndarray:
        """bool [B, N, 6] valid-action masks of the current state (a read-only view)."""
        v = self._valid.view()
        v.flags.writeable = False
        return v

    # ----------------------------------------------------------------------------------------
    def step(
        self,
        actions: np.ndarray,
        rankings: np.ndarray | None = None,
        exact: np.ndarray | None = None,
    ) -> StepResult:
        """Advance every env by one step.

        actions: int [B, N] proposed actions, each valid. rankings: int [B, N, 6], each row a
        permutation of the six actions, best first, which conflict resolution falls back on;
        None ranks the proposal first, then the rest by index. exact: bool [B], envs whose
        proposals are a planner's joint move (LaCAM's): executed as proposed, whatever the
        conflict mode (the PIBT shield would hold an agent on its goal that the plan moves);
        such a joint move must be free of vertex and swap conflicts (ValueError otherwise).
        """
        cfg = self.config
        proposed = np.asarray(actions, dtype=np.int64)
        if proposed.shape != self.status.shape:
            raise ValueError(f"actions must have shape {self.status.shape}, got {proposed.shape}")
        # A guard against a policy's bad input, read from the masks valid_masks wrote.
        bad = kernels.first_invalid_action(self._valid, self.active, proposed)
        if bad == -2:
            raise ValueError("actions must lie in [0, 6)")
        if bad >= 0:
            env_index, agent = divmod(int(bad), proposed.shape[1])
            raise ValueError(
                f"invalid action {int(proposed[env_index, agent])} for agent {agent} of env "
                f"{env_index} (valid: {np.flatnonzero(self._valid[env_index, agent]).tolist()})"
            )
        if rankings is None:
            ranking = self._proposal_first(proposed)
        else:
            ranking = np.asarray(rankings, dtype=np.int64)
            if ranking.shape != (*self.status.shape, NUM_ACTIONS):
                raise ValueError(f"rankings must have shape {(*self.status.shape, NUM_ACTIONS)}")
            # The kernels index fixed-size tables by rank (PIBT keeps <= 5 cells an agent):
            # a row that is not a permutation would write past them.
            if not kernels.rankings_are_permutations(ranking):
                raise ValueError("each rankings row must be a permutation of the six actions")
        self._exact[:] = False
        if exact is not None:
            exact = np.asarray(exact, dtype=np.bool_)
            if exact.shape != self.active.shape:
                raise ValueError(f"exact must have shape {self.active.shape}, got {exact.shape}")
            which = exact & self.active
            width = self.config.width
            bad = kernels.conflicting_envs(
                self.pos, self.count, proposed, which, width, self._cell_scratch
            )
            if bad >= 0:
                raise ValueError(
                    f"exact: the joint move of env {bad} has a vertex or swap conflict"
                )
            self._exact[:] = which
        kernels.step_kernel(self._rules, self._step_state(), proposed, ranking)
        task_done = self._task_done.copy()
        if cfg.tasks == LIFELONG:  # new goals: their distance maps (observations, PIBT rules)
            for b in np.flatnonzero(task_done.any(axis=1) & self.active):
                self._new_goal_maps(int(b), np.flatnonzero(task_done[b]))
        executed = self._act.astype(np.int8)
        # Action history: shift back one slot, newest first (inactive envs keep theirs).
        live = self.active
        self._act_hist[live, :, 1:] = self._act_hist[live, :, :-1]
        self._act_hist[live, :, 0] = executed[live]
        self._refresh(np.flatnonzero(live), shift_history=True)
        obs = self._obs()
        terminated, truncated = self._term.copy(), self._trunc.copy()
        ended = np.flatnonzero(terminated | truncated)
        final_obs = None
        episodes: list[EpisodeStats] = []
        if ended.size:
            final_obs = obs
            episodes = [self._episode_stats(int(b)) for b in ended]
            if self.autoreset:
                for b in ended:
                    self._start_episode(int(b))
                self._refresh(ended, shift_history=False)
                obs = self._obs()
            else:
                self.active[ended] = False
        return StepResult(
            obs=obs,
            rewards=self._rew.copy(),
            terminated=terminated,
            truncated=truncated,
            actions=executed,
            proposed=proposed.astype(np.int8),
            final_obs=final_obs,
            episodes=episodes,
            conflict_passes=self._passes.astype(np.int32),
            task_done=task_done,
        )

    def _step_state(self) -> kernels.StepState:
        """The arrays the step kernel reads and writes, kept between steps. Each is allocated
        once and written in place, except the task list and the distance cache's table, which
        are replaced when they grow: the structure is rebuilt when one of those two was."""
        state = self._state
        if (
            state is not None
            and state.task_list is self._task_list
            and state.goal_table is self.distance_cache.table
        ):
            return state
        table, cells, rows = self.goal_maps
        self._state = kernels.StepState(
            obstacles=self.obstacles,
            agent_count=self.count,
            pos=self.pos,
            goals=self.goals,
            status=self.status,
            load_count=self.load_count,
            t=self.t,
            cost=self.cost,
            active=self.active,
            valid=self._valid,
            rng_state=self.rng_state,
            tiebreak=self.tiebreak,
            since=self.since,
            tasks_done=self.tasks_done,
            goal_table=table,
            goal_cells=cells,
            goal_rows=rows,
            labels=self._labels,
            free_cells=self._free_cells,
            num_free=self._num_free,
            task_rng=self._task_rng,
            task_list=self._task_list,
            task_total=self._task_total,
            task_wrap=self._task_wrap,
            task_next=self._task_next,
            scratch=self._cell_scratch,
            exact=self._exact,
            act_out=self._act,
            reward_out=self._rew,
            terminated=self._term,
            truncated=self._trunc,
            passes_out=self._passes,
            task_done_out=self._task_done,
        )
        return self._state

    def _proposal_first(self, proposed: np.ndarray) -> np.ndarray:
        # Rank the proposal first, then the others by index: a stable sort on "is not proposed".
        key = np.arange(NUM_ACTIONS) != proposed[..., None]
        return np.argsort(key, axis=2, kind="stable")

    def episode_lower_bound(self, b: int) -> int:
        """Env b's sum of start -> goal BFS distances (computed here under guidance)."""
        if self._lower_bounds[b] == _BOUND_PENDING:
            inst = self.instances[b]
            self._lower_bounds[b] = lower_bound(inst.obstacles, inst.starts, inst.goals)
        return int(self._lower_bounds[b])

    def _episode_stats(self, b: int) -> EpisodeStats:
        k = int(self.count[b])
        # An agent is complete once it finished a task (one-shot: it is idle; lifelong: at
        # least one task in the horizon, so no agent stayed frozen).
        done = self.tasks_done[b, :k] >= 1
        cost = self.cost[b, :k]
        pogema = self.config.goal_rule == STAY_RULE and self.config.tasks == ONE_SHOT
        return EpisodeStats(
            env_index=b,
            length=int(self.t[b]),
            soc=int(cost.sum()),
            complete_rate=float(done.mean()),
            success=bool(done.all()),
            makespan=int(cost.max()),
            lower_bound=self.episode_lower_bound(b),
            terminated=bool(self._term[b]),
            agents=k,
            tasks=int(self.tasks_done[b, :k].sum()),
            # One-shot `stay`: tasks_done is "on the goal now", cost POGEMA's per-agent cost.
            isr=float(done.mean()) if pogema else None,
            csr=float(done.all()) if pogema else None,
        )
