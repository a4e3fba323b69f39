"""Generated warehouses (env/warehouse.py, `poaql warehouse`): exact layout, a valid map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from poaql_dist.cli import main
from poaql_dist.env.instance import InstanceError
from poaql_dist.env.instances import largest_component
from poaql_dist.env.movingai import instance_from_map, load_map
from poaql_dist.env.warehouse import WarehouseLayout, map_text

REPO = Path(__file__).resolve().parents[1]


def test_small_layout_exact() -> None:
    layout = WarehouseLayout(rows=2, cols=2, shelf_h=1, shelf_w=3, aisle=1, border=1)
    drawn = """
        . . . . . . . . .
        . # # # . # # # .
        . . . . . . . . .
        . # # # . # # # .
        . . . . . . . . .
    """
    expected = np.array([[c == "#" for c in row.split()] for row in drawn.strip().splitlines()])
    assert layout.shape == (5, 9)
    assert np.array_equal(layout.obstacles(), expected)
    assert layout.name == "warehouse-2-2-1x3-1-1"


def test_every_free_cell_is_connected_and_the_file_reads_back(tmp_path: Path) -> None:
    layout = WarehouseLayout()
    grid = layout.obstacles()
    assert grid.shape == (26, 34) and int((~grid).sum()) == 596
    assert np.array_equal(largest_component(grid), ~grid)
    path = tmp_path / "w.map"
    path.write_text(map_text(grid))
    assert np.array_equal(load_map(path), grid)
    inst = instance_from_map(load_map(path), 149, np.random.default_rng(0))
    assert inst.num_agents == 149


def test_committed_maps_are_the_generator_output() -> None:
    for path in sorted((REPO / "configs" / "maps").glob("warehouse-*.map")):
        r, c, hw, a, b = path.stem.split("-")[1:]
        h, w = hw.split("x")
        layout = WarehouseLayout(int(r), int(c), int(h), int(w), int(a), int(b))
        assert path.read_text() == map_text(layout.obstacles())


def test_bad_layouts_are_one_line_errors(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(InstanceError, match="aisle must be >= 1"):
        WarehouseLayout(aisle=0)
    assert main(["warehouse", "--rows", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rows must be >= 1" in err[0]


def test_cli_writes_the_named_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["warehouse", "--rows", "2", "--cols", "2", "--out", str(tmp_path)]) == 0
    out = tmp_path / "warehouse-2-2-2x6-2-2.map"
    # 2 x 2 + 2 x 2 rows + 2 aisle, 2 x 2 + 2 x 6 columns + 2 aisle; 180 - 48 shelf cells
    assert capsys.readouterr().out.strip() == (
        f"wrote {out}: 10 x 18, 132 free cells (one agent per 4 free cells: 33 agents)"
    )
    assert load_map(out).shape == (10, 18)
