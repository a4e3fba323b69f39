"""Egoistic and altruistic Q-networks (paper Fig. 2, docs/semantics.md §5).

Both end in a dueling head plus a heuristic (model.heuristic: the paper's Manhattan distance or
the BFS cost-to-go, computed in features.decode), so the network learns only the residual
from the single-agent optimum. The zeros of docs/semantics.md §5 (Q_e = 0 unless i is moving,
Q_a = 0 unless j is moving) are applied by the callers as masks, never learned.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn

from poaql_dist.config import ModelConfig
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.rules import NUM_ACTIONS, NUM_STATUSES
from poaql_dist.policies.features import Inputs, goal_features


def full_precision(x: torch.Tensor) -> contextlib.AbstractContextManager[None]:
    """A block that runs in fp32 even inside the learner's bf16 autocast
    (learning/precision.py): autocast off for x's device. A no-op outside autocast, so acting
    pays nothing for it."""
    if torch.is_autocast_enabled(x.device.type):
        return torch.autocast(x.device.type, enabled=False)
    return contextlib.nullcontext()


class ResidualViewEncoder(nn.Module):
    """Local view [S, 1, F, F] -> [S, d]: a conv stem and one residual block of two convs."""

    def __init__(self, fov: int, channels: int, out_dim: int) -> None:
        super().__init__()
        self.stem = nn.Conv2d(1, channels, 3, padding=1)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.out = nn.Linear(channels * fov * fov, out_dim)

    def forward(self, view: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.stem(view))
        x = torch.relu(x + self.conv2(torch.relu(self.conv1(x))))
        return torch.relu(self.out(x.flatten(1)))


class DuelingHead(nn.Module):
    """Features -> V + (A - mean A): [S, 6], always in fp32 (under the learner's bf16 mixed
    precision too: the values and the targets they make keep fp32's resolution; the heads
    are about 2 % of an update's products, learning/precision.py)."""

    def __init__(self, in_dim: int, hidden: int) -> None:
        super().__init__()
        self.value = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.advantage = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, NUM_ACTIONS)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with full_precision(x):
            x = x.float()
            a = self.advantage(x)
            return self.value(x) + a - a.mean(-1, keepdim=True)


class EgoisticNet(nn.Module):
    """Q_e(O_ii, .): view (residual conv), view differences (GRU), discounted action history,
    goal vector and distance, each to d features, concatenated, dueling head, plus H_e.

    `with_status` adds the status input for the IQL/VDN baselines, whose values must cover
    loading and idle agents too (paper section V.A).
    """

    def __init__(self, env: EnvConfig, model: ModelConfig, with_status: bool = False) -> None:
        super().__init__()
        d = model.feature_dim
        self.with_status = with_status
        self.view = ResidualViewEncoder(env.fov, model.conv_channels, d)
        self.gru = nn.GRU(env.fov * env.fov, model.gru_hidden, batch_first=True)
        self.history = nn.Linear(model.gru_hidden, d)
        self.actions = nn.Linear(NUM_ACTIONS, d)
        self.goal = nn.Linear(goal_features(model.heuristic), d)
        self.status = nn.Linear(NUM_STATUSES, d) if with_status else None
        self.head = DuelingHead(d * (5 if with_status else 4), model.head_hidden)

    def forward(self, x: Inputs) -> torch.Tensor:
        # Under the learner's bf16 autocast, torch's CPU GRU runs its matrix products and
        # gates in bf16 and carries the hidden state in fp32 (what the bf16 training was
        # measured with). On CUDA autocast would run cuDNN's GRU in fp16 whatever the
        # autocast dtype, with no loss scaling here: there it stays fp32.
        with full_precision(x.diffs) if x.diffs.is_cuda else contextlib.nullcontext():
            _, h = self.gru(x.diffs)
        parts = [
            self.view(x.view),
            torch.relu(self.history(h[-1])),
            torch.relu(self.actions(x.actions)),
            torch.relu(self.goal(x.goal)),
        ]
        if self.status is not None:
            parts.append(torch.relu(self.status(x.status)))
        return self.head(torch.cat(parts, -1)) + x.h_ego


