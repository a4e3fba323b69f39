"""Generated warehouses: blocks of shelves separated by aisles, in MovingAI `.map` format.

The layout of MovingAI's warehouse-10-20-10-2-x maps and POGEMA's warehouse: `rows` x `cols`
blocks of `shelf_h` x `shelf_w` shelf cells (obstacles), `aisle` free cells between blocks and
`border` free cells around them. Every free cell is connected (aisles and border form a grid
of corridors), so any free cell can be a start or a goal. `poaql warehouse` writes one; the
file is then a map like any other (`env.map_file`, `env.instances`, `poaql eval --map` or
`--cases`, `poaql render --map`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from poaql_dist.env.instance import InstanceError


@dataclass(frozen=True)
class WarehouseLayout:
    """Block counts and sizes of a generated warehouse (all in cells)."""

    rows: int = 6
    """Blocks of shelves stacked vertically."""
    cols: int = 4
    """Blocks of shelves side by side."""
    shelf_h: int = 2
    """Rows of one block (2: two shelves back to back, each reached from its own aisle)."""
    shelf_w: int = 6
    """Columns of one block."""
    aisle: int = 2
    """Free cells between two blocks (2 lets two robots pass)."""
    border: int = 2
    """Free cells between the blocks and the edge of the map."""

    def __post_init__(self) -> None:
        for name in ("rows", "cols", "shelf_h", "shelf_w", "aisle"):
            if getattr(self, name) < 1:
                raise InstanceError(f"warehouse: {name} must be >= 1, got {getattr(self, name)}")
        if self.border < 0:
            raise InstanceError(f"warehouse: border must be >= 0, got {self.border}")
        if self.border == 0 and (self.rows == 1 or self.cols == 1):
            raise InstanceError("warehouse: a single row or column of blocks needs a border >= 1")

    @property
    def shape(self) -> tuple[int, int]:
        h = 2 * self.border + self.rows * self.shelf_h + (self.rows - 1) * self.aisle
        w = 2 * self.border + self.cols * self.shelf_w + (self.cols - 1) * self.aisle
        return h, w

    @property
    def name(self) -> str:
        """`warehouse-R-C-HxW-A-B`, the file stem `poaql warehouse` uses."""
        r, c, h, w, a, b = (
            self.rows, self.cols, self.shelf_h, self.shelf_w, self.aisle, self.border
        )  # fmt: skip
        return f"warehouse-{r}-{c}-{h}x{w}-{a}-{b}"

    def obstacles(self) -> np.ndarray:
        """bool [H, W], True on shelf cells."""
        grid = np.zeros(self.shape, dtype=np.bool_)
        for i in range(self.rows):
            top = self.border + i * (self.shelf_h + self.aisle)
            for j in range(self.cols):
                left = self.border + j * (self.shelf_w + self.aisle)
                grid[top : top + self.shelf_h, left : left + self.shelf_w] = True
        return grid


def map_text(obstacles: np.ndarray) -> str:
    """A grid in MovingAI `.map` format (`@` blocked, `.` free)."""
    h, w = obstacles.shape
    rows = ["".join("@" if cell else "." for cell in row) for row in obstacles]
    return "\n".join(["type octile", f"height {h}", f"width {w}", "map", *rows]) + "\n"


def write_warehouse(layout: WarehouseLayout, path: str | Path) -> Path:
    """Write the layout's map file; returns its path."""
    path = Path(path)
    path.write_text(map_text(layout.obstacles()))
    return path
