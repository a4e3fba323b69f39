"""BFS distance maps shared by goal cell, bounded in bytes (issue 32: fleets of 10,000 agents).

The env, the PIBT shield, the PIBT policy and the cost-to-go observations all read the BFS
distance from an agent's goal to cells near it. One map per agent costs agents x cells: 1.4
GB of int16 for 10,000 agents on a 500 x 140 warehouse. Agents share goals, and a map depends
only on (map, goal cell), so maps are kept here once per key, for every agent and every env of
a batch on that map, and only over the map's free cells (38,586 of warehouse_large's 70,000).

Layout, read by the numba kernels (`goal_maps` there):

- `table` int16 [slots, columns]: one distance map per row, over the free cells of its map in
  row-major order (`columns` >= every attached map's free cells). Distances saturate at
  32,767, as the env's int16 maps always did; -1 marks a cell of another component.
- `cell_index(map_id)` int32 [H * W]: each cell's column, -1 on obstacles (the env keeps one
  row per env, refreshed per episode).
- the env keeps each agent's row (`slot`, int32 [B, N]), refreshed when its goal changes.

So agent i's distance at cell v is `table[slot[i], cells[v]]` (-1 where `cells[v]` is -1),
the value the per-agent maps held. Rows in use by some agent are pinned; a row no agent uses
stays cached (a later goal on that cell is a hit) until the table would exceed the budget,
then the least recently released goes. The table always holds one row per distinct current
goal, so memory is max(budget, distinct goals x row): bounded by goals, not agents. Maps of
a map no env plays any more are dropped with their rows.
"""

from __future__ import annotations

import hashlib
import mmap
import os
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from poaql_dist.env.config import NO_GUIDANCE
from poaql_dist.env.distances import SATURATE, store_row
from poaql_dist.env.guidance import dial_rows, incoming_costs, move_costs
from poaql_dist.env.instance import InstanceError

UNREACHED = -1
_BLOCKED = -2  # padded-grid template value of an obstacle (or the border)
_PARALLEL_FROM = 64  # misses per thread from which the BFS runs on several cores
_SMALL_PAGES_FROM = 64 << 20  # table bytes from which `_empty_table` maps 4 KiB pages


def _empty_table(rows: int, columns: int) -> np.ndarray:
    """An uninitialised int16 [rows, columns] table, in 4 KiB pages once it is large.

    Why: NumPy asks Linux for transparent huge pages on every large array, and the first write
    to a fresh 2 MiB page is far slower than to 4 KiB ones on this VM: writing 1 GB of new
    int16 took 2.75 s in huge pages and 0.42 s in small ones, which was half of a 10,000-agent
    reset on sortation_large (the BFS fills every row once; docs/scaling.md "Fleet scale").
    Huge pages make the later random reads a little cheaper (PIBT's step at 10,000 agents
    rose from 8.3 to about 11 ms without them), a price paid once per step instead of 2 s up
    front. An anonymous private mapping, advised off huge pages where the OS has the advice;
    elsewhere (and for small tables) plain `np.empty`."""
    nbytes = rows * columns * np.dtype(np.int16).itemsize
    if nbytes == 0 or nbytes < _SMALL_PAGES_FROM or not hasattr(mmap, "MAP_ANONYMOUS"):
        return np.empty((rows, columns), dtype=np.int16)
    buf = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    if hasattr(mmap, "MADV_NOHUGEPAGE"):
        buf.madvise(mmap.MADV_NOHUGEPAGE)
    return np.frombuffer(buf, dtype=np.int16).reshape(rows, columns)


@njit(cache=True)
def _bfs_row(
    table: np.ndarray,
    slot: int,
    source: int,
    template: np.ndarray,
    padded_free: np.ndarray,
    padded_width: int,
    dist: np.ndarray,
    queue: np.ndarray,
) -> None:
    """One BFS from padded cell `source` over the padded grid (a border of obstacles, so no
    bounds checks; template: -1 free, -2 blocked), gathered into table[slot] over the free
    cells (padded_free [F]), saturated at 32,767."""
    dist[:] = template
    dist[source] = 0
    queue[0] = source
    head, tail = 0, 1
    while head < tail:
        cur = queue[head]
        head += 1
        d = dist[cur] + 1
        for nb in (cur - padded_width, cur + padded_width, cur - 1, cur + 1):
            if dist[nb] == -1:
                dist[nb] = d
                queue[tail] = nb
                tail += 1
    store_row(table[slot], dist, padded_free)


