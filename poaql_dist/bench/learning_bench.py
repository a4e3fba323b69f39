"""`poaql bench learner` and `poaql bench replay`: throughput of the learning side.

learner: Adam updates per second at batch 64 per buffer on the local config (the paper's
training case), one torch thread, for `poaql` (egoistic + altruistic batch) and `vdn` (one
batch of joint samples). Each update is what the serial driver does: `Replay.sample` then
`Learner.update` (forward of online and target nets, backward, clip, step).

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

import numpy as np
import torch

from poaql_dist.config import Config, load_config
from poaql_dist.learning.learner import Learner
from poaql_dist.learning.replay import Replay
from poaql_dist.learning.rollout import Chunk, Rollout
from poaql_dist.learning.samples import size

LOCAL = Path(__file__).resolve().parents[2] / "configs" / "local.yaml"
METHODS = ("poaql", "vdn")


@dataclass(frozen=True)
class LearnerBenchResult:
    method: str
    batch: int
    buffers: int
    """Buffers each update draws a batch from (2 for POAQL, 1 for VDN's joint samples)."""
    updates_per_s: float
    samples_per_s: float
    """buffers x batch x updates_per_s."""
    agents_per_sample: int
    """Agents in one egoistic sample (VDN's joint samples hold every agent)."""
    threads: int
    repeats: int
    seconds: float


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


def _config(method: str, config: str | Path | None) -> Config:
    return load_config(config or LOCAL, [f"train.method={method}"])


def _chunks(cfg: Config, count: int) -> list[Chunk]:
    """`count` rollout chunks at the initial exploration rate, from untrained nets."""
    rollout = Rollout(cfg)
    return [rollout.collect(cfg.train.chunk_steps, cfg.train.epsilon_start) for _ in range(count)]


def _fill(cfg: Config, capacity: int, fill_chunks: int) -> Replay:
    replay = Replay(capacity, seed=cfg.train.seed)
    rollout = Rollout(cfg)
    batch = cfg.train.batch_size
    chunks = 0
    while (
        chunks < fill_chunks
        or replay.ego.size < batch
        or (cfg.train.method.startswith("poaql") and replay.alt.size < batch)
    ):
        chunk = rollout.collect(cfg.train.chunk_steps, cfg.train.epsilon_start)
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


def learner_bench(
    seconds: float = 2.0,
    repeats: int = 5,
    methods: tuple[str, ...] = METHODS,
    config: str | Path | None = None,
    fill_chunks: int = 4,
) -> list[LearnerBenchResult]:
    torch.set_num_threads(1)
    results = []
    for method in methods:
        cfg = _config(method, config)
        batch = cfg.train.batch_size
        replay = _fill(cfg, capacity=50_000, fill_chunks=fill_chunks)
        learner = Learner(cfg)
        buffers = 2 if replay.alt.size else 1

        def update(replay: Replay = replay, learner: Learner = learner, batch: int = batch) -> int:
            learner.update(*replay.sample(batch))
            return 1

        for _ in range(2):  # warm up allocator and kernels
            update()
        ups = _rate(update, seconds, repeats)
        ego = replay.ego.sample(1, replay.rng)
        results.append(
            LearnerBenchResult(
                method=method,
                batch=batch,
                buffers=buffers,
                updates_per_s=ups,
                samples_per_s=buffers * batch * ups,
                agents_per_sample=int(ego.action.shape[1]) if ego.action.ndim > 1 else 1,
                threads=torch.get_num_threads(),
                repeats=repeats,
                seconds=seconds,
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
    cfg = _config("poaql", config)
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
