"""Private memory of one process across repeated periodic evaluations (docs/soak.md, issue 21).

`greedy_evaluation` on the training case's fixed instances (configs/local.yaml: 100), N times,
with fresh random weights each time (`--weights new`: as in a training, where every evaluation
plays other episodes) or the same weights (`--weights same`), printing the process's RssAnon
after each evaluation as one JSON line. Set ONEDNN_PRIMITIVE_CACHE_CAPACITY in the environment
to see oneDNN's kernel cache at work.

    .venv/bin/python -m poaql_dist.bench.eval_memory --weights new --evaluations 12
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from poaql_dist.config import load_config
from poaql_dist.policies.qmodel import QModel
from poaql_dist.runtime.driver import _eval_instances, greedy_evaluation


def private_mib() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("RssAnon"):
                return int(line.split()[1]) // 1024
    raise RuntimeError("no RssAnon in /proc/self/status")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="configs/local.yaml")
    p.add_argument("--weights", choices=("new", "same"), default="new")
    p.add_argument("--evaluations", type=int, default=12)
    args = p.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.config, [])
    instances = _eval_instances(cfg)
    for i in range(args.evaluations):
        torch.manual_seed(i if args.weights == "new" else 0)
        weights = {k: v.detach().numpy().copy() for k, v in QModel(cfg).state_dict().items()}
        start = time.perf_counter()
        result = greedy_evaluation(cfg, weights, instances)
        row = {
            "evaluation": i + 1,
            "private_mib": private_mib(),
            "seconds": round(time.perf_counter() - start, 2),
            "eval_soc": round(result["eval_soc"], 2),
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
