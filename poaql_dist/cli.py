"""The `poaql` command line. Each subcommand imports its heavy modules lazily, so `--help` is fast.

Exit codes: 0 success, 1 a run that failed, 2 bad input (config key, map file, checkpoint...),
130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence

# One thread per process: the env is single-threaded by design, and on a shared 2-core machine
# oversubscribed BLAS/torch threads only add noise. Users can override these.
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


class UserError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""


def _env_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("instance")
    g.add_argument("--size", type=int, default=10, help="map side for random instances (10)")
    g.add_argument("--density", type=float, default=0.2, help="obstacle density in [0, 1) (0.2)")
    g.add_argument("--agents", type=int, default=10, help="number of agents (10)")
    g.add_argument("--seed", type=int, default=0, help="instance seed (0)")
    g.add_argument("--map", dest="map_file", help="a MovingAI .map file instead of a random map")
    g.add_argument("--scen", help="a MovingAI .scen file (starts and goals; --agents takes the first N)")


# --------------------------------------------------------------------------------------------
def cmd_render(args: argparse.Namespace) -> int:
    from poaql_dist.render import render_episode_cli

    out = render_episode_cli(args)
    print(f"wrote {out}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "env":
        from dataclasses import asdict

        from poaql_dist.bench.env_bench import run

        results = run(seconds=args.seconds, repeats=args.repeats)
        if not args.json:
            for r in results:
                print(
                    f"{r.size:>3}x{r.size:<3} d={r.density} N={r.agents:<3} B={r.batch:<2} "
                    f"{r.agent_steps_per_s:>12,.0f} agent-steps/s  "
                    f"{r.bytes_per_agent_obs:.0f} B/agent-obs"
                )
        print(json.dumps({"cases": [asdict(r) for r in results]}))
        return 0
    raise UserError(f"unknown benchmark {args.what!r}")


def cmd_info(args: argparse.Namespace) -> int:
    import numpy as np

    from poaql_dist.env.config import EnvConfig

    cfg = EnvConfig()
    print(f"poaql-dist: default env {cfg.height}x{cfg.width}, density {cfg.density}, ")
    print(f"  {cfg.num_agents} agents, fov {cfg.fov}, history {cfg.history}, horizon {cfg.horizon}")
    print(f"numpy {np.__version__}")
    return 0


# --------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="poaql",
        description=(
            "Train and evaluate POAQL (Partially Observable Altruistic Q-Learning) policies for "
            "multi-agent path finding in warehouses, serially or on Ray."
        ),
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "render",
        help="animate one episode of a policy to a GIF (or a PNG still)",
        description="Run one episode and draw it: obstacles, agents coloured by status "
        "(moving blue, loading orange, idle green), goals, and the step counter.",
    )
    p.add_argument("--policy", default="pibt", help="random | greedy | pibt (pibt)")
    p.add_argument("--checkpoint", help="a trained checkpoint instead of --policy")
    _env_args(p)
    p.add_argument("--out", default="episode.gif", help="output .gif or .png (episode.gif)")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many steps")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser(
        "bench",
        help="benchmarks that print JSON figures",
        description="env: agent-steps/s of the batched env with greedy proposals, bans and "
        "full observations, at (10, 0.2, 10), (40, 0.2, 40), (100, 0.2, 100) x B in {1, 16}.",
    )
    p.add_argument("what", choices=["env"], help="what to measure")
    p.add_argument("--json", action="store_true", help="print only the JSON line")
    p.add_argument("--seconds", type=float, default=1.0, help="seconds per repeat (1.0)")
    p.add_argument("--repeats", type=int, default=5, help="repeats; the median is reported (5)")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("info", help="print versions and the default configuration")
    p.set_defaults(func=cmd_info)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    from poaql_dist.env.instance import InstanceError

    try:
        return func(args)
    except (UserError, InstanceError, FileNotFoundError) as exc:
        print(f"poaql {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"poaql {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
