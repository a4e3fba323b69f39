"""`poaql bench learner` and `poaql bench replay` run and end with one JSON object."""

from __future__ import annotations

import json

import pytest

from poaql_dist.cli import main


def _last_json(capsys: pytest.CaptureFixture[str]) -> dict:
    out = capsys.readouterr().out.strip().splitlines()
    assert out
    return json.loads(out[-1])


def test_bench_learner_json(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["bench", "learner", "--learners", "1,2", "--json", "--seconds", "0.2"]
    assert main([*argv, "--repeats", "1"]) == 0
    data = _last_json(capsys)
    assert data["benchmark"] == "learner"
    cases = {(c["method"], c["learners"]): c for c in data["cases"]}
    assert set(cases) == {("poaql", 1), ("poaql", 2), ("vdn", 1), ("vdn", 2)}
    keys = {"method", "learners", "batch_per_rank", "buffers", "updates_per_s", "samples_per_s"}
    for (method, n), c in cases.items():
        assert keys <= c.keys()
        assert c["batch_per_rank"] == 256 and c["threads"] == 1 and c["repeats"] == 1
        assert c["updates_per_s"] > 0 and c["device"] == "cpu" and c["backend"] == "gloo"
        assert c["samples_per_s"] == pytest.approx(n * c["buffers"] * 256 * c["updates_per_s"])
        assert c["buffers"] == (2 if method == "poaql" else 1)
        one = cases[(method, 1)]["samples_per_s"]
        assert c["speedup"] == pytest.approx(c["samples_per_s"] / one)
    assert cases[("vdn", 1)]["agents_per_sample"] == 10
    assert cases[("poaql", 1)]["agents_per_sample"] == 1


def test_the_learner_bench_measures_what_make_train_local_trains() -> None:
    """The bench's default config is the Makefile's CONFIG: "the default settings" are one."""
    import re
    from pathlib import Path

    from poaql_dist.bench.learning_bench import RECIPE

    root = Path(__file__).resolve().parents[1]
    make_default = re.search(r"^CONFIG\s*\?=\s*(\S+)$", (root / "Makefile").read_text(), re.M)
    assert make_default is not None
    assert (root / make_default.group(1)).resolve() == RECIPE.resolve()


def test_bench_learner_batches(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["bench", "learner", "--batch", "32,128", "--json", "--seconds", "0.2"]
    assert main([*argv, "--repeats", "1"]) == 0
    cases = {(c["method"], c["batch_per_rank"]): c for c in _last_json(capsys)["cases"]}
    assert set(cases) == {("poaql", 32), ("poaql", 128), ("vdn", 32), ("vdn", 128)}
    for (_, batch), c in cases.items():
        per_buffer = batch * c["updates_per_s"]
        assert c["samples_per_s_per_buffer"] == pytest.approx(per_buffer)
        assert c["samples_per_s"] == pytest.approx(c["buffers"] * per_buffer)
        assert c["samples_per_s_per_core"] == pytest.approx(c["samples_per_s"])  # 1 rank, 1 thread
    assert main(["bench", "learner", "--batch", "0"]) == 2
    assert "--batch expects batch sizes >= 1" in capsys.readouterr().err


def test_bench_learner_reports_and_takes_the_precision(capsys: pytest.CaptureFixture[str]) -> None:
    import torch

    from poaql_dist.learning.precision import compute_dtype, name_of

    argv = ["bench", "learner", "--json", "--seconds", "0.2", "--repeats", "1", "--batch", "32"]
    assert main([*argv, "--set", "train.precision=fp32"]) == 0
    assert {c["precision"] for c in _last_json(capsys)["cases"]} == {"fp32"}
    assert main(argv) == 0  # the recipe's `auto`: what this machine's CPU resolves it to
    expected = name_of(compute_dtype("auto", torch.device("cpu")))
    assert {c["precision"] for c in _last_json(capsys)["cases"]} == {expected}
    assert main([*argv, "--set", "train.precision=half"]) == 2
    assert "train.precision must be one of fp32, bf16, auto" in capsys.readouterr().err
    assert main([*argv, "--set", "train.method=vdn"]) == 2
    assert "drop --set train.method" in capsys.readouterr().err


def test_bench_rejects_bad_lists(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "learner", "--learners", "one"]) == 2
    assert "--learners expects a list like 1,2" in capsys.readouterr().err


def test_bench_replay_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "replay", "--seconds", "0.2", "--repeats", "1"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 2  # a human line, then the JSON
    data = json.loads(out[-1])
    assert data["benchmark"] == "replay"
    for key in ("inserts_per_s", "sampled_batches_per_s"):
        assert data[key] > 0, key
    assert data["batch"] == 64
    assert data["bytes_per_ego_sample"] > 0 and data["bytes_per_alt_sample"] > 0
    assert data["chunk_ego_samples"] > 0 and data["chunk_alt_samples"] > 0


def test_bench_rejects_bad_durations(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "replay", "--seconds", "0", "--repeats", "1"]) == 2
    assert "--seconds" in capsys.readouterr().err


