"""The CUDA path of the learner (runtime.learner_num_gpus > 0, `poaql bench learner --device
cuda`). It runs where torch sees a GPU and reports a skip with the reason elsewhere; the
development machine has none, so these ran only where a GPU was lent (see docs/scaling.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from poaql_dist.config import load_config
from poaql_dist.learning.learner import Learner, learner_device
from poaql_dist.learning.replay import Replay
from poaql_dist.learning.rollout import Rollout
from tests.conftest import TINY

pytestmark = pytest.mark.skipif(
    not torch.cuda.is_available(), reason="torch sees no CUDA device on this machine"
)


def test_a_gpu_learner_matches_the_cpu_learner_after_three_updates() -> None:
    cfg = load_config(None, [*TINY, "runtime.learner_num_gpus=1"])
    assert learner_device(cfg).type == "cuda"
    chunk = Rollout(cfg).collect(40, epsilon=0.8)
    replay = Replay(4000, seed=1)
    replay.add(chunk.ego, chunk.alt)
    batches = [replay.sample(64) for _ in range(3)]
    gpu, cpu = Learner(cfg), Learner(cfg, device=torch.device("cpu"))
    assert next(gpu.online.parameters()).is_cuda
    for ego, alt in batches:
        gpu.update(ego, alt)
        cpu.update(ego, alt)
    _, w_gpu = gpu.weights()
    _, w_cpu = cpu.weights()
    for k in w_cpu:  # cuDNN kernels differ from the CPU's in rounding, not in what they compute
        np.testing.assert_allclose(w_gpu[k], w_cpu[k], rtol=1e-3, atol=1e-5, err_msg=k)


def test_bench_learner_runs_on_cuda(capsys: pytest.CaptureFixture[str]) -> None:
    from poaql_dist.cli import main

    assert main(["bench", "learner", "--device", "cuda", "--json", "--seconds", "0.5",
                 "--repeats", "1"]) == 0  # fmt: skip
    data = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {c["device"] for c in data["cases"]} == {"cuda"}
    assert all(c["backend"] == "nccl" and c["updates_per_s"] > 0 for c in data["cases"])


def test_bf16_on_the_gpu_is_within_the_cpu_test_tolerance_of_fp32() -> None:
    """The recipe's `precision: auto` picks bf16 on a GPU with native bf16 (Ampere and
    later): the convolutions in bfloat16, the GRU and the heads in fp32 (CUDA's autocast
    would run cuDNN's GRU in fp16), and the CPU test's bounds."""
    from tests.test_precision import GRAD_COSINE, LOSS_RTOL, _batch, _dtypes_seen, _loss_and_grad

    if not torch.cuda.is_bf16_supported(including_emulation=False):
        pytest.skip("this GPU has no native bf16")
    ego, alt = _batch("poaql")
    gpu = ["runtime.learner_num_gpus=1", "train.method=poaql"]
    fp32 = Learner(load_config(None, [*TINY, *gpu, "train.precision=fp32"]))
    auto = Learner(load_config(None, [*TINY, *gpu, "train.precision=auto"]))
    assert auto.compute_dtype == torch.bfloat16
    loss32, grad32 = _loss_and_grad(fp32, ego, alt)
    loss16, grad16 = _loss_and_grad(auto, ego, alt)
    assert loss16 != loss32
    assert abs(loss16 - loss32) <= LOSS_RTOL * abs(loss32)
    assert torch.nn.functional.cosine_similarity(grad16, grad32, dim=0) >= GRAD_COSINE
    seen = _dtypes_seen(Learner(load_config(None, [*TINY, *gpu, "train.precision=bf16"])), ego, alt)
    assert seen["conv"] == torch.bfloat16
    assert seen["gru_state"] == seen["ego_head"] == seen["alt_head"] == torch.float32
