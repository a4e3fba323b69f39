"""The table of metric names (poaql_dist/metric_names.py) is the columns of metrics.parquet:
exactly what a short serial run writes, in its order, and what the committed Ray runs wrote."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

from poaql_dist import metric_names as mn
from poaql_dist.config import load_config
from poaql_dist.runtime.driver import Trainer
from tests.conftest import SMALL_NETS, TINY

REPO = Path(__file__).resolve().parents[1]
SHORT = ("train.learning_starts=16", "train.log_every=32", "train.eval_every=64",
         "train.eval_episodes=2", "train.checkpoint_every=1000", "train.total_env_steps=128",
         "name=names")  # fmt: skip


def test_a_serial_run_writes_exactly_the_tables_serial_columns(tmp_path: Path) -> None:
    cfg = load_config(None, [*TINY, *SMALL_NETS, *SHORT])
    Trainer(cfg, tmp_path / "names").run()
    table = pq.read_table(tmp_path / "names" / "metrics.parquet")
    assert tuple(table.column_names) == mn.columns(serial=True)
    rows = table.to_pylist()
    assert rows[-1][mn.ENV_STEPS] == 128 and rows[-1][mn.EVAL_SOC] is not None
    assert mn.POLICY_LAG not in table.column_names  # the Ray parts' columns only


def test_the_committed_ray_run_has_exactly_the_tables_ray_columns() -> None:
    """checkpoints/poaql-lifelong was trained on Ray by today's driver (no chunk rejected)."""
    names = pq.read_schema(REPO / "checkpoints" / "poaql-lifelong" / "metrics.parquet").names
    assert tuple(names) == mn.columns(serial=False)


@pytest.mark.parametrize("run", sorted(p.name for p in (REPO / "checkpoints").iterdir()))
def test_every_committed_column_is_in_the_table(run: str) -> None:
    path = REPO / "checkpoints" / run / "metrics.parquet"
    if not path.is_file():
        pytest.skip(f"{run} has no metrics.parquet")
    for name in pq.read_schema(path).names:
        assert mn.metric(name).name == name


def test_rejection_columns_sit_after_rejection_restarts() -> None:
    cols = mn.columns(serial=False, rejected=("values", "layout"))
    at = cols.index(mn.REJECTION_RESTARTS)
    assert cols[at + 1 : at + 4] == ("rejected_layout", "rejected_values", mn.SKIPPED_UPDATES)
    assert mn.metric("rejected_layout") == mn.Metric(
        "rejected_layout", "chunks the replay shards rejected for `layout`", "chunks"
    )
    for unknown in ("rejected_", "eval_makespan", "q_ego"):
        with pytest.raises(KeyError):
            mn.metric(unknown)


def test_every_metric_has_a_meaning_and_a_unit_and_one_name() -> None:
    groups = (mn.PROGRESS, mn.LOSSES, mn.EVALUATION, mn.SERIAL, mn.DISTRIBUTED, mn.QUALITY)
    for group in groups:
        assert len({m.name for m in group}) == len(group)
        for m in group:
            assert m.meaning and m.unit and m.meaning[0].islower(), m
    # skipped_updates is written by both parts, with one meaning.
    both = [m for g in groups for m in g if m.name == mn.SKIPPED_UPDATES]
    assert len(both) == 2 and both[0] == both[1]
    assert len(mn.METRICS) == sum(len(g) for g in groups) - 1
    assert mn.columns(serial=True)[:3] == (mn.ENV_STEPS, mn.UPDATES, mn.EPISODES)
    assert mn.columns(serial=True)[-3:] == mn.QUALITY_KEYS
