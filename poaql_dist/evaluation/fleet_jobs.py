"""The jobs of `poaql experiment fleet` (issue 32; the report: report/fleet.py): warehouse
fleets on LoRR maps, one job per cell.

A cell is one play (PIBT, greedy, a checkpoint with its env overrides) on one map and agent
count over one horizon. Every play of a (map, count) plays the same problem: starts and a
global task list drawn uniformly over the map's free cells from seed 0 (`poaql problem`'s
generator, SILLM's "uniform" instances), written once to `root/problems/` in LoRR's format.
A cell writes `root/<play>/<map>-<agents>.json` (`FleetRun.record`) and the wait map beside it
(`.npy`); a cell whose JSON exists for the same horizon is done, so the experiment resumes
where it stopped. Each cell runs in a fresh spawned process (its peak RSS is its own) after a
16-agent warm-up play of 3 steps (numba and torch compile outside the timed steps).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from poaql_dist.env.config import LIFELONG, STAY_RULE
from poaql_dist.evaluation.jobs import Play, run_in_processes

REFERENCE_PLAYS = ("pibt", "greedy")
"""The reference planners every run plays, before the checkpoints."""
LIFELONG_PLAY = ("poaql-lifelong", "checkpoints/poaql-lifelong", ())
"""The shipped lifelong checkpoint every run plays, in its own env (the PIBT shield with the
lead and the swap)."""
GUIDANCE: tuple[tuple[str, Any], ...] = (
    ("guidance", "crisscross"),
    ("guidance_weight", 2),
    ("guidance_period", 3),
)
"""The fleet's guidance (env/guidance.py, docs/fleet.md "Guidance"): one-way bands of three
lines, a move against them costing 2; the period was chosen on other problems (seed 1)."""
GUIDED_PIBT = "pibt-guided"
"""PIBT under GUIDANCE: the guidance without the learned policy, beside the guided plays."""
FLEET_PLAY = ("poaql-fleet", "checkpoints/poaql-fleet", GUIDANCE)
"""The fleet checkpoint (configs/fleet.yaml), played under the guidance it was trained with;
played where it is shipped."""
TUNED_GUIDANCE: tuple[tuple[str, Any], ...] = (
    ("guidance", "crisscross"),
    ("guidance_weight", 4),
    ("guidance_period", 2),
    ("guidance_column_period", 4),
)
"""The crisscross with its weight and periods chosen by a sweep of guided PIBT on other
problems than the evaluation's (seed 1, 10,000 agents, 3,200 steps; docs/fleet.md "Tuning the
guidance"): rows in bands of 2, columns in bands of 4 (both LoRR maps' aisle columns then
alternate), a move against them costing 4; one setting for both maps."""
TUNED_PIBT = "pibt-tuned"
"""PIBT under TUNED_GUIDANCE."""
SHIELD: tuple[tuple[str, Any], ...] = (
    ("conflict_mode", "pibt"),
    ("pibt_lead", True),
    ("pibt_swap", True),
)
"""The PIBT shield with the lead and the swap (docs/env.md, "Conflict resolution"): the
conflict rules poaql-lifelong, poaql-fleet and poaql-fleet2 were trained and play under."""
SHIELD_PIBT = "pibt-tuned-shield"
"""PIBT's own ranking under TUNED_GUIDANCE and SHIELD: poaql-fleet2's env with PIBT's
ranking in place of the learned one, so the two side by side show what the learned ranking
adds under the same rules. (The shield without the lead and the swap replays PIBT's own
moves: the same tasks and waits as pibt-tuned at 10,000 agents, checked December 25.)"""
TUNED_FLEET_PLAY = ("poaql-fleet-tuned", FLEET_PLAY[1], TUNED_GUIDANCE)
"""The fleet checkpoint under TUNED_GUIDANCE (it was trained under GUIDANCE: the same
pattern, other weight and periods); played where it is shipped."""
FLEET2_PLAY = ("poaql-fleet2", "checkpoints/poaql-fleet2", TUNED_GUIDANCE)
"""The fleet checkpoint fine-tuned 40 minutes under TUNED_GUIDANCE (configs/fleet-tuned.yaml),
played under it; played where it is shipped."""
PLAIN_SHIELD: tuple[tuple[str, Any], ...] = (("pibt_lead", False), ("pibt_swap", False))
"""The PIBT shield without the lead and the swap, over a checkpoint's own shield."""
FLEET2_PLAIN_PLAY = ("poaql-fleet2-plain", FLEET2_PLAY[1], TUNED_GUIDANCE + PLAIN_SHIELD)
"""poaql-fleet2 under the tuned guidance and the shield without the lead and the swap: at
fleet scale those two rules cost PIBT's ranking 16 % of its throughput on warehouse_large
(SHIELD_PIBT), and without them the checkpoint trained under them is level or a little
better (docs/fleet.md, "The shield's rules at fleet scale"); played where it is shipped."""
FLEET_PLAYS = (FLEET_PLAY, TUNED_FLEET_PLAY, FLEET2_PLAY, FLEET2_PLAIN_PLAY)
"""The fleet checkpoints' plays, in the report's order; each played where its checkpoint is
shipped."""
MAPS = ("configs/maps/lorr/warehouse_large.map", "configs/maps/lorr/sortation_large.map")
AGENTS = (1000, 2000, 5000, 10000)
HORIZON = 3200
SEED = 0
WARMUP_AGENTS = 16


