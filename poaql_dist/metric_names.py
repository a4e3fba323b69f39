"""The columns of a run's `metrics.parquet`, named once: every metric the training driver
writes (runtime/driver.py), with what it means and its unit.

The driver writes one row per `train.log_every` env steps (and one at the end): the run's
progress, the losses, the last periodic evaluation, what the run's parts add (the serial
parts' timings, or the Ray parts' lag, restarts and rejections) and the time to quality. The
status page, the learning curves, the export README, TensorBoard (one tag per column) and the
experiment's report read the columns by these names. The order of each group below is the
column order of metrics.parquet (`columns`); a column whose value is not known yet (an
evaluation before the first one, the time to quality before it is met) is null.
"""

from __future__ import annotations

from typing import NamedTuple


class Metric(NamedTuple):
    """One column of metrics.parquet."""

    name: str
    """The column (and TensorBoard tag)."""
    meaning: str
    """What it measures, in one line."""
    unit: str
    """Its unit (the status page's y axis)."""


# Progress: every row, both modes.
ENV_STEPS = "env_steps"
UPDATES = "updates"
EPISODES = "episodes"
WALL_S = "wall_s"
ENV_STEPS_PER_S = "env_steps_per_s"
AGENT_STEPS_PER_S = "agent_steps_per_s"
UPDATES_PER_S = "updates_per_s"
EPSILON = "epsilon"
REPLAY_EGO = "replay_ego"
REPLAY_ALT = "replay_alt"
REPLAY_RATIO = "replay_ratio"
# The losses: means over the window's updates.
LOSS = "loss"
LOSS_EGO = "loss_ego"
LOSS_ALT = "loss_alt"
# The last periodic greedy evaluation (train.eval_every).
EVAL_SOC = "eval_soc"
EVAL_COMPLETE_RATE = "eval_complete_rate"
EVAL_SUCCESS_RATE = "eval_success_rate"
EVAL_THROUGHPUT = "eval_throughput"
# What the serial parts add (runtime/driver.py `SerialParts.extra_metrics`).
ACT_S = "act_s"
LEARN_S = "learn_s"
SKIPPED_UPDATES = "skipped_updates"
# What the Ray parts add (runtime/distributed.py `RayParts.extra_metrics`), and skipped_updates.
POLICY_LAG = "policy_lag"
LEARNER_IDLE = "learner_idle"
WORKER_RESTARTS = "worker_restarts"
LEARNER_RESTARTS = "learner_restarts"
REJECTED_CHUNKS = "rejected_chunks"
REJECTION_RESTARTS = "rejection_restarts"
REJECTED_PREFIX = "rejected_"
"""`rejected_<reason>`: one column per rejection reason a run has seen (chunks/wire.py
`WireError.reason`), sorted, after rejection_restarts; a reason first seen in a later row
adds its column at the end of the file's columns."""
# Time to quality (train.quality_target): null until the first evaluation that meets it.
QUALITY_MINUTE = "quality_minute"
QUALITY_ENV_STEPS = "quality_env_steps"
QUALITY_UPDATES = "quality_updates"

