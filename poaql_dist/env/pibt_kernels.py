"""Numba kernels of PIBT: the search shared by the `pibt` conflict mode (the CS-PIBT shield,
`resolve_pibt`) and the PIBT reference policy (policies/pibt.py), and the shield's rules.

PIBT is Okumura et al., IJCAI 2019 / AIJ 2022. The shield's optional rules (docs/env.md, PIBT
mode) are bits of one `rules` integer, so the step kernel carries one argument for all:
- `PIBT_LEAD` (env.pibt_lead): the first moving agent takes its cells by distance (`goal_maps`).
- `PIBT_SWAP` (env.pibt_swap): PIBT with swap (Okumura, "Engineering LaCAM*", AAMAS 2024),
  for the dead ends where plain PIBT leaves a pushed agent trapped, adapted to idle agents.
- `PIBT_SWAP_RANKED` (env.pibt_swap_test = ranking): a moving agent ahead is swapped with
  only where its own ranking takes it into the pusher's cell (`_swap_required`).

Cells are flat indices r * width + c; `goal_maps` = (table int16 [S, F], cells int32 [H*W],
rows int32 [N]) are the distances to each agent's goal over obstacles only (BFS, or the
guided ones under env.guidance: env/guidance.py), agent i's at
cell v `table[rows[i], cells[v]]` (`goal_distance`; -1: obstacle or another component), as
env/distance_cache.py keeps them, one row per goal cell shared by the agents.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from poaql_dist.env.rules import ACTION_DELTAS, IDLE, LOAD, LOADING, MOVING, NUM_ACTIONS, STOP

_DELTAS = ACTION_DELTAS.copy()

PIBT_LEAD = 1
PIBT_SWAP = 2
PIBT_SWAP_RANKED = 4


def pibt_rules(lead: bool, swap: bool, ranked: bool = False) -> int:
    """The `rules` bits of the shield from the config's flags (`ranked`:
    env.pibt_swap_test = ranking, read only with `swap`)."""
    bits = (PIBT_LEAD if lead else 0) | (PIBT_SWAP if swap else 0)
    return bits | (PIBT_SWAP_RANKED if swap and ranked else 0)


@njit(cache=True)
def goal_distance(maps, i: int, v: int) -> int:
    """Distance from cell v to agent i's goal (maps = goal_maps), -1 unreachable."""
    f = maps[1][v]
    if f < 0:
        return -1
    return maps[0][maps[2][i], f]


# --------------------------------------------------------------------------------------------
# The swap rule's geometry (PIBT with swap). Two agents face each other: the pusher i wants
# the cell of the puller j. If pushing j along i's way ends in a dead end, PIBT fails forever
# (j cannot leave, i cannot pass); instead i steps back and pulls j after it until the pair
# reaches a cell with room to pass, where the usual push lets them by.
@njit(cache=True)
def _neighbor(v: int, a: int, width: int, size: int) -> int:
    """The cell that move `a` (0-3) leads to from v, or -1 outside the grid."""
    r, c = v // width + _DELTAS[a, 0], v % width + _DELTAS[a, 1]
    if r < 0 or c < 0 or c >= width or r * width >= size:
        return -1
    return r * width + c


@njit(cache=True)
def _degree(v: int, maps, i: int, width: int) -> int:
    """Free neighbours of v, as agent i's goal map sees them (its component)."""
    n = 0
    for a in range(4):
        u = _neighbor(v, a, width, maps[1].shape[0])
        if u >= 0 and goal_distance(maps, i, u) >= 0:
            n += 1
    return n


@njit(cache=True)
def _room(
    v: int, came_from: int, maps, a: int, occ_now: np.ndarray, status: np.ndarray, width: int
) -> tuple[int, int]:
    """How many cells a pair passing through v could step into (its free neighbours other than
    `came_from`, not counting a dead end held by an agent that is not moving: nobody will
    push that one out), and one of them (the last seen). Free cells are those of agent a's
    goal map."""
    n, other = 0, -1
    for m in range(4):
        u = _neighbor(v, m, width, maps[1].shape[0])
        if u < 0 or u == came_from or goal_distance(maps, a, u) < 0:
            continue
        j = occ_now[u]
        if j >= 0 and status[j] != MOVING and _degree(u, maps, a, width) == 1:
            continue
        n += 1
        other = u
    return n, other


