"""The training driver loop, shared by the serial and the distributed modes.

collect -> add to replay -> update (holding the replay ratio) -> publish weights -> log, evaluate,
checkpoint. The loop talks to its parts through `Parts` (runtime/parts.py); the serial mode
builds them in this process (`SerialParts`), the Ray mode runs them as actors and polls them
(`distributed.RayParts`).
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from poaql_dist import metric_names as mn
from poaql_dist.config import (
    Config,
    ConfigError,
    config_from_dict,
    parse_quality_target,
    save_config,
)
from poaql_dist.env.config import LIFELONG
from poaql_dist.errors import UserError
from poaql_dist.learning.learner import Learner, learner_precision
from poaql_dist.learning.rollout import Rollout, epsilon_at
from poaql_dist.policies.qmodel import QModel
from poaql_dist.runtime.metrics import MetricsWriter
from poaql_dist.runtime.parts import Parts, Progress
from poaql_dist.storage import load_checkpoint, load_latest, save_checkpoint


@dataclass
class Counters:
    env_steps: int = 0
    updates: int = 0
    episodes: int = 0
    samples_inserted: int = 0
    samples_drawn: float = 0  # a float on Ray, as `Progress.samples_drawn`


PartsFactory = Callable[[Config, Counters, Path], Parts]
"""Builds a run's parts from its config, counters (non-zero on a resumed run) and run folder:
`SerialParts`, or `distributed.RayParts`."""


class SerialParts:
    """One rollout, one replay server, one learner, all in this process, driven by the same
    loops as the Ray mode's actors (`runtime/loops.py`) over in-process ports: `step` runs
    `RolloutLoop.step` (adopt the latest published weights, collect one chunk, push it), then
    `LearnerLoop.learn` while the replay server's ratio gate admits a batch (the gate the Ray
    mode's shards apply: samples drawn <= replay_ratio x egoistic samples inserted). What the
    serial mode has no use for stays out: no backpressure (the learner runs right after the
    push), no prefetch, no stop flag (the driver stops)."""

    def __init__(self, cfg: Config, counters: Counters, run_dir: Path | None = None) -> None:
        from poaql_dist.runtime.loops import LearnerLoop, LocalControl, LocalReplayPort, RolloutLoop
        from poaql_dist.runtime.services import Coordinator, ReplayServer

        self.cfg = cfg
        self.counters = counters
        self.rollout = Rollout(cfg)
        self.server = ReplayServer(cfg)
        self.replay = self.server.replay
        self.learner = Learner(cfg)
        self.coordinator = Coordinator(cfg)
        control = LocalControl(self.coordinator)
        port = LocalReplayPort(self.server)
        t = cfg.train
        self.rollout_loop = RolloutLoop(
            self.rollout, control, [port], worker=0, chunk_steps=t.chunk_steps,
            max_lag=float("inf"), max_inflight=1,
        )  # fmt: skip
        self.learner_loop = LearnerLoop(
            self.learner, control, [port], t.batch_size, cfg.runtime.sync_every
        )
        self._sync_weights()
        self.act_s = 0.0  # seconds spent acting (rollout) and learning (sample + update)
        self.learn_s = 0.0

    def restore(self, learner_state: dict[str, Any], replay_dir: Path) -> None:
        self.learner.load_state_dict(learner_state)
        if replay_dir.is_dir():
            self.server.restore(replay_dir)
        self._sync_weights()  # the rollout acts with the restored weights from the first step

    def rng_state(self) -> dict[str, Any]:
        """The random streams of this process, for a checkpoint: exploration, the expert
        planner, each env's instance stream, replay sampling and torch's generator."""
        r = self.rollout
        return {
            "policy": r.policy.rng.bit_generator.state,
            "expert": r.expert.rng.bit_generator.state if r.expert is not None else None,
            "envs": [g.bit_generator.state for g in r.env.generators],
            "replay": self.replay.rng.bit_generator.state,
            "torch": torch.get_rng_state(),
        }

    def restore_rng(self, state: dict[str, Any]) -> None:
        """Continue the streams of `rng_state`. The episodes that were running at the
        checkpoint are lost with the process: every env starts a new one, seeded from its
        saved stream, so a resumed run never replays the instances its start drew."""
        from poaql_dist.learning.emitter import SampleEmitter
        from poaql_dist.learning.methods import emitter_spec

        r = self.rollout
        r.policy.rng.bit_generator.state = state["policy"]
        if r.expert is not None and state.get("expert") is not None:
            r.expert.rng.bit_generator.state = state["expert"]
        self.replay.rng.bit_generator.state = state["replay"]
        torch.set_rng_state(state["torch"])
        envs = state["envs"]
        if len(envs) == r.env.batch:  # else train.num_envs changed: the fresh seeds stand
            streams = [np.random.default_rng() for _ in envs]
            for g, saved in zip(streams, envs, strict=True):
                g.bit_generator.state = saved
            r.obs = r.env.reset(seed=[int(g.integers(0, 2**63)) for g in streams])
            r.emitter = SampleEmitter(emitter_spec(self.cfg), r.obs)

    def _sync_weights(self) -> None:
        """Publish the learner's weights and have the rollout adopt them now."""
        self.learner_loop.publish()
        self.rollout_loop.adopt()

    def step(self, epsilon: float) -> Progress:
        t = self.cfg.train
        self.coordinator.set_epsilon(epsilon)
        chunk = self.rollout_loop.step()
        assert chunk is not None  # nobody stops the in-process coordinator
        self.server.drain()  # the driver counts this chunk from `Progress`
        inserted = int(chunk.ego.ret.shape[0]) if chunk.ego is not None else 0
        prog = Progress(chunk.env_steps, chunk.episodes, samples_inserted=inserted)
        self.act_s += chunk.act_seconds
        learn_start = time.perf_counter()
        while (batch := self.server.sample(t.batch_size)) is not None:
            result = self.learner_loop.learn(batch)
            prog.samples_drawn += t.batch_size
            if result.stepped:  # else skipped: a single learner is never stopped by a peer
                prog.metrics.append(result.metrics)
                prog.updates += 1
        self.learn_s += time.perf_counter() - learn_start
        return prog

    def weights(self) -> tuple[int, dict[str, np.ndarray]]:
        return self.learner.weights()

    def learner_state(self) -> dict[str, Any]:
        return self.learner.state_dict()

    def save_replay(self, directory: Path) -> None:
        self.replay.save(directory)

    def memory_estimate(self) -> str | None:
        return self.replay.memory_estimate() if self.replay.ego.storage else None

    def replay_sizes(self) -> tuple[int, int]:
        return self.replay.ego.size, self.replay.alt.size

    def extra_metrics(self) -> dict[str, float]:
        return {
            mn.ACT_S: self.act_s,
            mn.LEARN_S: self.learn_s,
            mn.SKIPPED_UPDATES: float(self.learner.skipped),
        }

    def publish_row(self, row: dict[str, Any]) -> None:
        """Serial mode has no status page."""

    def publish_evaluation(self, table: list[dict[str, Any]]) -> None:
        """Serial mode has no status page."""

    def publish_quality(self, quality: dict[str, Any]) -> None:
        """Serial mode has no status page."""

    def close(self) -> None:
        pass


