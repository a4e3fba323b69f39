"""Guidance: move costs that follow traffic, and goal distances over them (issue 32).

A guidance gives every free cell a cost for leaving it in each of the four directions (1 for
a move with the traffic, more against it); an agent's goal distance is then the cheapest
sum of move costs to its goal instead of the number of moves. The LoRR winners and SILLM plan
over such guidance graphs; here one hand-made pattern is offered:

- `crisscross`: one-way streets in a grid city. Moves east are with the traffic on even rows
  and west on odd rows, south on even columns and north on odd columns (rows and columns
  counted in bands of `env.guidance_period` lines, columns in bands of
  `env.guidance_column_period` where it is set); a move against it costs
  `env.guidance_weight` (an integer >= 2), so no cell is cut off, only made dearer to reach
  against the flow. The period matters where a map's aisles repeat with a stride: on LoRR's
  sortation_large the passages through the rows of chutes are every other column, so period 1
  sends them all north and period 2 alternates them; on warehouse_large the aisle columns
  are every fourth column, so period 4 alternates them and period 3 sends two of every three
  north (docs/fleet.md).

Everything that reads goal distances reads the guided ones: the PIBT policy ranks a move by
cost(v -> u) - 1 + d(u, goal) (stop by d(v, goal)), and the observation's `goal_dist` holds
that same sum for the four moves, so the cost-to-go heuristic of a learned policy follows the
guidance too (docs/env.md "Guidance"). Without guidance every cost is 1 and both are today's
BFS distances. The shield's PIBT rules (`pibt_lead`, swap) and the greedy policy read the
guided distances as they read the BFS ones: they see no move cost.

The distances come from Dial's algorithm (Dijkstra with a ring of buckets, the costs being
small integers), run backwards from the goal over the reversed moves, each cell holding the
costs of its four incoming moves (`incoming_costs`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from poaql_dist.env.config import CRISSCROSS, GUIDANCES, MAX_GUIDANCE_WEIGHT, NO_GUIDANCE
from poaql_dist.env.distances import store_row

# Directions in the order of rules.ACTION_DELTAS: up, down, left, right.
_UP, _DOWN, _LEFT, _RIGHT = 0, 1, 2, 3
_BLOCKED = -2  # the distance cache's template value of a blocked padded cell


def move_costs(
    obstacles: np.ndarray, guidance: str, weight: int, period: int = 1, column_period: int = 0
) -> np.ndarray:
    """int16 [H, W, 4]: the cost of leaving each cell up, down, left, right (1 everywhere
    under `none`; a move off the grid or onto an obstacle is never taken, its cost unused).
    `period`: rows r and columns c take their direction from the parity of r // period and
    c // column_period (1: every other line; larger periods give bands of lines one way);
    `column_period` 0 is `period`."""
    h, w = obstacles.shape
    costs = np.ones((h, w, 4), dtype=np.int16)
    if guidance == NO_GUIDANCE:
        return costs
    if guidance != CRISSCROSS:
        raise ValueError(f"env.guidance must be one of {GUIDANCES}, got {guidance!r}")
    if not 2 <= weight <= MAX_GUIDANCE_WEIGHT:
        raise ValueError(f"guidance weight must be from 2 to {MAX_GUIDANCE_WEIGHT}, got {weight}")
    even_row = ((np.arange(h) // period) % 2 == 0)[:, None]
    even_col = ((np.arange(w) // (column_period or period)) % 2 == 0)[None, :]
    costs[..., _RIGHT] = np.where(even_row, 1, weight)
    costs[..., _LEFT] = np.where(even_row, weight, 1)
    costs[..., _DOWN] = np.where(even_col, 1, weight)
    costs[..., _UP] = np.where(even_col, weight, 1)
    return costs


def incoming_costs(
    costs: np.ndarray, template: np.ndarray, padded_width: int, weight: int
) -> np.ndarray:
    """int8 [(H + 2) * (W + 2) * 4]: for each cell u of the distance cache's padded grid and
    direction d (up, down, left, right), the cost of the move from u's neighbour in direction
    d into u; 0 where u or that neighbour is blocked. The search runs backwards from the
    goal, so it reads these four costs beside u (one cache line) instead of one scattered
    cost at each neighbour; int8 because a cost is at most MAX_GUIDANCE_WEIGHT. `costs`
    (move_costs) must be 1 or `weight` everywhere: `dial_rows` keeps a bucket for each."""
    if not np.isin(costs, (1, weight)).all():
        raise ValueError(f"guided move costs must be 1 or the weight {weight}")
    h, w, _ = costs.shape
    padded = np.ones((h + 2, w + 2, 4), dtype=np.int8)
    padded[1:-1, 1:-1] = costs
    leave = padded.reshape(-1, 4)
    free = template != _BLOCKED
    n = template.shape[0]
    out = np.zeros((n, 4), dtype=np.int8)
    cells = np.flatnonzero(free)
    # The neighbour above u enters u by moving down, and so on.
    for d, (step, back) in enumerate(((-padded_width, _DOWN), (padded_width, _UP),
                                      (-1, _RIGHT), (1, _LEFT))):  # fmt: skip
        v = cells + step
        ok = free[v]
        out[cells[ok], d] = leave[v[ok], back]
    return out.reshape(-1)


@njit(cache=True, nogil=True)
def dial_rows(table, slots, sources, template, padded_free, padded_width, incoming, weight):
    """The guided distance of every padded cell to each goal sources[s] (template: -1 free,
    -2 blocked; incoming: `incoming_costs`, every cost 1 or `weight`), gathered into
    table[slots[s]] over padded_free by `store_row` (as the BFS rows are). Dial's algorithm: a ring of
    weight + 1 FIFO buckets, one per distance modulo the ring; a level fills only the
    buckets one and `weight` ahead, so their counts stay in registers while it runs.
    Releases the GIL, so threads run it side by side."""
    n = incoming.shape[0] // 4
    ring = weight + 1
    dist = np.empty(n, dtype=np.int32)
    cap = 4 * n + 1  # a cell enters a bucket at most once per neighbour
    buckets = np.empty(ring * cap, dtype=np.int32)
    filled = np.zeros(ring, dtype=np.int64)
    for s in range(slots.shape[0]):
        dist[:] = template
        filled[:] = 0
        dist[sources[s]] = 0
        buckets[0] = sources[s]
        filled[0] = 1
        pending = 1
        level = 0
        b = 0  # level's bucket: level modulo the ring
        while pending > 0:
            b1 = b + 1 if b + 1 < ring else 0
            bw = b + weight - ring if b + weight >= ring else b + weight
            f1, fw = filled[b1], filled[bw]
            for k in range(filled[b]):  # moves cost >= 1: nothing joins this level
                u = buckets[b * cap + k]
                if dist[u] != level:  # a stale entry: u was reached cheaper since
                    continue
                for d in range(4):
                    c = incoming[4 * u + d]
                    if c == 0:
                        continue
                    v = (
                        u - padded_width
                        if d == 0
                        else (u + padded_width if d == 1 else (u - 1 if d == 2 else u + 1))
                    )
                    if dist[v] < 0 or level + c < dist[v]:  # unseen (c > 0: v is free)
                        dist[v] = level + c
                        if c == 1:
                            buckets[b1 * cap + f1] = v
                            f1 += 1
                        else:
                            buckets[bw * cap + fw] = v
                            fw += 1
            filled[b1], filled[bw] = f1, fw
            filled[b] = 0
            pending = 0
            for r in range(ring):
                pending += filled[r]
            level += 1
            b = b1
        store_row(table[slots[s]], dist, padded_free)
