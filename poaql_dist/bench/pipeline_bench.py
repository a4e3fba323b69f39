"""`poaql bench pipeline`: end-to-end training throughput, serial vs Ray rollout workers and
learner ranks.

Each setting trains the local config (POAQL, 10x10, 10 agents) for a fixed wall time at the
same replay ratio, evaluation off, in a throw-away run directory. Throughput is measured from
the metric rows after a warm-up (the first quarter of the time: Ray start, compilation,
learning_starts), so start-up costs do not count.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq

from poaql_dist.config import load_config
from poaql_dist.runtime.driver import Trainer

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "local.yaml"


@dataclass(frozen=True)
class PipelineResult:
    workers: int
    learners: int
    env_steps_per_s: float
    updates_per_s: float
    replay_ratio: float
    learner_idle: float
    policy_lag: float
    act_s_per_step: float
    learn_s_per_step: float
    seconds: float


def _rate(rows: list[dict], key: str, warmup_s: float) -> float:
    rows = [r for r in rows if r["wall_s"] is not None]
    late = [r for r in rows if r["wall_s"] >= warmup_s]
    if len(late) < 2:
        late = rows[-2:]
    if len(late) < 2:
        return float("nan")
    dt = late[-1]["wall_s"] - late[0]["wall_s"]
    return (late[-1][key] - late[0][key]) / dt if dt > 0 else float("nan")


def run_one(
    workers: int,
    seconds: float,
    replay_ratio: float,
    config: Path = CONFIG,
    learners: int = 1,
    extra: tuple[str, ...] = (),
) -> PipelineResult:
    overrides = [
        f"runtime.workers={workers}",
        f"runtime.learners={learners}",
        f"train.max_minutes={seconds / 60}",
        f"train.replay_ratio={replay_ratio}",
        "train.eval_every=0",
        "train.checkpoint_every=100000000",
        "train.log_every=1000",
        "train.total_env_steps=100000000",
        "runtime.dashboard_port=0",
        f"name=bench-w{workers}-l{learners}",
        *extra,
    ]
    cfg = load_config(config, overrides)
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / cfg.name
        if workers:
            from poaql_dist.runtime.distributed import RayParts

            trainer = Trainer(cfg, run_dir, parts_factory=RayParts)
        else:
            trainer = Trainer(cfg, run_dir)
        trainer.run()
        rows = pq.read_table(run_dir / "metrics.parquet").to_pylist()
    warmup = seconds / 4
    c = trainer.counters
    last = rows[-1] if rows else {}
    act = last.get("act_s") or float("nan")
    learn = last.get("learn_s") or float("nan")
    return PipelineResult(
        workers=workers,
        learners=learners,
        env_steps_per_s=_rate(rows, "env_steps", warmup),
        updates_per_s=_rate(rows, "updates", warmup),
        replay_ratio=c.samples_drawn / max(c.samples_inserted, 1),
        learner_idle=float(last.get("learner_idle") or float("nan")),
        policy_lag=float(last.get("policy_lag") or 0.0) if workers else 0.0,
        act_s_per_step=act / c.env_steps if workers == 0 and c.env_steps else float("nan"),
        learn_s_per_step=learn / c.env_steps if workers == 0 and c.env_steps else float("nan"),
        seconds=seconds,
    )


def overlap_limit(serial: PipelineResult) -> float:
    """L = (act + learn) / max(act, learn): the speed-up perfect overlap of acting and
    learning on two cores would give."""
    a, b = serial.act_s_per_step, serial.learn_s_per_step
    if math.isnan(a) or math.isnan(b) or max(a, b) == 0:
        return float("nan")
    return (a + b) / max(a, b)
