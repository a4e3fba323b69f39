"""`poaql render`: one episode of a policy or a checkpoint as a GIF or a PNG still."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

from poaql_dist.errors import UserError

if TYPE_CHECKING:
    from poaql_dist.env.batched import WarehouseEnv
    from poaql_dist.env.config import EnvConfig


def _env_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("instance")
    g.add_argument("--size", type=int, default=10, help="map side for random instances (10)")
    g.add_argument("--density", type=float, default=0.2, help="obstacle density in [0, 1) (0.2)")
    g.add_argument("--agents", type=int, default=10, help="number of agents (10)")
    g.add_argument("--seed", type=int, default=0, help="instance seed (0)")
    g.add_argument("--map", dest="map_file", help="a MovingAI .map file instead of a random map")
    g.add_argument(
        "--scen", help="a MovingAI .scen file (starts and goals; --agents takes the first N)"
    )


def _instance_env(args: argparse.Namespace, conflicts: EnvConfig | None = None) -> WarehouseEnv:
    """A batch-1 env for --size/--density/--agents, --map with --agents, or --scen, under the
    conflict settings (`conflict_mode`, `penalty_rule`) of `conflicts` (default: EnvConfig's)."""
    import numpy as np

    from poaql_dist.env.batched import WarehouseEnv, fixed_source
    from poaql_dist.env.config import EnvConfig
    from poaql_dist.env.movingai import instance_from_map, load_map, load_scen

    rules = conflicts or EnvConfig()
    if args.scen:
        inst = load_scen(args.scen, num_agents=args.agents)
    elif args.map_file:
        inst = instance_from_map(
            load_map(args.map_file), args.agents, np.random.default_rng(args.seed)
        )
    else:
        cfg = EnvConfig(
            height=args.size,
            width=args.size,
            density=args.density,
            num_agents=args.agents,
            conflict_mode=rules.conflict_mode,
            penalty_rule=rules.penalty_rule,
        )
        return WarehouseEnv(cfg, batch=1, autoreset=False)
    cfg = EnvConfig(
        height=inst.height,
        width=inst.width,
        density=0.0,
        num_agents=inst.num_agents,
        conflict_mode=rules.conflict_mode,
        penalty_rule=rules.penalty_rule,
    )
    return WarehouseEnv(cfg, batch=1, source=fixed_source([inst]), autoreset=False)


def cmd_render(args: argparse.Namespace) -> int:
    from poaql_dist.env.config import EnvConfig
    from poaql_dist.evaluation.play import policy_from
    from poaql_dist.render import render_rollout

    # A checkpoint (which wins over --policy) plays under its own conflict settings.
    chosen = policy_from(
        None if args.checkpoint else args.policy, args.checkpoint or None, seed=args.seed
    )
    conflicts = EnvConfig(conflict_mode=chosen.conflict_mode, penalty_rule=chosen.penalty_rule)
    try:
        env = _instance_env(args, conflicts)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    try:
        out = render_rollout(
            env, chosen.policy.act, args.out, chosen.label, args.seed, args.max_frames
        )
    except ValueError as exc:
        raise UserError(str(exc)) from None
    print(f"wrote {out}")
    return 0


def add_render_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `poaql render` on the top-level subparsers."""
    p: argparse.ArgumentParser = subparsers.add_parser(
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
    return p
