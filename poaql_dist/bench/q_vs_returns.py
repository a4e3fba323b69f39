"""Learned values against Monte-Carlo returns on held episodes (is the loss growth overestimation?).

    .venv/bin/python -m poaql_dist.bench.q_vs_returns RUN_OR_CHECKPOINT ... [--episodes 100] [--seed S]

For each checkpoint: plays `--episodes` greedy episodes of its own training case (its env
config, conflict mode and penalty rule) on instances it never trained on (seeds from `--seed`),
and at every step of every moving agent records Q_e(o, a) of the action the replay would store
(proposed under `penalty`, executed under `bans`), the value the egoistic target trains (the
agent's own return, docs/semantics.md §6), the heuristic H_e(a) inside it,
and the agent's realised own return from that step to the episode's end (gamma = 1, as trained).
Prints one JSON line per checkpoint:

- q, ret: mean Q_e(o, a) and mean Monte-Carlo return; bias = mean(Q - G) (> 0: overestimation);
- heuristic, residual: mean H_e(a) and mean Q - H_e (what the network adds to the heuristic);
- bias_by_return: the bias in four quartiles of |G| (does the error grow with the return?);
- corr: Pearson correlation of Q and G; truncated: share of samples from truncated episodes
  (their G stops at the horizon, so it understates the cost there);
- metrics: from the run's metrics.parquet, the first and last logged loss and mean Q_e of the
  training (the curve whose growth is in question), when the file is there.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from poaql_dist.env.batched import WarehouseEnv
from poaql_dist.learning.methods import emitter_spec
from poaql_dist.policies.features import AgentRecord
from poaql_dist.policies.learned import load_model
from poaql_dist.policies.qmodel import LearnedPolicy


def play(path: str, episodes: int, seed: int) -> dict:
    model, cfg = load_model(path)
    env = WarehouseEnv(cfg.env, batch=episodes, autoreset=False)
    policy = LearnedPolicy(model, epsilon=0.0)
    spec = emitter_spec(cfg)
    obs = env.reset(seed=seed)
    q_rows, h_rows, rew_rows, moving_rows = [], [], [], []
    truncated = np.zeros(episodes, dtype=bool)
    with torch.no_grad():
        while not env.done.all():
            active = env.active.copy()
            proposed, ranking = policy.act(env, obs)
            x = model.inputs(AgentRecord.of(obs).reshape_flat(2))
            q_all = model.ego(x)
            res = env.step(proposed, ranking)
            # The action the replay stores: proposed under penalty, executed under bans.
            learned = proposed if spec.learn_proposed else res.actions
            a = torch.from_numpy(learned.reshape(-1).astype(np.int64))[:, None]
            q_rows.append(q_all.gather(1, a)[:, 0].numpy().reshape(proposed.shape))
            h_rows.append(x.h_ego.gather(1, a)[:, 0].numpy().reshape(proposed.shape))
            moving_rows.append(x.moving.numpy().reshape(proposed.shape) & active[:, None])
            rew_rows.append(np.where(active[:, None], res.rewards, 0.0))
            truncated |= res.truncated
            obs = res.obs
    q, h = np.stack(q_rows), np.stack(h_rows)  # [T, B, N]
    rew, moving = np.stack(rew_rows), np.stack(moving_rows)
    ret = np.flip(np.cumsum(np.flip(rew, 0), 0), 0)  # own return from each step on
    sel = moving
    qs, gs, hs = q[sel], ret[sel], h[sel]
    trunc = np.broadcast_to(truncated[None, :, None], q.shape)[sel]
    mag = np.abs(gs)
    edges = np.quantile(mag, [0.25, 0.5, 0.75])
    bins = np.digitize(mag, edges)
    by_return = []
    for k in range(4):
        m = bins == k
        if m.any():
            by_return.append(
                {
                    "mean_abs_return": round(float(mag[m].mean()), 2),
                    "bias": round(float((qs[m] - gs[m]).mean()), 2),
                    "samples": int(m.sum()),
                }
            )
    out = {
        "checkpoint": str(path),
        "method": cfg.train.method,
        "conflict_mode": cfg.env.conflict_mode,
        "penalty_rule": cfg.env.penalty_rule,
        "episodes": episodes,
        "samples": int(sel.sum()),
        "q": round(float(qs.mean()), 2),
        "ret": round(float(gs.mean()), 2),
        "bias": round(float((qs - gs).mean()), 2),
        "rmse": round(float(np.sqrt(((qs - gs) ** 2).mean())), 2),
        "heuristic": round(float(hs.mean()), 2),
        "residual": round(float((qs - hs).mean()), 2),
        "corr": round(float(np.corrcoef(qs, gs)[0, 1]), 3),
        "truncated": round(float(trunc.mean()), 3),
        "bias_by_return": by_return,
    }
    metrics = _metrics(Path(path))
    if metrics:
        out["metrics"] = metrics
    return out


def _metrics(path: Path) -> dict | None:
    for cand in (path, path.parent, path.parent.parent):
        f = cand / "metrics.parquet"
        if f.is_file():
            rows = [r for r in pq.read_table(f).to_pylist() if r.get("loss") is not None]
            if not rows:
                return None
            first, last = rows[0], rows[-1]
            keys = ("env_steps", "loss", "loss_ego", "q_ego", "loss_alt", "q_alt")
            return {
                "first": {k: first.get(k) for k in keys if first.get(k) is not None},
                "last": {k: last.get(k) for k in keys if last.get(k) is not None},
                "max_loss": max(r["loss"] for r in rows),
            }
    return None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+", help="run dirs, checkpoint dirs or files")
    p.add_argument("--episodes", type=int, default=100, help="held episodes per checkpoint")
    p.add_argument("--seed", type=int, default=987_654, help="first seed of the held episodes")
    args = p.parse_args()
    for path in args.checkpoints:
        print(json.dumps(play(path, args.episodes, args.seed)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