@njit(cache=True, nogil=True)
def _bfs_rows(table, slots, sources, template, padded_free, padded_width):
    """`_bfs_row` for each (slot, source); releases the GIL, so threads run it side by side."""
    dist = np.empty(template.shape[0], dtype=np.int32)
    queue = np.empty(template.shape[0], dtype=np.int32)
    for s in range(slots.shape[0]):
        _bfs_row(table, slots[s], sources[s], template, padded_free, padded_width, dist, queue)


@njit(cache=True)
def goal_distances(
    height: int,
    width: int,
    pos: np.ndarray,
    count: np.ndarray,
    deltas: np.ndarray,
    table: np.ndarray,
    cells: np.ndarray,
    slots: np.ndarray,
    costs: np.ndarray,
    out: np.ndarray,
) -> None:
    """out int16 [B, N, D]: each agent's goal distance at pos + deltas[d] (deltas [D, 2]), -1
    outside the grid, on obstacles, in another component and for the empty slots (>= count).
    For the four moves (d < 4, ACTION_DELTAS' order) the guidance's extra cost of the move
    from the agent's cell is added, costs [B, H * W, 4] - 1 (0 without guidance)."""
    for b in range(pos.shape[0]):
        for i in range(pos.shape[1]):
            for d in range(deltas.shape[0]):
                out[b, i, d] = -1
            if i >= count[b]:
                continue
            s = slots[b, i]
            for d in range(deltas.shape[0]):
                r, c = pos[b, i, 0] + deltas[d, 0], pos[b, i, 1] + deltas[d, 1]
                if 0 <= r < height and 0 <= c < width:
                    f = cells[b, r * width + c]
                    if f >= 0 and table[s, f] >= 0:
                        extra = 0
                        if d < 4:
                            extra = costs[b, pos[b, i, 0] * width + pos[b, i, 1], d] - 1
                        out[b, i, d] = min(table[s, f] + extra, SATURATE)


@dataclass
class _Map:
    """One attached map: its key, cell index and BFS template."""

    key: bytes
    cell_index: np.ndarray  # int32 [H * W]
    template: np.ndarray  # int32 [(H + 2) * (W + 2)]
    padded_free: np.ndarray  # int64 [F]
    costs: np.ndarray  # int16 [H * W, 4]: leaving a cell up, down, left, right (guidance.py)
    incoming: np.ndarray | None  # int8 [(H + 2) * (W + 2) * 4] (incoming_costs); None: all 1
    envs: int = 0
    rows: set[int] = field(default_factory=set)


