"""`poaql bench`: env, learner, replay, pipeline and soak benchmarks that print JSON."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from poaql_dist.cli.config_help import add_config_keys_help
from poaql_dist.errors import UserError


def _bench_env(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from poaql_dist.bench.env_bench import run

    results = run(seconds=args.seconds or 1.0, repeats=args.repeats)
    if not args.json:
        for r in results:
            print(
                f"{r.size:>3}x{r.size:<3} d={r.density} N={r.agents:<3} B={r.batch:<2} "
                f"{r.conflict_mode:<4} "
                f"{r.agent_steps_per_s:>12,.0f} agent-steps/s  "
                f"{r.bytes_per_agent_obs:.0f} B/agent-obs"
            )
    print(json.dumps({"cases": [asdict(r) for r in results]}))
    return 0


def _int_list(text: str, flag: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise UserError(f"{flag} expects a list like 1,2, got {text!r}") from None
    if not values or min(values) < 0:
        raise UserError(f"{flag} expects non-negative counts, got {text!r}")
    return values


def _bench_learner(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from poaql_dist.bench.learning_bench import learner_bench

    ranks = _int_list(args.learners, "--learners")
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise UserError("--device cuda: torch sees no CUDA device on this machine")
    batches = _int_list(args.batch, "--batch") if args.batch else None
    if batches is not None and min(batches) < 1:
        raise UserError(f"--batch expects batch sizes >= 1, got {args.batch!r}")
    if any(kv.split("=", 1)[0].strip() == "train.method" for kv in args.set):
        raise UserError("bench learner measures poaql and vdn itself; drop --set train.method")
    learners = learner_bench(
        seconds=args.seconds or 2.0,
        repeats=args.repeats,
        learners=ranks,
        device=args.device,
        batches=batches,
        overrides=tuple(args.set),
    )
    if not args.json:
        for lr in learners:
            print(
                f"{lr.method:>6} x{lr.learners}: {lr.updates_per_s:8.1f} updates/s  "
                f"{lr.samples_per_s:10,.0f} samples/s, {lr.samples_per_s_per_core:8,.0f} per "
                f"core ({lr.speedup:.2f}x one rank; batch "
                f"{lr.batch_per_rank} x {lr.buffers} buffer(s) per rank, {lr.device}/{lr.backend}, "
                f"{lr.precision})"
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

    workers = _int_list(args.workers, "--workers")
    learners = _int_list(args.learners, "--learners")
    if 0 in learners:
        raise UserError("--learners counts must be >= 1")
    # Every (workers, learners) pair, except learner groups without Ray (workers=0).
    settings = [(w, n) for n in learners for w in workers if w > 0 or n == 1]
    seconds = args.seconds or 120.0
    runs = []
    for w, n in settings:
        print(
            f"pipeline: workers={w} learners={n} for {seconds:.0f} s ...",
            file=sys.stderr,
            flush=True,
        )
        runs.append(run_one(w, seconds, args.replay_ratio, learners=n, extra=tuple(args.set)))
    serial = next((r for r in runs if r.workers == 0), None)
    limit = overlap_limit(serial) if serial else float("nan")
    if not args.json:
        for r in runs:
            speedup = r.env_steps_per_s / serial.env_steps_per_s if serial else float("nan")
            print(
                f"workers {r.workers} learners {r.learners}: {r.env_steps_per_s:7.1f} env-steps/s "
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


def _bench_soak(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from poaql_dist.bench.soak_bench import run_soak

    workers = _int_list(args.workers, "--workers")
    learners = _int_list(args.learners, "--learners")
    if len(workers) != 1 or len(learners) != 1 or workers[0] < 1 or learners[0] < 1:
        raise UserError("bench soak takes one --workers N >= 1 and one --learners N >= 1")
    out = Path(args.out or f"runs/soak-w{workers[0]}-l{learners[0]}")
    if out.exists():
        raise UserError(f"{out} exists: choose another --out")
    result = run_soak(
        args.minutes,
        workers[0],
        learners[0],
        out,
        sample_s=args.sample_seconds,
        overrides=tuple(args.set),
        progress=None if args.json else lambda line: print(line, file=sys.stderr, flush=True),
    )
    if not args.json:
        print(
            f"RSS {result.rss_total_mb_at_full:,.0f} MiB when the replay was full -> "
            f"{result.rss_total_mb_last:,.0f} MiB at the end ({result.rss_growth:+.1%}); worst "
            f"process {result.worst_process} {result.worst_process_growth:+.1%}; private "
            f"(RssAnon) {result.anon_total_mb_at_full:,.0f} -> {result.anon_total_mb_last:,.0f} "
            f"MiB ({result.anon_growth:+.1%}), worst {result.worst_process_anon} "
            f"{result.worst_process_anon_growth:+.1%}; rejected "
            f"chunks {result.rejected_chunks:.0f}, restarts {result.worker_restarts:.0f} worker / "
            f"{result.learner_restarts:.0f} learner; plot {result.plot}"
        )
    print(json.dumps({"benchmark": "soak", **asdict(result)}))
    return 0


def _bench_chaos(args: argparse.Namespace) -> int:
    from poaql_dist.bench.chaos_bench import CONFIG, as_json, run_chaos

    workers = _int_list(args.workers if args.workers != "0,1,2" else "2", "--workers")
    learners = _int_list(args.learners, "--learners")
    if len(workers) != 1 or len(learners) != 1 or workers[0] < 1 or learners[0] < 1:
        raise UserError("bench chaos takes one --workers N >= 1 and one --learners N >= 1")
    try:
        lo, hi = (float(v) for v in args.kill_every.split(","))
    except ValueError:
        raise UserError(f"--kill-every expects LO,HI seconds, got {args.kill_every!r}") from None
    if not 0 < lo <= hi:
        raise UserError(f"--kill-every expects 0 < LO <= HI, got {args.kill_every!r}")
    if args.minutes <= 0:
        raise UserError("--minutes must be > 0")
    config = Path(args.config) if args.config else CONFIG
    if not config.is_file():
        raise UserError(f"--config {config}: no such file")
    out = Path(args.out or "runs/chaos")
    for folder in (out, out.parent / f"{out.name}-baseline") if args.baseline else (out,):
        if folder.exists():
            raise UserError(f"{folder} exists: choose another --out")
    result = run_chaos(
        args.minutes,
        out,
        config=config,
        workers=workers[0],
        learners=learners[0],
        kill_every=(lo, hi),
        seed=args.seed,
        baseline=args.baseline,
        overrides=tuple(args.set),
        progress=None if args.json else lambda line: print(line, file=sys.stderr, flush=True),
    )
    if not args.json:
        acc = result.accounting
        print(
            f"kills {result.kills}; restarts: {result.worker_restarts} worker, "
            f"{result.shard_restarts} shard, {result.group_rebuilds} group rebuild(s); "
            f"{result.run.env_steps:,} env steps; accepted samples {acc['accepted_samples']:,} = "
            f"{acc['in_replay']:,} in replay + {acc['evicted']:,} evicted - "
            f"{acc['restored_at_start']:,} restored + {acc['lost_at_shard_restarts']:,} lost at "
            f"shard restarts ({'holds' if acc['identity_holds'] else 'DOES NOT HOLD'}); "
            f"rejected {acc['rejected_by_reason'] or 0}; non-finite values "
            f"{result.nonfinite_values} in {result.tensors_checked} tensors; quality at "
            f"{result.run.quality_minute} min"
            + (f" (undisturbed: {result.baseline.quality_minute})" if result.baseline else "")
        )
    print(json.dumps(as_json(result)))
    return 0


def _bench_crowd(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from poaql_dist.bench.crowd_bench import run

    agents = _int_list(args.agents or "16,64,256", "--agents")
    if min(agents) < 1:
        raise UserError(f"--agents expects positive counts, got {args.agents!r}")
    results = run(
        agents, seconds=args.seconds or 2.0, repeats=args.repeats, overrides=tuple(args.set)
    )
    if not args.json:
        for r in results:
            print(
                f"N={r.agents:<4} K={r.max_neighbors} {r.conflict_mode}: "
                f"{r.env_steps_per_s:8.1f} env steps/s, {r.ego_samples_per_env_step:.0f} + "
                f"{r.alt_samples_per_env_step:.0f} samples/env step, learner "
                f"{r.learner_samples_per_s:,.0f} samples/s = "
                f"{1000 * r.learner_s_per_env_step:.1f} ms of learning per env step ({r.precision})"
            )
    print(json.dumps({"cases": [asdict(r) for r in results]}))
    return 0


def _bench_fleet(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from poaql_dist.bench.fleet_bench import AGENTS, run
    from poaql_dist.config import ConfigError, parse_env_overrides
    from poaql_dist.evaluation.fleet_jobs import MAPS

    maps = args.map or list(MAPS)  # LoRR 2023's warehouse_large and sortation_large
    for m in maps:
        if not Path(m).is_file():
            raise UserError(f"--map {m}: no such file")
    agents = _int_list(args.agents, "--agents") if args.agents else AGENTS
    if min(agents) < 1:
        raise UserError(f"--agents expects positive counts, got {args.agents!r}")
    if args.steps < 1 or args.threads < 1:
        raise UserError("--steps and --threads must be >= 1")
    if args.policy not in ("pibt", "greedy", "random") and not Path(args.policy).exists():
        raise UserError(f"--policy {args.policy!r}: not pibt, greedy, random or a checkpoint")
    try:
        overrides = parse_env_overrides(args.set)
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    results = run(maps, agents, args.policy, args.steps, overrides, args.threads)
    if not args.json:
        for r in results:
            print(
                f"{r.map} N={r.agents:<6} {r.policy} ({r.conflict_mode}): reset "
                f"{r.reset_s:.2f} s, {r.ms_per_step_median:.1f} ms/step (p95 "
                f"{r.ms_per_step_p95:.1f}; act {r.act_ms_median:.1f}, env {r.env_ms_median:.1f}), "
                f"RSS {r.rss_mib:,.0f} MiB, {r.throughput:.2f} tasks/step"
            )
    print(json.dumps({"benchmark": "fleet", "cases": [asdict(r) for r in results]}))
    return 0


_BENCHMARKS: dict[str, Callable[[argparse.Namespace], int]] = {
    "crowd": _bench_crowd,
    "fleet": _bench_fleet,
    "env": _bench_env,
    "learner": _bench_learner,
    "replay": _bench_replay,
    "pipeline": _bench_pipeline,
    "soak": _bench_soak,
    "chaos": _bench_chaos,
}


def cmd_bench(args: argparse.Namespace) -> int:
    if args.repeats < 1 or (args.seconds is not None and args.seconds <= 0):
        raise UserError("--repeats must be >= 1 and --seconds > 0")
    bench = _BENCHMARKS.get(args.what)
    if bench is None:
        raise UserError(f"unknown benchmark {args.what!r}")
    return bench(args)


def add_bench_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `poaql bench` on the top-level subparsers."""
    p: argparse.ArgumentParser = add_config_keys_help(
        subparsers,
        "bench",
        help="benchmarks that print JSON figures",
        description="env: agent-steps/s of the batched env with greedy proposals, bans and "
        "full observations, at (10, 0.2, 10), (40, 0.2, 40), (100, 0.2, 100) x B in {1, 16}. "
        "learner: updates/s and samples/s (in all, per buffer and per core) at batch 256 per "
        "buffer (or each --batch) on configs/local-b256.yaml, what make train-local trains "
        "(bf16 mixed precision where the CPU or GPU has it in hardware; --set "
        "train.precision=fp32 to compare), "
        "one thread, for poaql and vdn. "
        "replay: samples/s through Replay.add of rollout chunks, "
        "sampled batches/s, bytes per stored sample. pipeline: end-to-end training throughput "
        "for each --workers x --learners setting (workers 0 = serial, one learner) at the same "
        "replay ratio, with the serial run's seconds per env step spent acting and learning "
        "and the overlap limit L they imply. learner and pipeline take --learners 1,2 (ranks "
        "of the data-parallel learner group). soak: a --minutes training with --workers W "
        "--learners L on Ray, sampling the RSS of the driver and every Ray process every "
        "--sample-seconds (rss.parquet, rss.png) and reporting growth after the replay is full, "
        "rejected chunks, restarts and time to quality. chaos: a --minutes training of "
        "--config (configs/local-b256.yaml, 2 workers, 1 learner) on Ray with a rollout "
        "worker, a replay shard or a learner rank SIGKILLed at random every --kill-every LO,HI "
        "seconds: kills, restarts, env steps, every chunk accounted for, non-finite values in "
        "the final checkpoint, time to quality (and an undisturbed run's with --baseline). "
        "crowd: for --agents N on a 32 x 32 "
        "map under configs/crowd.yaml (K = 4 and all neighbours, the PIBT shield): rollout env "
        "steps/s, samples emitted per env step, learner samples/s and the learner's seconds "
        "per env step at replay ratio 1. fleet: for each --map and --agents N (1000,2000,5000,"
        "10000), one lifelong env played by --policy (pibt, greedy, random or a checkpoint) "
        "for --steps: reset seconds, ms per step (median, p95; the policy's and the env's "
        "parts), peak RSS and tasks per step.",
    )
    p.add_argument(
        "what",
        choices=["env", "learner", "replay", "pipeline", "soak", "chaos", "crowd", "fleet"],
        help="what to measure",
    )
    p.add_argument(
        "--agents",
        default=None,
        help="crowd: agent counts on one 32 x 32 map (16,64,256); fleet: agent counts on each "
        "--map (1000,2000,5000,10000)",
    )
    p.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="FILE.map",
        help="fleet: a map (repeat; configs/maps/lorr/warehouse_large.map and sortation_large.map)",
    )
    p.add_argument(
        "--policy", default="pibt", help="fleet: pibt, greedy, random or a checkpoint (pibt)"
    )
    p.add_argument("--steps", type=int, default=100, help="fleet: steps per case (100)")
    p.add_argument("--threads", type=int, default=1, help="fleet: torch threads (1)")
    p.add_argument("--minutes", type=float, default=30.0, help="soak: training minutes (30)")
    p.add_argument(
        "--sample-seconds", type=float, default=30.0, help="soak: seconds between RSS samples (30)"
    )
    p.add_argument(
        "--out", default=None, help="soak, chaos: run folder (runs/soak-w<W>-l<L>, runs/chaos)"
    )
    p.add_argument(
        "--kill-every",
        default="60,120",
        metavar="LO,HI",
        help="chaos: seconds between kills, drawn uniformly (60,120)",
    )
    p.add_argument("--seed", type=int, default=0, help="chaos: seed of the kill schedule (0)")
    p.add_argument(
        "--baseline",
        action="store_true",
        help="chaos: then train undisturbed as long, into <out>-baseline, and compare",
    )
    p.add_argument(
        "--config", default=None, help="chaos: the recipe to train (configs/local-b256.yaml)"
    )
    p.add_argument("--workers", default="0,1,2", help="pipeline: worker counts, 0 = serial (0,1,2)")
    p.add_argument(
        "--learners",
        default="1",
        help="learner: group sizes to measure (1); pipeline: learner ranks per setting (1); "
        "e.g. 1,2",
    )
    p.add_argument(
        "--device", default="cpu", choices=["cpu", "cuda"], help="learner: where ranks run (cpu)"
    )
    p.add_argument(
        "--batch",
        default=None,
        help="learner: batch sizes per buffer per rank to measure, e.g. 64,128,256,512 "
        "(default: the config's; 256 for learner)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="learner, pipeline, soak, crowd: a config override (keys listed below) for every "
        "setting, e.g. --set runtime.worker_nice=10 or --set train.precision=fp32; fleet: "
        "env.KEY=VALUE of the play (e.g. env.conflict_mode=pibt)",
    )
    p.add_argument(
        "--replay-ratio", type=float, default=1.0, help="pipeline: replay ratio held (1.0)"
    )
    p.add_argument("--json", action="store_true", help="print only the JSON line")
    p.add_argument(
        "--seconds", type=float, default=None, help="seconds per repeat (env 1.0, others 2.0)"
    )
    p.add_argument("--repeats", type=int, default=5, help="repeats; the median is reported (5)")
    p.set_defaults(func=cmd_bench)
    return p