def _eval_instances(cfg: Config):
    """The fixed instances of the periodic evaluation: the training case's random grids, or,
    for a run on map files or a mix (env.map_file / env.instances), draws of its own sources
    (so a mixed run is judged on the mix it trains on)."""
    from poaql_dist.evaluation.cases import EvalCase, case_instances

    if cfg.env.map_file or cfg.env.instances:
        from poaql_dist.env.sources import source_for

        draw = source_for(cfg.env)
        n = cfg.train.eval_episodes
        return [draw(i, np.random.default_rng(10_000 + i)) for i in range(n)]
    case = EvalCase(
        name="train",
        height=cfg.env.height,
        width=cfg.env.width,
        density=cfg.env.density,
        agents=cfg.env.num_agents,
    )
    return case_instances(case, cfg.train.eval_episodes, base_seed=10_000)


def greedy_evaluation(cfg: Config, weights: dict[str, np.ndarray], instances) -> dict[str, float]:
    """Greedy episodes of the given weights on fixed instances of the training case."""
    from poaql_dist.env.batched import WarehouseEnv, fixed_source
    from poaql_dist.evaluation.play import play
    from poaql_dist.learning.learner import load_weights
    from poaql_dist.policies.qmodel import LearnedPolicy, QModel

    model = QModel(cfg)
    load_weights(model, weights)
    model.requires_grad_(False)
    env = WarehouseEnv(
        cfg.env, batch=len(instances), source=fixed_source(instances), autoreset=False
    )
    episodes = play(env, LearnedPolicy(model, epsilon=0.0), seed=0).episodes
    soc = float(np.mean([e.soc for e in episodes]))
    return {
        mn.EVAL_SOC: soc,
        mn.EVAL_COMPLETE_RATE: float(np.mean([e.complete_rate for e in episodes])),
        mn.EVAL_SUCCESS_RATE: float(np.mean([e.success for e in episodes])),
        # Tasks completed per step (the lifelong figure; one-shot: tasks over episode steps).
        mn.EVAL_THROUGHPUT: float(np.mean([e.throughput for e in episodes])),
    }