def test_bench_env_measures_each_conflict_mode() -> None:
    from poaql_dist.bench.env_bench import MODES, measure

    assert MODES == ("bans", "pibt")
    for mode in MODES:
        r = measure(6, 0.1, 3, 2, seconds=0.05, repeats=1, conflict_mode=mode)
        assert r.conflict_mode == mode and r.agent_steps_per_s > 0 and r.batch == 2


def test_bench_crowd_json(capsys: pytest.CaptureFixture[str]) -> None:
    from poaql_dist.cli import main

    assert (
        main(["bench", "crowd", "--agents", "8", "--seconds", "0.2", "--repeats", "1", "--json"])
        == 0
    )
    data = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    by_k = {c["max_neighbors"]: c for c in data["cases"]}
    assert set(by_k) == {4, 0} and all(c["agents"] == 8 for c in data["cases"])
    # At most K pair samples per egoistic sample with K = 4.
    k4 = by_k[4]
    assert k4["alt_samples_per_env_step"] <= 4 * k4["ego_samples_per_env_step"] + 1e-9
    assert k4["learner_s_per_env_step"] > 0 and k4["env_steps_per_s"] > 0
    assert {c["precision"] for c in data["cases"]} == {"fp32"}  # configs/crowd.yaml's


def test_bench_crowd_takes_a_precision(capsys: pytest.CaptureFixture[str]) -> None:
    from poaql_dist.cli import main

    argv = ["bench", "crowd", "--agents", "8", "--seconds", "0.1", "--repeats", "1", "--json"]
    assert main([*argv, "--set", "train.precision=bf16"]) == 0
    cases = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["cases"]
    assert {c["precision"] for c in cases} == {"bf16"}
    assert main([*argv, "--set", "train.precison=bf16"]) == 2
    assert "unknown config key 'train.precison'" in capsys.readouterr().err


FLEET_MAP = """type octile
height 6
width 10
map
..........
.@@@.@@@S.
.EEE.EEE..
..........
.@@@.@@@..
..........
"""


