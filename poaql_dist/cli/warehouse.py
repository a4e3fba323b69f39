"""`poaql warehouse`: write a generated warehouse map (`env/warehouse.py`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from poaql_dist.errors import UserError


def cmd_warehouse(args: argparse.Namespace) -> int:
    from poaql_dist.env.instance import InstanceError
    from poaql_dist.env.warehouse import WarehouseLayout, write_warehouse

    try:
        layout = WarehouseLayout(
            args.rows, args.cols, args.shelf_h, args.shelf_w, args.aisle, args.border
        )
    except InstanceError as exc:
        raise UserError(str(exc)) from None
    out = Path(args.out or f"{layout.name}.map")
    if out.is_dir():
        out = out / f"{layout.name}.map"
    write_warehouse(layout, out)
    grid = layout.obstacles()
    free = int((~grid).sum())
    print(
        f"wrote {out}: {grid.shape[0]} x {grid.shape[1]}, {free} free cells "
        f"(one agent per 4 free cells: {free // 4} agents)"
    )
    return 0


def add_warehouse_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `poaql warehouse` on the top-level subparsers."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "warehouse",
        help="write a generated warehouse map (blocks of shelves and aisles)",
        description="Write a MovingAI .map file of a warehouse: ROWS x COLS blocks of shelves "
        "(SHELF_H x SHELF_W obstacle cells each), AISLE free cells between blocks and BORDER "
        "around them; every free cell is connected. Use the file like any map: "
        "env.map_file, env.instances, poaql eval --map / --cases, poaql render --map.",
    )
    p.add_argument("--rows", type=int, default=6, help="blocks stacked vertically (6)")
    p.add_argument("--cols", type=int, default=4, help="blocks side by side (4)")
    p.add_argument("--shelf-h", type=int, default=2, help="rows of one block (2)")
    p.add_argument("--shelf-w", type=int, default=6, help="columns of one block (6)")
    p.add_argument("--aisle", type=int, default=2, help="free cells between blocks (2)")
    p.add_argument("--border", type=int, default=2, help="free cells around the blocks (2)")
    p.add_argument("--out", help="output file or folder (default: ./warehouse-R-C-HxW-A-B.map)")
    p.set_defaults(func=cmd_warehouse)
    return p
