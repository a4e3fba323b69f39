"""The README.md of an exported checkpoint, written by `poaql export` from the checkpoint's
counters and config and the run's `metrics.parquet`: never typed by hand, so its numbers are
the run's (tests/test_export_readme.py reads them back).

The metric row that describes a checkpoint is the last one at or before its env steps (the
final checkpoint's row is the run's last: the driver logs the last partial window first).
Runs from before the driver did so (`checkpoints/poaql-10x10`) end past their last row; the
README then says which row its wall time and rates come from.
"""

from __future__ import annotations

import math
import statistics
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from poaql_dist import metric_names as mn
from poaql_dist.config import Config, config_from_dict, parse_quality_target
from poaql_dist.env.config import LIFELONG

CURVES = "learning_curves.png"
WIDTH = 100
"""The README's source lines are wrapped to this width (Markdown joins them again)."""


def _fill(text: str, bullet: bool = True) -> str:
    """One paragraph (a list item when `bullet`) wrapped to WIDTH; words, paths and code
    spans are never split."""
    return textwrap.fill(
        text,
        WIDTH,
        initial_indent="- " if bullet else "",
        subsequent_indent="  " if bullet else "",
        break_on_hyphens=False,
        break_long_words=False,
    )


def _number(value: Any) -> float | None:
    """A metric value as a float, or None where it is missing (null, NaN)."""
    if value is None or isinstance(value, bool):
        return None
    number = float(value)
    return None if math.isnan(number) else number


def row_of_checkpoint(rows: Sequence[dict[str, Any]], env_steps: int) -> dict[str, Any] | None:
    """The last metric row at or before `env_steps` (None when there is none)."""
    before = [r for r in rows if r.get(mn.ENV_STEPS) is not None and r[mn.ENV_STEPS] <= env_steps]
    return before[-1] if before else None


def _median(rows: Sequence[dict[str, Any]], key: str) -> float | None:
    values = [v for r in rows if (v := _number(r.get(key))) is not None]
    return statistics.median(values) if values else None


def _settings(cfg: Config) -> str:
    t, rt, m = cfg.train, cfg.runtime, cfg.model
    budget = f"{t.total_env_steps:,} env steps"
    if t.max_minutes:
        budget += f" or {t.max_minutes:g} minutes"
    where = (
        f"{rt.workers} Ray rollout worker(s), {rt.learners} learner rank(s)"
        if rt.workers
        else "serially (one process)"
    )
    return (
        f"T = {t.n_step}, gamma {t.gamma:g}, lr {t.lr:g}, batch {t.batch_size} per buffer, "
        f"replay ratio {t.replay_ratio:g}, replay capacity {t.replay_capacity:,}, target update "
        f"every {t.target_update:,} updates, epsilon {t.epsilon_start:g} -> {t.epsilon_end:g} "
        f"(-{t.epsilon_decay:g} per env step), bootstrap `{t.bootstrap}`, seed {t.seed}; "
        f"budget {budget}; {where}; networks: conv {m.conv_channels}, features "
        f"{m.feature_dim}, GRU {m.gru_hidden}, heads {m.head_hidden}"
    )


def _quality_line(cfg: Config, rows: Sequence[dict[str, Any]], row: dict[str, Any]) -> str | None:
    """Time to quality from the row's quality_* columns (None for runs without them)."""
    if not any(c in r for r in rows for c in mn.QUALITY_KEYS):
        return None
    target = parse_quality_target(cfg.train.quality_target, cfg.train.method)
    what = target.describe() if target else "no target (train.quality_target=none)"
    minute = _number(row.get(mn.QUALITY_MINUTE))
    if minute is None:
        return f"Time to quality ({what}): not met by this checkpoint."
    steps = _number(row.get(mn.QUALITY_ENV_STEPS))
    updates = _number(row.get(mn.QUALITY_UPDATES))
    counts = ""
    if steps is not None and updates is not None:
        counts = f", {steps:,.0f} env steps, {updates:,.0f} updates"
    return f"Time to quality ({what}): met at minute {minute:.1f}{counts}."


def _trained_on(cfg: Config) -> str:
    """What the episodes were drawn from: random grids, a map file or the weighted mix."""
    e = cfg.env
    if e.map_file:
        return f"map {Path(e.map_file.removeprefix('movingai:')).name}"
    if e.instances:
        parts = []
        for s in e.instances:
            if s.map_file:
                parts.append(f"{s.weight:g} x {Path(s.map_file.removeprefix('movingai:')).name}")
            else:
                assert s.size is not None
                lo, hi = s.density or (e.density, e.density)
                parts.append(
                    f"{s.weight:g} x random {s.size[0]}-{s.size[1]} sides, density {lo:g}-{hi:g}"
                )
        return f"a mix on a {e.height}x{e.width} canvas: {'; '.join(parts)}"
    return f"{e.height}x{e.width}, density {e.density:g}"


