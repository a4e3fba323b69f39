"""LaCAM, the search-based MAPF planner (Okumura, AAAI 2023), with LaCAM*'s refinement
(IJCAI 2023), for one-shot MAPF under the `stay` goal rule: a plan that brings every agent
onto its goal at the same step.

PIBT alone decides one step at a time and can cycle for ever near the end of a one-shot
episode (agents on their goals pushing each other off). LaCAM searches over configurations
(where every agent stands) depth first, generating each successor with PIBT, and remembers
every configuration it has seen; from a configuration it has seen it goes back instead of
round again. To leave a configuration in a new way it fixes the moves of the first agents of
its order one by one (the "constraints", a breadth-first tree per configuration: agent 0's
five choices, then agent 1's for each, ...) and lets PIBT plan the rest. The search is
complete: on a solvable instance it finds a plan given time, and it proves an instance
unsolvable by running out of configurations. The refinement keeps every move between
configurations it has seen and goes on after the first plan, so the plan returned is the
shortest chain of those moves (the number of steps is the cost here, not LaCAM*'s sum of
costs: success within POGEMA's horizon is what counts).

Details where the papers leave a choice (mostly as Okumura's code takes them): a
configuration's agents are ordered by PIBT's priorities (+1 for each configuration off the
goal, back to the fraction on it; the fraction from the start's distance, ties by a seeded
permutation); each agent's candidates are its cell and its neighbours, sorted by distance to
its goal with seeded random ties; the generator is PIBT with swap (LaCAM*'s), the same
`pibt_search` as the env's shield; a successor with two agents on one cell or a swap (which
the constraints can force) is dropped. Moves follow the env's rules: following and
rotations are allowed, swaps and shared cells not (docs/env.md "Conflicts"). docs/pogema.md,
"LaCAM", says how it is played and how it compares.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from poaql_dist.env.pibt_kernels import PIBT_SWAP, goal_distance, pibt_search
from poaql_dist.env.rules import MOVING


def neighbour_table(obstacles: np.ndarray) -> np.ndarray:
    """int64 [H*W, 4]: the free cell up, down, left, right of each cell (-1: wall or edge)."""
    h, w = obstacles.shape
    free = ~obstacles.reshape(-1)
    cells = np.arange(h * w)
    r, c = cells // w, cells % w
    out = np.full((h * w, 4), -1, dtype=np.int64)
    for d, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
        rr, cc = r + dr, c + dc
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        target = np.where(inside, rr * w + cc, 0)
        out[:, d] = np.where(inside & free[target] & free, target, -1)
    return out


@njit(cache=True)
def _candidates(q_from, maps, nbrs, noise, cand, ncand) -> None:
    """cand[i, :ncand[i]]: agent i's cell and free neighbours, nearest to its goal first,
    ties in the order of noise[i] (a random key per slot)."""
    for i in range(q_from.shape[0]):
        v = q_from[i]
        cand[i, 0] = v
        m = 1
        for d in range(4):
            if nbrs[v, d] >= 0:
                cand[i, m] = nbrs[v, d]
                m += 1
        ncand[i] = m
        # Insertion sort by (distance, noise); five entries at most.
        for k in range(1, m):
            u = cand[i, k]
            key_d, key_n = goal_distance(maps, i, u), noise[i, k]
            j = k
            while j > 0:
                p = cand[i, j - 1]
                dp, np_ = goal_distance(maps, i, p), noise[i, j - 1]
                if dp < key_d or (dp == key_d and np_ <= key_n):
                    break
                cand[i, j] = p
                noise[i, j] = np_
                j -= 1
            cand[i, j] = u
            noise[i, j] = key_n


@njit(cache=True)
def configure(
    q_from, order, who, where, maps, nbrs, noise, q_to, scratch, width
) -> bool:  # fmt: skip
    """LaCAM's configuration generator: q_to [N] from q_from [N] with the agents `who` moved
    to `where` (the constraints) and PIBT with swap (pibt_kernels.pibt_search, LaCAM*'s
    generator) in `order` for the rest. False when the result has two agents on one cell or
    a swap (constraints can force either: one constraint a shared cell, two a swap; PIBT
    avoids both itself). scratch
    = (occ_now, occ_next, seen [H*W] of -1, returned so; cand [N, 5], ncand [N], stack
    [N, 3], status [N] of MOVING, partner [N], way [N])."""
    occ_now, occ_next, seen, cand, ncand, stack, status, partner, way = scratch
    n = q_from.shape[0]
    for i in range(n):
        occ_now[q_from[i]] = i
        q_to[i] = -1
        partner[i] = -1
        way[i] = -1
    _candidates(q_from, maps, nbrs, noise, cand, ncand)
    ok = True
    for k in range(who.shape[0]):
        i, v = who[k], where[k]
        if occ_next[v] >= 0:
            ok = False  # two constrained agents on one cell
            break
        q_to[i] = v
        occ_next[v] = i
    if ok:
        for k in range(n):
            i = order[k]
            if q_to[i] < 0:
                pibt_search(
                    i, q_from, cand, ncand, occ_now, occ_next, q_to, stack, PIBT_SWAP, status,
                    maps, width, partner, way,
                )  # fmt: skip
        for i in range(n):
            v = q_to[i]
            if v < 0 or seen[v] >= 0:
                ok = False
                break
            seen[v] = i
            j = occ_now[v]
            if j >= 0 and j != i and q_to[j] == q_from[i]:
                ok = False  # a swap
                break
    for i in range(n):
        occ_now[q_from[i]] = -1
        if q_to[i] >= 0:
            seen[q_to[i]] = -1
        for m in range(ncand[i]):
            occ_next[cand[i, m]] = -1
    return ok


# --------------------------------------------------------------------------------------------
# The high-level search in compiled code (a Python loop managed 5,000 configurations a second,
# too few for POGEMA's mazes). Every structure is an array of `_Pools`, grown by the caller
# when `_run` says one is full; the search runs in slices of iterations so that the caller
# can stop it on time (numba has no clock).
RUNNING, FOUND, EXHAUSTED, FULL = 0, 1, 2, 3
RESTART = 0.001  # the chance that a configuration seen again sends the search back to the start
_NODES, _LOWS, _TOP, _STATUS, _GOAL, _EDGES, _POOL = 0, 1, 2, 3, 4, 5, 6
POOL_LOWS, POOL_NODES, POOL_STACK, POOL_EDGES = 0, 1, 2, 3


@njit(cache=True)
def _hash(config) -> np.int64:
    """FNV-1a over the cells, in int64 (the products wrap)."""
    h = np.int64(-3750763034362895579)
    for v in config:
        h = (h ^ np.int64(v)) * np.int64(1099511628211)
    return h


@njit(cache=True)
def _find(configs, slots, config) -> tuple[int, int]:
    """(node holding `config` or -1, the hash slot where it is or would go)."""
    mask = slots.shape[0] - 1
    at = _hash(config) & mask
    while slots[at] >= 0:
        node = slots[at]
        same = True
        for i in range(config.shape[0]):
            if configs[node, i] != config[i]:
                same = False
                break
        if same:
            return node, at
        at = (at + 1) & mask
    return -1, at


@njit(cache=True)
def _add_low(c, parent, who, where, depth, low) -> int:
    """A new constraint (low-level node) in the pool (`_run` made room for it)."""
    k = c[_LOWS]
    low[k, 0], low[k, 1], low[k, 2], low[k, 3], low[k, 4] = parent, who, where, depth, -1
    c[_LOWS] = k + 1
    return k


@njit(cache=True)
def _enqueue(node, k, head, tail, low) -> None:
    if tail[node] < 0:
        head[node] = k
    else:
        low[tail[node], 4] = k
    tail[node] = k


@njit(cache=True)
def _link(h, v, c, steps, parent, edges, edge_head, queue, queued) -> None:
    """Record the move h -> v between configurations, and once a plan is held, if the move
    gives v a shorter way from the start, take it and pass the saving on through the moves
    known from v (LaCAM*'s rewiring, with the number of steps as the cost): the plan is then
    the shortest chain of the moves the search has seen, not the first chain it stumbled
    on."""
    e = edge_head[h]
    if e < 0 or edges[e, 0] != v:  # a move seen just before is not kept twice (the list is
        k = c[_EDGES]  # not searched: a configuration has hundreds of ways out)
        edges[k, 0], edges[k, 1] = v, edge_head[h]
        edge_head[h] = k
        c[_EDGES] = k + 1
    if c[_GOAL] < 0 or steps[h] + 1 >= steps[v]:
        return  # before the first plan the moves are only kept (`_shortest_ways` reads them)
    steps[v], parent[v] = steps[h] + 1, h
    size = queue.shape[0]
    first, count = 0, 1
    queue[0], queued[v] = v, True
    while count > 0:
        u = queue[first]
        first = first + 1 if first + 1 < size else 0
        count -= 1
        queued[u] = False
        e = edge_head[u]
        while e >= 0:
            w = edges[e, 0]
            if steps[u] + 1 < steps[w]:
                steps[w], parent[w] = steps[u] + 1, u
                if not queued[w]:
                    last = first + count
                    queue[last - size if last >= size else last] = w
                    queued[w] = True
                    count += 1
            e = edges[e, 1]


@njit(cache=True)
def _shortest_ways(count, steps, parent, edges, edge_head, queue) -> None:
    """Steps from the start and parents of nodes 0 .. count - 1 over every move kept: a
    breadth-first search, once, when the first plan is found (rewiring each shorter way as
    it turned up before then cost more than the search itself)."""
    steps[:count] = np.iinfo(np.int64).max
    steps[0] = 0
    queue[0] = 0
    first, last = 0, 1
    while first < last:
        u = queue[first]
        first += 1
        e = edge_head[u]
        while e >= 0:
            w = edges[e, 0]
            if steps[w] == np.iinfo(np.int64).max:
                steps[w], parent[w] = steps[u] + 1, u
                queue[last] = w
                last += 1
            e = edges[e, 1]


@njit(cache=True)
def _order(priority, out) -> np.ndarray:
    """The agents by descending priority (ties by index): an insertion sort while few, an
    argsort beyond."""
    n = priority.shape[0]
    if n > 32:
        out[:] = np.argsort(-priority, kind="mergesort")
        return out
    for k in range(n):
        j = k
        while j > 0 and priority[out[j - 1]] < priority[k]:
            out[j] = out[j - 1]
            j -= 1
        out[j] = k
    return out


@njit(cache=True)
def _run(
    c, configs, priority, head, tail, low, slots, stack, goals, nbrs, maps,
    q_to, scratch, width, links, bound, refine, iterations,
) -> None:  # fmt: skip
    """Up to `iterations` of LaCAM from the state in the arrays (c: the counters). Pools:
    configs [H, N], priority [H, N], head / tail [H] (each node's queue of constraints), low
    [L, 5] (parent, who, where, depth, next in the queue), slots (the hash table of
    configurations, a power of two > H), stack [S] (OPEN), links (`_Pools.links`: each
    node's steps from the start and parent among them), bound [H] (each configuration's
    farthest agent from its goal). With `refine` the search goes on past the first plan.
    Sets c[_STATUS] (and c[_POOL] when a pool is full)."""
    n = goals.shape[0]
    who = np.empty(n, dtype=np.int64)
    where = np.empty(n, dtype=np.int64)
    moves = np.empty(5, dtype=np.int64)
    noise = np.empty((n, 5))
    order_buf = np.empty(n, dtype=np.int64)
    for _ in range(iterations):
        top = c[_TOP]
        if top == 0:
            c[_STATUS] = EXHAUSTED
            return
        # Room for what one iteration may add, checked before it changes anything, so the
        # caller can grow a pool and call again.
        for pool, used, more, size in (
            (POOL_LOWS, c[_LOWS], 6, low.shape[0]),
            (POOL_NODES, c[_NODES], 1, configs.shape[0]),
            (POOL_STACK, top, 1, stack.shape[0]),
            (POOL_EDGES, c[_EDGES], 1, links[2].shape[0]),
        ):
            if used + more > size:
                c[_STATUS], c[_POOL] = FULL, pool
                return
        h = stack[top - 1]
        at_goal = True
        for i in range(n):
            if configs[h, i] != goals[i]:
                at_goal = False
                break
        steps = links[0]
        if at_goal:
            if c[_GOAL] < 0:
                c[_GOAL] = h
                _shortest_ways(c[_NODES], links[0], links[1], links[2], links[3], links[4])
            if not refine or steps[h] <= bound[0]:
                c[_STATUS] = FOUND  # the first plan, or one as short as the bound: done
                return
            c[_TOP] = top - 1  # refining: look for shorter ways to it elsewhere
            continue
        goal = c[_GOAL]
        if goal >= 0 and steps[h] + bound[h] >= steps[goal]:
            c[_TOP] = top - 1  # nothing through h can be shorter than the plan held
            continue
        k = head[h]
        if k < 0:
            c[_TOP] = top - 1  # every way out of h tried
            continue
        head[h] = low[k, 4]
        if head[h] < 0:
            tail[h] = -1
        order = _order(priority[h], order_buf)
        depth = low[k, 3]
        if depth < n:  # grow h's tree: the next agent of its order, each of its moves
            i = order[depth]
            v = configs[h, i]
            m = 1
            moves[0] = v
            for d in range(4):
                if nbrs[v, d] >= 0:
                    moves[m] = nbrs[v, d]
                    m += 1
            for a in range(m - 1, 0, -1):  # shuffled
                b = np.random.randint(0, a + 1)  # noqa: NPY002 (numba's own state)
                moves[a], moves[b] = moves[b], moves[a]
            for a in range(m):
                _enqueue(h, _add_low(c, k, i, moves[a], depth + 1, low), head, tail, low)
        walk = k
        nc = 0
        while low[walk, 3] > 0:
            who[nc], where[nc] = low[walk, 1], low[walk, 2]
            nc += 1
            walk = low[walk, 0]
        for i in range(n):
            for m in range(5):
                noise[i, m] = np.random.random()  # noqa: NPY002 (numba's own state)
        if not configure(
            configs[h], order, who[:nc], where[:nc], maps, nbrs, noise, q_to, scratch, width
        ):  # fmt: skip
            continue
        known, at = _find(configs, slots, q_to)
        if known >= 0:
            _link(h, known, c, *links)
        else:
            known = c[_NODES]
            c[_NODES] = known + 1
            configs[known] = q_to
            links[1][known] = h  # its parent
            links[0][known] = links[0][h] + 1
            links[3][known] = -1
            far = 0
            for i in range(n):
                far = max(far, goal_distance(maps, i, q_to[i]))
            bound[known] = far
            _link(h, known, c, *links)
            # LaCAM's priorities, PIBT's: +1 for each configuration an agent is off its
            # goal, back to the fraction on it.
            for i in range(n):
                p = priority[h, i]
                priority[known, i] = p + 1.0 if q_to[i] != goals[i] else p - np.floor(p)
            head[known], tail[known] = -1, -1
            _enqueue(known, _add_low(c, -1, -1, -1, 0, low), head, tail, low)
            slots[at] = known
        if known != c[_NODES] - 1 and np.random.random() < RESTART:  # noqa: NPY002
            known = 0  # seen: now and then start again from the start (LaCAM*)
        stack[top] = known  # new, or seen: then go back there rather than round again
        c[_TOP] = top + 1


@njit(cache=True)
def _seed(seed: int) -> None:
    """Seed the random state compiled code draws from: numba keeps its own, apart from
    numpy's, and reads the legacy `np.random` calls from it (a Generator object would have to
    be threaded through every kernel)."""
    np.random.seed(seed)  # noqa: NPY002


@dataclass(frozen=True)
class SearchResult:
    """What `lacam` found: `plan` [T + 1, N] flat cells (row 0 the start, the last all on
    their goals), or None with `exhausted` True (unsolvable: every configuration was tried)
    or False (out of time or memory)."""

    plan: np.ndarray | None
    exhausted: bool
    nodes: int
    seconds: float
    steps: int | None = None
    """The plan's length in steps (None without a plan)."""


@njit(cache=True)
def _rehash(configs, count, slots) -> None:
    """slots (all -1) filled with nodes 0 .. count - 1."""
    for node in range(count):
        _, at = _find(configs, slots, configs[node])
        slots[at] = node


def _grown(a: np.ndarray, used: int, fill: int | None = None) -> np.ndarray:
    """`a` at twice its length, its first `used` entries kept (the rest `fill` or empty)."""
    shape = (2 * a.shape[0], *a.shape[1:])
    out = np.empty(shape, dtype=a.dtype) if fill is None else np.full(shape, fill, a.dtype)
    out[:used] = a[:used]
    return out


class _Pools:
    """The search's arrays, each grown twice over when `_run` runs out of room."""

    def __init__(self, n: int, nodes: int) -> None:
        self.configs = np.empty((nodes, n), dtype=np.int32)
        self.priority = np.empty((nodes, n), dtype=np.float64)  # whole steps + a fraction
        self.head = np.full(nodes, -1, dtype=np.int64)
        self.tail = np.full(nodes, -1, dtype=np.int64)
        self.bound = np.empty(nodes, dtype=np.int64)
        # links: (steps from the start, parent, moves [E, 2] (to, next), each node's first
        # move, the rewiring's queue and its flags)
        self.steps = np.zeros(nodes, dtype=np.int64)
        self.parent = np.full(nodes, -1, dtype=np.int64)
        self.edges = np.empty((4 * nodes, 2), dtype=np.int64)
        self.edge_head = np.full(nodes, -1, dtype=np.int64)
        self.queue = np.empty(nodes, dtype=np.int64)
        self.queued = np.zeros(nodes, dtype=np.bool_)
        self.low = np.empty((6 * nodes, 5), dtype=np.int32)
        self.stack = np.empty(4 * nodes, dtype=np.int64)
        self.slots = np.full(1 << int(np.ceil(np.log2(2 * nodes))), -1, dtype=np.int64)

    def nbytes(self) -> int:
        return sum(a.nbytes for a in vars(self).values())

    def links(self) -> tuple[np.ndarray, ...]:
        return (self.steps, self.parent, self.edges, self.edge_head, self.queue, self.queued)

    def grow(self, pool: int, c: np.ndarray) -> None:
        if pool == POOL_LOWS:
            self.low = _grown(self.low, int(c[_LOWS]))
        elif pool == POOL_STACK:
            self.stack = _grown(self.stack, int(c[_TOP]))
        elif pool == POOL_EDGES:
            self.edges = _grown(self.edges, int(c[_EDGES]))
        else:
            used = int(c[_NODES])
            for name, fill in (("configs", None), ("priority", None), ("head", -1),
                               ("tail", -1), ("bound", None), ("steps", 0), ("parent", -1),
                               ("edge_head", -1), ("queue", None), ("queued", False)):  # fmt: skip
                setattr(self, name, _grown(getattr(self, name), used, fill))
            self.slots = np.full(2 * self.slots.shape[0], -1, dtype=np.int64)
            _rehash(self.configs, used, self.slots)


def lacam(
    nbrs: np.ndarray,
    width: int,
    maps: tuple[np.ndarray, np.ndarray, np.ndarray],
    starts: np.ndarray,
    goals: np.ndarray,
    seed: int = 0,
    seconds: float = 10.0,
    memory_mb: int = 2048,
    refine: bool = True,
) -> SearchResult:
    """A plan for agents from flat cells `starts` [N] to `goals` [N] on the map of `nbrs`
    (`neighbour_table` of a map `width` wide), distances by `maps` (the env's goal maps:
    (table, cells, rows), read by pibt_kernels.goal_distance; they must be step counts, the
    refinement's bound reads them), within `seconds` and
    `memory_mb` of pools (they start small and double as the search needs).
    With `refine` the search goes on after its first plan (LaCAM*'s anytime search, with
    the number of steps as the cost) until `seconds`, the end of the search, or a plan as
    short as the farthest agent's distance."""
    begin = time.perf_counter()
    n = int(starts.shape[0])
    table, cells, rows = maps
    starts = np.ascontiguousarray(starts, dtype=np.int64)
    goals = np.ascontiguousarray(goals, dtype=np.int64)
    pools = _Pools(n, 4096)
    c = np.zeros(7, dtype=np.int64)
    c[_GOAL] = -1
    rng = np.random.default_rng(seed)
    _seed(int(rng.integers(2**31)))
    dist = table[rows[:n], cells[starts]].astype(np.float64)
    pools.configs[0] = starts
    far = float(dist.max(initial=0.0))
    pools.priority[0] = (dist + rng.permutation(n) / max(n, 1)) / (far + 2.0)
    pools.bound[0] = int(far)
    c[_NODES] = 1
    _enqueue(0, _add_low(c, -1, -1, -1, 0, pools.low), pools.head, pools.tail, pools.low)
    _rehash(pools.configs, 1, pools.slots)
    pools.stack[0], c[_TOP] = 0, 1
    size = nbrs.shape[0]
    scratch = (
        np.full(size, -1, dtype=np.int64), np.full(size, -1, dtype=np.int64),
        np.full(size, -1, dtype=np.int64), np.empty((n, 5), dtype=np.int64),
        np.empty(n, dtype=np.int64), np.empty((n, 3), dtype=np.int64),
        np.full(n, MOVING, dtype=np.int8), np.empty(n, dtype=np.int64),
        np.empty(n, dtype=np.int64),
    )  # fmt: skip
    q_to = np.empty(n, dtype=np.int64)
    while time.perf_counter() - begin < seconds:
        p = pools
        _run(c, p.configs, p.priority, p.head, p.tail, p.low, p.slots, p.stack,
             goals, nbrs, maps, q_to, scratch, width, p.links(), p.bound, refine, 2000)  # fmt: skip
        if c[_STATUS] != FULL:
            if c[_STATUS] != RUNNING:
                break
            continue
        if pools.nbytes() * 2 > memory_mb * 2**20:
            break  # out of memory: the plan held, if any
        pools.grow(int(c[_POOL]), c)
        c[_STATUS] = RUNNING
    took = time.perf_counter() - begin
    if c[_GOAL] < 0:
        return SearchResult(None, c[_STATUS] == EXHAUSTED, int(c[_NODES]), took)
    path = []
    walk = int(c[_GOAL])
    while walk >= 0:
        path.append(pools.configs[walk].astype(np.int64))
        walk = int(pools.parent[walk])
    return SearchResult(np.stack(path[::-1]), False, int(c[_NODES]), took, len(path) - 1)
