"""One warehouse fleet played as the League of Robot Runners plays it (issue 32; docs/fleet.md).

A fleet run is one lifelong env on a LoRR problem (its starts and round-robin task streams,
env/lorr.py) under the benchmark's counting rule, `env.goal_rule: stay` (a task is done on
arrival, the next goal comes in the same step), for a fixed horizon. It records what the
report shows:

- throughput: tasks completed per step over the horizon (LoRR's and SILLM's figure), and the
  tasks of each window of `WINDOW` steps (the curve shows the warm-up from the uniform start);
- time: the reset, and per step the policy's `act` plus `env.step` (median, 95th percentile,
  the CPU milliseconds of all threads beside the wall time);
- memory: the peak RSS of the process from the env's construction on;
- congestion: per cell, the agent-steps spent waiting there, an agent that ends a step where
  it began it without completing a task (the heat map of docs/fleet.md).

`timed_play` is also `poaql bench fleet`'s loop (bench/fleet_bench.py), so the benchmark and
the experiment time the same thing.
"""

from __future__ import annotations

import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from poaql_dist.env.config import LIFELONG, STAY_RULE

WINDOW = 100
"""Steps per entry of `FleetRun.tasks_per_window`."""
TASKS_PER_AGENT = 20
"""Length of a generated problem's global task list per agent: round robin gives agent k
the tasks k, k + N, ..., so each stream holds 20 tasks before it wraps, more than an agent
completes in 3,200 steps on the 500 x 140 maps (a task is about 200 cells away)."""


def reset_peak_rss() -> bool:
    """Reset the kernel's record of this process's peak RSS (Linux); False where it cannot."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def peak_rss_mib() -> float:
    """Peak resident memory of this process since the last reset (or since it started)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024) if sys.platform == "darwin" else peak / 1024


@dataclass
class TimedPlay:
    """The per-step record of one env played to its end (`timed_play`)."""

    act_s: list[float] = field(default_factory=list)
    env_s: list[float] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)
    tasks: list[int] = field(default_factory=list)
    """Tasks completed at each step."""

    @property
    def steps(self) -> int:
        return len(self.act_s)

    @property
    def step_ms(self) -> np.ndarray:
        """float64 [steps]: wall milliseconds of each step, `act` plus `env.step`."""
        return np.add(self.act_s, self.env_s) * 1000

    @property
    def throughput(self) -> float:
        """Tasks completed per step over the steps played."""
        return sum(self.tasks) / max(self.steps, 1)

    def timings(self) -> dict[str, float]:
        """The step's time as `FleetRun` and the bench's result record it: the wall median
        and 95th percentile, the CPU median, and the medians of `act` and `env.step`."""
        total = self.step_ms
        return {
            "ms_per_step_median": float(np.median(total)),
            "ms_per_step_p95": float(np.percentile(total, 95)),
            "cpu_ms_per_step_median": float(np.median(self.cpu_s) * 1000),
            "act_ms_median": float(np.median(self.act_s) * 1000),
            "env_ms_median": float(np.median(self.env_s) * 1000),
        }


def timed_play(policy: Any, env: Any, obs: Any, waits: np.ndarray | None = None) -> TimedPlay:
    """Play `env` (one env, reset, with its first observations `obs`) to its end with
    `policy`, timing each step. With `waits` (int64 [H * W]) each agent that ends a step on
    the cell it began it on, without completing a task there, adds 1 to that cell."""
    if env.pos.shape[0] != 1:
        raise ValueError(f"timed_play plays one env, got {env.pos.shape[0]}")
    out = TimedPlay()
    width = env.config.width
    while not env.done.all():
        before = env.pos[0].copy() if waits is not None else None
        t0, c0 = time.perf_counter(), time.process_time()
        actions = policy.act(env, obs)
        t1 = time.perf_counter()
        res = env.step(*actions)
        out.env_s.append(time.perf_counter() - t1)
        out.act_s.append(t1 - t0)
        out.cpu_s.append(time.process_time() - c0)
        done = res.task_done[0] if res.task_done is not None else None
        out.tasks.append(int(done.sum()) if done is not None else 0)
        if waits is not None and before is not None:
            after = env.pos[0]
            still = (before == after).all(axis=1) & (before[:, 0] >= 0)
            if done is not None:
                still &= ~done
            cells = before[still, 0] * width + before[still, 1]
            waits += np.bincount(cells, minlength=waits.size)
        obs = res.obs
    return out


