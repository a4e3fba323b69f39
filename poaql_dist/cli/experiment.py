"""`poaql experiment paper|crowds|lifelong|pogema`: the shell side of report/experiment.py and
results.py, of the crowd and lifelong jobs (evaluation/crowds.py, lifelong.py) and their
reports (report/crowds.py, lifelong.py), and of the POGEMA jobs and report
(evaluation/pogema_jobs.py, report/pogema.py): the arguments read into a plan, the invocation
recorded in commands.txt, the stages run."""

from __future__ import annotations

import argparse
import shlex
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from poaql_dist.env.config import TASK_MODES
from poaql_dist.errors import UserError

STAGES = ("train", "eval", "report")
# Run only when asked for (--stage carry-over), before the others.
CARRY_OVER = "carry-over"


def _episodes(args: argparse.Namespace) -> int:
    """--episodes of the paper and crowd experiments: 100 unless given (pogema's default is
    every instance)."""
    return 100 if args.episodes is None else int(args.episodes)


def _names(value: str, allowed: tuple[str, ...] | None, what: str) -> tuple[str, ...]:
    names = tuple(v.strip() for v in value.split(",") if v.strip())
    if allowed is not None:
        bad = [n for n in names if n not in allowed]
        if bad:
            raise UserError(f"{what}: unknown {', '.join(bad)} (valid: {', '.join(allowed)})")
    return names


def plan_from_args(args: argparse.Namespace):  # -> Plan (lazy import keeps --help fast)
    from poaql_dist.report.experiment import METHODS, Plan
    from poaql_dist.report.story import load_story, paper_story

    if not 0 < args.budget <= 10:
        raise UserError(f"--budget must be in (0, 10], got {args.budget}")
    episodes = _episodes(args)
    for flag in ("parallel", "episodes_100", "episodes_maps"):
        if getattr(args, flag) < 1:
            raise UserError(f"--{flag.replace('_', '-')} must be >= 1")
    if episodes < 1:
        raise UserError("--episodes must be >= 1")
    if args.episodes_table3_100 < 0:
        raise UserError("--episodes-table3-100 must be >= 0")
    if args.workers < 0:
        raise UserError("--workers must be >= 0")
    stages = tuple(s for s in (CARRY_OVER, *STAGES) if s in args.stage) if args.stage else STAGES
    extra = []
    for item in args.extra:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise UserError(f"--extra expects NAME=CHECKPOINT, got {item!r}")
        if name in METHODS or name in ("greedy", "pibt", "random"):
            raise UserError(f"--extra: name {name!r} is taken by a method or planner")
        if not Path(path).exists():
            # Only the eval stage plays an extra. Carry-over and the report need its name
            # alone (its rows come from the report's artifacts), so a committed report can be
            # rendered again on a machine without the runs behind its extras.
            if "eval" in stages:
                raise UserError(f"--extra {name}: {path}: no such checkpoint")
            print(
                f"experiment: --extra {name}: {path} is not here; its rows are the ones "
                "carried over",
                file=sys.stderr,
            )
        extra.append((name, path))
    names = tuple(n for n, _ in extra)
    beyond = _names(args.beyond, names, "--beyond (names of --extra checkpoints)")
    from poaql_dist.env.movingai import benchmark_maps_dir

    maps = None if args.no_maps else Path(args.maps) if args.maps else benchmark_maps_dir()
    if maps is not None and not maps.is_dir():
        print(f"experiment: {maps} not found; the real-map cases are skipped", file=sys.stderr)
        maps = None
    return Plan(
        root=Path(args.root),
        results=Path(args.results),
        artifacts=Path(args.artifacts),
        budget=args.budget,
        methods=METHODS if args.methods == "all" else _names(args.methods, METHODS, "--methods"),
        configs=Path(args.configs),
        workers=args.workers,
        parallel=args.parallel,
        episodes=episodes,
        episodes_100=args.episodes_100,
        episodes_table3_100=args.episodes_table3_100,
        episodes_maps=args.episodes_maps,
        generalize=_names(args.generalize, None, "--generalize"),
        extra=tuple(extra),
        beyond=beyond,
        maps_dir=maps,
        stages=stages,
        only=_names(args.only, None, "--only") if args.only else (),
        story=load_story(args.story) if args.story else paper_story(),
    )


