"""`poaql render`: one episode of a policy or a checkpoint as a GIF or a PNG still."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

from poaql_dist.env.config import CONFLICT_MODES, LIFELONG
from poaql_dist.errors import UserError

if TYPE_CHECKING:
    from poaql_dist.env.batched import WarehouseEnv
    from poaql_dist.evaluation.play import ChosenPolicy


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
    g.add_argument(
        "--problem",
        metavar="FILE.json",
        help="a LoRR problem: its starts and task streams, lifelong (docs/lifelong.md)",
    )
    g.add_argument(
        "--window",
        metavar="ROW,COL,H,W",
        help="draw only this part of the map (first row, first column, height, width) and "
        "the agents in it, e.g. 0,0,20,40 on a large map",
    )


def _instance_env(args: argparse.Namespace, chosen: ChosenPolicy) -> WarehouseEnv:
    """A batch-1 env for --size/--density/--agents, --map with --agents, --scen, or
    --problem (lifelong), in the policy's play env (`ChosenPolicy.case_env`: its training
    env, the instance put in, the overrides on top)."""
    import dataclasses

    import numpy as np

    from poaql_dist.env.batched import WarehouseEnv, fixed_source
    from poaql_dist.env.lorr import read_problem
    from poaql_dist.env.movingai import instance_from_map, load_map, load_scen

    if args.problem:
        if args.scen or args.map_file:
            raise UserError("--problem cannot be combined with --map or --scen")
        inst = read_problem(args.problem).instance()
        cfg = chosen.case_env(inst.height, inst.width, 0.0, inst.num_agents)
        if cfg.tasks != LIFELONG:  # a problem is a stream of tasks
            cfg = dataclasses.replace(cfg, tasks=LIFELONG)
        return WarehouseEnv(cfg, batch=1, source=fixed_source([inst]), autoreset=False)
    if args.scen:
        inst = load_scen(args.scen, num_agents=args.agents)
    elif args.map_file:
        inst = instance_from_map(
            load_map(args.map_file), args.agents, np.random.default_rng(args.seed)
        )
    else:
        cfg = chosen.case_env(args.size, args.size, args.density, args.agents)
        return WarehouseEnv(cfg, batch=1, autoreset=False)
    cfg = chosen.case_env(inst.height, inst.width, 0.0, inst.num_agents)
    return WarehouseEnv(cfg, batch=1, source=fixed_source([inst]), autoreset=False)


def _window(text: str | None) -> tuple[int, int, int, int] | None:
    """--window ROW,COL,H,W as four integers."""
    if text is None:
        return None
    parts = text.split(",")
    if len(parts) != 4 or not all(p.strip().isdigit() for p in parts):
        raise UserError(f"--window must be ROW,COL,H,W (four integers >= 0), got {text!r}")
    r0, c0, h, w = (int(p) for p in parts)
    return r0, c0, h, w


def cmd_render(args: argparse.Namespace) -> int:
    from poaql_dist.config import ConfigError, parse_env_overrides
    from poaql_dist.evaluation.play import policy_from
    from poaql_dist.render import render_rollout

    try:
        overrides = parse_env_overrides(args.set)
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    # A checkpoint (which wins over --policy) plays in its own training env.
    chosen = policy_from(
        None if args.checkpoint else args.policy,
        args.checkpoint or None,
        seed=args.seed,
        conflict_mode=args.conflict_mode,
        env_overrides=overrides,
    )
    window = _window(args.window)
    try:
        env = _instance_env(args, chosen)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    extra = {} if window is None else {"window": window}
    try:
        out = render_rollout(
            env, chosen.policy.act, args.out, chosen.label, args.seed, args.max_frames, **extra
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
        "(moving blue, loading orange, idle green; under one-shot --set env.goal_rule=stay an "
        "agent on its goal is green and the title counts them), goals, and the step counter.",
    )
    p.add_argument("--policy", default="pibt", help="random | greedy | pibt (pibt)")
    p.add_argument("--checkpoint", help="a trained checkpoint instead of --policy")
    p.add_argument(
        "--conflict-mode",
        choices=CONFLICT_MODES,
        default=None,
        help="conflict resolution (default: the checkpoint's own, bans for --policy)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="env.KEY=VALUE",
        help="override one env key of the play, e.g. env.max_neighbors=4 (repeatable)",
    )
    _env_args(p)
    p.add_argument("--out", default="episode.gif", help="output .gif or .png (episode.gif)")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many steps")
    p.set_defaults(func=cmd_render)
    return p
