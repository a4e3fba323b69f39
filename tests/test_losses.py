"""Golden values of `poaql_loss`, `iql_loss` and `vdn_loss` on 2-sample batches, computed by
hand.

The networks are stand-ins whose outputs are fixed tables: `inputs(rec)` keeps each record's
`position[..., 0]` as a sample id and its status, the heads return the id's row of Q-values. So
every Q, every target (eq. 4 / eq. 5 / the VDN sum) and the mean squared errors below follow
from the numbers in this file alone.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from poaql_dist.env import observation_spec as spec
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.rules import IDLE, LOADING, MOVING
from poaql_dist.learning.losses import iql_loss, poaql_loss, vdn_loss
from poaql_dist.learning.samples import AltSamples, EgoSamples
from poaql_dist.policies.features import AgentRecord

RADIUS = 4


class TableInputs(NamedTuple):
    """What the stand-in decodes: the sample ids and the moving mask (rows may be joined)."""

    ids: torch.Tensor
    moving: torch.Tensor


class TableNets:
    """A QModel stand-in: Q rows by sample id, for the egoistic and the altruistic head."""

    def __init__(self, ego: dict[int, list[float]], alt: dict[int, list[float]]) -> None:
        self.ego_rows, self.alt_rows = ego, alt
        self.device = torch.device("cpu")
        self.radius = RADIUS
        self.alt = self._alt
        self.relatives: list[torch.Tensor] = []
        self.seen: list[tuple[str, list[int]]] = []  # (head, ids) of every call

    def inputs(self, rec: AgentRecord) -> TableInputs:
        return TableInputs(
            ids=torch.as_tensor(rec.position[:, 0].astype(np.int64)),
            moving=torch.as_tensor(rec.status == MOVING),
        )

    def ego(self, x: TableInputs) -> torch.Tensor:
        self.seen.append(("ego", x.ids.tolist()))
        return torch.tensor([self.ego_rows[int(i)] for i in x.ids])

    def _alt(self, x: TableInputs, relative: torch.Tensor) -> torch.Tensor:
        self.relatives.append(relative)
        self.seen.append(("alt", x.ids.tolist()))
        return torch.tensor([self.alt_rows[int(i)] for i in x.ids])


# A 1 x 1 map seen through a 1 x 1 view: the smallest arrays of every record field.
ONE_CELL = EnvConfig(height=1, width=1, num_agents=1, fov=1, history=1)


def record(ids: list, status: list) -> AgentRecord:
    """A record whose only read fields are the ids (position[..., 0]) and the statuses; the
    others are zeros of the observation spec's dtypes and shapes."""
    ids_a = np.asarray(ids, np.int16)
    lead = ids_a.shape
    fields = {f.name: np.zeros((*lead, *f.shape(ONE_CELL)), f.dtype) for f in spec.RECORD}
    fields["status"] = np.asarray(status, np.int8)
    fields["position"] = np.stack([ids_a, np.zeros_like(ids_a)], axis=-1)
    return AgentRecord(**fields)


def row(at: int, value: float, filler: float = 9.0) -> list[float]:
    """Six Q-values: `value` at action `at`, `filler` elsewhere (never selected)."""
    return [value if a == at else filler for a in range(6)]


def f32(values: list) -> np.ndarray:
    return np.asarray(values, np.float32)


