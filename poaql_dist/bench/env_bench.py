"""`poaql bench env`: agent-steps per second of the batched env, greedy proposals, bans.

Measures the whole loop a rollout runs per step: greedy values and rankings from the egoistic
heuristic, conflict resolution by bans, execution, and the full compact egoistic and
altruistic observations (views, histories, neighbour lists), single process and one thread.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from poaql_dist.env.batched import WarehouseEnv
from poaql_dist.env.config import EnvConfig
from poaql_dist.policies.reference import GreedyPolicy

CASES = ((10, 0.2, 10), (40, 0.2, 40), (100, 0.2, 100))
BATCHES = (1, 16)


@dataclass(frozen=True)
class EnvBenchResult:
    size: int
    density: float
    agents: int
    batch: int
    agent_steps_per_s: float
    bytes_per_agent_obs: float
    repeats: int


def measure(size: int, density: float, agents: int, batch: int, seconds: float, repeats: int):
    cfg = EnvConfig(height=size, width=size, density=density, num_agents=agents)
    env = WarehouseEnv(cfg, batch=batch)
    policy = GreedyPolicy()
    obs = env.reset(seed=0)
    for _ in range(20):  # compile and warm caches
        obs = env.step(*policy.act(env, obs)).obs
    rates = []
    for _ in range(repeats):
        steps, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < seconds:
            for _ in range(10):
                obs = env.step(*policy.act(env, obs)).obs
            steps += 10
        rates.append(steps * batch * agents / elapsed)
    return EnvBenchResult(
        size, density, agents, batch, float(np.median(rates)), obs.bytes_per_agent(), repeats
    )


def run(seconds: float = 1.0, repeats: int = 5) -> list[EnvBenchResult]:
    return [
        measure(size, density, agents, batch, seconds, repeats)
        for size, density, agents in CASES
        for batch in BATCHES
    ]