def _record(plan: Any, argv: list[str], note: str = "") -> list[str]:
    """Append this invocation (after a comment line with the time and `note`) to
    root/commands.txt and return every recorded command.

    A report-only invocation produces no results, so it is not logged; it is listed last."""
    plan.root.mkdir(parents=True, exist_ok=True)
    log = plan.root / "commands.txt"
    stamp = f"# {datetime.now(UTC):%Y-%m-%d %H:%M} UTC"
    line = [stamp + (f": {note}" if note else ""), f"poaql {shlex.join(argv)}"]
    if plan.stages == ("report",):
        before = log.read_text().splitlines() if log.is_file() else []
        return [*before, line[0] + " (this report)", line[1]]
    with log.open("a") as f:
        f.write("\n".join(line) + "\n")
    return log.read_text().splitlines()


def _eval_report_stages(args: argparse.Namespace) -> list[str]:
    """The --stage values of an experiment that has the stages eval and report (both by
    default); another is a one-line error."""
    stages = args.stage or ["eval", "report"]
    unknown = [s for s in stages if s not in ("eval", "report")]
    if unknown:
        raise UserError(
            f"poaql experiment {args.which} has the stages eval and report, not {unknown[0]}"
        )
    return list(stages)


def _log_command(root: Path, argv: list[str]) -> None:
    """Append this invocation, after a line with the time, to root/commands.txt."""
    root.mkdir(parents=True, exist_ok=True)
    with open(root / "commands.txt", "a") as log:
        log.write(f"# {datetime.now(UTC):%Y-%m-%d %H:%M} UTC\n{shlex.join(argv)}\n")


def _refuse_dirty(plan: Any) -> None:
    """A report names the revision it was made at: refuse a git tree with uncommitted changes
    outside the report's own outputs (results.outputs)."""
    from poaql_dist.report.provenance import dirty_paths
    from poaql_dist.report.results import outputs

    dirty = dirty_paths(exclude=outputs(plan))
    if dirty:
        raise UserError(
            f"the report needs a clean git tree, and {len(dirty)} paths have uncommitted "
            f"changes (first: {dirty[0]}); commit them, or give --allow-dirty (the report "
            "then says 'with uncommitted changes')"
        )


def _play(text: str, checkpoints: dict[str, str]):  # -> crowds.Play
    """`NAME@MODE[+KEY=VALUE...]`, NAME an --extra checkpoint or a reference policy."""
    from poaql_dist.config import ConfigError, parse_env_overrides
    from poaql_dist.evaluation.crowds import MODES, Play

    head, *sets = text.split("+")
    name, sep, mode = head.partition("@")
    if not sep or mode not in MODES:
        raise UserError(f"--play {text!r}: expected NAME@MODE[+KEY=VALUE...], MODE in {MODES}")
    if name not in checkpoints and name not in ("greedy", "pibt", "random"):
        raise UserError(f"--play {text!r}: {name} is neither an --extra checkpoint nor a planner")
    try:
        overrides = parse_env_overrides([f"env.{s}" for s in sets])
    except ConfigError as exc:
        raise UserError(f"--play {text!r}: {exc}") from None
    if "conflict_mode" in overrides:
        raise UserError(f"--play {text!r}: the conflict mode is the @MODE part, not a +KEY")
    return Play(name, mode, checkpoints.get(name), tuple(overrides.items()))


