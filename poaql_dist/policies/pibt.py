"""PIBT, Priority Inheritance with Backtracking (Okumura et al., IJCAI 2019 / AIJ 2022),
adapted to the warehouse rules of docs/semantics.md §2-3.

PIBT plans one step at a time. Agents are visited in priority order; an agent reserves the
best free cell among its neighbours and its own cell (by BFS distance to its goal). If that
cell holds an agent that has not planned yet, the occupant inherits the priority and must
move elsewhere (it may not swap into the pusher's cell); if it cannot, the pusher backtracks
to its next candidate, and an agent with no candidate left stays. The result is a joint move
with no vertex and no swap conflict, where following and rotations are allowed, exactly what
the env's conflict rule permits, so the env's bans loop finds nothing to resolve.

Adaptation to these rules:
- A loading agent must `load` and cannot be pushed: its cell is reserved before planning. A
  moving agent on its goal proposes `load` (loading is its only way to finish) and is fixed
  the same way; loading lasts `loading_steps` steps, so such a block is temporary.
- Under the goal rule `stay` (docs/env.md) nobody loads: a moving agent on its goal is
  planned as an idle one, and its elapsed term restarts there, as PIBT's agents at their goal.
- Idle agents (task done) have the lowest priority. They are never pushed to make progress of
  their own: unpushed, they stay; pushed, they take any free cell (staying first is moot,
  the pusher holds it), ties broken at random. This is PIBT's "agent at its goal" case: it is
  pushed away when a higher-priority agent needs its cell.
- Priorities of moving agents: PIBT's elapsed term (+1 for each step the agent has not
  reached its goal) plus a fractional tie-break from the initial BFS distance (larger first,
  as in Okumura's pibt2) and a random number. Because a moving agent here never leaves its
  goal again, the elapsed terms of all moving agents are equal and the order is fixed for the
  episode: the highest-priority moving agent then gets closer to its goal every step on
  maps where PIBT's guarantee holds, and dead ends of random maps are where it can fail.
- Candidate cells of a moving agent are sorted by BFS distance to its goal, ties at random
  (a seeded generator, so a policy seed fixes the plan).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from poaql_dist.env.batched import AgentObs, WarehouseEnv
from poaql_dist.env.config import STAY_RULE
from poaql_dist.env.pibt_kernels import pibt_plan
from poaql_dist.env.rules import ACTION_DELTAS, IDLE, LOAD, LOADING, MOVING, STOP
from poaql_dist.policies.selection import rank_actions

_DELTAS = ACTION_DELTAS.copy()
_FAR = 1 << 30  # distance key of a cell the agent cannot reach (never a real choice)
_PROPOSAL_BONUS = 1e12  # value added to the PIBT move so the ranking puts it first


@njit(cache=True)
def pibt_kernel(
    obstacles: np.ndarray,
    count: np.ndarray,
    pos: np.ndarray,
    goals: np.ndarray,
    status: np.ndarray,
    active: np.ndarray,
    goal_maps: tuple[np.ndarray, np.ndarray, np.ndarray],
    move_costs: np.ndarray,
    priority: np.ndarray,
    noise: np.ndarray,
    act_out: np.ndarray,
    values_out: np.ndarray,
    occ_now: np.ndarray,
    occ_next: np.ndarray,
) -> None:
    """One PIBT step for every env of a batch.

    obstacles [B,H,W]; pos, goals [B,N,2]; status [B,N]; active [B]; goal_maps = (table,
    cells [B,H*W], rows [B,N]): the env's BFS distances to each agent's goal (-1 unreachable;
    `WarehouseEnv.goal_maps`); move_costs [B,H*W,4] (`WarehouseEnv.move_costs`: a move is
    ranked by its cost - 1 + the target's distance, stop by the own cell's; all 1 without
    guidance); priority [B,N] (larger plans first);
    noise [B,N,5] uniform [0,1) tie-breaks. Writes act_out [B,N] (the PIBT action) and
    values_out [B,N,6] (ranking values: minus the target's distance, the PIBT action
    boosted). occ_now / occ_next are [H*W] scratch of -1, returned to -1.
    """
    nb, n = pos.shape[0], pos.shape[1]
    h, w = obstacles.shape[1], obstacles.shape[2]
    cur = np.empty(n, dtype=np.int64)
    nxt = np.empty(n, dtype=np.int64)
    cand = np.empty((n, 5), dtype=np.int64)
    cand_act = np.empty((n, 5), dtype=np.int64)
    ncand = np.zeros(n, dtype=np.int64)
    keys = np.empty(5, dtype=np.float64)
    order_key = np.empty(n, dtype=np.float64)
    stack = np.empty((n, 3), dtype=np.int64)
    no_status = np.zeros(n, dtype=np.int8)  # plain PIBT: the shield's rules are off
    no_maps = (np.zeros((1, 1), dtype=np.int16), np.zeros(1, np.int32), np.zeros(1, np.int32))
    table, cells, rows = goal_maps
    for b in range(nb):
        k = count[b] if active[b] else 0  # agents planned: the env's, none if it ended
        for i in range(n):
            for a in range(6):
                values_out[b, i, a] = 0.0
            if i >= k:
                act_out[b, i] = LOAD if status[b, i] == LOADING else STOP
                values_out[b, i, act_out[b, i]] = _PROPOSAL_BONUS
        if not active[b]:
            continue
        for i in range(k):
            r, c = pos[b, i, 0], pos[b, i, 1]
            cur[i] = r * w + c
            occ_now[cur[i]] = i
            nxt[i] = -1
            ncand[i] = 0
            s = status[b, i]
            on_goal = r == goals[b, i, 0] and c == goals[b, i, 1]
            if s == LOADING or (s == MOVING and on_goal):
                nxt[i] = cur[i]
                occ_next[cur[i]] = i
                continue
            # Candidates: the four moves that stay on free cells, and stop (a = 4).
            for a in range(5):
                rr, cc = r + _DELTAS[a, 0], c + _DELTAS[a, 1]
                if rr < 0 or rr >= h or cc < 0 or cc >= w or obstacles[b, rr, cc]:
                    continue
                v = rr * w + cc
                if s == IDLE:
                    key = 0.0 if a == STOP else 1.0 + noise[b, i, a]
                else:
                    f = cells[b, v]
                    d = -1 if f < 0 else table[rows[b, i], f]
                    if d >= 0 and a < 4:
                        d += move_costs[b, cur[i], a] - 1
                    key = (d if d >= 0 else _FAR) + noise[b, i, a]
                    values_out[b, i, a] = -float(d if d >= 0 else _FAR)
                m = ncand[i]
                while m > 0 and keys[m - 1] > key:  # insertion sort, at most 5 entries
                    keys[m] = keys[m - 1]
                    cand[i, m] = cand[i, m - 1]
                    cand_act[i, m] = cand_act[i, m - 1]
                    m -= 1
                keys[m] = key
                cand[i, m] = v
                cand_act[i, m] = a
                ncand[i] += 1
        # Moving agents by decreasing priority, then idle agents; fixed agents are done.
        for i in range(k):
            if status[b, i] == IDLE:
                order_key[i] = 1.0 + noise[b, i, 4]
            else:
                order_key[i] = -priority[b, i]
        pibt_plan(
            np.argsort(order_key[:k]), cur[:k], cand[:k], ncand[:k], occ_now, occ_next,
            nxt[:k], stack[:k], 0, no_status[:k], no_maps, w,
        )  # fmt: skip
        for i in range(k):
            a = LOAD
            for m in range(ncand[i]):
                if cand[i, m] == nxt[i]:
                    a = cand_act[i, m]
            act_out[b, i] = a
            values_out[b, i, a] += _PROPOSAL_BONUS


class PIBTPolicy:
    """PIBT as a reference policy; keeps per-env priorities and BFS maps across steps.

    BFS distance maps are the env's (`env.goal_maps`, one per goal cell); priorities
    restart when an env starts a new episode (new instance object or `env.t[b] == 0`), and an
    agent's elapsed term when it gets a new goal (PIBT: time since the last goal reached).
    """

    reads_views = False
    """PIBT reads the env's state and maps, no view (`WarehouseEnv` views)."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self._shape = (0, 0, 0)
        self._cached: list[object] = []
        self._episode: list[object] = []
        self._elapsed = np.zeros((0, 0), dtype=np.float64)
        self._base = np.zeros((0, 0), dtype=np.float64)
        self._scratch = np.zeros((2, 0), dtype=np.int64)
        self._goals = np.zeros((0, 0, 2), dtype=np.int64)  # the goals the maps were made for

    def _prepare(self, env: WarehouseEnv) -> None:
        b, n = env.status.shape
        h, w = env.obstacles.shape[1:]
        if self._shape != (b, n, h * w):
            self._shape = (b, n, h * w)
            self._cached = [None] * b
            self._episode = [None] * b
            self._elapsed = np.zeros((b, n), dtype=np.float64)
            self._base = np.zeros((b, n), dtype=np.float64)
            self._scratch = np.full((2, h * w), -1, dtype=np.int64)
            self._goals = np.full((b, n, 2), -1, dtype=np.int64)
        at_goal = (env.pos == env.goals).all(-1)
        table, cells, rows = env.goal_maps
        for e in range(b):
            inst = env.instances[e]
            k = inst.num_agents  # the env's slots above it are empty
            if self._cached[e] is not inst:
                self._cached[e] = inst
                self._goals[e] = env.goals[e]
            moved = np.flatnonzero((env.goals[e, :k] != self._goals[e, :k]).any(-1))
            # lifelong: a new goal (its map is the env's) and a fresh elapsed term
            self._goals[e, moved] = env.goals[e, moved]
            self._elapsed[e, moved] = 0.0
            if self._episode[e] is not inst or env.t[e] == 0:
                self._episode[e] = inst
                self._elapsed[e] = 0.0
                starts = inst.starts[:, 0] * w + inst.starts[:, 1]
                d0 = np.zeros(n)
                d0[:k] = table[rows[e, :k], cells[e, starts]]
                self._base[e] = (d0 + self.rng.random(n)) / (h * w + 1)
            else:
                self._elapsed[e] += (env.status[e] == MOVING) & ~at_goal[e]
            if env.config.goal_rule == STAY_RULE:  # PIBT: the elapsed term restarts at the goal
                self._elapsed[e, at_goal[e]] = 0.0

    def act(self, env: WarehouseEnv, obs: AgentObs) -> tuple[np.ndarray, np.ndarray]:
        self._prepare(env)
        b, n = env.status.shape
        status = env.status
        if env.config.goal_rule == STAY_RULE:
            # No loading: an agent on its goal is PIBT's agent at its goal, planned as an idle
            # one here (holds its cell unless pushed, after the agents off their goals).
            at_goal = (env.pos == env.goals).all(-1)
            status = np.where(at_goal & (status == MOVING), np.int8(IDLE), status)
        actions = np.empty((b, n), dtype=np.int64)
        values = np.empty((b, n, 6), dtype=np.float64)
        pibt_kernel(
            env.obstacles,
            env.count,
            env.pos,
            env.goals,
            status,
            env.active,
            env.goal_maps,
            env.move_costs,
            self._elapsed + self._base,
            self.rng.random((b, n, 5)),
            actions,
            values,
            self._scratch[0],
            self._scratch[1],
        )
        _, ranking = rank_actions(values, obs.valid)
        return actions, ranking