@dataclass(frozen=True)
class FleetCell:
    play: Play
    map_file: str
    agents: int
    horizon: int
    root: Path
    threads: int = 1

    @property
    def map_name(self) -> str:
        return Path(self.map_file).stem

    @property
    def out(self) -> Path:
        return self.root / self.play.name / f"{self.map_name}-{self.agents}.json"

    @property
    def key(self) -> str:
        return f"{self.play.name} {self.map_name} {self.agents}"


def default_plays(
    checkpoints: list[tuple[str, str, tuple[tuple[str, Any], ...]]],
    references: tuple[str, ...] = REFERENCE_PLAYS,
    lifelong: bool = True,
) -> list[Play]:
    """`references`, PIBT under the guidance and under the tuned guidance (by its own moves,
    and ranking moves under poaql-fleet2's shield), poaql-lifelong,
    poaql-fleet under both guidances and poaql-fleet2 under the tuned one, with and without
    its shield's lead and swap (unless not
    `lifelong`; the fleet checkpoints where they are shipped), then `checkpoints` ((name,
    path, overrides))."""
    plays = [Play(name, policy=name) for name in references]
    if "pibt" in references:
        plays.append(Play(GUIDED_PIBT, policy="pibt", overrides=GUIDANCE))
        plays.append(Play(TUNED_PIBT, policy="pibt", overrides=TUNED_GUIDANCE))
        plays.append(Play(SHIELD_PIBT, policy="pibt", overrides=TUNED_GUIDANCE + SHIELD))
    shipped = [LIFELONG_PLAY, *(p for p in FLEET_PLAYS if Path(p[1]).is_dir())]
    for name, path, overrides in [*(shipped if lifelong else []), *checkpoints]:
        plays.append(Play(name, checkpoint=path, overrides=overrides))
    return plays


def plan_cells(
    plays: list[Play],
    root: Path,
    maps: tuple[str, ...] = MAPS,
    agents: tuple[int, ...] = AGENTS,
    horizon: int = HORIZON,
    threads: int = 1,
) -> list[FleetCell]:
    """Every (play, map, count) cell, plays outermost, counts innermost."""
    return [
        FleetCell(play, m, n, horizon, root, threads)
        for play in plays
        for m in maps
        for n in agents
    ]


def problem_file(root: Path, map_file: str, agents: int) -> Path:
    """The (map, count)'s uniform problem under `root/problems/`, written on first use."""
    import numpy as np

    from poaql_dist.env.lorr import uniform_problem, write_problem
    from poaql_dist.env.sources import map_path, read_map
    from poaql_dist.evaluation.fleet_play import TASKS_PER_AGENT

    src = map_path(map_file)
    name = f"{src.stem}-n{agents}-s{SEED}"
    path = root / "problems" / f"{name}.json"
    if path.is_file():
        return path
    obstacles = read_map(map_file, "fleet map")
    starts, tasks = uniform_problem(
        obstacles, agents, TASKS_PER_AGENT * agents, np.random.default_rng(SEED)
    )
    return write_problem(root / "problems", name, src, starts, tasks)


