"""The learned policy's env step in a crowd, at batch 1 (issue 19's "<= 20 ms at 400 agents").

    .venv/bin/python -m poaql_dist.bench.crowd_step --episodes 3 --threads 1 \
        --set pibt_lead=true --set pibt_swap=true

Plays `--episodes` episodes of a checkpoint (poaql-crowd) on a MovingAI map (den312d, 400
agents) one env at a time, in the checkpoint's training env with the `--set` overrides, and
times each step (the policy's action and the env's step together). Prints one JSON line: the
median of the first 50 steps (every agent still moving), the mean over whole episodes, and
the episodes' lengths and complete rates.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from poaql_dist.config import _parse_value
from poaql_dist.env.batched import WarehouseEnv, fixed_source
from poaql_dist.env.config import play_config
from poaql_dist.env.movingai import instance_from_map, load_map
from poaql_dist.env.sources import map_path
from poaql_dist.policies.learned import load_policy_and_env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="checkpoints/poaql-crowd")
    ap.add_argument("--map", default="movingai:den312d.map")
    ap.add_argument("--agents", type=int, default=400)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    policy, trained = load_policy_and_env(args.checkpoint)
    grid = load_map(map_path(args.map))
    overrides = {k: _parse_value(v) for k, v in (s.split("=", 1) for s in args.set)}
    cfg = play_config(
        trained,
        height=grid.shape[0],
        width=grid.shape[1],
        density=0.0,
        num_agents=args.agents,
        overrides={"conflict_mode": "pibt", **overrides},
    )
    first, whole, lengths, complete = [], [], [], []
    for ep in range(args.episodes):
        inst = instance_from_map(grid, args.agents, np.random.default_rng(ep))
        env = WarehouseEnv(cfg, batch=1, source=fixed_source([inst]), autoreset=False)
        obs = env.reset(ep)
        times = []
        while not env.done.all():
            t0 = time.perf_counter()
            proposed, ranking = policy.act(env, obs)
            res = env.step(proposed, ranking)
            times.append(time.perf_counter() - t0)
            obs = res.obs
        first.extend(times[:50])
        whole.append(sum(times) / len(times))
        lengths.append(len(times))
        complete.append(res.episodes[0].complete_rate)
    print(
        json.dumps(
            {
                "checkpoint": args.checkpoint,
                "map": args.map,
                "agents": args.agents,
                "threads": args.threads,
                "overrides": overrides,
                "first_50_steps_median_ms": round(1000 * statistics.median(first), 2),
                "episode_mean_ms": [round(1000 * m, 2) for m in whole],
                "lengths": lengths,
                "complete_rate": complete,
            }
        )
    )


if __name__ == "__main__":
    main()
