"""The script `ray submit` runs on the head node: `poaql train` connected to the running cluster.

    ray submit deploy/cluster.yaml deploy/train.py -- \
        --config ~/poaql/configs/cluster.yaml --runs ~/poaql-runs [--set KEY=VALUE ...]

`ray submit` copies this file to the head and runs `python ~/train.py ...` in a login shell
(the venv from the setup commands). Unlike a `ray job submit` job, that process has no
RAY_ADDRESS, and `poaql train` without one starts a private single-node Ray instance; this
script points it at the cluster (`--address`, default: RAY_ADDRESS or the head's running
cluster), checks that the cluster can ever hold the actors the config asks for (otherwise
Ray waits for them forever), and then runs `poaql train` with the remaining arguments.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--address",
        default=os.environ.get("RAY_ADDRESS", "auto"),
        help="the cluster's GCS address (default: RAY_ADDRESS, else the cluster on this node)",
    )
    parser.add_argument("--config", default=str(Path("~/poaql/configs/cluster.yaml").expanduser()))
    parser.add_argument("--runs", default=str(Path("~/poaql-runs").expanduser()))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--no-check", action="store_true", help="skip the resource check")
    args, rest = parser.parse_known_args(argv)

    import ray

    from poaql_dist import cli

    cli.apply_thread_defaults()  # as `poaql` does, before load_config imports numpy
    from poaql_dist.config import ConfigError, load_config, resources_needed

    try:
        cfg = load_config(args.config, args.set)
    except ConfigError as exc:
        print(f"train.py: error: {exc}", file=sys.stderr)
        return 2
    # RayParts connects (instead of starting its own instance) when RAY_ADDRESS is set.
    os.environ["RAY_ADDRESS"] = args.address
    ray.init(address=args.address, log_to_driver=True)
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    total = ray.cluster_resources()
    print(
        f"cluster: {len(nodes)} node(s), {total.get('CPU', 0):g} CPU, {total.get('GPU', 0):g} GPU",
        file=sys.stderr,
    )
    if not args.no_check:
        for name, need in resources_needed(cfg).items():
            if need > total.get(name, 0.0) + 1e-9:
                print(
                    f"train.py: error: the config asks for {need:g} {name} in all, the cluster "
                    f"has {total.get(name, 0.0):g}; Ray would wait for them forever "
                    "(lower runtime.workers / learners / learner_num_gpus, or add nodes)",
                    file=sys.stderr,
                )
                return 2
    train_args = ["train", "--config", args.config, "--runs", args.runs]
    for item in args.set:
        train_args += ["--set", item]
    return cli.main(train_args + rest)


if __name__ == "__main__":
    sys.exit(main())
