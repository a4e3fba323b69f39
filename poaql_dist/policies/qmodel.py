"""The networks of one method, and the values they act on (paper eq. 3).

POAQL: Q(O_i, a) = Q_e(O_ii, a) * [i moving] + sum_{j in view} Q_a(O_ij, a) * [j moving].
IQL and VDN: Q_i(O_i, a) from the egoistic structure with the status input.
One batched forward evaluates every agent and every neighbour pair of a batch of envs.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numpy as np
import torch
from torch import nn

from poaql_dist.config import Config
from poaql_dist.env.batched import AgentObs, WarehouseEnv
from poaql_dist.env.rules import MOVING, NUM_ACTIONS
from poaql_dist.policies.features import AgentRecord, Inputs, decode
from poaql_dist.policies.networks import AltruisticNet, EgoisticNet, parameter_count
from poaql_dist.policies.selection import epsilon_greedy, rank_actions

ACTION_HISTORY_DISCOUNT = 0.9

_Rows = TypeVar("_Rows", torch.Tensor, Inputs)


class QModel(nn.Module):
    """Egoistic (and, for POAQL, altruistic) networks of a method."""

    def __init__(self, cfg: Config) -> None:
        super().__init__()
        self.method = cfg.train.method
        self.altruistic = cfg.train.descriptor.altruistic
        self.fov = cfg.env.fov
        self.radius = cfg.env.radius
        self.heuristic = cfg.model.heuristic
        self.ego = EgoisticNet(cfg.env, cfg.model, with_status=not self.altruistic)
        self.alt = AltruisticNet(cfg.env, cfg.model) if self.altruistic else None

    @property
    def device(self) -> torch.device:
        """Where the parameters are (the learner may move them to a GPU)."""
        return next(self.parameters()).device

    def inputs(self, rec: AgentRecord, device: torch.device | str | None = None) -> Inputs:
        """Decoded network inputs, on the model's device unless told otherwise."""
        return decode(
            rec, self.fov, ACTION_HISTORY_DISCOUNT, device or self.device, heuristic=self.heuristic
        )

    def parameter_counts(self) -> dict[str, int]:
        counts = {"egoistic": parameter_count(self.ego)}
        if self.alt is not None:
            counts["altruistic"] = parameter_count(self.alt)
        return counts

    def agent_values(self, obs: AgentObs) -> torch.Tensor:
        """Values every agent acts on: float [B, N, 6] (POAQL: the subteam value).

        POAQL evaluates only what the masks keep (docs/semantics.md §5): Q_e of the moving agents,
        and the agent features of the moving agents that are someone's neighbour, each once.
        In a crowd late in an episode most agents are idle, so this is most of the cost saved;
        the values are those of the dense computation (rows of a batch are independent)."""
        b, n = obs.status.shape
        rec = AgentRecord.of(obs).reshape_flat(2)
        x = self.inputs(rec)
        if self.alt is None:
            return self.ego(x).reshape(b, n, -1)
        moving = rec.status == MOVING
        dev = x.moving.device
        q = torch.zeros(b * n, NUM_ACTIONS, device=dev)
        rows = np.flatnonzero(moving)
        if rows.size:
            q[torch.from_numpy(rows).to(dev)] = _forward_rows(self.ego, x, rows, dev)
        nb = obs.neighbors.reshape(b * n, -1).astype(np.int64)
        i_idx, k_idx = np.nonzero(nb >= 0)
        j_idx = (i_idx // n) * n + nb[i_idx, k_idx]
        keep = moving[j_idx]  # Q_a = 0 unless j is moving
        i_idx, j_idx = i_idx[keep], j_idx[keep]
        if i_idx.size:
            needed, inverse = np.unique(j_idx, return_inverse=True)
            features = _forward_rows(self.alt.agent_features, x, needed, dev)
            offset = rec.position[j_idx].astype(np.int64) - rec.position[i_idx] + self.radius
            offset = offset[:, 0] * (2 * self.radius + 1) + offset[:, 1]
            qa = self.alt.gathered_pair_values(
                features,
                torch.from_numpy(inverse.astype(np.int64)).to(dev),
                torch.from_numpy(offset).to(dev),
                x.h_self[torch.from_numpy(needed).to(dev)],
                self.radius,
            )
            q = q.index_add(0, torch.from_numpy(i_idx).to(dev), qa)
        return q.reshape(b, n, -1)


def padded_size(n: int) -> int:
    """The batch size a forward over n rows runs at: n rounded up to three significant bits
    (4 sizes an octave, at most 25 % more rows), n itself below 4.

    Why: oneDNN (torch's CPU convolutions) builds and caches one kernel per input shape, up to
    1,024 of them. Acting forwards only the moving agents, so every env step brings a new row
    count; a periodic evaluation over 100 envs met hundreds of counts and filled the cache with
    about 280 MiB of kernels in the driver (docs/soak.md, issue 21). Rounding bounds the shapes
    (36 sizes up to 1,024 rows). Rows are independent, so the values of the real rows do not
    change (checked bit for bit from 4 rows up: tests/test_learner.py); below 4 rows oneDNN
    takes another kernel whose last bits differ, so those counts are left as they are."""
    if n < 4:
        return n
    step = 1 << max(n.bit_length() - 3, 0)
    return -(-n // step) * step


def padded_rows(rows: torch.Tensor, at_least: int = 0) -> torch.Tensor:
    """Row indices [n] (n >= 1) padded to max(padded_size(n), at_least) with copies of the
    last one: a forward over `take_rows(x, padded_rows(rows))` keeps its first n outputs."""
    pad = max(padded_size(rows.numel()), at_least) - rows.numel()
    return torch.cat([rows, rows[-1:].expand(pad)]) if pad > 0 else rows


def take_rows(x: _Rows, index: torch.Tensor) -> _Rows:
    """The rows `index` of a tensor, or of every field of a NamedTuple of tensors (Inputs)."""
    if isinstance(x, torch.Tensor):
        return x.index_select(0, index)
    return type(x)(*(t.index_select(0, index) for t in x))


def _rows(x: Inputs, rows: np.ndarray, device: torch.device, at_least: int = 0) -> Inputs:
    """The inputs of the given rows only, padded to `padded_size` rows (`padded_rows`)."""
    return take_rows(x, padded_rows(torch.from_numpy(rows).to(device), at_least))


ACT_CHUNK = 256
"""Rows per acting forward beyond which `_forward_rows` splits a forward. Why: at 10,000
agents one forward's activations (10,240 x 16 x 9 x 9 floats, 53 MB a layer) leave the caches;
in chunks of 256 rows the view encoder ran 2.9x and the GRU 1.7x faster on this CPU (issue
32, docs/scaling.md "Fleet scale"), and rows are independent: the same values bit for bit."""


def _forward_rows(
    fn: Callable[[Inputs], torch.Tensor], x: Inputs, rows: np.ndarray, device: torch.device
) -> torch.Tensor:
    """fn over the inputs of `rows` [n] -> [n, ...]: one padded forward up to ACT_CHUNK rows
    (as before), else chunks of ACT_CHUNK rows, the last padded to 4 rows at least (from 4
    rows up a row's values do not depend on the batch, `padded_size`)."""
    if rows.size <= ACT_CHUNK:
        return fn(_rows(x, rows, device))[: rows.size]
    parts = []
    for lo in range(0, rows.size, ACT_CHUNK):
        chunk = rows[lo : lo + ACT_CHUNK]
        parts.append(fn(_rows(x, chunk, device, at_least=4))[: chunk.size])
    return torch.cat(parts)


class LearnedPolicy:
    """A QModel as a `Policy`: epsilon-greedy (greedy when epsilon is 0) over the valid mask.

    After `act`, `last_greedy` holds the greedy actions (the bootstrap actions for
    `bootstrap = greedy` and at final observations).
    """

    def __init__(self, model: QModel, epsilon: float = 0.0, seed: int = 0) -> None:
        self.model = model
        self.epsilon = epsilon
        self.rng = np.random.default_rng(seed)
        self.last_greedy: np.ndarray | None = None

    @torch.no_grad()
    def values(self, obs: AgentObs) -> np.ndarray:
        return self.model.agent_values(obs).cpu().numpy()

    def greedy(self, obs: AgentObs) -> np.ndarray:
        return rank_actions(self.values(obs), obs.valid)[0]

    def act(self, env: WarehouseEnv | None, obs: AgentObs) -> tuple[np.ndarray, np.ndarray]:
        q = self.values(obs)
        greedy, ranking = rank_actions(q, obs.valid)
        self.last_greedy = greedy
        if self.epsilon > 0:
            return epsilon_greedy(q, obs.valid, self.epsilon, self.rng)
        return greedy, ranking