def _crowds(args: argparse.Namespace) -> int:
    """`poaql experiment crowds` and `poaql experiment lifelong`: evaluate their cases
    (evaluation/crowds.py, lifelong.py) and report them (report/crowds.py, lifelong.py); the
    same jobs and stages."""
    from poaql_dist.evaluation import crowds, lifelong
    from poaql_dist.report import crowds as crowds_report
    from poaql_dist.report import lifelong as lifelong_report

    checkpoints: dict[str, str] = {}
    for item in args.extra:
        name, sep, path = item.partition("=")
        if not sep or not name or not path or not Path(path).exists():
            raise UserError(f"--extra expects NAME=CHECKPOINT of an existing checkpoint: {item!r}")
        if name in ("greedy", "pibt", "random"):
            raise UserError(f"--extra: name {name!r} is taken by a planner")
        checkpoints[name] = path
    if _episodes(args) < 1 or args.parallel < 1:
        raise UserError("--episodes and --parallel must be >= 1")
    is_lifelong = args.which == "lifelong"
    flag = "--lifelong-cases" if is_lifelong else "--crowd-cases"
    try:
        cases = crowds.load_crowd_cases(
            Path(args.lifelong_cases if is_lifelong else args.crowd_cases)
        )
    except (OSError, ValueError) as exc:
        raise UserError(f"{flag}: {exc}") from None
    extra = tuple(_play(p, checkpoints) for p in args.play)
    default_root = "runs/lifelong-eval" if is_lifelong else "runs/crowds"
    root = Path(default_root if args.root == "runs/paper" else args.root)
    common = dict(
        root=root,
        episodes=_episodes(args),
        parallel=args.parallel,
        cases=cases,
        only=_names(args.only, None, "--only") if args.only else (),
    )
    if is_lifelong:
        plan = lifelong.plan(
            report=Path(args.lifelong_report),
            artifacts=Path(args.lifelong_artifacts),
            plays=tuple(lifelong.plays(list(checkpoints.items()), extra)),
            **common,
        )
    else:
        plan = crowds.CrowdPlan(
            report=Path(args.crowd_report),
            artifacts=Path(args.crowd_artifacts),
            plays=tuple(crowds.plays(list(checkpoints.items()), extra)),
            **common,
        )
    stages = _eval_report_stages(args)
    _log_command(root, args.argv)
    status = 1 if "eval" in stages and crowds.run_all(plan) else 0
    if "report" in stages and is_lifelong:
        out = lifelong_report.write_report(plan)
        print(f"wrote {out} and {plan.artifacts}/episodes.parquet, throughput.png")
        results = Path(args.results)
        if lifelong_report.write_results_section(plan.artifacts, plan.report, results):
            print(f"wrote the section {lifelong_report.RESULTS_HEADING[3:]!r} of {results}")
    elif "report" in stages:
        out = crowds_report.write_report(plan)
        print(f"wrote {out} and {plan.artifacts}/episodes.parquet, unfinished.parquet")
        results = Path(args.results)
        if crowds_report.write_results_section(plan.artifacts, plan.report, results):
            print(f"wrote the section {crowds_report.RESULTS_HEADING[3:]!r} of {results}")
    return status


def _pogema_checkpoint(item: str) -> tuple[str, str, tuple[tuple[str, Any], ...]]:
    """`NAME=DIR[+KEY=VALUE...]`: a checkpoint and env overrides of its play."""
    from poaql_dist.config import ConfigError, parse_env_overrides
    from poaql_dist.evaluation import pogema_jobs

    head, *sets = item.split("+")
    name, sep, path = head.partition("=")
    if not sep or not name or not path or not Path(path).exists():
        raise UserError(f"--checkpoint expects NAME=DIR[+KEY=VALUE...] of a checkpoint: {item!r}")
    if name == "random" or name in {play.name for play in pogema_jobs.default_plays([])}:
        raise UserError(f"--checkpoint: name {name!r} is taken by a play of every run")
    try:
        overrides = parse_env_overrides([f"env.{s}" for s in sets])
    except ConfigError as exc:
        raise UserError(f"--checkpoint {item!r}: {exc}") from None
    return name, path, tuple(overrides.items())