@njit(cache=True)
def _swap_required(
    i: int,
    j: int,
    cur: np.ndarray,
    goal_maps,
    occ_now: np.ndarray,
    status: np.ndarray,
    width: int,
    cand: np.ndarray,
    ncand: np.ndarray,
    ranked: bool,
) -> bool:
    """Would pushing j along i's shortest way leave no room for either to pass? Walks the
    corridor ahead while i gets closer to its goal: a cell with two exits means j can step
    aside (no swap); a dead end means it cannot. A moving j must also want to come i's way
    (LaCAM*'s test, on the distance maps); with `ranked`, also by its own ranking (cand [N,
    <=5], j's cells best first, ncand [N] how many): LaCAM* ranks moves by the distances its
    test reads, the shield by a ranking (learned, guided, a plan) that may send j the other
    way, and then a swap drags back an agent that was leaving. An idle j has no way of its
    own, so the dead end decides."""
    if ranked and status[j] == MOVING and (ncand[j] == 0 or cand[j, 0] != cur[i]):
        return False  # before the walk: its answer could not make this True
    pusher, puller = cur[i], cur[j]
    dead_end = False
    while goal_distance(goal_maps, i, puller) < goal_distance(goal_maps, i, pusher):
        n, other = _room(puller, pusher, goal_maps, i, occ_now, status, width)
        if n >= 2:
            return False
        if n <= 0:
            dead_end = True
            break
        pusher, puller = puller, other
    if status[j] != MOVING:
        return dead_end
    dj_pusher, dj_puller = goal_distance(goal_maps, j, pusher), goal_distance(goal_maps, j, puller)
    di_pusher, di_puller = goal_distance(goal_maps, i, pusher), goal_distance(goal_maps, i, puller)
    return dj_pusher < dj_puller and (di_pusher == 0 or di_puller < di_pusher)


@njit(cache=True)
def _swap_possible(
    i: int,
    j: int,
    cur: np.ndarray,
    goal_maps,
    occ_now: np.ndarray,
    status: np.ndarray,
    width: int,
) -> bool:
    """Could i, stepping back with j pulled after it, reach a cell with room for both? Walks
    back from i's cell, away from j, until a cell with two exits (yes) or a dead end (no)."""
    pusher, puller = cur[j], cur[i]
    while puller != cur[j]:  # a ring of corridor cells leads back to j: no
        n, other = _room(puller, pusher, goal_maps, i, occ_now, status, width)
        if n >= 2:
            return True
        if n <= 0:
            return False
        pusher, puller = puller, other
    return False


@njit(cache=True)
def _sort_by_distance(i: int, cand: np.ndarray, ncand: np.ndarray, maps, a: int, far_first):
    """Stable insertion sort of agent i's candidate cells by the distance to agent a's goal
    (-1 unreachable: last), nearest first, or farthest first with `far_first`; equal
    distances keep their order (the ranking's)."""
    big = 1 << 30
    for k in range(1, ncand[i]):
        v = cand[i, k]
        dv = goal_distance(maps, a, v)
        d = dv if dv >= 0 else (-1 if far_first else big)
        m = k
        while m > 0:
            u = cand[i, m - 1]
            du = goal_distance(maps, a, u)
            du = du if du >= 0 else (-1 if far_first else big)
            if (du >= d) if far_first else (du <= d):
                break
            cand[i, m] = cand[i, m - 1]
            m -= 1
        cand[i, m] = v


