"""`poaql plot`: learning curves of a run, or evaluation outputs side by side.

matplotlib and pyarrow are imported inside the command so that `poaql --help` stays fast.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from poaql_dist.errors import UserError


def cmd_plot(args: argparse.Namespace) -> int:
    """Learning curves of one run, or criteria of several evaluation outputs side by side."""
    if bool(args.run_dir) == bool(args.compare):
        raise UserError("give either RUN_DIR or --compare DIR1 DIR2 ...")
    if args.run_dir:
        from poaql_dist.evaluation.plots import plot_learning_curves

        metrics = Path(args.run_dir) / "metrics.parquet"
        if not metrics.is_file():
            raise UserError(f"{metrics}: no such file (is {args.run_dir} a training run?)")
        try:
            out = plot_learning_curves(
                metrics, Path(args.out or args.run_dir) / "learning_curves.png"
            )
        except ValueError as exc:
            raise UserError(str(exc)) from None
        print(f"wrote {out}")
        return 0
    from poaql_dist.evaluation.runner import combine, write_report
    from poaql_dist.storage import write_parquet

    try:
        table = combine(args.compare)
    except (FileNotFoundError, ValueError) as exc:
        raise UserError(str(exc)) from None
    out_dir = Path(args.out or "runs/compare")
    out_dir.mkdir(parents=True, exist_ok=True)
    write_parquet(table, out_dir / "episodes.parquet")
    write_report(table, out_dir)
    print(f"wrote {out_dir}/criteria.png, summary.md, summary.json, episodes.parquet")
    return 0


def add_plot_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `poaql plot` on the top-level subparsers."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "plot",
        help="draw learning curves of a run, or compare evaluation outputs",
        description="poaql plot RUN_DIR draws RUN_DIR/learning_curves.png from "
        "RUN_DIR/metrics.parquet. poaql plot --compare DIR1 DIR2 ... merges the "
        "episodes.parquet of several `poaql eval` outputs and draws their criteria side by "
        "side (criteria.png, summary.md, summary.json) into --out.",
    )
    p.add_argument("run_dir", nargs="?", metavar="RUN_DIR", help="a training run folder")
    p.add_argument("--compare", nargs="+", metavar="DIR", help="`poaql eval` output folders")
    p.add_argument(
        "--out",
        metavar="DIR",
        help="output folder (RUN_DIR itself, or runs/compare with --compare)",
    )
    p.set_defaults(func=cmd_plot)
    return p