def _pogema(args: argparse.Namespace) -> int:
    """`poaql experiment pogema`: play the cells (evaluation/pogema_jobs.py), then write the
    report and RESULTS.md's section (report/pogema.py); `--anchors-git` first rebuilds the
    anchors' means from the sources' git directories."""
    from poaql_dist.evaluation import pogema_jobs, pogema_play
    from poaql_dist.report import pogema as report

    if args.parallel < 1 or (args.episodes is not None and args.episodes < 1):
        raise UserError("--episodes and --parallel must be >= 1")
    root = Path("runs/pogema" if args.root == "runs/paper" else args.root)
    artifacts = Path(args.pogema_artifacts)
    if args.anchors_git:
        dirs = {}
        for item in args.anchors_git:
            name, _, path = item.partition("=")
            if name not in [s.name for s in report.SOURCES] or not Path(path).is_dir():
                valid = ", ".join(s.name for s in report.SOURCES)
                raise UserError(f"--anchors-git expects NAME=GITDIR, NAME one of {valid}: {item!r}")
            dirs[name] = Path(path)
        missing = [s.name for s in report.SOURCES if s.name not in dirs]
        if missing:
            raise UserError(f"--anchors-git: give every source ({', '.join(missing)} missing)")
        report.write_anchors(
            report.build_anchors(report.git_reader(dirs)), artifacts / report.ANCHORS_FILE
        )
        print(f"wrote {artifacts / report.ANCHORS_FILE}")
    suites = tuple(pogema_play.suite(s).name for s in _names(args.suites, None, "--suites"))
    tasks = pogema_jobs.TASKS if args.tasks == "both" else (args.tasks,)
    try:
        agents = tuple(int(n) for n in _names(args.agents, None, "--agents"))
    except ValueError:
        raise UserError(f"--agents expects counts, e.g. 64,192: {args.agents!r}") from None
    plays = pogema_jobs.default_plays([_pogema_checkpoint(c) for c in args.checkpoint])
    cells = pogema_jobs.plan_cells(plays, root, suites, tasks, agents, args.largest, args.episodes)
    if not cells:
        raise UserError(f"--agents {args.agents}: no suite of {', '.join(suites)} plays them")
    stages = _eval_report_stages(args)
    status = 0
    if "eval" in stages:
        pogema_play.load_pogema()  # a missing package is one line before any job starts
        _log_command(root, args.argv)
        status = 1 if pogema_jobs.run_all(cells, args.parallel) else 0
    if "report" in stages:
        out = report.write_report(root, Path(args.pogema_report), artifacts)
        if out is None:
            print(f"report: no rows under {root}", file=sys.stderr)
            return status
        print(report.report_tables(out))
        print(f"wrote {out} and {artifacts}/episodes.parquet, plays.json")
        results = Path(args.results)
        if report.write_results_section(artifacts, out, results):
            print(f"wrote the section {report.RESULTS_HEADING[3:]!r} of {results}")
    return status


def _fleet(args: argparse.Namespace) -> int:
    """`poaql experiment fleet`: play the cells (evaluation/fleet_jobs.py), then write the
    report, its pictures and RESULTS.md's section (report/fleet.py)."""
    from poaql_dist.evaluation import fleet_jobs
    from poaql_dist.report import fleet as report

    if args.parallel < 1 or args.horizon < 1 or args.threads < 1:
        raise UserError("--parallel, --horizon and --threads must be >= 1")
    root = Path("runs/fleet" if args.root == "runs/paper" else args.root)
    maps = _names(args.fleet_maps, None, "--fleet-maps")
    if not maps:
        raise UserError("--fleet-maps: give at least one map file")
    for m in maps:
        if not Path(m).is_file():
            raise UserError(f"--fleet-maps: {m}: no such map file")
    stems = [Path(m).stem for m in maps]
    twice = sorted({s for s in stems if stems.count(s) > 1})
    if twice:  # the cells' files are named by the map's stem
        raise UserError(f"--fleet-maps: two maps named {twice[0]!r}")
    try:
        agents = tuple(int(n) for n in _names(args.agents, None, "--agents")) or fleet_jobs.AGENTS
    except ValueError:
        raise UserError(f"--agents expects counts, e.g. 1000,10000: {args.agents!r}") from None
    if min(agents) < 1:
        raise UserError(f"--agents must be >= 1, got {min(agents)}")
    extra = [_pogema_checkpoint(c) for c in args.checkpoint]
    # The plays of every run, and the fleet checkpoints' even where they are not shipped.
    taken = {p.name for p in fleet_jobs.default_plays([])}
    taken |= {name for name, _, _ in fleet_jobs.FLEET_PLAYS}
    for name, _, _ in extra:
        if name in taken:
            raise UserError(f"--checkpoint: name {name!r} is taken")
        taken.add(name)
    plays = fleet_jobs.default_plays(extra)
    if args.only:
        wanted = _names(args.only, None, "--only")
        unknown = [w for w in wanted if w not in [p.name for p in plays]]
        if unknown:
            valid = ", ".join(p.name for p in plays)
            raise UserError(f"--only: no play {unknown[0]!r} (plays: {valid})")
        plays = [p for p in plays if p.name in wanted]
    cells = fleet_jobs.plan_cells(plays, root, maps, agents, args.horizon, args.threads)
    stages = _eval_report_stages(args)
    status = 0
    if "eval" in stages:
        _log_command(root, args.argv)
        status = 1 if fleet_jobs.run_all(cells, args.parallel) else 0
    if "report" in stages:
        out = report.write_report(root, Path(args.fleet_report), Path(args.fleet_artifacts))
        if out is None:
            print(f"report: no cells under {root}", file=sys.stderr)
            return status
        print(report.report_tables(out))
        print(f"wrote {out} and {args.fleet_artifacts}/")
        results = Path(args.results)
        if report.write_results_section(Path(args.fleet_artifacts), out, results):
            print(f"wrote the section {report.PLACE.heading[3:]!r} of {results}")
    return status