def _eval_line(cfg: Config, rows: Sequence[dict[str, Any]]) -> str | None:
    evaluated = [r for r in rows if _number(r.get(mn.EVAL_SOC)) is not None]
    if not evaluated:
        return None
    last = evaluated[-1]
    return (
        f"Last periodic evaluation ({cfg.train.eval_episodes} fixed-seed episodes of the "
        f"training {'sources' if cfg.env.map_file or cfg.env.instances else 'case'}, greedy; the metric row at {last[mn.ENV_STEPS]:,} env steps): SoC "
        f"{last[mn.EVAL_SOC]:.1f}, complete {last[mn.EVAL_COMPLETE_RATE]:.3f}, success "
        f"{last[mn.EVAL_SUCCESS_RATE]:.2f}{_throughput(cfg, last)}."
    )


def _throughput(cfg: Config, row: dict[str, Any]) -> str:
    """Lifelong tasks: the evaluation's throughput too (tasks completed per step)."""
    value = _number(row.get(mn.EVAL_THROUGHPUT))
    if cfg.env.tasks != LIFELONG or value is None:
        return ""
    return f", throughput {value:.3f} tasks per step (lifelong tasks)"


def checkpoint_readme(
    data: dict[str, Any],
    checkpoint: Path,
    command: str,
    files: Sequence[str],
    rows: Sequence[dict[str, Any]] | None,
) -> str:
    """The README of an exported checkpoint: `data` is the checkpoint (config, counters),
    `checkpoint` the exported file, `command` how it was written, `files` the run files
    copied beside it, `rows` the run's metric rows (None without metrics.parquet)."""
    cfg = config_from_dict(data["config"])
    counters = data["counters"]
    env_steps = int(counters["env_steps"])
    e, method = cfg.env, cfg.train.descriptor
    size = checkpoint.stat().st_size / 1e6
    title = (
        f"# {method.paper_label} checkpoint `{cfg.name}` ({_trained_on(cfg)}, "
        f"{e.num_agents} agents, conflicts `{e.conflict_mode}`"
        + (f", heuristic `{cfg.model.heuristic}`)" if cfg.model.heuristic != "manhattan" else ")")
    )
    intro = (
        f"Written by `{command}` from the run's counters and metrics (export again rather "
        "than edit it)."
    )
    items = [
        f"`{checkpoint.name}` ({size:.1f} MB): the online networks, the resolved config and "
        "the counters; no target net, optimiser or replay, so it evaluates (`poaql eval "
        "--checkpoint DIR`) and renders (`poaql render --checkpoint DIR`) but does not "
        "`--resume`.",
        f"Method `{method.name}` ({method.paper_label}): {_settings(cfg)}.",
    ]
    training = (
        f"Training: {env_steps:,} env steps, {int(counters['updates']):,} updates, "
        f"{int(counters['episodes']):,} episodes"
    )
    row = row_of_checkpoint(rows or [], env_steps)
    if row is None:
        items.append(training + " (no metrics.parquet came with the run).")
    else:
        upto = [r for r in rows or [] if r.get(mn.ENV_STEPS, math.inf) <= env_steps]
        wall = _number(row.get(mn.WALL_S))
        if row[mn.ENV_STEPS] != env_steps:  # a run that did not log its last partial window
            training += (
                f"; the last metric row before the checkpoint is at {row[mn.ENV_STEPS]:,} env "
                f"steps and {row.get(mn.UPDATES) or 0:,} updates"
            )
            if wall is not None:
                training += f", after {wall / 60:.1f} minutes of training wall time"
        elif wall is not None:
            training += f" in {wall / 60:.1f} minutes of training wall time"
        rates = [
            f"{v:,.1f} {what}"
            for key, what in ((mn.ENV_STEPS_PER_S, "env steps/s"), (mn.UPDATES_PER_S, "updates/s"))
            if (v := _median(upto, key)) is not None
        ]
        if rates:
            training += f"; median {' and '.join(rates)} over {len(upto)} metric rows"
        ratio = _number(row.get(mn.REPLAY_RATIO))
        if ratio is not None:
            training += f"; replay ratio {ratio:.2f}"
        items.append(training + ".")
        items += [
            line for line in (_quality_line(cfg, rows or [], row), _eval_line(cfg, upto)) if line
        ]
    described = {
        "config.yaml": "the run's config",
        "metrics.parquet": f"the metric rows, one per {cfg.train.log_every:,} env steps",
        CURVES: "the learning curves of these metrics",
    }
    listed = [f"`{name}` ({described.get(name, 'from the run')})" for name in files]
    if CURVES not in files:
        listed.append(f"no `{CURVES}` (the run had none; `poaql plot DIR` draws it)")
    items.append(f"Files: {', '.join(listed)}.")
    return "\n".join([title, "", _fill(intro, bullet=False), "", *map(_fill, items), ""])
