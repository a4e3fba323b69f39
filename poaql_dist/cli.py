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
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from poaql_dist.policies.reference import Policy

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
    g.add_argument(
        "--scen", help="a MovingAI .scen file (starts and goals; --agents takes the first N)"
    )


# --------------------------------------------------------------------------------------------
def cmd_train(args: argparse.Namespace) -> int:
    from poaql_dist.config import ConfigError, load_config
    from poaql_dist.runtime.checkpoint import CheckpointError

    overrides = list(args.set)
    if args.workers is not None:
        overrides.append(f"runtime.workers={args.workers}")
    if args.serial:
        overrides.append("runtime.workers=0")
    try:
        if args.resume:
            run_dir = Path(args.resume)
            if not (run_dir / "config.yaml").is_file():
                raise UserError(f"--resume {run_dir}: not a run directory (no config.yaml)")
            cfg = load_config(run_dir / "config.yaml", overrides)
        else:
            if not args.config:
                raise UserError("give --config FILE (or --resume RUN_DIR)")
            cfg = load_config(args.config, overrides)
            run_dir = Path(args.runs) / cfg.name
        if cfg.runtime.workers > 0:
            from poaql_dist.runtime.distributed import train_distributed

            train_distributed(cfg, run_dir, resume=bool(args.resume))
        else:
            from poaql_dist.runtime.driver import train

            train(cfg, run_dir, resume=bool(args.resume))
    except (ConfigError, CheckpointError) as exc:
        raise UserError(str(exc)) from None
    print(f"run directory: {run_dir}")
    return 0


def _instance_env(args: argparse.Namespace, conflict_mode: str = "bans"):
    """A batch-1 env for --size/--density/--agents, --map with --agents, or --scen."""
    import numpy as np

    from poaql_dist.env.batched import WarehouseEnv, fixed_source
    from poaql_dist.env.config import EnvConfig
    from poaql_dist.env.movingai import instance_from_map, load_map, load_scen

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
            conflict_mode=conflict_mode,
        )
        return WarehouseEnv(cfg, batch=1, autoreset=False)
    cfg = EnvConfig(
        height=inst.height,
        width=inst.width,
        density=0.0,
        num_agents=inst.num_agents,
        conflict_mode=conflict_mode,
    )
    return WarehouseEnv(cfg, batch=1, source=fixed_source([inst]), autoreset=False)


def cmd_render(args: argparse.Namespace) -> int:
    from poaql_dist.render import render_rollout

    policy: Policy
    mode = "bans"
    if args.checkpoint:
        from poaql_dist.policies.learned import load_policy_and_mode
        from poaql_dist.runtime.checkpoint import CheckpointError

        try:
            policy, mode = load_policy_and_mode(args.checkpoint)
        except CheckpointError as exc:
            raise UserError(str(exc)) from None
        label = f"checkpoint {Path(args.checkpoint).name}"
    else:
        from poaql_dist.policies.reference import make_policy

        try:
            policy = make_policy(args.policy, seed=args.seed)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        label = args.policy
    try:
        env = _instance_env(args, mode)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    try:
        out = render_rollout(env, policy.act, args.out, label, args.seed, args.max_frames)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    print(f"wrote {out}")
    return 0


