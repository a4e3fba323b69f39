"""One small loss per method: `loss(online, target, ego_batch, alt_batch) -> (loss, metrics)`.

Targets come from the pure functions in `targets.py`, evaluated with the target networks under
no_grad; the online networks are evaluated at the sampled actions.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from poaql_dist.learning.samples import AltSamples, EgoSamples
from poaql_dist.learning.targets import (
    altruistic_target,
    egoistic_target,
    independent_target,
    vdn_target,
)
from poaql_dist.policies.features import AgentRecord, Inputs, to_tensor
from poaql_dist.policies.qmodel import QModel

Metrics = dict[str, float]
LossFn = Callable[[QModel, QModel, EgoSamples, AltSamples | None], tuple[torch.Tensor, Metrics]]


def _t(a, device: torch.device) -> torch.Tensor:
    # Sampled batches are numpy on the CPU; the networks may live on a GPU.
    return to_tensor(a, device, non_blocking=True)


def _at(q: torch.Tensor, action) -> torch.Tensor:
    return q.gather(-1, _t(action, q.device).long().unsqueeze(-1)).squeeze(-1)


def poaql_loss(
    online: QModel, target: QModel, ego: EgoSamples, alt: AltSamples | None
) -> tuple[torch.Tensor, Metrics]:
    """MSE of Q_e against the egoistic target plus MSE of Q_a against eq. 4 / eq. 5."""
    assert online.alt is not None and target.alt is not None
    dev = online.device
    pairs = alt if alt is not None and alt.ret.shape[0] > 0 else None
    x = online.inputs(ego.obs)
    q = _at(online.ego(x), ego.action)
    with torch.no_grad():
        xn = target.inputs(ego.next_obs)
        if pairs is not None:
            xan = target.inputs(pairs.next_obs)
            # eq. 4 / eq. 5 need Q_e of j at its next observation: one egoistic forward over
            # both buffers' next observations (rows are independent, the values those of two
            # forwards) costs less than two on a CPU (issue 23).
            q_ego_all = target.ego(_cat(xn, xan))
            q_ego_n, q_ego_an = q_ego_all[: len(ego.ret)], q_ego_all[len(ego.ret) :]
        else:
            q_ego_n = target.ego(xn)
        qn = _at(q_ego_n, ego.next_action)
        y = egoistic_target(_t(ego.ret, dev), _t(ego.discount, dev), qn, xn.moving)
    loss_ego = F.mse_loss(q, y)
    metrics = {"loss_ego": loss_ego.item(), "q_ego": q.mean().item()}
    loss = loss_ego
    if pairs is not None:
        radius = online.radius
        xa = online.inputs(pairs.obs)
        rel = _t(pairs.relative, dev).float() / radius
        qa = _at(online.alt(xa, rel), pairs.action)
        with torch.no_grad():
            rel_n = _t(pairs.next_relative, dev).float() / radius
            q_alt_next = _at(target.alt(xan, rel_n), pairs.next_action)
            q_ego_next = _at(q_ego_an, pairs.next_action)
            ya = altruistic_target(
                _t(pairs.ret, dev),
                _t(pairs.discount, dev),
                q_alt_next,
                q_ego_next,
                _t(pairs.observed, dev),
                xan.moving,
            )
        loss_alt = F.mse_loss(qa, ya)
        loss = loss + loss_alt
        metrics.update(loss_alt=loss_alt.item(), q_alt=qa.mean().item())
    return loss, metrics


def _cat(a: Inputs, b: Inputs) -> Inputs:
    """The rows of `a`, then those of `b`."""
    return type(a)(*(torch.cat([u, v]) for u, v in zip(a, b, strict=True)))


def iql_loss(
    online: QModel, target: QModel, ego: EgoSamples, alt: AltSamples | None
) -> tuple[torch.Tensor, Metrics]:
    """Independent Q-learning on the team (iql-team) or individual (iql-penalty) return."""
    dev = online.device
    q = _at(online.ego(online.inputs(ego.obs)), ego.action)
    with torch.no_grad():
        qn = _at(target.ego(target.inputs(ego.next_obs)), ego.next_action)
        y = independent_target(_t(ego.ret, dev), _t(ego.discount, dev), qn)
    loss = F.mse_loss(q, y)
    return loss, {"loss_ego": loss.item(), "q_ego": q.mean().item()}


def _flat(rec: AgentRecord) -> AgentRecord:
    return rec.reshape_flat(2)


def vdn_loss(
    online: QModel, target: QModel, ego: EgoSamples, alt: AltSamples | None
) -> tuple[torch.Tensor, Metrics]:
    """VDN: Q_tot = sum_i Q_i(O_i, A_i) against the team return (joint samples [S, N])."""
    s, n = ego.action.shape
    dev = online.device
    mask = torch.ones(s, n, device=dev)  # every agent is real here; padding would be False
    q = _at(online.ego(online.inputs(_flat(ego.obs))), ego.action.reshape(-1)).reshape(s, n)
    q_tot = (q * mask).sum(-1)
    with torch.no_grad():
        qn = _at(target.ego(target.inputs(_flat(ego.next_obs))), ego.next_action.reshape(-1))
        y = vdn_target(_t(ego.ret, dev), _t(ego.discount, dev), qn.reshape(s, n), mask)
    loss = F.mse_loss(q_tot, y)
    return loss, {"loss_ego": loss.item(), "q_tot": q_tot.mean().item()}


# Keyed by `Method.loss` (poaql_dist/methods.py): the penalty variants share POAQL's and IQL's.
LOSSES: dict[str, LossFn] = {"poaql": poaql_loss, "iql": iql_loss, "vdn": vdn_loss}