# --------------------------------------------------------------------------------------------
@njit(cache=True)
def pibt_search(
    root: int,
    cur: np.ndarray,
    cand: np.ndarray,
    ncand: np.ndarray,
    occ_now: np.ndarray,
    occ_next: np.ndarray,
    nxt: np.ndarray,
    stack: np.ndarray,
    rules: int,
    status: np.ndarray,
    goal_maps: tuple[np.ndarray, np.ndarray, np.ndarray],
    width: int,
    partner: np.ndarray,
    way: np.ndarray,
) -> None:
    """PIBT(root, none) with an explicit stack instead of recursion. cur [N] flat cells; cand
    [N, <=5] candidate cells of each agent, best first, ncand [N] how many; occ_now / occ_next
    [H*W] who stands / will stand on a cell (-1 none); nxt [N] the planned cell (-1
    unplanned); stack [N, 3] scratch.

    Numba's on-disk cache of recursive functions segfaults (numba issue #6061), so the
    recursion PIBT(i, parent) is unrolled: a frame is (agent, parent, candidate index) in
    `stack` [N, 3]. Each agent is on the stack at most once (it reserves a cell before it
    pushes anyone, and only unplanned agents are pushed), so depth <= N.

    With `rules & PIBT_SWAP` (status [N], goal_maps, partner [N] and way [N] of -1,
    written), two additions, both at the moment an agent's frame opens:
    - a moving agent i whose best cell holds an unplanned j where a swap is required and
      possible (`_swap_required`, `_swap_possible`) orders its cells farthest from its goal
      first, and if it then takes its first one, j is pulled into i's cell (partner[i] = j);
    - an idle agent pushed on behalf of a moving agent m (way = m) orders its cells farthest
      from m's goal first: it steps out of m's way instead of running ahead of it.
    Without the bit, the other arguments are not read (the reference policy passes dummies).
    """
    swap = (rules & PIBT_SWAP) != 0
    ranked = (rules & PIBT_SWAP_RANKED) != 0
    stack[0, 0], stack[0, 1], stack[0, 2] = root, -1, 0
    depth = 1
    ret = -1  # what the frame just popped returned: -1 nothing, 0 failed, 1 succeeded
    while depth > 0:
        t = depth - 1
        i = stack[t, 0]  # stack[t, 1] is its pusher, whom the swap test below covers
        if ret == 1:
            if swap:
                _pull(i, stack[t, 2], cur, occ_next, nxt, partner)
            depth -= 1  # a child succeeded, so this agent keeps its reservation: success
            continue
        if ret == 0:
            stack[t, 2] += 1  # the child could not leave (it now holds the cell): next one
        elif swap and status[i] == MOVING and ncand[i] > 0 and cand[i, 0] != cur[i]:
            j = occ_now[cand[i, 0]]
            if (
                j >= 0
                and nxt[j] < 0
                and _swap_required(
                    i, j, cur, goal_maps, occ_now, status, width, cand, ncand, ranked
                )
                and _swap_possible(i, j, cur, goal_maps, occ_now, status, width)
            ):
                partner[i] = j
                _sort_by_distance(i, cand, ncand, goal_maps, i, True)
        ret = -1
        pushed = False
        while stack[t, 2] < ncand[i]:
            v = cand[i, stack[t, 2]]
            j = occ_now[v]
            if occ_next[v] >= 0 or (j >= 0 and j != i and nxt[j] == cur[i]):
                # Reserved, or a swap with the agent that moves into i's cell: the agent
                # pushing i, or one whose move was fixed before the search (LaCAM's
                # constraints, policies/lacam_search.py).
                stack[t, 2] += 1
                continue
            occ_next[v] = i
            nxt[i] = v
            if j >= 0 and j != i and nxt[j] < 0:
                stack[depth, 0], stack[depth, 1], stack[depth, 2] = j, i, 0
                depth += 1
                pushed = True
                if swap and status[j] == IDLE:
                    way[j] = i if status[i] == MOVING else way[i]
                    if way[j] >= 0:
                        _sort_by_distance(j, cand, ncand, goal_maps, way[j], True)
            else:
                ret = 1
            break
        if pushed:
            continue
        if ret != 1:  # no candidate left: stay put
            occ_next[cur[i]] = i
            nxt[i] = cur[i]
            ret = 0
        elif swap:
            _pull(i, stack[t, 2], cur, occ_next, nxt, partner)
        depth -= 1


@njit(cache=True)
def _pull(
    i: int, k: int, cur: np.ndarray, occ_next: np.ndarray, nxt: np.ndarray, partner: np.ndarray
) -> None:
    """After agent i secured its k-th cell: if it took its first (the step back of a swap),
    its partner, still unplanned, follows into i's cell, unless someone reserved it or that
    would be a swap of the two."""
    j = partner[i]
    if j < 0 or k != 0 or nxt[j] >= 0 or occ_next[cur[i]] >= 0 or nxt[i] == cur[j]:
        return
    nxt[j] = cur[i]
    occ_next[cur[i]] = j


@njit(cache=True)
def pibt_plan(
    order: np.ndarray,
    cur: np.ndarray,
    cand: np.ndarray,
    ncand: np.ndarray,
    occ_now: np.ndarray,
    occ_next: np.ndarray,
    nxt: np.ndarray,
    stack: np.ndarray,
    rules: int,
    status: np.ndarray,
    goal_maps: tuple[np.ndarray, np.ndarray, np.ndarray],
    width: int,
) -> None:
    """Run `pibt_search` from every agent not yet planned, in `order` (highest priority
    first), then return the scratch `occ_now` / `occ_next` to -1 (the cells of `cur`, `nxt`
    and `cand` are the only ones the search writes)."""
    n = cur.shape[0]
    partner = np.full(n, -1, dtype=np.int64)
    way = np.full(n, -1, dtype=np.int64)
    for k in range(order.shape[0]):
        i = order[k]
        if nxt[i] < 0:
            pibt_search(
                i, cur, cand, ncand, occ_now, occ_next, nxt, stack,
                rules, status, goal_maps, width, partner, way,
            )  # fmt: skip
    for i in range(n):
        occ_now[cur[i]] = -1
        occ_next[cur[i]] = -1
        for k in range(ncand[i]):
            occ_next[cand[i, k]] = -1


