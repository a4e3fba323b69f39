"""A rollout: B envs driven by the latest weights it holds, emitting T-step samples in chunks."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from poaql_dist.config import Config
from poaql_dist.env.batched import AgentObs, EpisodeStats, WarehouseEnv
from poaql_dist.learning.emitter import SampleEmitter
from poaql_dist.learning.learner import load_weights
from poaql_dist.learning.methods import emitter_spec
from poaql_dist.learning.samples import AltSamples, EgoSamples, concat
from poaql_dist.policies.pibt import PIBTPolicy
from poaql_dist.policies.qmodel import LearnedPolicy, QModel


@dataclass
class Chunk:
    """What one `collect` produced: samples, finished episodes and how long it took."""

    ego: EgoSamples | None
    alt: AltSamples | None
    env_steps: int
    episodes: list[EpisodeStats] = field(default_factory=list)
    policy_version: int = -1
    act_seconds: float = 0.0
    worker: int = 0


class Rollout:
    def __init__(self, cfg: Config, worker: int = 0) -> None:
        self.cfg = cfg
        self.worker = worker
        seed = cfg.train.seed * 1_000_003 + worker * 10_007
        torch.manual_seed(seed)
        self.env = WarehouseEnv(cfg.env, batch=cfg.train.num_envs)
        self.model = QModel(cfg)
        self.model.requires_grad_(False)
        self.policy = LearnedPolicy(self.model, epsilon=cfg.train.epsilon_start, seed=seed)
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