PROGRESS: tuple[Metric, ...] = (
    Metric(ENV_STEPS, "env steps taken, summed over every env of every worker", "env steps"),
    Metric(UPDATES, "learner updates (a learner group's steps together: rank 0's)", "updates"),
    Metric(EPISODES, "episodes ended (done or truncated) in training", "episodes"),
    Metric(WALL_S, "wall-clock time of the run, earlier pieces of a resumed run included", "s"),
    Metric(ENV_STEPS_PER_S, "env steps per second over the log window", "env steps / s"),
    Metric(AGENT_STEPS_PER_S, "env steps per second times env.num_agents", "agent steps / s"),
    Metric(UPDATES_PER_S, "learner updates per second over the log window", "updates / s"),
    Metric(EPSILON, "the exploration epsilon at env_steps", "probability"),
    Metric(REPLAY_EGO, "samples held by the egoistic replay buffer", "samples"),
    Metric(REPLAY_ALT, "samples held by the altruistic replay buffer", "samples"),
    Metric(REPLAY_RATIO, "samples drawn over samples inserted, since the start", "ratio"),
)
LOSSES: tuple[Metric, ...] = (
    Metric(LOSS, "the method's loss, the mean over the window's updates", "MSE"),
    Metric(LOSS_EGO, "its egoistic part (the whole loss of IQL and VDN)", "MSE"),
    Metric(LOSS_ALT, "its altruistic part (Q_a against eq. 4 / eq. 5; POAQL's)", "MSE"),
)
EVALUATION: tuple[Metric, ...] = (
    Metric(EVAL_SOC, "sum of costs, the mean over the evaluation's episodes", "steps"),
    Metric(EVAL_COMPLETE_RATE, "tasks completed, the mean over its episodes", "share of tasks"),
    Metric(EVAL_SUCCESS_RATE, "episodes that succeeded (every task done)", "share of episodes"),
    Metric(EVAL_THROUGHPUT, "tasks completed per step, the mean over episodes", "tasks / step"),
)
# Both modes write it, in their own place among their extras.
_SKIPPED = Metric(SKIPPED_UPDATES, "updates skipped for a non-finite loss or gradient", "updates")
SERIAL: tuple[Metric, ...] = (
    Metric(ACT_S, "seconds spent collecting chunks (the rollout), since the start", "s"),
    Metric(LEARN_S, "seconds spent sampling and updating, since the start", "s"),
    _SKIPPED,
)
DISTRIBUTED: tuple[Metric, ...] = (
    Metric(POLICY_LAG, "published policy version minus the workers', their mean", "versions"),
    Metric(LEARNER_IDLE, "share of its time learner rank 0 waited for a batch", "share"),
    Metric(WORKER_RESTARTS, "rollout workers restarted after they died", "restarts"),
    Metric(LEARNER_RESTARTS, "learner groups rebuilt after a rank died", "restarts"),
    Metric(REJECTED_CHUNKS, "chunks the replay shards rejected (chunks/validation.py)", "chunks"),
    Metric(REJECTION_RESTARTS, "workers restarted for rejected chunks in a row", "restarts"),
    _SKIPPED,
)
QUALITY: tuple[Metric, ...] = (
    Metric(QUALITY_MINUTE, "wall-clock minute the quality target was first met", "min"),
    Metric(QUALITY_ENV_STEPS, "env steps at which it was first met", "env steps"),
    Metric(QUALITY_UPDATES, "learner updates at which it was first met", "updates"),
)

METRICS: dict[str, Metric] = {
    m.name: m for m in (*PROGRESS, *LOSSES, *EVALUATION, *SERIAL, *DISTRIBUTED, *QUALITY)
}
"""Every metric by name (`rejected_<reason>` columns: `metric`)."""

LOSS_KEYS: tuple[str, ...] = tuple(m.name for m in LOSSES)
EVAL_KEYS: tuple[str, ...] = tuple(m.name for m in EVALUATION)
QUALITY_KEYS: tuple[str, ...] = tuple(m.name for m in QUALITY)


def metric(name: str) -> Metric:
    """The metric of a metrics.parquet column, a `rejected_<reason>` one included; KeyError
    for a name the driver never writes."""
    if name in METRICS:
        return METRICS[name]
    if name.startswith(REJECTED_PREFIX) and len(name) > len(REJECTED_PREFIX):
        reason = name[len(REJECTED_PREFIX) :]
        return Metric(name, f"chunks the replay shards rejected for `{reason}`", "chunks")
    raise KeyError(name)


def columns(serial: bool, rejected: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The columns of metrics.parquet, in order, for a serial run or a Ray one that has seen
    the rejection reasons `rejected` (from its first row on)."""
    if serial:
        extra = tuple(m.name for m in SERIAL)
    else:
        parts = [m.name for m in DISTRIBUTED]
        at = parts.index(REJECTION_RESTARTS) + 1
        extra = (*parts[:at], *(REJECTED_PREFIX + r for r in sorted(rejected)), *parts[at:])
    head = tuple(m.name for m in (*PROGRESS, *LOSSES, *EVALUATION))
    return (*head, *extra, *QUALITY_KEYS)