def initial_weights(cfg: Config, source: str | Path) -> dict[str, Any]:
    """The learner state that `poaql train --init` starts from: a checkpoint's (file, folder,
    run or export) online net, and its target net where it has one (an export has not: the
    online net is copied), with update 0 and no optimiser state, so Adam, epsilon, counters and
    replay start afresh under `cfg`. The method, the networks and the heuristic must be the
    checkpoint's (the weights mean nothing under others): ConfigError otherwise."""
    data = load_checkpoint(source)
    saved = config_from_dict(data["config"])
    for what, mine, theirs in (
        ("train.method", cfg.train.method, saved.train.method),
        ("model", cfg.model, saved.model),
        ("env.fov", cfg.env.fov, saved.env.fov),
        ("env.history", cfg.env.history, saved.env.history),
    ):
        if mine != theirs:
            raise ConfigError(
                f"--init {source}: {what} is {theirs!r} in the checkpoint but {mine!r} here; "
                "a checkpoint's weights only start a run of the same method, networks and "
                "heuristic"
            )
    online = data["learner"]["online"]
    target = data["learner"].get("target", online)
    print(f"initialising from {source} ({saved.train.method})", file=sys.stderr)
    return {"online": online, "target": target, "updates": 0}


class Trainer:
    """The driver loop. `parts` decides where rollout, replay and learner run."""

    def __init__(
        self,
        cfg: Config,
        run_dir: str | Path,
        resume: bool = False,
        parts_factory: PartsFactory | None = None,
        init: str | Path | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.counters = Counters()
        state = None
        if resume:
            state = load_latest(self.ckpt_dir)
            # The caller's config (RUN_DIR/config.yaml plus --set) governs the rest of the run,
            # e.g. a raised train.total_env_steps; the networks must stay those of the checkpoint.
            saved = config_from_dict(state["config"])
            if (cfg.train.method, cfg.model, cfg.env.fov) != (
                saved.train.method,
                saved.model,
                saved.env.fov,
            ):
                raise ConfigError(
                    f"cannot resume {state['path']}: train.method, model.* and env.fov must "
                    "match the checkpoint's"
                )
            # Values learned under one conflict resolution are wrong under another.
            rules = ("conflict_mode", "penalty_rule")
            if any(getattr(cfg.env, k) != getattr(saved.env, k) for k in rules):
                raise ConfigError(
                    f"cannot resume {state['path']}: env.conflict_mode and env.penalty_rule "
                    f"must match the checkpoint's ({saved.env.conflict_mode}, "
                    f"{saved.env.penalty_rule})"
                )
            # The same map names with other contents would resume on other maps unnoticed.
            from poaql_dist.env.sources import map_digests

            for name, digest in state.get("maps", {}).items():
                now = map_digests(cfg.env).get(name)
                if now is not None and now != digest:
                    raise ConfigError(
                        f"cannot resume {state['path']}: the map {name} changed since the "
                        f"checkpoint (sha256 {digest[:12]} then, {now[:12] or 'missing'} now)"
                    )
            print(f"resuming from {state['path']}", file=sys.stderr)
        elif any(self.ckpt_dir.glob("ckpt-*.pt")):
            raise FileExistsError(
                f"{self.run_dir} already holds a run: continue it with --resume {self.run_dir} "
                "or choose another name with --set name=..."
            )
        if init is not None and resume:
            raise ConfigError("give --init CHECKPOINT or --resume RUN_DIR, not both")
        init_state = initial_weights(cfg, init) if init is not None else None
        self.cfg = cfg
        from poaql_dist.env.sources import map_digests

        self._maps = map_digests(cfg.env)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, self.run_dir / "config.yaml")
        if state is not None:
            self.counters = Counters(**state["counters"])
        factory: PartsFactory = parts_factory or SerialParts
        self.parts: Parts = factory(cfg, self.counters, self.run_dir)
        if state is not None:
            self.parts.restore(state["learner"], self.run_dir / "replay")
            if isinstance(self.parts, SerialParts) and state.get("rng") is not None:
                self.parts.restore_rng(state["rng"])
        elif init_state is not None:
            # Weights only: no replay (the folder does not exist yet), fresh counters.
            self.parts.restore(init_state, self.run_dir / "replay")
        self.metrics = MetricsWriter(
            self.run_dir / "metrics.parquet",
            resume=resume,
            tensorboard_dir=self.run_dir / "tensorboard",
        )
        self.eval_instances = _eval_instances(cfg) if cfg.train.eval_every else []
        self.last_eval: dict[str, float] = {}
        self.quality_target = parse_quality_target(cfg.train.quality_target, cfg.train.method)
        self.quality = self._resumed_quality()
        self._wall0 = time.perf_counter() - self._resumed_wall()
        self._stop = False
        # Writes that failed (a full disk): docs/distributed.md, "What each fault costs".
        self.failed_checkpoints = 0  # in a row; MAX_FAILED_CHECKPOINTS stop the run
        self.last_checkpoint_error: str | None = None
        self.last_checkpoint: int | None = state["counters"]["env_steps"] if state else None
        self.metrics_error: str | None = None

    # ----------------------------------------------------------------------------------------
    def _absorb(self, prog: Progress) -> None:
        c = self.counters
        c.env_steps += prog.env_steps
        c.episodes += len(prog.episodes)
        c.samples_inserted += prog.samples_inserted
        c.samples_drawn += prog.samples_drawn
        c.updates += prog.updates

    def checkpoint(self) -> Path | None:
        """Write a checkpoint and the replay snapshot beside it. A write that fails (a full
        disk: ENOSPC, any OSError) costs this checkpoint only: one line on stderr, the
        temporary files removed, the previous checkpoint as it was, the error on the status
        page; None is returned. `MAX_FAILED_CHECKPOINTS` in a row stop the run (`run`)."""
        payload: dict[str, Any] = {
            "config": self.cfg.to_dict(),
            "learner": self.parts.learner_state(),
            "counters": vars(self.counters).copy(),
            "maps": self._maps,
        }
        if isinstance(self.parts, SerialParts):
            payload["rng"] = self.parts.rng_state()
        steps = self.counters.env_steps
        try:
            path = save_checkpoint(self.ckpt_dir, steps, payload)
        except OSError as exc:
            self._write_failed("checkpoint", exc)
            return None
        self.last_checkpoint = steps
        try:
            self.parts.save_replay(self.run_dir / "replay")
        except OSError as exc:  # on Ray, a shard's OSError arrives as a subclass of it
            _remove_temporary_files(self.run_dir / "replay")
            self._write_failed("replay snapshot", exc)  # the replay keeps its older snapshot
        else:
            self.failed_checkpoints, self.last_checkpoint_error = 0, None
        self._flush_metrics()
        return path

    def _write_failed(self, what: str, exc: OSError) -> None:
        cause = getattr(exc, "cause", None)  # a shard's error on Ray: the OSError it raised,
        if isinstance(cause, OSError):  # not the remote traceback that Ray's wrapper prints
            exc = cause
        self.failed_checkpoints += 1
        reason = " ".join(str(exc).split())[:160] or type(exc).__name__
        steps = self.counters.env_steps
        self.last_checkpoint_error = f"{what} at {steps:,} env steps not written: {reason}"
        last = self.last_checkpoint
        print(
            f"warning: {self.last_checkpoint_error}; the run goes on (last checkpoint at "
            f"{'-' if last is None else f'{last:,}'} env steps; {self.failed_checkpoints} of "
            f"{MAX_FAILED_CHECKPOINTS} failed writes in a row stop it)",
            file=sys.stderr,
            flush=True,
        )

    def _flush_metrics(self) -> None:
        """Rewrite metrics.parquet; a failed write keeps the rows in memory for the next flush
        and prints one line per run of failures, never stopping the run."""
        try:
            self.metrics.flush()
        except OSError as exc:
            if self.metrics_error is None:
                reason = " ".join(str(exc).split())[:160] or type(exc).__name__
                print(f"warning: metrics.parquet not written ({reason}); its rows are kept "
                      "for the next write", file=sys.stderr, flush=True)  # fmt: skip
            self.metrics_error = str(exc)
        else:
            self.metrics_error = None

    def evaluate(self) -> None:
        _, weights = self.parts.weights()
        self.last_eval = greedy_evaluation(self.cfg, weights, self.eval_instances)
        ev, target = self.last_eval, self.quality_target
        if (
            not self.quality
            and target is not None
            and target.met(ev[mn.EVAL_SOC], ev[mn.EVAL_COMPLETE_RATE], ev[mn.EVAL_SUCCESS_RATE])
        ):
            # Time to quality: the first periodic evaluation that meets the target.
            wall = time.perf_counter() - self._wall0
            self.quality = {
                mn.QUALITY_MINUTE: wall / 60,
                mn.QUALITY_ENV_STEPS: float(self.counters.env_steps),
                mn.QUALITY_UPDATES: float(self.counters.updates),
            }
            print(
                f"time to quality: {target.describe()} met at {wall / 60:.1f} min, "
                f"{self.counters.env_steps:,} env steps",
                file=sys.stderr,
            )
            self.parts.publish_quality({**self.quality, "target": target.describe()})
        e = self.cfg.env
        self.parts.publish_evaluation(
            [
                {
                    "case": f"{e.height}x{e.width} d{e.density} n{e.num_agents}",
                    "episodes": len(self.eval_instances),
                    "env_steps": self.counters.env_steps,
                    "soc": self.last_eval[mn.EVAL_SOC],
                    "complete_rate": self.last_eval[mn.EVAL_COMPLETE_RATE],
                    "success_rate": self.last_eval[mn.EVAL_SUCCESS_RATE],
                }
            ]
        )

    def run(self) -> Path:
        cfg, t, c = self.cfg, self.cfg.train, self.counters
        print(f"replay: capacity {t.replay_capacity:,} samples per buffer", file=sys.stderr)
        counts = QModel(cfg).parameter_counts()
        print(f"method {t.method}: parameters {counts}", file=sys.stderr)
        print(f"learner: {learner_precision(cfg)}", file=sys.stderr)
        # Ctrl-C stops cleanly with a final checkpoint; signals only reach the main thread.
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, self._on_sigint) if main else None
        self._wall0 = wall0 = time.perf_counter() - self._resumed_wall()
        next_log = c.env_steps + t.log_every
        next_eval = c.env_steps + t.eval_every if t.eval_every else None
        next_ckpt = c.env_steps + t.checkpoint_every
        failed: str | None = None  # set when too many checkpoint writes failed in a row
        window = Progress()
        window_t = time.perf_counter()
        printed_memory = False
        try:
            while c.env_steps < t.total_env_steps and not self._stop:
                # wall0 counts the wall time of earlier pieces: the budget is the run's.
                if t.max_minutes and time.perf_counter() - wall0 > 60 * t.max_minutes:
                    break
                prog = self.parts.step(epsilon_at(cfg.train, c.env_steps))
                self._absorb(prog)
                window.env_steps += prog.env_steps
                window.updates += prog.updates
                window.metrics.extend(prog.metrics)
                if not printed_memory and (memory := self.parts.memory_estimate()):
                    print(memory, file=sys.stderr)
                    printed_memory = True
                if next_eval is not None and c.env_steps >= next_eval:
                    self.evaluate()
                    next_eval = c.env_steps + t.eval_every
                if c.env_steps >= next_log:
                    self._log(window, time.perf_counter() - window_t, time.perf_counter() - wall0)
                    window, window_t = Progress(), time.perf_counter()
                    next_log = c.env_steps + t.log_every
                if c.env_steps >= next_ckpt:
                    self.checkpoint()
                    next_ckpt = c.env_steps + t.checkpoint_every
                    if self.failed_checkpoints >= MAX_FAILED_CHECKPOINTS:
                        failed = self.last_checkpoint_error
                        break
        finally:
            if main:
                signal.signal(signal.SIGINT, previous)
            if window.env_steps:  # the last partial window still gets its metric row
                self._log(window, time.perf_counter() - window_t, time.perf_counter() - wall0)
            try:
                # Stopped for failed writes: no fourth try; the newest written one stands.
                path = self.checkpoint() if failed is None else None
                if path is not None:
                    print(f"final checkpoint {path}", file=sys.stderr)
                try:
                    self._write_summary(time.perf_counter() - wall0)
                except OSError as exc:
                    print(f"warning: summary.json not written ({exc})", file=sys.stderr)
            finally:
                try:
                    self.metrics.close()
                except OSError:
                    pass  # _flush_metrics already said so; the rows are lost with the process
                self.parts.close()
        newest = (
            None
            if self.last_checkpoint is None
            else self.ckpt_dir / f"ckpt-{self.last_checkpoint:012d}.pt"
        )
        if failed is not None:
            raise CheckpointWriteError(
                f"stopped at {c.env_steps:,} env steps: {MAX_FAILED_CHECKPOINTS} checkpoint "
                f"writes in a row failed (the last: {failed}); "
                + (
                    f"--resume {self.run_dir} continues from {newest.name}"
                    if newest
                    else "no checkpoint was written"
                )
            )
        if path is None:
            if newest is None:
                raise CheckpointWriteError(f"no checkpoint written: {self.last_checkpoint_error}")
            path = newest  # the final write failed: the newest one that was written
        return path

    def _write_summary(self, wall_s: float) -> None:
        """run_dir/summary.json: the counters, wall time, last evaluation and time to quality
        (null when the target was never met)."""
        import json

        target = self.quality_target
        summary = {
            "name": self.cfg.name,
            "method": self.cfg.train.method,
            "workers": self.cfg.runtime.workers,
            "learners": self.cfg.runtime.learners,
            "wall_minutes": wall_s / 60,
            **vars(self.counters),
            "last_eval": self.last_eval or None,
            "quality_target": target.describe() if target else None,
            "time_to_quality": self.quality or None,
        }
        tmp = self.run_dir / ".summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=1))
        tmp.replace(self.run_dir / "summary.json")

    def _resumed_wall(self) -> float:
        rows = self.metrics.rows
        return float(rows[-1].get(mn.WALL_S) or 0.0) if rows else 0.0

    def _resumed_quality(self) -> dict[str, float]:
        rows = self.metrics.rows
        last = rows[-1] if rows else {}
        if last.get(mn.QUALITY_MINUTE) is None:
            return {}
        return {k: float(last[k]) for k in mn.QUALITY_KEYS if last.get(k) is not None}

    def _on_sigint(self, signum, frame) -> None:
        if self._stop:  # a second Ctrl-C stops at once
            raise KeyboardInterrupt
        print("\nstopping: writing a final checkpoint (Ctrl-C again to abort)", file=sys.stderr)
        self._stop = True

    def _log(self, window: Progress, dt: float, wall: float) -> None:
        c = self.counters
        dt = max(dt, 1e-9)
        losses = window.metrics
        mean = {
            k: float(np.mean([m[k] for m in losses if k in m]))
            for k in mn.LOSS_KEYS
            if any(k in m for m in losses)
        }
        ego_size, alt_size = self.parts.replay_sizes()
        row = {
            mn.ENV_STEPS: c.env_steps,
            mn.UPDATES: c.updates,
            mn.EPISODES: c.episodes,
            mn.WALL_S: wall,
            mn.ENV_STEPS_PER_S: window.env_steps / dt,
            mn.AGENT_STEPS_PER_S: window.env_steps * self.cfg.env.num_agents / dt,
            mn.UPDATES_PER_S: window.updates / dt,
            mn.EPSILON: epsilon_at(self.cfg.train, c.env_steps),
            mn.REPLAY_EGO: ego_size,
            mn.REPLAY_ALT: alt_size,
            mn.REPLAY_RATIO: c.samples_drawn / max(c.samples_inserted, 1),
            **{k: mean.get(k, float("nan")) for k in mn.LOSS_KEYS},
            **{k: self.last_eval.get(k, float("nan")) for k in mn.EVAL_KEYS},
            **self.parts.extra_metrics(),
            **{k: self.quality.get(k, float("nan")) for k in mn.QUALITY_KEYS},
        }
        self.metrics.add(row)
        self._flush_metrics()
        # The status page also says how the run's writes fare (not metrics columns).
        self.parts.publish_row(
            {
                **row,
                "last_checkpoint": self.last_checkpoint,
                "failed_checkpoints": self.failed_checkpoints,
                "last_checkpoint_error": self.last_checkpoint_error,
                "metrics_error": self.metrics_error,
            }
        )
        ev = (
            f" | eval soc {row[mn.EVAL_SOC]:.1f} complete {row[mn.EVAL_COMPLETE_RATE]:.3f} "
            f"success {row[mn.EVAL_SUCCESS_RATE]:.2f}"
            if self.last_eval
            else ""
        )
        if self.last_eval and self.cfg.env.tasks == LIFELONG:
            ev += f" throughput {row[mn.EVAL_THROUGHPUT]:.3f}"
        print(
            f"[{wall:7.0f}s] steps {c.env_steps:>9,} | {row[mn.ENV_STEPS_PER_S]:6.0f} env-steps/s "
            f"{row[mn.UPDATES_PER_S]:5.1f} upd/s | eps {row[mn.EPSILON]:.3f} "
            f"| loss {row[mn.LOSS]:.4f} "
            f"| replay {ego_size:,}/{alt_size:,}{ev}",
            file=sys.stderr,
            flush=True,
        )


MAX_FAILED_CHECKPOINTS = 3
"""Checkpoint writes (checkpoint or replay snapshot) that may fail in a row, e.g. on a full
disk, before the run stops (`CheckpointWriteError`); each failure costs its checkpoint only."""


class CheckpointWriteError(UserError):
    """The run stopped because its checkpoints could not be written: one line, exit 2."""


def _remove_temporary_files(replay_dir: Path) -> None:
    """What a failed replay snapshot left (`.ego.arrow.tmp`, ...), in each shard's folder:
    on a full disk they hold the space the next write needs."""
    if replay_dir.is_dir():
        for tmp in [*replay_dir.glob(".*.tmp"), *replay_dir.glob("shard-*/.*.tmp")]:
            tmp.unlink(missing_ok=True)


def train(
    cfg: Config, run_dir: str | Path, resume: bool = False, init: str | Path | None = None
) -> Path:
    return Trainer(cfg, run_dir, resume=resume, init=init).run()
