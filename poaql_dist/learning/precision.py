"""The learner's compute precision (`train.precision`): fp32, or bf16 mixed precision.

Why (issue 23, docs/scaling.md): at batch 256 an update is the networks' arithmetic, and the
convolutions and matrix products run close to what one core gives in fp32. Where the hardware
multiplies bfloat16 natively (AVX512-BF16 or AMX on x86 CPUs, a GPU of the Ampere generation
or later) oneDNN and cuBLAS do twice the products per instruction and move half the bytes: a
16-channel conv forward + backward over 256 views took 0.55x the fp32 time on this project's
2-core machine.

What bf16 means here is the usual mixed precision: `torch.autocast` runs the convolutions and
linear layers of the forward (and so their backward) on bfloat16 copies of the inputs and
weights, accumulating in fp32. On the CPU autocast also reaches inside torch's GRU: its matrix
products and gates run in bf16, its hidden state is carried in fp32 (on CUDA the GRU stays
fp32: `networks.EgoisticNet` says why). Everything else stays fp32: the parameters, Adam and
its moments, the gradients, the dueling heads (the values: `networks.DuelingHead` runs in
`networks.full_precision`), the heuristics, the targets and the loss. So the values a target
reads differ from fp32's by bfloat16's rounding of the features, which tests/test_precision.py
bounds on a training batch.

Acting (rollout workers, evaluation) always runs in fp32: the precision is the learner's.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from poaql_dist.config import PRECISIONS


def native_bf16(device: torch.device) -> bool:
    """Whether `device` multiplies bfloat16 in hardware (else torch emulates it, slower than
    fp32): a CUDA GPU with native bf16 (Ampere and later), or a CPU with AVX512-BF16 or AMX."""
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)
    if device.type == "cpu":
        return bool(torch.backends.mkldnn.is_available() and _cpu_bf16_probe())
    return False


def _cpu_bf16_probe() -> bool:
    # The CPU's own bf16 instructions. Not mkldnn's `_is_mkldnn_bf16_supported`, which says
    # True from AVX-512 up (Skylake, Ice Lake), where oneDNN emulates bf16 slower than fp32.
    # Private torch helpers (torch 2.x): a torch without them gets fp32.
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except (AttributeError, RuntimeError):
        return False


def compute_dtype(precision: str, device: torch.device) -> torch.dtype:
    """The dtype the learner's forward computes in on `device` for `train.precision`."""
    if precision == "fp32":
        return torch.float32
    if precision == "bf16":
        return torch.bfloat16
    if precision == "auto":
        return torch.bfloat16 if native_bf16(device) else torch.float32
    raise ValueError(f"train.precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")


def name_of(dtype: torch.dtype) -> str:
    """'bf16' or 'fp32': what a run log and a benchmark report."""
    return "bf16" if dtype == torch.bfloat16 else "fp32"


@contextlib.contextmanager
def mixed_precision(device: torch.device, dtype: torch.dtype) -> Iterator[None]:
    """Autocast to `dtype` on `device` inside the block; nothing at all for fp32."""
    if dtype == torch.float32:
        yield
        return
    with torch.autocast(device.type, dtype=dtype):
        yield