def cmd_experiment(args: argparse.Namespace) -> int:
    from poaql_dist.report.experiment import eval_all, train_all
    from poaql_dist.report.results import write_results

    if args.which == "pogema":
        return _pogema(args)
    if args.which == "fleet":
        return _fleet(args)
    if args.which in ("crowds", "lifelong"):
        return _crowds(args)
    if args.which != "paper":
        raise UserError(
            f"unknown experiment {args.which!r} (valid: paper, crowds, lifelong, pogema, fleet)"
        )
    plan = plan_from_args(args)
    for method in plan.methods:
        if not (plan.configs / f"{method}.yaml").is_file():
            raise UserError(f"{plan.configs}/{method}.yaml: no such recipe")
    if "report" in plan.stages:
        missing = [n for n in args.notes if not Path(n).is_file()]
        if missing:
            raise UserError(f"--notes: {missing[0]}: no such file")
        if not args.allow_dirty:
            _refuse_dirty(plan)  # before hours of training, not after
    note = ""
    if CARRY_OVER in plan.stages:
        from poaql_dist.report.carry import carry_over, report_command

        carried = carry_over(plan)
        note = "carried over " + ("; ".join(carried) if carried else "nothing")
        print(f"carry-over: {note}", file=sys.stderr)
        if plan.results.is_file() and (cmd := report_command(plan.results.read_text())):
            print(f"carry-over: {plan.results} was written by: {cmd}", file=sys.stderr)
    commands = _record(plan, args.argv, note)
    status = 0
    if "train" in plan.stages:
        codes = train_all(plan)
        if any(codes.values()):
            status = 1
    if "eval" in plan.stages and eval_all(plan):
        status = 1
    if "report" in plan.stages:
        notes = "\n\n".join(Path(n).read_text().strip() for n in args.notes)
        out = write_results(plan, commands, notes)
        print(
            f"wrote {out}, {plan.artifacts}/fig4-*.png and {plan.artifacts}/episodes.parquet, "
            "training.parquet, unfinished.parquet"
        )
    return status


