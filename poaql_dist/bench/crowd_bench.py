"""`poaql bench crowd`: what a crowd costs per env step, acting and learning (issue 19).

For each agent count on one 32 x 32 map (random-32-32-20 when the MovingAI maps are present,
else a random 32 x 32 grid of density 0.2), with POAQL under the crowd recipe's settings
(configs/crowd.yaml: the nearest `max_neighbors` neighbours, the PIBT shield):

- rollout: env steps per second of one `Rollout` (the learned policy's forward for every agent
  and kept pair, the shield, the env step, the sample emitter), one thread, and the egoistic and
  altruistic samples it emits per env step;
- learner: samples per second of one `Learner` (batch per buffer of the config) on a replay
  filled by that rollout;
- the learner's seconds per env step at replay ratio 1 (every emitted sample drawn once):
  (egoistic + altruistic samples per env step) / learner samples per second. This is the figure
  `env.max_neighbors` bounds: a pair sample per kept neighbour, so at most (1 + K) x N samples
  per env step instead of N x (neighbours in view).

Medians over the repeats; untrained networks (the cost does not depend on the weights).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from poaql_dist.config import Config, load_config
from poaql_dist.learning.learner import Learner
from poaql_dist.learning.precision import name_of
from poaql_dist.learning.replay import Replay
from poaql_dist.learning.rollout import Rollout

CROWD = Path(__file__).resolve().parents[2] / "configs" / "crowd.yaml"
AGENTS = (16, 64, 256)


@dataclass(frozen=True)
class CrowdBenchResult:
    agents: int
    max_neighbors: int
    conflict_mode: str
    map: str
    env_steps_per_s: float
    """Single env steps per second of one rollout (num_envs envs stepped together)."""
    agent_steps_per_s: float
    ego_samples_per_env_step: float
    alt_samples_per_env_step: float
    learner_samples_per_s: float
    """Egoistic + altruistic samples per second of one learner (both batches)."""
    learner_s_per_env_step: float
    """Learning seconds per env step at replay ratio 1."""
    repeats: int
    seconds: float
    precision: str = "fp32"
    """What the learner computed in (`train.precision`, resolved on this machine)."""


def _config(
    agents: int, max_neighbors: int, conflict_mode: str, overrides: tuple[str, ...] = ()
) -> tuple[Config, str]:
    from poaql_dist.env.movingai import benchmark_maps_dir

    room = benchmark_maps_dir() / "random-32-32-20.map"
    source = f"[{{map_file: {room}}}]" if room.is_file() else "[{size: 32, density: 0.2}]"
    cfg = load_config(
        CROWD,
        [
            f"env.num_agents={agents}",
            f"env.max_neighbors={max_neighbors}",
            f"env.conflict_mode={conflict_mode}",
            f"env.instances={source}",
            "train.num_envs=4",
            *overrides,
        ],
    )
    return cfg, room.stem if room.is_file() else "random-32x32-d0.2"


def measure(
    agents: int, max_neighbors: int = 4, conflict_mode: str = "pibt", seconds: float = 2.0,
    repeats: int = 3, overrides: tuple[str, ...] = (),
) -> CrowdBenchResult:  # fmt: skip
    cfg, name = _config(agents, max_neighbors, conflict_mode, overrides)
    rollout = Rollout(cfg)
    replay = Replay(50_000, seed=0)
    eps = 0.1
    steps = cfg.train.chunk_steps
    chunk = rollout.collect(steps, eps)  # warm up (numba, torch)
    rates, ego_n, alt_n, env_n = [], 0, 0, 0
    for _ in range(repeats):
        count, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < seconds:
            chunk = rollout.collect(steps, eps)
            replay.add(chunk.ego, chunk.alt)
            count += chunk.env_steps
            env_n += chunk.env_steps
            ego_n += 0 if chunk.ego is None else int(chunk.ego.ret.shape[0])
            alt_n += 0 if chunk.alt is None else int(chunk.alt.ret.shape[0])
        rates.append(count / elapsed)
    learner = Learner(cfg)
    batch = cfg.train.batch_size
    for _ in range(2):
        learner.update(*replay.sample(batch))
    ups = []
    for _ in range(repeats):
        count, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < seconds:
            learner.update(*replay.sample(batch))
            count += 1
        ups.append(count / elapsed)
    env_rate = float(np.median(rates))
    samples_per_s = 2 * batch * float(np.median(ups))
    ego_per, alt_per = ego_n / env_n, alt_n / env_n
    return CrowdBenchResult(
        agents=agents,
        max_neighbors=max_neighbors,
        conflict_mode=conflict_mode,
        map=name,
        env_steps_per_s=env_rate,
        agent_steps_per_s=env_rate * agents,
        ego_samples_per_env_step=ego_per,
        alt_samples_per_env_step=alt_per,
        learner_samples_per_s=samples_per_s,
        learner_s_per_env_step=(ego_per + alt_per) / samples_per_s,
        repeats=repeats,
        seconds=seconds,
        precision=name_of(learner.compute_dtype),
    )


def run(
    agents: tuple[int, ...] = AGENTS,
    neighbors: tuple[int, ...] = (4, 0),
    seconds: float = 2.0,
    repeats: int = 3,
    overrides: tuple[str, ...] = (),
) -> list[CrowdBenchResult]:
    """`overrides`: `--set` keys on top of configs/crowd.yaml (e.g. train.precision=auto)."""
    torch.set_num_threads(1)
    _config(agents[0], neighbors[0], "pibt", overrides)  # a bad key fails here, in one line
    return [measure(n, k, "pibt", seconds, repeats, overrides) for n in agents for k in neighbors]
