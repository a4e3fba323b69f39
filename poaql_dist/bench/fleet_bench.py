"""`poaql bench fleet`: what one lifelong env of a warehouse fleet costs (issue 32).

For each map and agent count: one env (`env.tasks = lifelong`, the horizon = --steps) on the
evaluation's instance of `map_case(map, agents)` (starts and first goals uniform over the
map's largest component, seed 0), played by a reference policy or a checkpoint in the env it
plays in under `poaql eval` (a checkpoint: its training env with the case put in; a reference
policy: `EnvConfig`'s defaults), `--set env.KEY=VALUE` winning over both. Reported:

- reset_s: `WarehouseEnv.reset` (distance maps, lower bound, first observations), wall and
  CPU seconds;
- ms per step, median and 95th percentile over the steps: the policy's `act` plus `env.step`,
  the loop `poaql eval` runs (the env computes views only for a policy that reads them), the
  two parts' medians apart, and the step's CPU milliseconds (all threads);
- rss_mib: the peak resident memory of the process that played the case, from the env's
  construction on (each case runs in a fresh process after a tiny warm-up play; Linux resets
  the peak before the case via /proc/self/clear_refs, elsewhere the warm-up's counts too);
- throughput: tasks completed per step over the steps played.

One thread for torch (the eval's setting on this 2-core machine is torch's default; --threads
changes it). Figures depend on the machine and its other load: say what else ran.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from poaql_dist.env.config import LIFELONG
from poaql_dist.evaluation.fleet_play import peak_rss_mib, reset_peak_rss, timed_play

AGENTS = (1000, 2000, 5000, 10000)


@dataclass(frozen=True)
class FleetBenchResult:
    map: str
    free_cells: int
    agents: int
    policy: str
    conflict_mode: str
    steps: int
    reset_s: float
    reset_cpu_s: float
    """CPU seconds of the reset, all threads (the BFS runs on every core)."""
    ms_per_step_median: float
    ms_per_step_p95: float
    act_ms_median: float
    """The policy's share of a step (`act`)."""
    env_ms_median: float
    """The env's share of a step (`step`)."""
    cpu_ms_per_step_median: float
    """CPU milliseconds of a step, all threads: on a machine shared with other work, what
    the step costs whatever waited for a core."""
    rss_mib: float
    throughput: float
    """Tasks completed per step."""
    distance_maps: int
    """Distance maps the env's cache held at the end (one per distinct goal at least)."""


def measure(
    map_file: str | Path,
    agents: int,
    policy: str,
    steps: int,
    overrides: dict[str, Any] | None = None,
    seed: int = 0,
) -> FleetBenchResult:
    """One case: `policy` is `pibt`, `greedy`, `random` or a checkpoint path."""
    from poaql_dist.env.batched import WarehouseEnv, fixed_source
    from poaql_dist.evaluation.cases import case_instances, episode_seeds, map_case
    from poaql_dist.evaluation.play import policy_from

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    case = map_case(map_file, agents)
    reference = policy in ("pibt", "greedy", "random")
    chosen = policy_from(
        policy if reference else None,
        None if reference else policy,
        seed=seed,
        env_overrides={"tasks": LIFELONG, "max_steps": steps, **(overrides or {})},
    )
    config = chosen.case_env(case.height, case.width, case.density, agents, max_steps=steps)
    instances = case_instances(case, 1, seed)
    env_seed = episode_seeds(case, 1, seed)
    reset_peak_rss()
    views = getattr(chosen.policy, "reads_views", True)  # as `poaql eval` plays it
    env = WarehouseEnv(config, 1, fixed_source(instances), False, views)
    start, cpu = time.perf_counter(), time.process_time()
    obs = env.reset(seed=env_seed)
    reset_s, reset_cpu_s = time.perf_counter() - start, time.process_time() - cpu
    played = timed_play(chosen.policy, env, obs)
    return FleetBenchResult(
        map=Path(map_file).stem,
        free_cells=int((~instances[0].obstacles).sum()),
        agents=agents,
        policy=chosen.name,
        conflict_mode=config.conflict_mode,
        steps=played.steps,
        reset_s=reset_s,
        reset_cpu_s=reset_cpu_s,
        **played.timings(),
        rss_mib=peak_rss_mib(),
        throughput=played.throughput,
        distance_maps=env.distance_cache.num_maps,
    )


def _fresh_case(
    map_file: str | Path,
    agents: int,
    policy: str,
    steps: int,
    overrides: dict[str, Any] | None,
    threads: int,
) -> FleetBenchResult:
    """One case as the only work of a process: a tiny warm-up play first (numba loads its
    compiled kernels, torch builds its own), then the case."""
    import torch

    torch.set_num_threads(threads)
    measure(map_file, min(16, agents), policy, 3, overrides)
    return measure(map_file, agents, policy, steps, overrides)


def run(
    maps: Sequence[str | Path],
    agents: Sequence[int] = AGENTS,
    policy: str = "pibt",
    steps: int = 100,
    overrides: dict[str, Any] | None = None,
    threads: int = 1,
    fresh_process: bool = True,
) -> list[FleetBenchResult]:
    """Every (map, agent count) case, in that order, each in a process of its own (spawned,
    so the peak RSS is the case's alone, not memory an earlier case left with the allocator);
    `fresh_process=False` plays them all here."""
    cases = [(m, n, policy, steps, overrides, threads) for m in maps for n in agents]
    if not fresh_process:
        return [_fresh_case(*case) for case in cases]
    import multiprocessing

    out = []
    for case in cases:
        with multiprocessing.get_context("spawn").Pool(1) as pool:
            out.append(pool.apply(_fresh_case, case))
    return out