def add_experiment_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `poaql experiment` on the top-level subparsers."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "experiment",
        help="reproduce the paper: train every method, evaluate, write RESULTS.md",
        description="poaql experiment paper trains POAQL, POAQL-penalty, IQL-team, "
        "IQL-penalty and VDN on the training case (configs/paper/), evaluates them with greedy "
        "and PIBT on the training case, the paper's Table III cases and (for --generalize "
        "policies) all 27 cases and the real MovingAI maps, and writes RESULTS.md with the "
        "paper's figures beside ours and Fig. 4-style plots. Every stage is idempotent: run "
        "the same command again to continue an interrupted experiment.",
    )
    p.add_argument(
        "which",
        choices=["paper", "crowds", "lifelong", "pogema", "fleet"],
        help="paper: the paper's experiment (RESULTS.md); crowds: the crowd cases of "
        "--crowd-cases, PIBT, greedy and every --extra checkpoint under bans and under the "
        "PIBT shield, into --crowd-report (stages eval and report; --episodes, --parallel, "
        "--only and --play apply); lifelong: the lifelong cases of --lifelong-cases "
        "(env.tasks=lifelong: throughput), PIBT, random, greedy and every --extra checkpoint "
        "on the same instances and task streams, into --lifelong-report and its curves (the "
        "same stages and options); pogema: PIBT, greedy, LaCAM (one-shot), poaql-crowd, "
        "poaql-lmapf (lifelong) and every --checkpoint inside POGEMA on pogema-benchmark's "
        "suites (one-shot and lifelong), beside the published anchors, into --pogema-report "
        "(stages eval and report; --episodes, --parallel, --suites, --agents, --largest, "
        "--tasks apply; --root default runs/pogema); "
        "fleet: PIBT, greedy, PIBT under the crisscross guidance and under its tuned setting "
        "(by its own moves, and ranking moves under poaql-fleet2's shield), "
        "poaql-lifelong, poaql-fleet under both, poaql-fleet2 (with and without the shield's "
        "lead and swap) and every --checkpoint on LoRR's large warehouses "
        "at 1,000-10,000 agents for --horizon steps (a task done on arrival), into "
        "--fleet-report with throughput and wait-map pictures (stages eval and report; "
        "--fleet-maps, --agents, --horizon, --threads, --only, --parallel apply; --root default "
        "runs/fleet)",
    )
    p.add_argument(
        "--suites",
        default=",".join(["random", "mazes", "warehouse", "movingai", "puzzles"]),
        help="pogema: the suites (random,mazes,warehouse,movingai,puzzles)",
    )
    p.add_argument(
        "--agents",
        default="",
        metavar="COUNTS",
        help="pogema: only these agent counts; fleet: the agent counts (1000,2000,5000,10000)",
    )
    p.add_argument(
        "--fleet-maps",
        default="configs/maps/lorr/warehouse_large.map,configs/maps/lorr/sortation_large.map",
        metavar="FILES",
        help="fleet: the maps, comma-separated (LoRR 2023's warehouse_large and sortation_large)",
    )
    p.add_argument("--horizon", type=int, default=3200, help="fleet: steps per run (3200)")
    p.add_argument("--threads", type=int, default=1, help="fleet: torch threads of each run (1)")
    p.add_argument("--fleet-report", default="docs/fleet.md", help="fleet: the report")
    p.add_argument(
        "--fleet-artifacts",
        default="docs/results/fleet",
        help="fleet: the report's cells and pictures (docs/results/fleet)",
    )
    p.add_argument(
        "--largest", action="store_true", help="pogema: only each suite's largest agent count"
    )
    p.add_argument(
        "--tasks",
        choices=[*TASK_MODES, "both"],
        default="both",
        help="pogema: one-shot (on_target nothing), lifelong (restart) or both (both)",
    )
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="NAME=DIR[+KEY=VALUE]",
        help="pogema, fleet: a further checkpoint to play, with env overrides (repeatable)",
    )
    p.add_argument("--pogema-report", default="docs/pogema-results.md", help="pogema: the report")
    p.add_argument(
        "--pogema-artifacts",
        default="docs/results/pogema",
        help="pogema: the report's rows and the anchors' means, anchors.json (docs/results/pogema)",
    )
    p.add_argument(
        "--anchors-git",
        action="append",
        default=[],
        metavar="NAME=GITDIR",
        help="pogema: rebuild anchors.json from git directories of its sources "
        "(pogema-benchmark, MAPF-GPT-DDG), each at the commit report/pogema.py names",
    )
    p.add_argument(
        "--lifelong-cases",
        default="configs/cases/lifelong.yaml",
        help="lifelong: the cases (configs/cases/lifelong.yaml)",
    )
    p.add_argument("--lifelong-report", default="docs/lifelong.md", help="lifelong: the report")
    p.add_argument(
        "--lifelong-artifacts",
        default="docs/results/lifelong",
        help="lifelong: where the report's rows and curves go (docs/results/lifelong)",
    )
    p.add_argument(
        "--crowd-cases",
        default="configs/cases/crowds.yaml",
        help="crowds: the cases (configs/cases/crowds.yaml)",
    )
    p.add_argument("--crowd-report", default="docs/crowds.md", help="crowds: the report")
    p.add_argument(
        "--crowd-artifacts",
        default="docs/results/crowds",
        help="crowds: where the report's rows go (docs/results/crowds)",
    )
    p.add_argument(
        "--play",
        action="append",
        default=[],
        metavar="NAME@MODE[+KEY=VALUE]",
        help="crowds: a further play, e.g. poaql-ctg@bans+max_neighbors=4 (repeatable)",
    )
    p.add_argument(
        "--budget",
        type=float,
        default=1.0,
        help="training wall-clock per method as a share of 120 min (1.0; 0.25 = 30 min)",
    )
    p.add_argument(
        "--methods",
        default="all",
        help="methods to train, e.g. poaql,vdn (all: poaql, iql-team, vdn, iql-penalty, "
        "poaql-penalty)",
    )
    p.add_argument(
        "--generalize",
        default="poaql,greedy,pibt",
        help="policies evaluated on all 27 cases and the real maps (poaql,greedy,pibt); the "
        "rest get the training case and the Table III cases",
    )
    p.add_argument(
        "--extra",
        action="append",
        default=[],
        metavar="NAME=CHECKPOINT",
        help="also evaluate a checkpoint under NAME (repeatable)",
    )
    p.add_argument(
        "--beyond",
        default="",
        metavar="NAMES",
        help="--extra checkpoints that go beyond the paper, e.g. poaql-ctg (POAQL with the "
        "cost-to-go heuristic): evaluated as --generalize policies and on the --story's own "
        "maps (so are the policies the story compares them with, where they are --generalize "
        "policies), and reported in a section of their own after the paper's tables",
    )
    p.add_argument(
        "--story",
        default=None,
        metavar="FILE.yaml",
        help="paper: what the report tells beyond the paper's tables: whom the --beyond "
        "checkpoints are compared with, their maps, recipe, notes and goals, and the sections "
        "of the crowd and lifelong experiments (configs/report/paper.yaml, this repository's)",
    )
    p.add_argument("--workers", type=int, default=0, help="Ray rollout workers per training (0)")
    p.add_argument("--parallel", type=int, default=1, help="trainings / eval processes at once")
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="instances per case (100); pogema: the first N instances per suite and count (all)",
    )
    p.add_argument(
        "--episodes-100",
        type=int,
        default=100,
        help="per 100x100 case (100) but Table III's 100x100/100, which gets --episodes",
    )
    p.add_argument(
        "--episodes-table3-100",
        type=int,
        default=0,
        help="for Table III's 100x100 / 100-agent case (0: --episodes)",
    )
    p.add_argument("--episodes-maps", type=int, default=100, help="per real-map case (100)")
    p.add_argument(
        "--maps",
        default=None,
        help="folder of the MovingAI maps ($POAQL_MOVINGAI_DIR, else the maps shipped in "
        "poaql_dist/data/movingai)",
    )
    p.add_argument("--no-maps", action="store_true", help="skip the real-map cases")
    p.add_argument("--root", default="runs/paper", help="experiment folder (runs/paper)")
    p.add_argument("--results", default="RESULTS.md", help="report path (RESULTS.md)")
    p.add_argument(
        "--artifacts",
        default="docs/results",
        help="folder of the report's figures and its tables' inputs: episodes.parquet, "
        "training.parquet, unfinished.parquet (docs/results)",
    )
    p.add_argument("--configs", default="configs/paper", help="recipes folder (configs/paper)")
    p.add_argument(
        "--notes",
        action="append",
        default=[],
        metavar="FILE.md",
        help="markdown to put under Notes in the report (repeatable, in order)",
    )
    p.add_argument(
        "--only",
        metavar="POLICIES",
        help="eval stage: only these policies, e.g. poaql,vdn (to split the work over processes)",
    )
    p.add_argument(
        "--stage",
        action="append",
        choices=(CARRY_OVER, *STAGES),
        help="run only this stage (repeatable; default: train, eval, report). carry-over "
        "(never by default, run first) seeds --root from the committed report: the eval files "
        "from ARTIFACTS/episodes.parquet, the training and why-undone rows from "
        "ARTIFACTS/training.parquet and unfinished.parquet (refused if either is missing), the "
        "command list from --results; a method trained in --root replaces its carried rows",
    )
    p.add_argument(
        "--allow-dirty",
        action="store_true",
        help="let the report stage run from a git tree with uncommitted changes (outside the "
        "report's outputs); its header then says 'with uncommitted changes'",
    )
    p.set_defaults(func=cmd_experiment)
    return p
