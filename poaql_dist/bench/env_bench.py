"""`poaql bench env`: agent-steps per second of the batched env, greedy proposals, under
each conflict mode that a bans method trains in (`bans`, and the PIBT shield `pibt`).

Measures the whole loop a rollout runs per step: greedy values and rankings from the egoistic
heuristic, conflict resolution, execution, and the full compact egoistic and altruistic
observations (views, histories, neighbour lists), single process and one thread. The crowd
case (64 x 64, 256 agents) is where the bans loop's passes and PIBT's linear sweep part.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from poaql_dist.env.batched import WarehouseEnv
from poaql_dist.env.config import BANS_MODE, PIBT_MODE, ConflictMode, EnvConfig
from poaql_dist.policies.reference import GreedyPolicy

CASES = ((10, 0.2, 10), (40, 0.2, 40), (100, 0.2, 100), (64, 0.2, 256))
BATCHES = (1, 16)
MODES: tuple[ConflictMode, ...] = (BANS_MODE, PIBT_MODE)


@dataclass(frozen=True)
class EnvBenchResult:
    size: int
    density: float
    agents: int
    batch: int
    conflict_mode: str
    agent_steps_per_s: float
    bytes_per_agent_obs: float
    repeats: int


def measure(
    size: int,
    density: float,
    agents: int,
    batch: int,
    seconds: float,
    repeats: int,
    conflict_mode: ConflictMode = BANS_MODE,
) -> EnvBenchResult:
    cfg = EnvConfig(
        height=size, width=size, density=density, num_agents=agents, conflict_mode=conflict_mode
    )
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
        size,
        density,
        agents,
        batch,
        conflict_mode,
        float(np.median(rates)),
        obs.bytes_per_agent(),
        repeats,
    )


def run(seconds: float = 1.0, repeats: int = 5) -> list[EnvBenchResult]:
    return [
        measure(size, density, agents, batch, seconds, repeats, mode)
        for size, density, agents in CASES
        for batch in BATCHES
        for mode in MODES
    ]
