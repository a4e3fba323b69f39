"""The training driver loop, shared by the serial and the distributed modes.

collect -> add to replay -> update (holding the replay ratio) -> publish weights -> log, evaluate,
checkpoint. The loop talks to its parts through `Parts`; the serial mode builds them in this
process, the Ray mode (runtime/ray_actors.py) would hand in proxies with the same methods.
"""

from __future__ import annotations

import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from poaql_dist.config import Config, ConfigError, config_from_dict, save_config
from poaql_dist.learning.learner import Learner
from poaql_dist.learning.replay import Replay
from poaql_dist.learning.rollout import Chunk, Rollout
from poaql_dist.runtime.checkpoint import load_latest, save_checkpoint
from poaql_dist.runtime.metrics import MetricsWriter


def epsilon_at(cfg: Config, env_steps: int) -> float:
    t = cfg.train
    return max(t.epsilon_end, t.epsilon_start - t.epsilon_decay * env_steps)


@dataclass
class Counters:
    env_steps: int = 0
    updates: int = 0
    episodes: int = 0
    samples_inserted: int = 0
    samples_drawn: int = 0


class Parts:
    """The serial parts: one rollout, one replay, one learner, all in this process."""

    def __init__(self, cfg: Config) -> None:
        self.rollout = Rollout(cfg)
        self.replay = Replay(cfg.train.replay_capacity, seed=cfg.train.seed)
        self.learner = Learner(cfg)
        self.rollout.set_weights(*self.learner.weights())


def _eval_instances(cfg: Config):
    from poaql_dist.evaluation.cases import EvalCase, case_instances

    case = EvalCase(
        name="train",
        height=cfg.env.height,
        width=cfg.env.width,
        density=cfg.env.density,
        agents=cfg.env.num_agents,
    )
    return case_instances(case, cfg.train.eval_episodes, base_seed=10_000)


def greedy_evaluation(cfg: Config, learner: Learner, instances) -> dict[str, float]:
    """Greedy episodes of the current online net on fixed instances of the training case."""
    from poaql_dist.env.batched import WarehouseEnv, fixed_source
    from poaql_dist.policies.qmodel import LearnedPolicy

    env = WarehouseEnv(cfg.env, batch=len(instances), source=fixed_source(instances), autoreset=False)
    policy = LearnedPolicy(learner.online, epsilon=0.0)
    obs = env.reset(seed=0)
    episodes = []
    while not env.done.all():
        res = env.step(*policy.act(env, obs))
        episodes.extend(res.episodes)
        obs = res.obs
    soc = float(np.mean([e.soc for e in episodes]))
    return {
        "eval_soc": soc,
        "eval_complete_rate": float(np.mean([e.complete_rate for e in episodes])),
        "eval_success_rate": float(np.mean([e.success for e in episodes])),
    }


