"""`poaql bench learner` and `poaql bench replay`: throughput of the learning side.

learner: Adam updates per second per rank on the recipe `make train-local` trains
(`configs/local-b256.yaml`: the paper's training case at batch 256 per buffer; `--batch`
measures others), one torch thread per rank, for `poaql` (egoistic + altruistic batch)
and `vdn` (one batch of joint samples), for each learner-group size N: N processes in a real
torch.distributed group (gloo; NCCL with --device cuda). Each update is what a learner rank
does: `Replay.sample` then `Learner.update` (forward of online and target nets, backward,
all_reduce of the gradients when N > 1, clip, step).

replay: samples per second through `Replay.add` of rollout-sized chunks (both buffers),
`Replay.sample` calls per second (a batch of 64 from each buffer), and the bytes one stored
sample takes in each buffer.

The replay is filled from a real `Rollout` first, so samples have the shapes and the
egoistic/altruistic mix of training. Figures are medians over the repeats.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from poaql_dist.config import Config, load_config
from poaql_dist.learning.learner import Learner, Outcome
from poaql_dist.learning.precision import name_of
from poaql_dist.learning.replay import Replay
from poaql_dist.learning.rollout import Chunk, Rollout, epsilon_at
from poaql_dist.learning.samples import size
from poaql_dist.methods import POAQL, VDN

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
LOCAL = CONFIGS / "local.yaml"
RECIPE = CONFIGS / "local-b256.yaml"
"""What the learner bench measures by default: the recipe `make train-local` trains (the
Makefile's CONFIG), chosen by time to quality (docs/scaling.md, "Batch size")."""
# The learner bench measures one altruistic and one joint method.
METHODS = (POAQL.name, VDN.name)


@dataclass(frozen=True)
class LearnerBenchResult:
    method: str
    learners: int
    """Ranks of the learner group (a real torch.distributed group, one process each)."""
    batch_per_rank: int
    buffers: int
    """Buffers each update draws a batch from (2 for POAQL, 1 for VDN's joint samples)."""
    updates_per_s: float
    """Group updates per second (every rank takes each one)."""
    samples_per_s: float
    """learners x buffers x batch_per_rank x updates_per_s."""
    samples_per_s_per_buffer: float
    """samples_per_s / buffers: what each replay buffer gives per second."""
    samples_per_s_per_core: float
    """samples_per_s / (learners x threads): the learner's cost per sample, inverted."""
    speedup: float
    """samples_per_s over that of one rank at the same batch (nan when 1 was not measured)."""
    agents_per_sample: int
    """Agents in one egoistic sample (VDN's joint samples hold every agent)."""
    device: str
    backend: str
    threads: int
    repeats: int
    seconds: float
    precision: str = "fp32"
    """What the rank computed in: `bf16` (mixed precision) or `fp32` (`train.precision`)."""

    @property
    def batch(self) -> int:
        return self.batch_per_rank


@dataclass(frozen=True)
class ReplayBenchResult:
    batch: int
    capacity: int
    chunk_ego_samples: float
    """Mean egoistic samples per rollout chunk (chunk_steps x num_envs env steps)."""
    chunk_alt_samples: float
    inserts_per_s: float
    """Samples (egoistic + altruistic) per second through `Replay.add`."""
    sampled_batches_per_s: float
    """`Replay.sample(batch)` calls per second, each a batch from both buffers."""
    bytes_per_ego_sample: int
    bytes_per_alt_sample: int
    repeats: int
    seconds: float


def _config(
    method: str,
    config: str | Path | None,
    batch: int | None = None,
    default: Path = LOCAL,
    extra: tuple[str, ...] = (),
) -> Config:
    overrides = [*extra, f"train.method={method}"]
    if batch is not None:
        overrides.append(f"train.batch_size={batch}")
    return load_config(config or default, overrides)


def _chunks(cfg: Config, count: int) -> list[Chunk]:
    """`count` rollout chunks at the initial exploration rate, from untrained nets."""
    rollout = Rollout(cfg)
    return [rollout.collect(cfg.train.chunk_steps, epsilon_at(cfg.train, 0)) for _ in range(count)]


def _fill(cfg: Config, capacity: int, fill_chunks: int) -> Replay:
    replay = Replay(capacity, seed=cfg.train.seed)
    rollout = Rollout(cfg)
    batch = cfg.train.batch_size
    chunks = 0
    while (
        chunks < fill_chunks
        or replay.ego.size < batch
        or (cfg.train.descriptor.altruistic and replay.alt.size < batch)
    ):
        chunk = rollout.collect(cfg.train.chunk_steps, epsilon_at(cfg.train, 0))
        replay.add(chunk.ego, chunk.alt)
        chunks += 1
        if chunks > 100:
            raise RuntimeError(f"bench: rollouts gave fewer than {batch} samples per buffer")
    return replay


def _rate(step: Callable[[], int], seconds: float, repeats: int) -> float:
    """Median over `repeats` of (sum of step() results) / elapsed, each run >= `seconds`."""
    rates = []
    for _ in range(repeats):
        count, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < seconds:
            count += step()
        rates.append(count / elapsed)
    return float(np.median(rates))


def _bench_rank(
    sync: Any,
    method: str,
    config: str | Path | None,
    seconds: float,
    repeats: int,
    fill_chunks: int,
    device: str,
    batch_size: int | None = None,
    extra: tuple[str, ...] = (),
) -> dict[str, Any]:
    """One rank of `learner_bench` (a spawned process): updates per second, median over the
    repeats. Rank 0 keeps the time and ends each repeat with `Learner.leave`, so every rank
    takes the same number of updates and none waits on a collective."""
    import torch.distributed as dist

    cfg = _config(method, config, batch_size, default=RECIPE, extra=extra)
    replay = _fill(cfg, capacity=50_000, fill_chunks=fill_chunks)
    replay.rng = np.random.default_rng(cfg.train.seed + 1000 * sync.rank)  # own batches
    learner = Learner(cfg, device=torch.device(device), sync=sync)
    batch = cfg.train.batch_size
    for _ in range(2):  # warm up allocator and kernels
        learner.update(*replay.sample(batch))
    rates = []
    for _ in range(repeats):
        if sync.world_size > 1:
            dist.barrier()
        count, start = 0, time.perf_counter()
        while True:
            if sync.rank == 0 and time.perf_counter() - start >= seconds:
                learner.leave()
                break
            if learner.update(*replay.sample(batch)).outcome is Outcome.STOPPED:
                break
            count += 1
        if device == "cuda":
            torch.cuda.synchronize()
        rates.append(count / (time.perf_counter() - start))
    ego = replay.ego.sample(1, replay.rng)
    return {
        "updates_per_s": float(np.median(rates)),
        "buffers": 2 if replay.alt.size else 1,
        "batch": batch,
        "agents": int(ego.action.shape[1]) if ego.action.ndim > 1 else 1,
        "threads": torch.get_num_threads(),
        "precision": name_of(learner.compute_dtype),
    }


def _timeout(seconds: float, repeats: int, batch: int | None) -> float:
    """How long a rank may take: filling the replay, then the repeats; the warm-up updates and
    the last update of a repeat grow with the batch (VDN at 512 makes one update a second)."""
    return 120 + 3 * seconds * repeats * max(1.0, (batch or 64) / 64)


def learner_bench(
    seconds: float = 2.0,
    repeats: int = 5,
    methods: tuple[str, ...] = METHODS,
    config: str | Path | None = None,
    fill_chunks: int = 4,
    learners: tuple[int, ...] = (1,),
    device: str = "cpu",
    batches: tuple[int, ...] | None = None,
    overrides: tuple[str, ...] = (),
) -> list[LearnerBenchResult]:
    """Each (method, batch, N) in a fresh group of N processes: what `runtime.learners=N`
    ranks do per update (sample from a filled replay, forward, backward, all_reduce, clip,
    step). `batches`: batch sizes per buffer per rank (None: the config's); `overrides`:
    `--set` keys on top of the config (e.g. `train.precision=fp32`)."""
    from poaql_dist.learning.learner_group import backend_for, run_ranks

    backend = backend_for(torch.device(device))
    for method in methods:  # a bad --set key: a one-line ConfigError here, not in a rank
        _config(method, config, None, RECIPE, overrides)
    results = []
    for method in methods:
        for batch in batches or (None,):
            one_rank: float | None = None
            for n in learners:
                ranks = run_ranks(
                    n, _bench_rank, method, config, seconds, repeats, fill_chunks, device,
                    batch, overrides, backend=backend, timeout_s=_timeout(seconds, repeats, batch),
                )  # fmt: skip
                r0 = ranks[0]
                ups = r0["updates_per_s"]
                samples = n * r0["buffers"] * r0["batch"] * ups
                if n == 1:
                    one_rank = samples
                results.append(
                    LearnerBenchResult(
                        method=method,
                        learners=n,
                        batch_per_rank=r0["batch"],
                        buffers=r0["buffers"],
                        updates_per_s=ups,
                        samples_per_s=samples,
                        samples_per_s_per_buffer=samples / r0["buffers"],
                        samples_per_s_per_core=samples / (n * r0["threads"]),
                        speedup=samples / one_rank if one_rank else float("nan"),
                        agents_per_sample=r0["agents"],
                        device=device,
                        backend=backend,
                        threads=r0["threads"],
                        repeats=repeats,
                        seconds=seconds,
                        precision=r0["precision"],
                    )
                )
    return results


def replay_bench(
    seconds: float = 2.0,
    repeats: int = 5,
    config: str | Path | None = None,
    chunks: int = 4,
    capacity: int | None = None,
) -> ReplayBenchResult:
    torch.set_num_threads(1)
    cfg = _config(POAQL.name, config)  # both buffers
    batch = cfg.train.batch_size
    capacity = capacity or cfg.train.replay_capacity
    parts = _chunks(cfg, chunks)
    pairs = [(c.ego, c.alt) for c in parts if c.ego is not None]
    if not pairs:
        raise RuntimeError("bench: the rollout produced no samples")
    per_chunk = [size(e) + (size(a) if a is not None else 0) for e, a in pairs]
    replay = Replay(capacity, seed=cfg.train.seed)
    for e, a in pairs:  # allocate, and make sure both buffers can be sampled
        replay.add(e, a)
    cursor = [0]

    def insert() -> int:
        k = cursor[0] % len(pairs)
        cursor[0] += 1
        replay.add(*pairs[k])
        return per_chunk[k]

    def sample() -> int:
        replay.sample(batch)
        return 1

    inserts = _rate(insert, seconds, repeats)
    batches = _rate(sample, seconds, repeats)
    return ReplayBenchResult(
        batch=batch,
        capacity=capacity,
        chunk_ego_samples=float(np.mean([size(e) for e, _ in pairs])),
        chunk_alt_samples=float(np.mean([size(a) if a is not None else 0 for _, a in pairs])),
        inserts_per_s=inserts,
        sampled_batches_per_s=batches,
        bytes_per_ego_sample=replay.ego.bytes_per_sample,
        bytes_per_alt_sample=replay.alt.bytes_per_sample,
        repeats=repeats,
        seconds=seconds,
    )