def test_bench_fleet_json(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    """A tiny fleet case: the keys, and figures that hang together (LoRR's E and S cells are
    free cells)."""
    path = tmp_path / "tiny-warehouse.map"
    path.write_text(FLEET_MAP)
    argv = ["bench", "fleet", "--map", str(path), "--agents", "4,12", "--steps", "6", "--json"]
    assert main(argv) == 0
    data = _last_json(capsys)
    assert data["benchmark"] == "fleet"
    cases = data["cases"]
    assert [(c["map"], c["agents"]) for c in cases] == [
        ("tiny-warehouse", 4),
        ("tiny-warehouse", 12),
    ]
    for c in cases:
        assert c["free_cells"] == 60 - 12 and c["policy"] == "pibt" and c["steps"] == 6
        assert c["conflict_mode"] == "bans"
        assert 0 < c["reset_s"] < 60 and c["reset_cpu_s"] >= 0
        assert 0 < c["ms_per_step_median"] <= c["ms_per_step_p95"]
        assert c["act_ms_median"] > 0 and c["env_ms_median"] > 0
        assert c["cpu_ms_per_step_median"] >= 0
        assert 50 < c["rss_mib"] < 4096
        assert 0 <= c["throughput"] <= c["agents"]
        # One map per distinct goal at least, never more than the free cells.
        assert 1 <= c["distance_maps"] <= c["free_cells"]


def test_bench_fleet_plays_a_checkpoint_and_refuses_bad_input(
    tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "tiny-warehouse.map"
    path.write_text(FLEET_MAP)
    argv = ["bench", "fleet", "--map", str(path), "--agents", "6", "--steps", "3", "--json"]
    assert main([*argv, "--policy", "checkpoints/poaql-lifelong"]) == 0
    (case,) = _last_json(capsys)["cases"]
    # The checkpoint's own env: the PIBT shield it was trained under.
    assert case["policy"] == "poaql-lifelong" and case["conflict_mode"] == "pibt"
    assert case["steps"] == 3 and case["ms_per_step_median"] > 0
    assert main(["bench", "fleet", "--map", str(tmp_path / "none.map")]) == 2
    assert main([*argv, "--policy", "nothing-like-this"]) == 2
    assert main([*argv, "--set", "env.num_agents=3"]) == 2  # the case gives the agents
    assert "--map" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.ray
def test_bench_chaos_accounts_for_every_chunk(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    """A one-minute chaos run on configs/debug.yaml, a part SIGKILLed every 3-6 s once the
    learner updates: every kill recovered from, every accepted chunk accounted for (counted =
    in replay + evicted - restored at the start + lost at shard restarts, each shard's last
    incarnation drained exactly of what it inserted) and no non-finite value in the final
    checkpoint."""
    pytest.importorskip("ray")
    out = tmp_path / "chaos"
    argv = ["bench", "chaos", "--config", "configs/debug.yaml", "--minutes", "1", "--json"]
    assert main([*argv, "--kill-every", "3,6", "--seed", "1", "--out", str(out)]) == 0
    data = _last_json(capsys)
    assert data["benchmark"] == "chaos" and data["workers"] == 2 and data["learners"] == 1
    kills, log = data["kills"], data["kill_log"]
    assert sum(kills.values()) == len(log) >= 2, log
    assert {k["kind"] for k in log} <= {"worker", "shard", "learner"}
    assert data["shard_restarts"] == kills["shard"]  # each seen as a new pid
    assert data["group_rebuilds"] >= kills["learner"]
    assert data["worker_restarts"] <= kills["worker"]
    acc = data["accounting"]
    assert acc["identity_holds"] is True, acc
    assert acc["accepted_samples"] == (
        acc["in_replay"] + acc["evicted"] - acc["restored_at_start"] + acc["lost_at_shard_restarts"]
    )
    assert acc["accepted_samples"] > 0 and acc["rejected"] == 0 and acc["rejected_by_reason"] == {}
    assert data["nonfinite_values"] == 0 and data["tensors_checked"] > 0
    assert data["run"]["env_steps"] > 0 and data["checkpoint"].endswith(".pt")
    assert data["baseline"] is None and data["slowdown"] is None
    assert main([*argv, "--out", str(out)]) == 2  # the folder exists
    assert "exists" in capsys.readouterr().err


def test_bench_chaos_refuses_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    base = ["bench", "chaos", "--config", "configs/debug.yaml"]
    for bad, says in (
        (["--kill-every", "60"], "expects LO,HI"),
        (["--kill-every", "9,3"], "0 < LO <= HI"),
        (["--minutes", "0"], "--minutes"),
        (["--workers", "1,2"], "one --workers"),
        (["--config", "nope.yaml"], "no such file"),
    ):
        assert main([*base, *bad]) == 2
        assert says in capsys.readouterr().err
