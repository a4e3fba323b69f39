"""`poaql info`: the resolved configuration, every method's parameter counts, versions."""

from __future__ import annotations

import argparse
from typing import Any

from poaql_dist.cli.config_help import add_config_keys_help
from poaql_dist.errors import UserError


def cmd_info(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from poaql_dist.config import ConfigError, load_config
    from poaql_dist.methods import METHODS
    from poaql_dist.policies.qmodel import QModel

    try:
        cfg = load_config(args.config, args.set)
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    e = cfg.env
    print(
        f"env: {e.height}x{e.width}, density {e.density}, {e.num_agents} agents, fov {e.fov}, "
        f"history {e.history}, horizon {e.horizon}, conflicts {e.conflict_mode}"
    )
    for method in METHODS:
        m = load_config(
            args.config,
            [*args.set, f"train.method={method.name}", f"env.conflict_mode={method.conflict_mode}"],
        )
        counts = QModel(m).parameter_counts()
        print(
            f"{method.name:>14}: "
            + ", ".join(f"{k} net {v:,} parameters" for k, v in counts.items())
        )
    print(f"numpy {np.__version__}, torch {torch.__version__}")
    return 0


def add_info_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `poaql info` on the top-level subparsers."""
    p: argparse.ArgumentParser = add_config_keys_help(
        subparsers,
        "info",
        help="print the configuration, network parameter counts and versions",
        description="Resolve a config (defaults, --config, --set) and print the env settings "
        "and the parameter counts of every method's networks.",
    )
    p.add_argument("--config", help="a YAML file of overrides")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config key (listed below; repeatable)",
    )
    p.set_defaults(func=cmd_info)
    return p