def guidance_key(play: Play) -> str:
    """The play's guidance overrides as the report matches them ("none" without)."""
    sets = [f"{k}={v}" for k, v in play.overrides if k.startswith("guidance")]
    return ", ".join(sets) if sets else "none"


def warmup_agents(agents: int) -> int:
    """The warm-up play's agents: 16, or the cell's count where it is smaller."""
    return min(WARMUP_AGENTS, agents)


def done(cell: FleetCell) -> bool:
    """Whether the cell's result is on disk for its horizon, threads and play (its label
    carries the env overrides); a record that cannot be read is not done."""
    if not cell.out.is_file() or not cell.out.with_suffix(".npy").is_file():
        return False
    try:
        record = json.loads(cell.out.read_text())
    except (OSError, ValueError):
        return False
    wanted = {"horizon": cell.horizon, "threads": cell.threads, "label": cell.play.label}
    return all(record.get(k) == v for k, v in wanted.items())


def _chosen(play: Play) -> Any:
    from poaql_dist.evaluation.play import policy_from

    return policy_from(
        play.policy,
        play.checkpoint,
        name=play.name,
        env_overrides={**dict(play.overrides), "tasks": LIFELONG, "goal_rule": STAY_RULE},
    )


def run_cell(cell: FleetCell) -> tuple[str, float]:
    """Play the cell and write its JSON and wait map; returns (a line saying what it did,
    seconds). Importable: the experiment runs it in spawned processes."""
    import io

    import numpy as np

    from poaql_dist.evaluation.fleet_play import play_problem
    from poaql_dist.storage import write_bytes_atomic

    start = time.perf_counter()
    chosen = _chosen(cell.play)
    warm = problem_file(cell.root, cell.map_file, warmup_agents(cell.agents))
    play_problem(chosen, warm, 3, cell.threads)
    run = play_problem(
        chosen, problem_file(cell.root, cell.map_file, cell.agents), cell.horizon, cell.threads
    )
    cell.out.parent.mkdir(parents=True, exist_ok=True)
    heat = io.BytesIO()
    np.save(heat, run.heat.astype(np.int32))
    # The wait map first, the record last: the record is what makes the cell done.
    write_bytes_atomic(cell.out.with_suffix(".npy"), heat.getvalue())
    record = {
        **run.record(),
        "label": cell.play.label,
        "map_file": cell.map_file,
        "planner": cell.play.policy,
        "guidance": guidance_key(cell.play),
    }
    write_bytes_atomic(cell.out, (json.dumps(record, indent=1) + "\n").encode())
    line = (
        f"{cell.key}: {run.throughput:.2f} tasks per step over {run.steps} steps, "
        f"{run.ms_per_step_median:.1f} ms per step, {run.rss_mib:.0f} MiB"
    )
    return line, time.perf_counter() - start


def run_all(cells: list[FleetCell], parallel: int) -> int:
    """Run every cell not done, `parallel` fresh processes at a time; returns how many
    failed. The problems are written first, once, here."""

    todo = [c for c in cells if not done(c)]
    for cell in todo:
        problem_file(cell.root, cell.map_file, cell.agents)
        problem_file(cell.root, cell.map_file, warmup_agents(cell.agents))
    return run_in_processes(run_cell, todo, parallel, "fleet", lambda c: c.key, fresh=True)


def collect(root: Path) -> list[dict[str, Any]]:
    """Every cell's record under `root`, the JSON files of `root/<play>/`, with `heat_file`,
    its wait map's path, or None where the map is not beside it (a record restored from an
    earlier run's cells.json: in the tables, not in the wait pictures)."""
    rows = []
    for path in sorted(root.glob("*/*.json")):
        if path.parent.name == "problems":
            continue
        row = json.loads(path.read_text())
        heat = path.with_suffix(".npy")
        row["heat_file"] = str(heat) if heat.is_file() else None
        rows.append(row)
    return rows
