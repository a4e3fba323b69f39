"""From action values to proposals and rankings, shared by every policy (docs/semantics.md §5).

Conflict resolution needs a full ranking of each agent's valid actions, so a policy hands the
env `(proposed, ranking)`: the ranking orders valid actions by value, best first, ties preferring
`stop` and then the lower index; invalid actions come last.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from poaql_dist.env.rules import ACTION_DELTAS, LOAD, NUM_ACTIONS, STOP

# Tie-break rank of each action: stop first, then by index.
_TIE_ORDER = np.array([1, 2, 3, 4, 0, 5], dtype=np.float64)


def rank_actions(values: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """values float [..., 6], valid bool [..., 6] -> (proposed int64 [...], ranking int64 [..., 6]).

    The proposal is the best valid action; ties prefer stop, then the lower index.
    """
    v = np.where(valid, values.astype(np.float64), -np.inf)
    ranking = np.empty(v.shape, dtype=np.int64)
    # A sort of six per row in compiled code (at 10,000 agents numpy's lexsort was most of
    # the ranking's cost); the same order as lexsort((tie, -v)): by value, then the tie order.
    _rank_rows(v.reshape(-1, v.shape[-1]), _TIE_ORDER, ranking.reshape(-1, v.shape[-1]))
    return ranking[..., 0], ranking


@njit(cache=True)
def _before(va: float, ta: float, vb: float, tb: float) -> bool:
    """Whether an action of value va, tie rank ta comes before one of vb, tb: the larger
    value first (NaN last, as numpy sorts it), then the smaller tie rank."""
    if np.isnan(va) or np.isnan(vb):
        if np.isnan(va) != np.isnan(vb):
            return np.isnan(vb)
        return ta < tb
    return va > vb or (va == vb and ta < tb)


@njit(cache=True)
def _rank_rows(v: np.ndarray, tie: np.ndarray, out: np.ndarray) -> None:
    """out[r] = the actions of row r of v [R, A] in ranking order (insertion sort)."""
    for r in range(v.shape[0]):
        for k in range(v.shape[1]):
            a = k
            m = k
            while m > 0 and _before(v[r, a], tie[a], v[r, out[r, m - 1]], tie[out[r, m - 1]]):
                out[r, m] = out[r, m - 1]
                m -= 1
            out[r, m] = a


_DELTAS_F32 = ACTION_DELTAS.astype(np.float32)


def heuristic_egoistic(goal_offset: np.ndarray) -> np.ndarray:
    """H_e(a) = -(1 + manhattan(pos + delta_a, goal)) for moves and stop, 0 for load.

    goal_offset int [..., 2] = goal - pos -> float32 [..., 6]. It is the exact optimal value
    on an empty map with no other agents (each step costs 1, the step onto the goal included).
    The one definition: the networks' input (`features.decode`) and the greedy policies
    read it. Computed in float32 (exact for distances below 2^24), rows and columns apart: a
    numpy sum over a 2-long axis costs several times the arithmetic.
    """
    rows = goal_offset[..., 0:1].astype(np.float32) - _DELTAS_F32[:, 0]  # [..., 6]
    h = np.abs(rows, out=rows)
    h += np.abs(goal_offset[..., 1:2].astype(np.float32) - _DELTAS_F32[:, 1])
    h += 1.0
    np.negative(h, out=h)
    h[..., LOAD] = 0.0
    return h


def heuristic_altruistic(goal_offset_j: np.ndarray) -> np.ndarray:
    """H_a = -manhattan(pos_j, goal_j) for every action of i: goal_offset int [..., 2] ->
    float32 [..., 6]."""
    d = np.abs(goal_offset_j.astype(np.int64)).sum(-1).astype(np.float32)
    return np.repeat(-d[..., None], NUM_ACTIONS, axis=-1)


def epsilon_greedy(
    values: np.ndarray, valid: np.ndarray, epsilon: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """With probability epsilon an agent ranks its valid actions in a random order (so its
    proposal is uniform over the valid mask), else greedily by value."""
    explore = rng.random(valid.shape[:-1]) < epsilon
    if explore.any():
        noise = rng.random(valid.shape)
        values = np.where(explore[..., None], noise, values)
    return rank_actions(values, valid)


__all__ = [
    "NUM_ACTIONS",
    "STOP",
    "epsilon_greedy",
    "heuristic_altruistic",
    "heuristic_egoistic",
    "rank_actions",
]
