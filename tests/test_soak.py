"""`poaql bench soak`: RSS growth is measured from the first sample with a full replay, per
process alive throughout and in total; the samples find the driver and Ray's processes."""

from __future__ import annotations

import math
import os

import pytest

from poaql_dist.bench.soak_bench import rss_growth, sample_rss


def _rows(t: float, sizes: dict[int, float]) -> list[dict]:
    return [{"t_s": t, "pid": pid, "role": f"p{pid}", "rss_mb": mb} for pid, mb in sizes.items()]


def test_growth_counts_from_the_first_full_sample_to_the_last() -> None:
    rows = (
        _rows(0, {1: 50, 2: 10})  # filling: ignored
        + _rows(30, {1: 100, 2: 100})  # replay full from here
        + _rows(60, {1: 101, 2: 100, 3: 40})  # a restarted process appears
        + _rows(90, {1: 110, 2: 99, 3: 41})
    )
    total0, total1, growth, worst, name = rss_growth(rows, full_at=30)
    assert (total0, total1) == (200, 250)
    assert growth == pytest.approx(0.25)
    assert worst == pytest.approx(0.10) and name == "p1 (pid 1)"  # pid 3 was not alive at 30 s
    assert all(math.isnan(v) for v in rss_growth(rows, full_at=math.inf)[:4])


def test_growth_of_a_part_of_the_resident_set() -> None:
    rows = [
        {"t_s": t, "pid": 1, "role": "d", "rss_mb": 100 + t, "anon_mb": a, "shmem_mb": 90 + t}
        for t, a in ((0, 10), (30, 10), (60, 11))
    ]
    assert rss_growth(rows, full_at=0)[2] == pytest.approx(0.6)  # the shared pages grew
    assert rss_growth(rows, full_at=0, key="anon_mb")[:3] == (10, 11, pytest.approx(0.1))


def test_samples_include_the_driver() -> None:
    rows = sample_rss(0.0)
    mine = [r for r in rows if r["pid"] == os.getpid()]
    assert len(mine) == 1 and mine[0]["role"] == "driver" and mine[0]["rss_mb"] > 10
    if os.path.exists(f"/proc/{os.getpid()}/status"):  # Linux: the parts add up to the RSS
        parts = mine[0]["anon_mb"] + mine[0]["file_mb"] + mine[0]["shmem_mb"]
        assert 10 < mine[0]["anon_mb"] and abs(parts - mine[0]["rss_mb"]) < 0.05 * mine[0]["rss_mb"]