@dataclass(frozen=True)
class FleetRun:
    """What one fleet run measured (`play_problem`); `heat` is its wait map."""

    map: str
    free_cells: int
    agents: int
    play: str
    horizon: int
    steps: int
    tasks: int
    throughput: float
    """Tasks completed per step over the steps played."""
    reset_s: float
    reset_cpu_s: float
    ms_per_step_median: float
    ms_per_step_p95: float
    cpu_ms_per_step_median: float
    act_ms_median: float
    env_ms_median: float
    rss_mib: float
    waits: int
    """Agent-steps spent waiting (the heat map's sum)."""
    tasks_per_window: list[int]
    """Tasks completed in steps [0, WINDOW), [WINDOW, 2 WINDOW), ..."""
    threads: int
    heat: np.ndarray = field(repr=False, compare=False)
    """int64 [H, W]: the agent-steps spent waiting on each cell."""

    def record(self) -> dict[str, Any]:
        """The run as JSON-ready values, without the heat map."""
        return {k: v for k, v in self.__dict__.items() if k != "heat"}


def play_problem(chosen: Any, problem_file: str | Path, horizon: int, threads: int = 1) -> FleetRun:
    """Play the LoRR problem `problem_file` for `horizon` steps with `chosen` (a
    `play.ChosenPolicy`: its env puts the problem in, `tasks: lifelong` and `goal_rule: stay`
    win over it) in one env, torch on `threads` threads."""
    import torch

    from poaql_dist.env.batched import WarehouseEnv, fixed_source
    from poaql_dist.evaluation.cases import case_instances, episode_seeds, problem_case

    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    torch.set_num_threads(threads)
    case = problem_case(problem_file)
    config = chosen.case_env(case.height, case.width, case.density, case.agents, horizon)
    if config.tasks != LIFELONG or config.goal_rule != STAY_RULE:
        raise ValueError("a fleet run plays lifelong tasks under goal_rule stay")
    instances = case_instances(case, 1)
    reset_peak_rss()
    views = getattr(chosen.policy, "reads_views", True)  # as `poaql eval` plays it
    env = WarehouseEnv(config, 1, fixed_source(instances), False, views)
    start, cpu = time.perf_counter(), time.process_time()
    obs = env.reset(seed=episode_seeds(case, 1)[0])
    reset_s, reset_cpu_s = time.perf_counter() - start, time.process_time() - cpu
    waits = np.zeros(config.height * config.width, dtype=np.int64)
    played = timed_play(chosen.policy, env, obs, waits)
    h, w = instances[0].obstacles.shape
    heat = waits.reshape(config.height, config.width)[:h, :w].copy()
    per_window = np.add.reduceat(played.tasks, np.arange(0, played.steps, WINDOW))
    return FleetRun(
        map=Path(case.map_file or problem_file).stem,
        free_cells=int((~instances[0].obstacles).sum()),
        agents=case.agents,
        play=chosen.name,
        horizon=horizon,
        steps=played.steps,
        tasks=int(sum(played.tasks)),
        throughput=played.throughput,
        reset_s=reset_s,
        reset_cpu_s=reset_cpu_s,
        **played.timings(),
        rss_mib=peak_rss_mib(),
        waits=int(heat.sum()),
        tasks_per_window=[int(x) for x in per_window],
        threads=threads,
        heat=heat,
    )
