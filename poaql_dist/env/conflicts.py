"""Conflict resolution as pure functions of one env's proposals and rankings
(docs/semantics.md §3.2).

The batched env calls the same compiled kernel inside its step; these wrappers exist for tests,
diagnostics and other callers that hold a single env's arrays.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from poaql_dist.env import kernels
from poaql_dist.env.config import ALL_STOP, PENALTY_MODE
from poaql_dist.env.pibt_kernels import pibt_rules


class Resolution(NamedTuple):
    """actions: int64 [N] resolved actions; penalized: bool [N] (penalty mode only);
    passes: loop passes; rng_state: the generator state after resolution."""

    actions: np.ndarray
    penalized: np.ndarray
    passes: int
    rng_state: int


def _as_table(
    goal_maps: np.ndarray | None, n: int, cells: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-agent maps int [N, H, W] as the kernels' goal_maps: one table row per agent, every
    cell its own column (env/distance_cache.py keeps rows per goal cell instead)."""
    if goal_maps is None:
        table = np.full((n, cells), -1, dtype=np.int16)
    else:
        table = np.ascontiguousarray(goal_maps, dtype=np.int16).reshape(n, cells)
    return table, np.arange(cells, dtype=np.int32), np.arange(n, dtype=np.int32)


def _resolve(
    mode: int,
    positions: np.ndarray,
    statuses: np.ndarray,
    valid: np.ndarray,
    proposed: np.ndarray,
    ranking: np.ndarray,
    grid_shape: tuple[int, int],
    rng_state: int,
    tiebreak: np.ndarray | None = None,
    goal_maps: np.ndarray | None = None,
    rules: int = 0,
) -> Resolution:
    pos = np.ascontiguousarray(positions, dtype=np.int64)
    n = pos.shape[0]
    height, width = grid_shape
    act = np.zeros(n, dtype=np.int64)
    penalized = np.zeros(n, dtype=np.bool_)
    state = np.array([rng_state], dtype=np.uint64)
    scratch = np.full((2, height * width), -1, dtype=np.int64)
    passes = kernels.resolve_env(
        mode,
        pos,
        np.asarray(statuses, dtype=np.int8),
        np.asarray(valid, dtype=np.bool_),
        np.asarray(proposed, dtype=np.int64),
        np.asarray(ranking, dtype=np.int64),
        state,
        0,
        width,
        act,
        penalized,
        scratch,
        np.zeros(n) if tiebreak is None else np.asarray(tiebreak, dtype=np.float64),
        _as_table(goal_maps, n, height * width),
        rules,
        np.zeros(n, dtype=np.int64),  # since: equal, so the tie-breaks alone order (one-shot)
    )
    return Resolution(act, penalized, int(passes), int(state[0]))


def resolve_bans(
    positions: np.ndarray,
    statuses: np.ndarray,
    valid: np.ndarray,
    proposed: np.ndarray,
    ranking: np.ndarray,
    grid_shape: tuple[int, int],
    rng_state: int = 0,
) -> Resolution:
    """The paper's coordination loop: ban one agent of a random conflicting pair at a time.

    positions int [N,2], statuses int [N], valid bool [N,6], proposed int [N] (valid), ranking
    int [N,6] (permutations, best first). Randomness comes from the splitmix64 `rng_state`.
    """
    return _resolve(0, positions, statuses, valid, proposed, ranking, grid_shape, rng_state)


def resolve_penalty(
    positions: np.ndarray,
    statuses: np.ndarray,
    valid: np.ndarray,
    proposed: np.ndarray,
    ranking: np.ndarray,
    grid_shape: tuple[int, int],
    rule: str = ALL_STOP,
    rng_state: int = 0,
) -> Resolution:
    """PRIMAL/DHC-style resolution: every mover (a move action) in a conflict is forced to stop
    and penalised once, until conflict-free. An agent staying in its cell (stop, load on its
    goal, or loading) is never changed nor penalised.

    rule `all_stop` stops every mover of a conflict (the paper's text); `one_mover` lets one
    mover, drawn from the splitmix64 `rng_state`, take a cell that only movers want. Swaps and
    moves into a staying agent's cell are stopped under both rules.
    """
    mode = kernels.conflict_mode_code(PENALTY_MODE, rule)
    return _resolve(mode, positions, statuses, valid, proposed, ranking, grid_shape, rng_state)


def resolve_pibt(
    positions: np.ndarray,
    statuses: np.ndarray,
    valid: np.ndarray,
    ranking: np.ndarray,
    grid_shape: tuple[int, int],
    tiebreak: np.ndarray,
    goal_maps: np.ndarray | None = None,
    lead: bool = False,
    swap: bool = False,
    swap_ranked: bool = False,
) -> Resolution:
    """CS-PIBT (conflict mode `pibt`, docs/env.md): PIBT with priority inheritance and
    backtracking over each agent's ranking (int [N,6], best first; invalid entries skipped).
    tiebreak float [N] in [0, 1): the priorities (larger plans first; idle agents after the
    others; an idle agent stays unless pushed). `lead` and `swap` turn on `env.pibt_lead` (the
    first moving agent takes its cells by distance) and `env.pibt_swap` (PIBT with swap); both
    need `goal_maps` int [N, H, W] (BFS distances to each agent's goal, -1 unreachable);
    `swap_ranked` is `env.pibt_swap_test: ranking`.
    Deterministic: no random draw. The proposals are the rankings'
    first valid actions, so none is passed."""
    if (lead or swap) and goal_maps is None:
        raise ValueError("pibt_lead and pibt_swap need each agent's goal_maps")
    ranking = np.asarray(ranking, dtype=np.int64)
    if not (np.sort(ranking, axis=-1) == np.arange(6)).all():
        raise ValueError("each ranking row must be a permutation of the six actions")
    valid = np.asarray(valid, dtype=np.bool_)
    proposed = np.array(
        [next(a for a in row if v[a]) for row, v in zip(ranking, valid, strict=True)]
    )
    return _resolve(
        3, positions, statuses, valid, proposed, ranking, grid_shape, 0, tiebreak,
        goal_maps, pibt_rules(lead, swap, swap_ranked),
    )  # fmt: skip


def find_conflicts(positions: np.ndarray, actions: np.ndarray, grid_shape: tuple[int, int]):
    """All conflicting pairs (a < b) of a joint action: list of (a, b).

    Stop and load end in the agent's own cell, so a move into the cell of an agent that stops
    or loads is a vertex conflict."""
    pos = np.ascontiguousarray(positions, dtype=np.int64)
    n = pos.shape[0]
    height, width = grid_shape
    scratch = np.full((2, height * width), -1, dtype=np.int64)
    cap = n * (n - 1) // 2 + n
    pa, pb = np.empty(cap, np.int64), np.empty(cap, np.int64)
    m = kernels._find_conflicts(
        pos,
        np.asarray(actions, dtype=np.int64),
        width,
        scratch[0],
        scratch[1],
        np.empty(n, np.int64),
        pa,
        pb,
    )
    return sorted(zip(pa[:m].tolist(), pb[:m].tolist(), strict=True))