class Trainer:
    def __init__(self, cfg: Config, run_dir: str | Path, resume: bool = False) -> None:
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
            print(f"resuming from {state['path']}", file=sys.stderr)
        self.cfg = cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, self.run_dir / "config.yaml")
        self.parts = Parts(cfg)
        if state is not None:
            self.parts.learner.load_state_dict(state["learner"])
            self.counters = Counters(**state["counters"])
            snapshot = self.run_dir / "replay"
            if snapshot.is_dir():
                self.parts.replay.load(snapshot)
            self.parts.rollout.set_weights(*self.parts.learner.weights())
        self.metrics = MetricsWriter(self.run_dir / "metrics.parquet", resume=resume)
        self.eval_instances = _eval_instances(cfg) if cfg.train.eval_every else []
        self.last_eval: dict[str, float] = {}
        self._stop = False

    # ----------------------------------------------------------------------------------------
    def _updates_due(self) -> int:
        t, c = self.cfg.train, self.counters
        if self.parts.replay.ego.size < t.learning_starts:
            return 0
        wanted = t.replay_ratio * c.samples_inserted
        return max(0, int((wanted - c.samples_drawn) // t.batch_size))

    def _ingest(self, chunk: Chunk) -> None:
        self.parts.replay.add(chunk.ego, chunk.alt)
        self.counters.env_steps += chunk.env_steps
        self.counters.episodes += len(chunk.episodes)
        if chunk.ego is not None:
            self.counters.samples_inserted += int(chunk.ego.ret.shape[0])

    def checkpoint(self) -> Path:
        payload: dict[str, Any] = {
            "config": self.cfg.to_dict(),
            "learner": self.parts.learner.state_dict(),
            "counters": vars(self.counters).copy(),
        }
        path = save_checkpoint(self.ckpt_dir, self.counters.env_steps, payload)
        self.parts.replay.save(self.run_dir / "replay")
        self.metrics.flush()
        return path

    def run(self) -> Path:
        cfg, t, c = self.cfg, self.cfg.train, self.counters
        print(self.parts.replay.memory_estimate() if self.parts.replay.ego.storage else
              f"replay: capacity {t.replay_capacity:,} samples per buffer", file=sys.stderr)
        counts = self.parts.learner.online.parameter_counts()
        print(f"method {t.method}: parameters {counts}", file=sys.stderr)
        previous = signal.signal(signal.SIGINT, self._on_sigint)
        start, wall0 = time.perf_counter(), time.perf_counter()
        next_log = c.env_steps + t.log_every
        next_eval = c.env_steps + t.eval_every if t.eval_every else None
        next_ckpt = c.env_steps + t.checkpoint_every
        window = {"env_steps": 0, "updates": 0, "t": time.perf_counter(), "losses": []}
        printed_memory = bool(self.parts.replay.ego.storage)
        try:
            while c.env_steps < t.total_env_steps and not self._stop:
                if t.max_minutes and time.perf_counter() - start > 60 * t.max_minutes:
                    break
                chunk = self.parts.rollout.collect(t.chunk_steps, epsilon_at(cfg, c.env_steps))
                self._ingest(chunk)
                if not printed_memory and self.parts.replay.ego.storage:
                    print(self.parts.replay.memory_estimate(), file=sys.stderr)
                    printed_memory = True
                window["env_steps"] += chunk.env_steps
                for _ in range(self._updates_due()):
                    ego, alt = self.parts.replay.sample(t.batch_size)
                    m = self.parts.learner.update(ego, alt)
                    c.updates += 1
                    c.samples_drawn += t.batch_size
                    window["updates"] += 1
                    window["losses"].append(m)
                    if c.updates % cfg.runtime.sync_every == 0:
                        self.parts.rollout.set_weights(*self.parts.learner.weights())
                if next_eval is not None and c.env_steps >= next_eval:
                    self.last_eval = greedy_evaluation(cfg, self.parts.learner, self.eval_instances)
                    next_eval += t.eval_every
                if c.env_steps >= next_log:
                    self._log(window, time.perf_counter() - wall0)
                    window = {"env_steps": 0, "updates": 0, "t": time.perf_counter(), "losses": []}
                    next_log += t.log_every
                if c.env_steps >= next_ckpt:
                    self.checkpoint()
                    next_ckpt += t.checkpoint_every
        finally:
            signal.signal(signal.SIGINT, previous)
            path = self.checkpoint()
            print(f"final checkpoint {path}", file=sys.stderr)
        return path

    def _on_sigint(self, signum, frame) -> None:  # noqa: ANN001
        if self._stop:  # a second Ctrl-C stops at once
            raise KeyboardInterrupt
        print("\nstopping after this chunk (Ctrl-C again to abort)", file=sys.stderr)
        self._stop = True

    def _log(self, window: dict[str, Any], wall: float) -> None:
        c, replay = self.counters, self.parts.replay
        dt = max(time.perf_counter() - window["t"], 1e-9)
        losses = window["losses"]
        mean = {k: float(np.mean([m[k] for m in losses if k in m])) for k in (losses[0] if losses else {})}
        row = {
            "env_steps": c.env_steps,
            "updates": c.updates,
            "episodes": c.episodes,
            "wall_s": wall,
            "env_steps_per_s": window["env_steps"] / dt,
            "updates_per_s": window["updates"] / dt,
            "epsilon": epsilon_at(self.cfg, c.env_steps),
            "replay_ego": replay.ego.size,
            "replay_alt": replay.alt.size,
            "replay_ratio": c.samples_drawn / max(c.samples_inserted, 1),
            **{k: mean.get(k, float("nan")) for k in ("loss", "loss_ego", "loss_alt")},
            **{k: self.last_eval.get(k, float("nan")) for k in ("eval_soc", "eval_complete_rate", "eval_success_rate")},
        }
        self.metrics.add(row)
        self.metrics.flush()
        ev = (
            f" | eval soc {row['eval_soc']:.1f} complete {row['eval_complete_rate']:.3f} "
            f"success {row['eval_success_rate']:.2f}"
            if self.last_eval
            else ""
        )
        print(
            f"[{wall:7.0f}s] steps {c.env_steps:>9,} | {row['env_steps_per_s']:6.0f} env-steps/s "
            f"{row['updates_per_s']:5.1f} upd/s | eps {row['epsilon']:.3f} | loss {row['loss']:.4f} "
            f"| replay {replay.ego.size:,}/{replay.alt.size:,}{ev}",
            file=sys.stderr,
            flush=True,
        )


def train(cfg: Config, run_dir: str | Path, resume: bool = False) -> Path:
    return Trainer(cfg, run_dir, resume=resume).run()
