"""4-connected grid distances and connected components (docs/semantics.md §1).

Heuristics, observations and instance generation all need BFS distances many times per
episode, so the loops are Numba-compiled over flat arrays: a Python-level BFS on a 100x100 map
costs milliseconds, the compiled one tens of microseconds. Cells are indexed flat,
``index = row * width + col``, and moves are up/down/left/right only.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from poaql_dist.env.instance import InstanceError

SATURATE = np.iinfo(np.int16).max  # int16 distance maps saturate here


@njit(cache=True, inline="always")
def store_row(row: np.ndarray, dist: np.ndarray, padded_free: np.ndarray) -> None:
    """row[k] = dist[padded_free[k]] over the free cells of a padded-grid search (the
    distance cache's BFS and guided kernels), -1 where it did not reach, saturated at
    SATURATE."""
    for k in range(padded_free.shape[0]):
        d = dist[padded_free[k]]
        row[k] = -1 if d < 0 else min(d, SATURATE)


def _as_obstacles(obstacles: np.ndarray) -> np.ndarray:
    """Return the map as a C-contiguous 2-D bool array, so the kernels can index it flat."""
    grid = np.asarray(obstacles)
    if grid.ndim != 2 or grid.dtype != np.bool_:
        raise InstanceError(
            f"obstacles must be a 2-D bool array, got {grid.ndim}-D {grid.dtype} "
            f"of shape {grid.shape}"
        )
    return np.ascontiguousarray(grid)


def _flat_cells(positions: np.ndarray | tuple[int, int], height: int, width: int) -> np.ndarray:
    """Flat indices of (row, col) positions; out-of-bounds positions are an error, not a wrap."""
    pos = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    for r, c in pos:
        if not (0 <= r < height and 0 <= c < width):
            raise InstanceError(f"position ({r}, {c}) is outside the {height}x{width} map")
    return np.ascontiguousarray(pos[:, 0] * width + pos[:, 1])


@njit(cache=True, inline="always")
def neighbor_cell(cur: int, r: int, c: int, k: int, height: int, width: int) -> int:
    """The flat cell a move k (0 up, 1 down, 2 left, 3 right, the actions' order) leads to from
    `cur` = (r, c), or -1 outside the grid: the one 4-neighbourhood every BFS here expands."""
    if k == 0:
        return cur - width if r > 0 else -1
    if k == 1:
        return cur + width if r < height - 1 else -1
    if k == 2:
        return cur - 1 if c > 0 else -1
    return cur + 1 if c < width - 1 else -1


@njit(cache=True)
def _bfs_many(blocked: np.ndarray, height: int, width: int, sources: np.ndarray) -> np.ndarray:
    """One BFS per source over the flat map; -1 marks unreached cells. One shared queue."""
    n = height * width
    out = np.empty((sources.shape[0], n), dtype=np.int32)
    out[:] = -1
    queue = np.empty(n, dtype=np.int64)
    for s in range(sources.shape[0]):
        src = sources[s]
        if blocked[src]:
            continue
        dist = out[s]
        dist[src] = 0
        queue[0] = src
        head = 0
        tail = 1
        while head < tail:
            cur = queue[head]
            head += 1
            d = dist[cur] + 1
            r = cur // width
            c = cur - r * width
            for k in range(4):
                nb = neighbor_cell(cur, r, c, k, height, width)
                if nb >= 0 and not blocked[nb] and dist[nb] < 0:
                    dist[nb] = d
                    queue[tail] = nb
                    tail += 1
    return out


@njit(cache=True)
def _pair_distances(
    blocked: np.ndarray, height: int, width: int, sources: np.ndarray, targets: np.ndarray
) -> np.ndarray:
    """BFS distance source[i] -> target[i] (-1 if unreachable), stopping at the target.

    Reuses one distance array (reset only where it was written), so memory stays O(H*W)
    however many pairs are asked for.
    """
    n = height * width
    dist = np.full(n, -1, dtype=np.int32)
    queue = np.empty(n, dtype=np.int64)
    out = np.full(sources.shape[0], -1, dtype=np.int64)
    for i in range(sources.shape[0]):
        src = sources[i]
        dst = targets[i]
        if blocked[src] or blocked[dst]:
            continue
        dist[src] = 0
        queue[0] = src
        head = 0
        tail = 1
        while head < tail:
            cur = queue[head]
            head += 1
            if cur == dst:
                out[i] = dist[cur]
                break
            d = dist[cur] + 1
            r = cur // width
            c = cur - r * width
            for k in range(4):
                nb = neighbor_cell(cur, r, c, k, height, width)
                if nb >= 0 and not blocked[nb] and dist[nb] < 0:
                    dist[nb] = d
                    queue[tail] = nb
                    tail += 1
        for j in range(tail):
            dist[queue[j]] = -1
    return out


@njit(cache=True)
def _label_components(
    blocked: np.ndarray, height: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """Label free cells by component, numbered in order of their smallest flat index."""
    n = height * width
    labels = np.full(n, -1, dtype=np.int32)
    sizes = np.zeros(n, dtype=np.int64)
    queue = np.empty(n, dtype=np.int64)
    count = 0
    for start in range(n):
        if blocked[start] or labels[start] >= 0:
            continue
        labels[start] = count
        queue[0] = start
        head = 0
        tail = 1
        while head < tail:
            cur = queue[head]
            head += 1
            r = cur // width
            c = cur - r * width
            for k in range(4):
                nb = neighbor_cell(cur, r, c, k, height, width)
                if nb >= 0 and not blocked[nb] and labels[nb] < 0:
                    labels[nb] = count
                    queue[tail] = nb
                    tail += 1
        sizes[count] = tail
        count += 1
    return labels, sizes[:count]


def bfs_distances(obstacles: np.ndarray, source: tuple[int, int] | np.ndarray) -> np.ndarray:
    """Distance in 4-connected moves from ``source`` (row, col) to every cell.

    Returns int32 [H, W]; obstacles and unreachable cells are -1. A source on an obstacle
    reaches nothing, so its map is all -1. A source outside the map is an ``InstanceError``.
    """
    grid = _as_obstacles(obstacles)
    h, w = grid.shape
    src = _flat_cells(source, h, w)
    if src.shape[0] != 1:
        raise InstanceError(f"source must be one (row, col) position, got {src.shape[0]}")
    return _bfs_many(grid.reshape(-1), h, w, src)[0].reshape(h, w)


def distance_maps(obstacles: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Distance maps from each goal: int32 [N, H, W], ``out[i, r, c]`` = moves from (r, c) to goal i.

    Moves are reversible, so the distance from a goal equals the distance to it; one compiled
    call does all N searches.
    """
    grid = _as_obstacles(obstacles)
    h, w = grid.shape
    src = _flat_cells(goals, h, w)
    return _bfs_many(grid.reshape(-1), h, w, src).reshape(src.shape[0], h, w)


def component_labels(obstacles: np.ndarray) -> np.ndarray:
    """int32 [H, W]: the 4-connected component id of each free cell, -1 on obstacles.

    Ids count up in order of each component's smallest flat index (row-major scan), so two
    cells are mutually reachable exactly when their labels are equal and not -1.
    """
    grid = _as_obstacles(obstacles)
    h, w = grid.shape
    labels, _ = _label_components(grid.reshape(-1), h, w)
    return labels.reshape(h, w)


def largest_component(obstacles: np.ndarray) -> np.ndarray:
    """bool [H, W] mask of the largest 4-connected free component (all False if none is free).

    Ties go to the component containing the smallest flat index, so the choice is
    deterministic and instance generation stays a pure function of the seed.
    """
    grid = _as_obstacles(obstacles)
    h, w = grid.shape
    labels, sizes = _label_components(grid.reshape(-1), h, w)
    if sizes.shape[0] == 0:
        return np.zeros((h, w), dtype=np.bool_)
    # argmax returns the first maximum, i.e. the component discovered first in the scan.
    best = int(np.argmax(sizes))
    return (labels == best).reshape(h, w)


def lower_bound(obstacles: np.ndarray, starts: np.ndarray, goals: np.ndarray) -> int:
    """Sum over agents of the start -> goal BFS distance: a lower bound on the sum of costs.

    An agent whose goal is unreachable has no finite bound, which is an ``InstanceError``.
    """
    grid = _as_obstacles(obstacles)
    h, w = grid.shape
    src = _flat_cells(starts, h, w)
    dst = _flat_cells(goals, h, w)
    if src.shape[0] != dst.shape[0]:
        raise InstanceError(f"{src.shape[0]} starts but {dst.shape[0]} goals")
    dists = _pair_distances(grid.reshape(-1), h, w, src, dst)
    bad = np.flatnonzero(dists < 0)
    if bad.size:
        i = int(bad[0])
        raise InstanceError(
            f"agent {i}: goal ({dst[i] // w}, {dst[i] % w}) is unreachable from start "
            f"({src[i] // w}, {src[i] % w})"
        )
    return int(dists.sum())
