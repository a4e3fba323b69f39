"""The learner's compute precision (`train.precision`, poaql_dist/learning/precision.py).

fp32 is the default and changes nothing (the golden tables of test_losses.py and the
bit-for-bit tests of test_learner.py run in it). bf16 must really run the convolutions and
linear layers in bfloat16, keep the values (dueling heads), the GRU's state and everything
after them in fp32, and give a loss and gradients within the stated tolerance of fp32's on a
training batch. `auto`'s probe is replaced here by both answers: what it reads is the CPU's
own bf16 instructions (AVX512-BF16, AMX), which a test cannot choose.
"""

from __future__ import annotations

import pytest
import torch

from poaql_dist.config import ConfigError, load_config
from poaql_dist.learning import precision
from poaql_dist.learning.learner import Learner
from poaql_dist.learning.precision import compute_dtype, mixed_precision
from poaql_dist.learning.replay import Replay
from poaql_dist.learning.rollout import Rollout
from poaql_dist.policies.networks import full_precision
from tests.conftest import TINY

torch.set_num_threads(1)

CPU = torch.device("cpu")

# Stated tolerances of bf16 against fp32 on one training batch of 64 per buffer. Measured on
# December 21: loss relative differences of 4e-6 (poaql), 4e-5 (vdn), 2e-6 (iql-team) and
# gradient cosines of 0.99998-0.99999; the bounds leave 25x and 20x room.
LOSS_RTOL = 1e-3
GRAD_COSINE = 0.9995


def _cfg(method: str, prec: str):
    return load_config(None, [*TINY, f"train.method={method}", f"train.precision={prec}"])


def _batch(method: str):
    cfg = _cfg(method, "fp32")
    chunk = Rollout(cfg).collect(40, epsilon=0.8)
    replay = Replay(2000, seed=1)
    replay.add(chunk.ego, chunk.alt)
    return replay.sample(64)


def test_precision_names_resolve_to_dtypes(monkeypatch: pytest.MonkeyPatch) -> None:
    assert compute_dtype("fp32", CPU) == torch.float32
    assert compute_dtype("bf16", CPU) == torch.bfloat16
    monkeypatch.setattr(precision, "_cpu_bf16_probe", lambda: True)
    assert compute_dtype("auto", CPU) == torch.bfloat16
    monkeypatch.setattr(precision, "_cpu_bf16_probe", lambda: False)
    assert compute_dtype("auto", CPU) == torch.float32  # emulated bf16 is slower than fp32
    with pytest.raises(ValueError, match=r"train\.precision"):
        compute_dtype("fp16", CPU)


def test_an_unknown_precision_is_a_one_line_config_error() -> None:
    with pytest.raises(ConfigError, match=r"train\.precision must be one of fp32, bf16, auto"):
        _cfg("poaql", "half")


def test_fp32_is_the_default_and_autocasts_nothing() -> None:
    assert load_config(None, list(TINY)).train.precision == "fp32"
    conv = torch.nn.Conv2d(1, 2, 3)
    with mixed_precision(CPU, torch.float32):
        assert not torch.is_autocast_enabled("cpu")
        assert conv(torch.zeros(1, 1, 3, 3)).dtype == torch.float32
    with mixed_precision(CPU, torch.bfloat16):
        assert conv(torch.zeros(1, 1, 3, 3)).dtype == torch.bfloat16
        with full_precision(torch.zeros(1)):
            assert conv(torch.zeros(1, 1, 3, 3)).dtype == torch.float32


def _dtypes_seen(learner: Learner, ego, alt) -> dict[str, torch.dtype]:
    """The output dtype of a convolution, the view encoder's linear layer and the heads in one
    update."""
    seen: dict[str, torch.dtype] = {}
    modules = {
        "conv": learner.online.ego.view.conv1,
        "view_linear": learner.online.ego.view.out,
        "ego_head": learner.online.ego.head,
    }
    if learner.online.alt is not None:
        modules["alt_head"] = learner.online.alt.head

    def hook(name: str):
        def record(_module, _inputs, out) -> None:  # returns None: keeps the output
            seen.setdefault(name, out[1].dtype if isinstance(out, tuple) else out.dtype)

        return record

    modules["gru_state"] = learner.online.ego.gru  # (output, h): the hidden state's dtype
    handles = [m.register_forward_hook(hook(name)) for name, m in modules.items()]
    learner.update(ego, alt)
    for h in handles:
        h.remove()
    return seen


@pytest.mark.parametrize("method", ["poaql", "vdn"])
def test_bf16_runs_the_features_in_bfloat16_and_the_values_in_fp32(method: str) -> None:
    ego, alt = _batch(method)
    seen = _dtypes_seen(Learner(_cfg(method, "bf16")), ego, alt)
    assert seen["conv"] == seen["view_linear"] == torch.bfloat16
    assert seen["ego_head"] == seen["gru_state"] == torch.float32
    if method == "poaql":
        assert seen["alt_head"] == torch.float32
    fp32 = _dtypes_seen(Learner(_cfg(method, "fp32")), ego, alt)
    assert set(fp32.values()) == {torch.float32}
    # The parameters and Adam's moments stay fp32 whatever the precision.
    learner = Learner(_cfg(method, "bf16"))
    learner.update(ego, alt)
    state = learner.optimizer.state_dict()["state"]
    assert {p.dtype for p in learner.online.parameters()} == {torch.float32}
    assert {s["exp_avg"].dtype for s in state.values()} == {torch.float32}


def test_on_the_cpu_autocast_reaches_the_grus_products_and_keeps_its_state_fp32() -> None:
    """What docs/scaling.md and learning/precision.py say of the GRU on the CPU: its matrix
    products run in bf16 (its output moves), its hidden state comes back as fp32."""
    torch.manual_seed(0)
    gru = torch.nn.GRU(81, 64, batch_first=True)
    diffs = torch.randint(-1, 2, (32, 10, 81)).float()
    _, h32 = gru(diffs)
    with mixed_precision(CPU, torch.bfloat16):
        _, h16 = gru(diffs)
    assert h16.dtype == torch.float32
    assert not torch.equal(h16, h32)
    assert torch.allclose(h16, h32, atol=0.05)


def _loss_and_grad(learner: Learner, ego, alt) -> tuple[float, torch.Tensor]:
    with mixed_precision(learner.device, learner.compute_dtype):
        loss, _ = learner.loss_fn(learner.online, learner.target, ego, alt)
    assert loss.dtype == torch.float32
    learner.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad = torch.cat([p.grad.flatten() for p in learner.params if p.grad is not None])
    return float(loss.detach()), grad


@pytest.mark.parametrize("method", ["poaql", "vdn", "iql-team"])
def test_bf16_loss_and_gradients_are_within_the_stated_tolerance_of_fp32(method: str) -> None:
    ego, alt = _batch(method)
    # Same seed: the two learners start from the same parameters.
    loss32, grad32 = _loss_and_grad(Learner(_cfg(method, "fp32")), ego, alt)
    loss16, grad16 = _loss_and_grad(Learner(_cfg(method, "bf16")), ego, alt)
    assert loss16 != loss32  # bf16 really ran
    assert abs(loss16 - loss32) <= LOSS_RTOL * abs(loss32)
    cosine = torch.nn.functional.cosine_similarity(grad16, grad32, dim=0)
    assert cosine >= GRAD_COSINE