def _bench_env(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from poaql_dist.bench.env_bench import run

    results = run(seconds=args.seconds or 1.0, repeats=args.repeats)
    if not args.json:
        for r in results:
            print(
                f"{r.size:>3}x{r.size:<3} d={r.density} N={r.agents:<3} B={r.batch:<2} "
                f"{r.agent_steps_per_s:>12,.0f} agent-steps/s  "
                f"{r.bytes_per_agent_obs:.0f} B/agent-obs"
            )
    print(json.dumps({"cases": [asdict(r) for r in results]}))
    return 0


def _bench_learner(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from poaql_dist.bench.learning_bench import learner_bench

    learners = learner_bench(seconds=args.seconds or 2.0, repeats=args.repeats)
    if not args.json:
        for lr in learners:
            print(
                f"{lr.method:>6}: {lr.updates_per_s:8.1f} updates/s  "
                f"{lr.samples_per_s:10,.0f} samples/s  (batch {lr.batch} x {lr.buffers} "
                f"buffer(s), {lr.threads} thread)"
            )
    print(json.dumps({"benchmark": "learner", "cases": [asdict(r) for r in learners]}))
    return 0


def _bench_replay(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from poaql_dist.bench.learning_bench import replay_bench

    rb = replay_bench(seconds=args.seconds or 2.0, repeats=args.repeats)
    if not args.json:
        print(
            f"inserts {rb.inserts_per_s:,.0f} samples/s (chunks of {rb.chunk_ego_samples:.0f} "
            f"egoistic + {rb.chunk_alt_samples:.0f} altruistic), sampling "
            f"{rb.sampled_batches_per_s:,.0f} batches/s (batch {rb.batch} per buffer), "
            f"{rb.bytes_per_ego_sample} B/egoistic, {rb.bytes_per_alt_sample} B/altruistic sample"
        )
    print(json.dumps({"benchmark": "replay", **asdict(rb)}))
    return 0


def _bench_pipeline(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from poaql_dist.bench.pipeline_bench import overlap_limit, run_one

    try:
        settings = [int(w) for w in args.workers.split(",")]
    except ValueError:
        raise UserError(f"--workers expects a list like 0,1,2, got {args.workers!r}") from None
    seconds = args.seconds or 120.0
    runs = []
    for w in settings:
        print(f"pipeline: workers={w} for {seconds:.0f} s ...", file=sys.stderr, flush=True)
        runs.append(run_one(w, seconds, args.replay_ratio))
    serial = next((r for r in runs if r.workers == 0), None)
    limit = overlap_limit(serial) if serial else float("nan")
    if not args.json:
        for r in runs:
            speedup = r.env_steps_per_s / serial.env_steps_per_s if serial else float("nan")
            print(
                f"workers {r.workers}: {r.env_steps_per_s:7.1f} env-steps/s "
                f"({speedup:.2f}x serial), {r.updates_per_s:5.1f} updates/s, replay ratio "
                f"{r.replay_ratio:.2f}, learner idle {r.learner_idle:.2f}, lag {r.policy_lag:.1f}"
            )
        if serial:
            print(
                f"serial: act {serial.act_s_per_step * 1e3:.2f} ms + learn "
                f"{serial.learn_s_per_step * 1e3:.2f} ms per env step; overlap limit L = {limit:.2f}"
            )
    print(json.dumps({"runs": [asdict(r) for r in runs], "overlap_limit": limit}))
    return 0


_BENCHMARKS: dict[str, Callable[[argparse.Namespace], int]] = {
    "env": _bench_env,
    "learner": _bench_learner,
    "replay": _bench_replay,
    "pipeline": _bench_pipeline,
}


def cmd_bench(args: argparse.Namespace) -> int:
    if args.repeats < 1 or (args.seconds is not None and args.seconds <= 0):
        raise UserError("--repeats must be >= 1 and --seconds > 0")
    bench = _BENCHMARKS.get(args.what)
    if bench is None:
        raise UserError(f"unknown benchmark {args.what!r}")
    return bench(args)


def cmd_export(args: argparse.Namespace) -> int:
    from poaql_dist.runtime.checkpoint import export_policy

    path = export_policy(args.source, args.out)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from poaql_dist.config import METHODS, ConfigError, load_config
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
        mode = "penalty" if method.endswith("penalty") else "bans"
        m = load_config(
            args.config, [*args.set, f"train.method={method}", f"env.conflict_mode={mode}"]
        )
        counts = QModel(m).parameter_counts()
        print(f"{method:>14}: " + ", ".join(f"{k} net {v:,} parameters" for k, v in counts.items()))
    print(f"numpy {np.__version__}, torch {torch.__version__}")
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
        "train",
        help="train a method (serially, or with Ray rollout workers)",
        description="Train POAQL or a compared method. Rollout, replay and learner run in this "
        "process with --serial (or runtime.workers=0); with --workers N they run as Ray actors. "
        "Writes runs/<name>/: config.yaml, metrics.parquet, checkpoints/, replay/.",
    )
    p.add_argument("--config", help="a YAML file of overrides (configs/*.yaml)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one field, e.g. --set train.lr=3e-4 (repeatable)",
    )
    p.add_argument("--serial", action="store_true", help="run everything in this process")
    p.add_argument("--workers", type=int, default=None, help="Ray rollout workers (0 = serial)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its latest checkpoint")
    p.add_argument("--runs", default="runs", help="parent of run directories (runs)")
    p.set_defaults(func=cmd_train)

    from poaql_dist.evaluation.cli import add_eval_parser, add_plot_parser

    add_eval_parser(sub)
    add_plot_parser(sub)

    from poaql_dist.evaluation.experiment_cli import add_experiment_parser

    add_experiment_parser(sub)

    from poaql_dist.runtime.status_cli import add_status_parser

    add_status_parser(sub)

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
        "full observations, at (10, 0.2, 10), (40, 0.2, 40), (100, 0.2, 100) x B in {1, 16}. "
        "learner: updates/s and samples/s at batch 64 per buffer on the local config, one "
        "thread, for poaql and vdn. replay: samples/s through Replay.add of rollout chunks, "
        "sampled batches/s, bytes per stored sample. pipeline: end-to-end training throughput "
        "for each --workers setting (0 = serial) at the same replay ratio, with the serial "
        "run's seconds per env step spent acting and learning.",
    )
    p.add_argument("what", choices=["env", "learner", "replay", "pipeline"], help="what to measure")
    p.add_argument("--workers", default="0,1,2", help="pipeline: worker counts, 0 = serial (0,1,2)")
    p.add_argument(
        "--replay-ratio", type=float, default=1.0, help="pipeline: replay ratio held (1.0)"
    )
    p.add_argument("--json", action="store_true", help="print only the JSON line")
    p.add_argument(
        "--seconds", type=float, default=None, help="seconds per repeat (env 1.0, others 2.0)"
    )
    p.add_argument("--repeats", type=int, default=5, help="repeats; the median is reported (5)")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser(
        "export",
        help="write a small evaluate-only copy of a trained checkpoint",
        description="Copy the online networks, resolved config and counters of a checkpoint "
        "(a .pt file, a checkpoints/ folder or a run folder: its newest readable checkpoint) "
        "into OUT, with the run's config.yaml, metrics.parquet and learning_curves.png. The "
        "copy is a few MB instead of the run's checkpoint with target net and optimiser; "
        "`poaql eval --checkpoint OUT` and `poaql render --checkpoint OUT` take it, "
        "`--resume` does not.",
    )
    p.add_argument("source", metavar="CHECKPOINT", help="a .pt file, checkpoints/ or run folder")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser(
        "info",
        help="print the configuration, network parameter counts and versions",
        description="Resolve a config (defaults, --config, --set) and print the env settings "
        "and the parameter counts of every method's networks.",
    )
    p.add_argument("--config", help="a YAML file of overrides")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=cmd_info)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # recorded by `poaql experiment`
    func: Callable[[argparse.Namespace], int] = args.func
    from poaql_dist.config import ConfigError
    from poaql_dist.env.instance import InstanceError
    from poaql_dist.runtime.checkpoint import CheckpointError

    try:
        return func(args)
    except (
        UserError,
        InstanceError,
        ConfigError,
        CheckpointError,
        FileNotFoundError,
        FileExistsError,
    ) as exc:
        print(f"poaql {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"poaql {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