class DistanceCache:
    """Distance maps keyed by (map, goal cell), for maps of one canvas (`height` x `width`),
    kept within `budget_bytes` of table where the pinned rows allow."""

    def __init__(
        self,
        height: int,
        width: int,
        budget_bytes: int,
        guidance: str = NO_GUIDANCE,
        guidance_weight: int = 2,
        guidance_period: int = 1,
        guidance_column_period: int = 0,
    ) -> None:
        """`guidance` (env/guidance.py): the maps hold the cheapest move-cost sums to each
        goal under it instead of BFS step counts."""
        self.height, self.width = height, width
        self.budget_bytes = budget_bytes
        self.guidance = (guidance, guidance_weight, guidance_period, guidance_column_period)
        move_costs(np.zeros((1, 1), dtype=np.bool_), *self.guidance)  # checks the name
        self.table = np.zeros((0, 1), dtype=np.int16)
        self._maps: dict[int, _Map] = {}
        self._by_key: dict[bytes, int] = {}
        self._next_map = 0
        self._index: dict[tuple[int, int], int] = {}  # (map id, flat goal cell) -> row
        self._row_key: list[tuple[int, int] | None] = []
        self._refs = np.zeros(0, dtype=np.int64)
        self._released: OrderedDict[int, None] = OrderedDict()  # unpinned rows, oldest first
        self._spare: list[int] = []  # filled rows that hold nothing any more
        self._filled = 0
        self.misses = 0
        """BFS runs so far (rows computed)."""

    # ---------------------------------------------------------------------------------------
    @property
    def num_maps(self) -> int:
        """Distance maps held (pinned or cached)."""
        return len(self._index)

    @property
    def nbytes(self) -> int:
        return int(self.table.nbytes)

    def attach(self, obstacles: np.ndarray) -> int:
        """An env starts an episode on `obstacles` [H, W]: the map's id (the same for equal
        maps, so their goals share rows). Pair with `detach` when it leaves."""
        grid = np.ascontiguousarray(obstacles, dtype=np.bool_)
        if grid.shape != (self.height, self.width):
            raise InstanceError(
                f"map is {grid.shape}, the cache's canvas {self.height}x{self.width}"
            )
        key = hashlib.blake2b(np.packbits(grid).tobytes(), digest_size=16).digest()
        map_id = self._by_key.get(key)
        if map_id is None:
            map_id = self._new_map(key, grid)
        self._maps[map_id].envs += 1
        return map_id

    def detach(self, map_id: int) -> None:
        """An env left map `map_id` (its agents' rows released first); the last env to leave
        drops the map and its cached rows."""
        m = self._maps[map_id]
        m.envs -= 1
        if m.envs > 0:
            return
        for row in m.rows:
            if self._refs[row] != 0:
                raise RuntimeError(f"distance cache: row {row} of a detached map is in use")
            self._released.pop(row, None)
            del self._index[self._row_key[row]]  # type: ignore[arg-type]
            self._row_key[row] = None
            self._spare.append(row)
        del self._maps[map_id]
        del self._by_key[m.key]

    def cell_index(self, map_id: int) -> np.ndarray:
        """int32 [H * W]: each cell's column in the table, -1 on obstacles."""
        return self._maps[map_id].cell_index

    def move_costs(self, map_id: int) -> np.ndarray:
        """int16 [H * W, 4]: the guidance's cost of leaving each cell up, down, left, right
        (all 1 without guidance)."""
        return self._maps[map_id].costs

    def acquire(self, map_id: int, cells: np.ndarray) -> np.ndarray:
        """Rows int32 [K] of the maps from flat goal cells [K] of map `map_id`, pinned once
        per entry (release each once). Missing maps come from one batched BFS."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1)
        m = self._maps[map_id]
        if cells.size and (m.cell_index[cells] < 0).any():
            bad = int(cells[m.cell_index[cells] < 0][0])
            raise InstanceError(f"goal ({bad // self.width}, {bad % self.width}) is an obstacle")
        unique, inverse, counts = np.unique(cells, return_inverse=True, return_counts=True)
        rows = np.empty(unique.size, dtype=np.int64)
        missing: list[int] = []
        for k, cell in enumerate(unique.tolist()):
            row = self._index.get((map_id, cell), -1)
            rows[k] = row
            if row < 0:
                missing.append(k)
            elif self._refs[row] == 0:
                self._released.pop(row, None)
        if missing:
            self._reserve(len(missing))
            for k in missing:
                row = self._take_row()
                key = (map_id, int(unique[k]))
                self._index[key] = row
                self._row_key[row] = key
                m.rows.add(row)
                rows[k] = row
            self._compute(m, rows[missing], unique[missing])
        self._refs[rows] += counts
        return rows[inverse].astype(np.int32)

    def release(self, rows: np.ndarray) -> None:
        """Unpin rows from `acquire` (entries < 0 are ignored)."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        rows = rows[rows >= 0]
        if not rows.size:
            return
        np.subtract.at(self._refs, rows, 1)
        for row in np.unique(rows).tolist():
            if self._refs[row] == 0:
                self._released[row] = None  # most recently released last

    # ---------------------------------------------------------------------------------------
    def _new_map(self, key: bytes, grid: np.ndarray) -> int:
        h, w = grid.shape
        free = np.flatnonzero(~grid.reshape(-1))
        cell_index = np.full(h * w, -1, dtype=np.int32)
        cell_index[free] = np.arange(free.size, dtype=np.int32)
        padded = np.ones((h + 2, w + 2), dtype=np.bool_)
        padded[1:-1, 1:-1] = grid
        template = np.where(padded.reshape(-1), _BLOCKED, UNREACHED).astype(np.int32)
        padded_free = np.ascontiguousarray((free // w + 1) * (w + 2) + free % w + 1)
        costs = move_costs(grid, *self.guidance)
        weight = self.guidance[1]
        guided = incoming_costs(costs, template, w + 2, weight) if (costs != 1).any() else None
        if free.size > self.table.shape[1]:
            self._resize(self.table.shape[0], free.size)
        map_id = self._next_map
        self._next_map += 1
        self._maps[map_id] = _Map(
            key, cell_index, template, padded_free, costs.reshape(-1, 4), guided
        )
        self._by_key[key] = map_id
        return map_id

    def _row_bytes(self) -> int:
        return self.table.shape[1] * self.table.itemsize

    def _reserve(self, new: int) -> None:
        """Grow the table once for `new` rows about to be taken (not row by row)."""
        free_now = len(self._spare) + self.table.shape[0] - self._filled
        if new <= free_now:
            return
        budget_rows = self.budget_bytes // self._row_bytes()
        pinned = self._filled - len(self._spare) - len(self._released)
        # Rows beyond the budget only for what must be pinned; released rows are evicted then.
        want = max(budget_rows, pinned + new)
        need = min(self._filled + new - len(self._spare), want)
        if need > self.table.shape[0]:
            # Twice the need: np.empty's pages cost memory only once written, and a table
            # that grows by a few rows a step would copy itself every step.
            self._resize(2 * need, self.table.shape[1])

    def _take_row(self) -> int:
        if self._spare:
            return self._spare.pop()
        over = (self._filled + 1) * self._row_bytes() > self.budget_bytes
        if self._released and (over or self._filled == self.table.shape[0]):
            row, _ = self._released.popitem(last=False)
            key = self._row_key[row]
            assert key is not None
            del self._index[key]
            self._maps[key[0]].rows.discard(row)
            return row
        if self._filled == self.table.shape[0]:
            self._resize(2 * self._filled + 1, self.table.shape[1])
        self._filled += 1
        return self._filled - 1

    def _resize(self, rows: int, columns: int) -> None:
        grown = _empty_table(rows, columns)
        old_rows, old_cols = self._filled, self.table.shape[1]
        if old_rows:
            grown[:old_rows, :old_cols] = self.table[:old_rows]
        self.table = grown
        self._row_key += [None] * (rows - len(self._row_key))
        refs = np.zeros(rows, dtype=np.int64)
        refs[: self._refs.size] = self._refs
        self._refs = refs

    def _compute(self, m: _Map, rows: np.ndarray, cells: np.ndarray) -> None:
        w = self.width
        sources = np.ascontiguousarray((cells // w + 1) * (w + 2) + cells % w + 1)
        rows = np.ascontiguousarray(rows)
        kernel: Any = _bfs_rows
        args: tuple[Any, ...] = (m.template, m.padded_free, w + 2)
        if m.incoming is not None:
            kernel, args = dial_rows, (*args, m.incoming, self.guidance[1])
        threads = min(os.cpu_count() or 1, rows.size // _PARALLEL_FROM)
        if threads <= 1:
            kernel(self.table, rows, sources, *args)
        else:
            # Python threads, not numba's OpenMP pool: its workers spin after a parallel
            # region and slowed torch's acting forwards in the same process 2x (issue 32).
            parts = np.array_split(np.arange(rows.size), threads)
            with ThreadPoolExecutor(threads) as pool:
                done = [pool.submit(kernel, self.table, rows[p], sources[p], *args) for p in parts]
                for f in done:
                    f.result()
        self.misses += int(rows.size)
