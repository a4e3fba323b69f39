"""Guidance: move costs that follow traffic, and goal distances over them (issue 32).

A guidance gives every free cell a cost for leaving it in each of the four directions (1 for
a move with the traffic, more against it); an agent's goal distance is then the cheapest
sum of move costs to its goal instead of the number of moves. The LoRR winners and SILLM plan
over such guidance graphs; here one hand-made pattern is offered:

- `crisscross`: one-way streets in a grid city. Moves east are with the traffic on even rows
  and west on odd rows, south on even columns and north on odd columns (rows and columns
  counted in bands of `env.guidance_period` lines); a move against it costs
  `env.guidance_weight` (an integer >= 2), so no cell is cut off, only made dearer to reach
  against the flow. The period matters where a map's aisles repeat with a stride: on LoRR's
  sortation_large the passages through the rows of chutes are every other column, so period 1
  sends them all north; period 3 alternates them on both LoRR maps (docs/fleet.md).

Everything that reads goal distances reads the guided ones: the PIBT policy ranks a move by
cost(v -> u) - 1 + d(u, goal) (stop by d(v, goal)), and the observation's `goal_dist` holds
that same sum for the four moves, so the cost-to-go heuristic of a learned policy follows the
guidance too (docs/env.md "Guidance"). Without guidance every cost is 1 and both are today's
BFS distances. The shield's PIBT rules (`pibt_lead`, swap) and the greedy policy keep reading
the plain distance table.

The distances come from Dial's algorithm (Dijkstra with a ring of buckets, the costs being
small integers), run backwards from the goal over the reversed moves.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from poaql_dist.env.config import CRISSCROSS, GUIDANCES, NO_GUIDANCE
from poaql_dist.env.distances import store_row

# Directions in the order of rules.ACTION_DELTAS: up, down, left, right.
_UP, _DOWN, _LEFT, _RIGHT = 0, 1, 2, 3


def move_costs(obstacles: np.ndarray, guidance: str, weight: int, period: int = 1) -> np.ndarray:
    """int16 [H, W, 4]: the cost of leaving each cell up, down, left, right (1 everywhere
    under `none`; a move off the grid or onto an obstacle is never taken, its cost unused).
    `period`: rows r and columns c take their direction from the parity of r // period and
    c // period (1: every other line; larger periods give bands of lines one way)."""
    h, w = obstacles.shape
    costs = np.ones((h, w, 4), dtype=np.int16)
    if guidance == NO_GUIDANCE:
        return costs
    if guidance != CRISSCROSS:
        raise ValueError(f"env.guidance must be one of {GUIDANCES}, got {guidance!r}")
    even_row = ((np.arange(h) // period) % 2 == 0)[:, None]
    even_col = ((np.arange(w) // period) % 2 == 0)[None, :]
    costs[..., _RIGHT] = np.where(even_row, 1, weight)
    costs[..., _LEFT] = np.where(even_row, weight, 1)
    costs[..., _DOWN] = np.where(even_col, 1, weight)
    costs[..., _UP] = np.where(even_col, weight, 1)
    return costs


def padded_costs(costs: np.ndarray) -> np.ndarray:
    """int32 [(H + 2) * (W + 2), 4]: `costs` on the distance cache's padded grid."""
    h, w, _ = costs.shape
    out = np.ones((h + 2, w + 2, 4), dtype=np.int32)
    out[1:-1, 1:-1] = costs
    return out.reshape(-1, 4)


@njit(cache=True)
def dial_row(
    table: np.ndarray,
    slot: int,
    source: int,
    template: np.ndarray,
    padded_free: np.ndarray,
    padded_width: int,
    costs: np.ndarray,
    dist: np.ndarray,
    buckets: np.ndarray,
    filled: np.ndarray,
) -> None:
    """The guided distance of every padded cell to goal `source` (template: -1 free, -2
    blocked; costs [cells, 4] of leaving a cell up, down, left, right), gathered into
    table[slot] over padded_free, saturated at 32,767. buckets [C + 1, 4 cells] and filled
    [C + 1] are scratch for the ring (C the largest cost)."""
    ring = buckets.shape[0]
    dist[:] = template
    for k in range(ring):
        filled[k] = 0
    dist[source] = 0
    buckets[0, 0] = source
    filled[0] = 1
    pending = 1
    level = 0
    steps = (-padded_width, padded_width, -1, 1)  # up, down, left, right from u
    while pending > 0:
        b = level % ring
        k = 0
        while k < filled[b]:  # moves cost >= 1: nothing joins this level while it runs
            u = buckets[b, k]
            k += 1
            if dist[u] != level:  # a stale entry: u was reached cheaper since
                continue
            for d in range(4):
                v = u + steps[d]
                if dist[v] == -2:
                    continue
                # v reaches u by the opposite move: v -> u goes down when u is above v.
                back = 1 if d == 0 else (0 if d == 1 else (3 if d == 2 else 2))
                new = level + costs[v, back]
                if dist[v] == -1 or new < dist[v]:
                    dist[v] = new
                    nb = new % ring
                    buckets[nb, filled[nb]] = v
                    filled[nb] += 1
                    pending += 1
        pending -= filled[b]
        filled[b] = 0
        level += 1
    store_row(table[slot], dist, padded_free)


@njit(cache=True, nogil=True)
def dial_rows(table, slots, sources, template, padded_free, padded_width, costs, ring):
    """`dial_row` for each (slot, source), `ring` (> the largest cost) buckets; releases
    the GIL, so threads run it side by side."""
    dist = np.empty(template.shape[0], dtype=np.int32)
    buckets = np.empty((ring, 4 * template.shape[0] + 1), dtype=np.int32)
    filled = np.zeros(ring, dtype=np.int64)
    for s in range(slots.shape[0]):
        dial_row(
            table, slots[s], sources[s], template, padded_free, padded_width, costs, dist,
            buckets, filled,
        )  # fmt: skip