def test_poaql_loss_golden() -> None:
    ego = EgoSamples(
        obs=record([0, 1], [MOVING, MOVING]),
        action=np.array([2, 0], np.int8),
        ret=f32([-1.0, -2.0]),
        discount=f32([0.5, 0.25]),
        next_obs=record([10, 11], [MOVING, LOADING]),  # sample 1: i loads at t+n, no bootstrap
        next_action=np.array([1, 5], np.int8),
    )
    alt = AltSamples(
        obs=record([20, 21], [MOVING, MOVING]),
        relative=np.array([[4, 0], [-2, 2]], np.int16),
        action=np.array([4, 3], np.int8),
        ret=f32([-1.0, -3.0]),
        discount=f32([0.5, 0.25]),
        next_obs=record([30, 31], [MOVING, MOVING]),
        next_relative=np.array([[1, 1], [5, 0]], np.int16),
        observed=np.array([True, False]),  # sample 0: eq. 4; sample 1: j left the view, eq. 5
        next_action=np.array([0, 2], np.int8),
    )
    online = TableNets(
        ego={0: row(2, 3.0), 1: row(0, 0.5)},
        alt={20: row(4, 1.5), 21: row(3, -0.5)},
    )
    target = TableNets(
        ego={10: row(1, 2.0), 11: row(5, 7.0), 30: row(0, -6.0), 31: row(2, 4.0)},
        alt={30: row(0, 1.0), 31: row(2, -8.0)},
    )
    loss, metrics = poaql_loss(online, target, ego, alt)  # type: ignore[arg-type]
    # Egoistic: y = ret + discount * Qbar_e(next) while i still moves.
    #   y0 = -1 + 0.5 * 2.0 = 0.0 against Q 3.0; y1 = -2 + 0.25 * 0 = -2.0 against Q 0.5
    #   loss_ego = ((3 - 0)^2 + (0.5 + 2)^2) / 2 = (9 + 6.25) / 2 = 7.625
    # Altruistic: y0 = -1 + 0.5 * Qbar_a(30)[0] = -1 + 0.5 * 1.0 = -0.5 against 1.5 (eq. 4,
    #   not the egoistic -6.0);
    #   y1 = -3 + 0.25 * Qbar_e(31)[2] = -3 + 0.25 * 4.0 = -2.0 against -0.5 (eq. 5, not the
    #   altruistic -8.0); loss_alt = ((1.5 + 0.5)^2 + (-0.5 + 2)^2) / 2 = (4 + 2.25) / 2 = 3.125
    assert loss.item() == 7.625 + 3.125
    assert metrics == {"loss_ego": 7.625, "q_ego": 1.75, "loss_alt": 3.125, "q_alt": 0.5}
    # The altruistic head sees relative positions in view radii (online at t, target at t+n).
    assert online.relatives[0].tolist() == [[1.0, 0.0], [-0.5, 0.5]]
    # The target heads run only on rows whose bootstrap a target uses (issue 23): Q_e at 10
    # (sample 0, i moving) and at 31 (eq. 5), not at 11 (i loads) nor at 30 (eq. 4 reads Q_a);
    # Q_a only at 30. Picked rows are padded to 4 with copies of the last.
    assert target.seen == [("ego", [10, 31, 31, 31]), ("alt", [30, 30, 30, 30])]
    assert target.relatives[0].tolist() == [[0.25, 0.25]] * 4


def test_vdn_loss_golden() -> None:
    # Joint samples [S=2, N=2]; ids [[s0 a0, s0 a1], [s1 a0, s1 a1]].
    ego = EgoSamples(
        obs=record([[0, 1], [2, 3]], [[MOVING, MOVING], [MOVING, LOADING]]),
        action=np.array([[0, 1], [2, 3]], np.int8),
        ret=f32([-2.0, -4.0]),
        discount=f32([0.5, 0.0]),  # sample 1 terminated inside the window
        next_obs=record([[10, 11], [12, 13]], [[MOVING, LOADING], [IDLE, IDLE]]),
        next_action=np.array([[5, 4], [3, 2]], np.int8),
    )
    online = TableNets(
        ego={0: row(0, 1.0), 1: row(1, 2.0), 2: row(2, 0.5), 3: row(3, -1.5)}, alt={}
    )
    target = TableNets(
        ego={10: row(5, 1.5), 11: row(4, 0.5), 12: row(3, 4.0), 13: row(2, -2.0)}, alt={}
    )
    loss, metrics = vdn_loss(online, target, ego, None)  # type: ignore[arg-type]
    # Q_tot = sum_i Q_i: s0 1.0 + 2.0 = 3.0; s1 0.5 - 1.5 = -1.0 (no status mask in VDN).
    # y0 = -2 + 0.5 * (1.5 + 0.5) = -1.0; y1 = -4 + 0 * (4.0 - 2.0) = -4.0
    # loss = ((3 + 1)^2 + (-1 + 4)^2) / 2 = (16 + 9) / 2 = 12.5
    assert loss.item() == 12.5
    assert metrics == {"loss_ego": 12.5, "q_tot": 1.0}


def test_iql_loss_golden() -> None:
    # IQL bootstraps whatever the status at t+n (the status is an input of its net): sample 1
    # is loading at t+n and still bootstraps, unlike POAQL's egoistic target.
    ego = EgoSamples(
        obs=record([0, 1], [MOVING, IDLE]),
        action=np.array([3, 4], np.int8),
        ret=f32([-3.0, 0.0]),
        discount=f32([1.0, 0.5]),
        next_obs=record([10, 11], [MOVING, LOADING]),
        next_action=np.array([0, 5], np.int8),
    )
    online = TableNets(ego={0: row(3, -1.0), 1: row(4, 2.0)}, alt={})
    target = TableNets(ego={10: row(0, -4.0), 11: row(5, 6.0)}, alt={})
    loss, metrics = iql_loss(online, target, ego, None)  # type: ignore[arg-type]
    # y0 = -3 + 1.0 * -4.0 = -7.0 against Q -1.0; y1 = 0 + 0.5 * 6.0 = 3.0 against Q 2.0
    # loss = ((-1 + 7)^2 + (2 - 3)^2) / 2 = (36 + 1) / 2 = 18.5; mean Q = 0.5
    assert loss.item() == 18.5
    assert metrics == {"loss_ego": 18.5, "q_ego": 0.5}