# --------------------------------------------------------------------------------------------
@njit(cache=True)
def resolve_pibt(
    pos: np.ndarray,
    status: np.ndarray,
    valid: np.ndarray,
    ranking: np.ndarray,
    tiebreak: np.ndarray,
    since: np.ndarray,
    width: int,
    act: np.ndarray,
    scratch: np.ndarray,
    goal_maps: tuple[np.ndarray, np.ndarray, np.ndarray],
    rules: int,
) -> None:
    """Mode 3 = pibt (CS-PIBT, Veerapaneni et al., ICAPS 2024): every agent's ranking of its
    valid actions is its preference order over cells (a move its target cell, stop and load
    its own cell, the first of the two it ranks), and PIBT's priority inheritance with
    backtracking turns them into a joint move with no vertex and no swap conflict.

    Fixed before planning (they cannot be pushed): loading agents, and moving agents whose
    best-ranked valid action is load (on their goal, about to start it). Then moving agents
    plan in decreasing priority, then idle agents. The priority is PIBT's: `since` [N], the
    steps since the agent's task began, then the per-episode `tiebreak` [N] in [0, 1) drawn
    by the env's generator (fixed for the episode, as PIBT's guarantee needs). In one-shot
    episodes every moving agent has been moving since the start, so `since` is equal for all
    and the tie-break alone orders them; in lifelong ones an agent that just got a new task
    goes last. An agent that stays executes its best-ranked staying action (stop or load).

    Rules of PIBT itself (docs/env.md): an idle agent (task done) keeps its cell unless
    pushed: its own cell is its first candidate, its ranked moves follow (the ways it may be
    pushed). Left to their rankings, idle agents wandered into the dead ends of mazes and
    filled them, where nothing can push them out. With `rules & PIBT_LEAD` (env.pibt_lead),
    the moving agent of highest priority that is free to move takes its cells in order of the
    distance to its goal (`goal_maps`, `goal_distance`, -1 unreachable; ties in its ranking's
    order): PIBT's guarantee that the first agent gets closer to its goal every step. With
    `rules & PIBT_SWAP` (env.pibt_swap): `pibt_search`'s swap and make-way rules. Writes
    `act` [N]; `scratch` [2, H*W] of -1 is restored.
    """
    n = pos.shape[0]
    occ_now, occ_next = scratch[0], scratch[1]
    cur = np.empty(n, dtype=np.int64)
    nxt = np.full(n, -1, dtype=np.int64)
    cand = np.empty((n, 5), dtype=np.int64)
    ncand = np.zeros(n, dtype=np.int64)
    stay = np.empty(n, dtype=np.int64)  # the staying action an agent executes if it stays
    stack = np.empty((n, 3), dtype=np.int64)
    order_key = np.empty(n, dtype=np.float64)
    for i in range(n):
        cur[i] = pos[i, 0] * width + pos[i, 1]
        occ_now[cur[i]] = i
    for i in range(n):
        stay[i] = LOAD if status[i] == LOADING else STOP
        stay_seen = False
        first = -1
        if status[i] == IDLE:  # hold the cell unless pushed (load is never valid when idle)
            cand[i, 0] = cur[i]
            ncand[i] = 1
            stay_seen = True
        for k in range(NUM_ACTIONS):
            a = ranking[i, k]
            if not valid[i, a]:
                continue
            if first < 0:
                first = a
            if a == STOP or a == LOAD:
                if stay_seen:
                    continue
                stay_seen = True
                stay[i] = a
                v = cur[i]
            else:
                v = (pos[i, 0] + _DELTAS[a, 0]) * width + pos[i, 1] + _DELTAS[a, 1]
            cand[i, ncand[i]] = v
            ncand[i] += 1
        if status[i] == LOADING or first == LOAD:
            nxt[i] = cur[i]
            occ_next[cur[i]] = i
        order_key[i] = -tiebreak[i]
    # Moving agents first, longest since their task began first, then by tie-break (larger
    # first); then idle ones. Two stable sorts, so that equal `since` leaves the tie-break's
    # order exactly as it is (no sum of the two that rounding could tie).
    by_tiebreak = np.argsort(order_key)
    for i in range(n):
        order_key[i] = (1e9 if status[i] == IDLE else 0.0) - since[i]
    order = by_tiebreak[np.argsort(order_key[by_tiebreak], kind="mergesort")]
    if rules & PIBT_LEAD:
        for k in range(n):  # the first moving agent in that order that is free to move
            i = order[k]
            if status[i] == MOVING and nxt[i] < 0:
                _sort_by_distance(i, cand, ncand, goal_maps, i, False)
                break
    pibt_plan(
        order, cur, cand, ncand, occ_now, occ_next, nxt, stack, rules, status, goal_maps, width
    )
    for i in range(n):
        # The executed action is the move onto the planned cell (the swap rule may reorder an
        # agent's cells, so they are read back by geometry, not by position in its list).
        act[i] = stay[i]
        if nxt[i] != cur[i]:
            for a in range(4):
                v = (pos[i, 0] + _DELTAS[a, 0]) * width + pos[i, 1] + _DELTAS[a, 1]
                if valid[i, a] and v == nxt[i]:
                    act[i] = a
