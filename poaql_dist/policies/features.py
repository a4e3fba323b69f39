"""Decoding compact agent records into network inputs (docs/semantics.md §4).

The env and the replay keep small integer codes; only here do they become floats, on the
device that runs the network.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from poaql_dist.config import COST_TO_GO, MANHATTAN
from poaql_dist.env.batched import AgentObs
from poaql_dist.env.rules import ACTION_DELTAS, CELL_VALUES, MOVING, NUM_ACTIONS, NUM_STATUSES
from poaql_dist.policies.selection import heuristic_egoistic


class AgentRecord(NamedTuple):
    """One agent's compact observation (AgentObs minus the neighbour list), any leading shape.

    One field per `in_record` entry of `env.observation_spec.OBSERVATION` (`RECORD_NAMES`), in
    its order, each [..., *shape] in the field's dtype (view uint8 [..., F, F], ..., goal_dist
    int16 [..., 5]: the table has them all); tests/test_observation_spec.py holds the two to
    each other.
    """

    view: np.ndarray
    obstacle_history: np.ndarray
    action_history: np.ndarray
    goal_offset: np.ndarray
    status: np.ndarray
    position: np.ndarray
    valid: np.ndarray
    goal_dist: np.ndarray

    @staticmethod
    def of(obs: AgentObs) -> AgentRecord:
        """The record fields of `obs`, by name (the arrays themselves, not copies)."""
        return AgentRecord._make(getattr(obs, name) for name in AgentRecord._fields)

    def select(self, *idx: np.ndarray | slice | int) -> AgentRecord:
        """`a[idx]` for every field (named `select`: a NamedTuple's `index` is tuple.index)."""
        return AgentRecord(*(a[idx] for a in self))

    def reshape_flat(self, lead: int) -> AgentRecord:
        """Merge the leading `lead` axes into one."""
        return AgentRecord(*(a.reshape(-1, *a.shape[lead:]) for a in self))


class Inputs(NamedTuple):
    """Float network inputs for S agents (torch).

    view [S, 1, F, F]; diffs [S, P, F*F] oldest first; actions [S, 6] discounted sum;
    goal [S, G] (`goal_features`); status [S, 3] one-hot; moving [S] bool;
    goal_offset [S, 2] float; valid [S, 6] bool; h_ego [S, 6] the egoistic heuristic H_e;
    h_self [S, 1] = -d(pos, goal), the altruistic heuristic H_a of this agent as j.
    """

    view: torch.Tensor
    diffs: torch.Tensor
    actions: torch.Tensor
    goal: torch.Tensor
    status: torch.Tensor
    moving: torch.Tensor
    goal_offset: torch.Tensor
    valid: torch.Tensor
    h_ego: torch.Tensor
    h_self: torch.Tensor


def goal_features(heuristic: str) -> int:
    """G, the width of the goal input: (unit vector, straight distance / F) for `manhattan`;
    `cost_to_go` adds the mean direction of the shortest-path steps and the BFS distance / F."""
    return 3 if heuristic == MANHATTAN else 6


_CELL_VALUES = torch.from_numpy(CELL_VALUES)
_SHIFTS = torch.arange(7, -1, -1, dtype=torch.uint8)


def to_tensor(
    a: np.ndarray, device: torch.device | str, non_blocking: bool = False
) -> torch.Tensor:
    """A numpy batch as a tensor on `device`, sharing memory on the CPU where it may."""
    a = np.ascontiguousarray(a)
    if not a.flags.writeable:  # arrays read zero-copy from Ray's object store: torch warns
        a = a.copy()
    return torch.from_numpy(a).to(device, non_blocking=non_blocking)


def decode(
    rec: AgentRecord,
    fov: int,
    action_discount: float,
    device: torch.device | str = "cpu",
    need_history: bool = True,
    heuristic: str = MANHATTAN,
) -> Inputs:
    """AgentRecord with one leading axis [S] -> Inputs, with `heuristic`'s H_e, H_a and goal
    features (`manhattan`: the paper's, from goal_offset; `cost_to_go`: from goal_dist)."""
    view_codes = to_tensor(rec.view, device).long()
    view = _CELL_VALUES.to(device)[view_codes].unsqueeze(1)
    s = view.shape[0]
    if need_history:
        packed = to_tensor(rec.obstacle_history, device)  # [S, P+1, NB]
        bits = (packed.unsqueeze(-1) >> _SHIFTS.to(device)) & 1  # [S, P+1, NB, 8]
        bits = bits.reshape(s, packed.shape[1], -1)[..., : fov * fov].float()
        diffs = bits[:, :-1] - bits[:, 1:]  # slot d minus slot d+1: newest first
        diffs = diffs.flip(1)  # the GRU reads oldest first
        hist = to_tensor(rec.action_history, device).long()  # [S, P], -1 = none
        p = hist.shape[1]
        onehot = torch.nn.functional.one_hot(hist.clamp(min=0), NUM_ACTIONS).float()
        onehot = onehot * (hist >= 0).unsqueeze(-1)
        weights = action_discount ** torch.arange(p, device=device, dtype=torch.float32)
        actions = (onehot * weights[None, :, None]).sum(1)
    else:
        diffs = torch.zeros(s, 0, fov * fov, device=device)
        actions = torch.zeros(s, NUM_ACTIONS, device=device)
    off = to_tensor(rec.goal_offset, device).float()
    norm = off.norm(dim=-1, keepdim=True)
    unit = torch.where(norm > 0, off / norm.clamp(min=1e-6), torch.zeros_like(off))
    goal = torch.cat([unit, norm.clamp(max=float(fov)) / fov], dim=-1)
    if heuristic == MANHATTAN:
        h_ego = to_tensor(heuristic_egoistic(rec.goal_offset), device)  # exact on the integers
        h_self = -off.abs().sum(-1, keepdim=True)
    elif heuristic == COST_TO_GO:
        dist = to_tensor(rec.goal_dist, device).float()
        h_ego, h_self, step = cost_to_go(dist)
        here = h_self.neg().clamp(max=float(fov)) / fov
        goal = torch.cat([goal, step, here], dim=-1)
    else:
        raise ValueError(f"unknown heuristic {heuristic!r}")
    status_idx = to_tensor(rec.status, device).long()
    status = torch.nn.functional.one_hot(status_idx, NUM_STATUSES).float()
    return Inputs(
        view=view,
        diffs=diffs,
        actions=actions,
        goal=goal,
        status=status,
        moving=status_idx == MOVING,
        goal_offset=off,
        valid=to_tensor(rec.valid, device).bool(),
        h_ego=h_ego,
        h_self=h_self,
    )


# The env's moves as floats, for the cost-to-go heuristic's step direction.
_DELTAS = torch.as_tensor(ACTION_DELTAS, dtype=torch.float32)


def cost_to_go(goal_dist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The cost-to-go heuristic from goal_dist [S, 5] (BFS distances of the up, down, left,
    right neighbour cells and of the own cell, -1 = blocked).

    Returns H_e [S, 6] = -(1 + d(pos + delta_a, goal)) for moves and stop, 0 for load; the
    own value -d(pos, goal) [S, 1] (H_a when this agent is j); and the mean direction of the
    shortest-path steps [S, 2] (unit length; zero on the goal). A blocked neighbour gets
    d(pos) + 1: its action is invalid and masked, but its value stays finite and below stop's.
    """
    here = goal_dist[:, 4:5]
    nbr = torch.where(goal_dist[:, :4] < 0, here + 1.0, goal_dist[:, :4])
    h_ego = torch.cat([-(1.0 + nbr), -(1.0 + here), torch.zeros_like(here)], dim=-1)
    on_path = (nbr == here - 1.0).float()  # neighbours one step closer (none on the goal)
    step = on_path @ _DELTAS[:4].to(goal_dist.device)
    length = step.norm(dim=-1, keepdim=True)
    step = torch.where(length > 0, step / length.clamp(min=1e-6), torch.zeros_like(step))
    return h_ego, -here, step