class AltruisticNet(nn.Module):
    """Q_a(O_ij, .): j's view (residual conv), j's goal, j's status, relative position,
    dueling head, plus H_a.

    Split in two so that a batch evaluates each agent's own features once and every pair only
    adds its relative position: `agent_features` per agent, `pair_values` per pair.
    """

    def __init__(self, env: EnvConfig, model: ModelConfig) -> None:
        super().__init__()
        d = model.feature_dim
        self.view = ResidualViewEncoder(env.fov, model.conv_channels, d)
        self.goal = nn.Linear(goal_features(model.heuristic), d)
        self.status = nn.Linear(NUM_STATUSES, d)
        self.relative = nn.Linear(2, d)
        self.head = DuelingHead(4 * d, model.head_hidden)

    def agent_features(self, x: Inputs) -> torch.Tensor:
        """[S, 3d] features of agent j that do not depend on the observer."""
        return torch.cat(
            [
                self.view(x.view),
                torch.relu(self.goal(x.goal)),
                torch.relu(self.status(x.status)),
            ],
            -1,
        )

    def pair_values(
        self, features_j: torch.Tensor, relative: torch.Tensor, h_self_j: torch.Tensor
    ) -> torch.Tensor:
        """features_j [P, 3d], relative [P, 2] = (pos_j - pos_i) / radius, h_self_j [P, 1]
        = -d(pos_j, goal_j) -> Q_a [P, 6] (H_a is the same for every action of i)."""
        x = torch.cat([features_j, torch.relu(self.relative(relative))], -1)
        return self.head(x) + h_self_j

    def forward(self, x: Inputs, relative: torch.Tensor) -> torch.Tensor:
        return self.pair_values(self.agent_features(x), relative, x.h_self)

    def gathered_pair_values(
        self,
        features: torch.Tensor,
        j_of_pair: torch.Tensor,
        offset_of_pair: torch.Tensor,
        h_self: torch.Tensor,
        radius: int,
    ) -> torch.Tensor:
        """`pair_values(features[j_of_pair], rel, h_self[j_of_pair])` with rel the offset's
        (dy, dx) / radius, computed with the head's first layers split by input: features
        [U, 3d] of the distinct agents j; j_of_pair [P] long rows of `features`;
        offset_of_pair [P] long, (dy + radius) * (2 radius + 1) + (dx + radius); h_self [U, 1].

        Why: in a fleet every agent has a dozen neighbours, and the head's first layers (4d
        inputs, both streams) were a third of an acting step at 10,000 agents. A pair's first
        layer is W_f f_j + W_r relu(relative(rel)) + b: the first term is one product per agent
        j, the second one of (2 radius + 1)^2 rows (a neighbour sits at one of the view's
        offsets), so a pair costs an add and the small second layers. The same values as
        `pair_values` up to float rounding (the sums run in another order; checked to 1e-5 and
        to the same actions on fleet trajectories, tests/test_acting_pairs.py)."""
        d = features.shape[-1]
        side = 2 * radius + 1
        dy, dx = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
        rel = (torch.stack([dy, dx], -1).reshape(-1, 2) - radius).to(features) / radius
        relative = torch.relu(self.relative(rel))  # [side^2, d']
        value_in, advantage_in = self.head.value[0], self.head.advantage[0]
        assert isinstance(value_in, nn.Linear) and isinstance(advantage_in, nn.Linear)
        weight = torch.cat([value_in.weight, advantage_in.weight])  # [2 hidden, 4d]
        bias = torch.cat([value_in.bias, advantage_in.bias])
        per_agent = torch.addmm(bias, features, weight[:, :d].t())  # [U, 2 hidden]
        per_offset = relative @ weight[:, d:].t()  # [side^2, 2 hidden]
        hidden = torch.relu(per_agent[j_of_pair] + per_offset[offset_of_pair])
        v_hidden, a_hidden = hidden.split(value_in.out_features, -1)
        v = self.head.value[2](v_hidden)
        a = self.head.advantage[2](a_hidden)
        return v + a - a.mean(-1, keepdim=True) + h_self[j_of_pair]


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
