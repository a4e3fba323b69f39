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
