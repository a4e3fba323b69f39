"""A rollout: B envs driven by the latest weights it holds, emitting T-step samples in chunks."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from poaql_dist.config import Config, TrainConfig
from poaql_dist.env.batched import AgentObs, EpisodeStats, WarehouseEnv
from poaql_dist.learning.emitter import SampleEmitter
from poaql_dist.learning.learner import load_weights
from poaql_dist.learning.methods import emitter_spec
from poaql_dist.learning.samples import AltSamples, EgoSamples, concat
from poaql_dist.policies.pibt import PIBTPolicy
from poaql_dist.policies.qmodel import LearnedPolicy, QModel


def epsilon_at(train: TrainConfig, env_steps: int) -> float:
    """The exploration rate after `env_steps` env steps: train.epsilon_start, less
    train.epsilon_decay per env step, never below train.epsilon_end (the one schedule: the
    driver sets it, the coordinator and a fresh rollout start at it)."""
    return max(train.epsilon_end, train.epsilon_start - train.epsilon_decay * env_steps)


# Worker ids. The runtime (the driver, the supervisor, the coordinator's worker table, the status
# page, workers.json) counts Ray's rollout workers from 0: its worker index. A chunk carries a
# worker id (`Chunk.worker`, the wire's `meta.worker`, the replay's per-sender counters) that
# also seeds its rollout, counted from 1 so that 0 stays the serial mode's one rollout; chunks
# in replay snapshots and tests hold those ids. `chunk_worker_id` is the one place the two meet.
SERIAL_WORKER_ID = 0
"""The worker id of the serial mode's rollout (its chunks and its seed)."""


def chunk_worker_id(worker_index: int) -> int:
    """The worker id of Ray rollout worker `worker_index` (0-based): `worker_index + 1`."""
    return worker_index + 1


@dataclass
class Chunk:
    """What one `collect` produced: samples, finished episodes and how long it took."""

    ego: EgoSamples | None
    alt: AltSamples | None
    env_steps: int
    episodes: list[EpisodeStats] = field(default_factory=list)
    policy_version: int = -1
    act_seconds: float = 0.0
    worker: int = SERIAL_WORKER_ID
    """The worker id of its rollout (`chunk_worker_id`)."""


class Rollout:
    def __init__(self, cfg: Config, worker: int = SERIAL_WORKER_ID) -> None:
        """`worker`: the worker id its chunks carry and its seed is drawn from (the serial
        rollout's, or `chunk_worker_id` of a Ray worker's index)."""
        self.cfg = cfg
        self.worker = worker
        seed = cfg.train.seed * 1_000_003 + worker * 10_007
        torch.manual_seed(seed)
        self.env = WarehouseEnv(cfg.env, batch=cfg.train.num_envs)
        self.model = QModel(cfg)
        self.model.requires_grad_(False)
        self.policy = LearnedPolicy(self.model, epsilon=epsilon_at(cfg.train, 0), seed=seed)
        self.obs = self.env.reset(seed=seed)
        self.emitter = SampleEmitter(emitter_spec(cfg), self.obs)
        self.version = -1
        # Expert episodes: the first `expert_envs` envs follow PIBT (the planner sees the same
        # env), the rest the policy; every transition goes to the replay alike.
        self.experts = cfg.train.expert_envs
        self.expert = PIBTPolicy(seed=seed) if self.experts else None

    def set_weights(self, version: int, arrays: dict[str, np.ndarray]) -> None:
        # Any other version, older included: a learner group rebuilt from a checkpoint
        # publishes the checkpoint's (older) version, and those are the weights to act with.
        if version != self.version:
            load_weights(self.model, arrays)
            self.version = version

    def collect(self, steps: int, epsilon: float) -> Chunk:
        """Run `steps` batched env steps (steps x B env steps) at exploration `epsilon`."""
        self.policy.epsilon = epsilon
        egos, alts, episodes = [], [], []
        start = time.perf_counter()
        for _ in range(steps):
            proposed, ranking = self.policy.act(self.env, self.obs)
            greedy = self.policy.last_greedy
            assert greedy is not None  # act() sets it
            if self.expert is not None:
                k = self.experts
                planned, planned_ranking = self.expert.act(self.env, self.obs)
                proposed, ranking = proposed.copy(), ranking.copy()
                proposed[:k], ranking[:k] = planned[:k], planned_ranking[:k]
            res = self.env.step(proposed, ranking)
            final_greedy = None
            if res.final_obs is not None:
                # Greedy actions at the final observations, for the envs that ended only.
                ended = np.flatnonzero(res.terminated | res.truncated)
                final_greedy = np.zeros_like(res.actions)
                final_greedy[ended] = self.policy.greedy(
                    AgentObs(*(a[ended] for a in res.final_obs))
                )
            ego, alt = self.emitter.add(res, greedy, final_greedy)
            if ego is not None:
                egos.append(ego)
            if alt is not None:
                alts.append(alt)
            episodes.extend(res.episodes)
            self.obs = res.obs
        return Chunk(
            ego=concat(egos) if egos else None,
            alt=concat(alts) if alts else None,
            env_steps=steps * self.env.batch,
            episodes=episodes,
            policy_version=self.version,
            act_seconds=time.perf_counter() - start,
            worker=self.worker,
        )
