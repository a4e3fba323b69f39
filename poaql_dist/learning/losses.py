"""One small loss per method: `loss(online, target, ego_batch, alt_batch) -> (loss, metrics)`.

Targets come from the pure functions in `targets.py`, evaluated with the target networks under
no_grad; the online networks are evaluated at the sampled actions.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from poaql_dist.env.rules import NUM_ACTIONS
from poaql_dist.learning.samples import AltSamples, EgoSamples
from poaql_dist.learning.targets import (
    altruistic_target,
    egoistic_target,
    independent_target,
    vdn_target,
)
from poaql_dist.metric_names import LOSS_ALT, LOSS_EGO
from poaql_dist.policies.features import AgentRecord, Inputs, to_tensor
from poaql_dist.policies.qmodel import QModel, padded_rows, take_rows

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
        disc = _t(ego.discount, dev)
        # Bootstrap values only where a target uses them (issue 23): i still moving at t+n
        # and the episode not over; every other row's target is its return.
        boot = xn.moving & (disc > 0)
        if pairs is not None:
            xan = target.inputs(pairs.next_obs)
            disc_a = _t(pairs.discount, dev)
            observed = _t(pairs.observed, dev).bool()
            live = xan.moving & (disc_a > 0)
            # eq. 5 needs Q_e of j at its next observation where j left the view: one
            # egoistic forward over both buffers' rows that need it.
            q_ego_all = values_where(torch.cat([boot, live & ~observed]), target.ego, _cat(xn, xan))
            q_ego_n, q_ego_an = q_ego_all[: len(ego.ret)], q_ego_all[len(ego.ret) :]
        else:
            q_ego_n = values_where(boot, target.ego, xn)
        qn = _at(q_ego_n, ego.next_action)
        y = egoistic_target(_t(ego.ret, dev), disc, qn, xn.moving)
    loss_ego = F.mse_loss(q, y)
    metrics = {LOSS_EGO: loss_ego.item(), "q_ego": q.mean().item()}
    loss = loss_ego
    if pairs is not None:
        radius = online.radius
        xa = online.inputs(pairs.obs)
        rel = _t(pairs.relative, dev).float() / radius
        qa = _at(online.alt(xa, rel), pairs.action)
        with torch.no_grad():
            rel_n = _t(pairs.next_relative, dev).float() / radius
            # eq. 4: Q_a at t+n only where j is still in view and moving.
            q_alt_n = values_where(live & observed, target.alt, xan, rel_n)
            ya = altruistic_target(
                _t(pairs.ret, dev),
                disc_a,
                _at(q_alt_n, pairs.next_action),
                _at(q_ego_an, pairs.next_action),
                observed,
                xan.moving,
            )
        loss_alt = F.mse_loss(qa, ya)
        loss = loss + loss_alt
        metrics.update({LOSS_ALT: loss_alt.item(), "q_alt": qa.mean().item()})
    return loss, metrics


def values_where(need: torch.Tensor, forward: Callable[..., torch.Tensor], *inputs) -> torch.Tensor:
    """forward(*inputs) [S, 6] at the rows where `need` [S] is True, zeros elsewhere.

    A target network's forward is most of the cost of a target, and many rows never use it
    (eq. 4 and eq. 5 each need one of the two bootstraps of a pair; nothing once j stopped).
    The picked rows are padded to `padded_size` (at least 4) with copies of the last: a
    bounded set of batch shapes for oneDNN's kernel cache, and from 4 rows up a row's values
    do not depend on how many rows share the forward (tests/test_learner.py), so the targets
    are those of the forward over every row, bit for bit."""
    rows = need.nonzero().squeeze(1)
    n = rows.numel()
    out = torch.zeros(need.shape[0], NUM_ACTIONS, device=need.device)
    if n == 0:
        return out
    picked = padded_rows(rows, at_least=4)
    out[rows] = forward(*(take_rows(a, picked) for a in inputs))[:n]
    return out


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
    return loss, {LOSS_EGO: loss.item(), "q_ego": q.mean().item()}


def _flat(rec: AgentRecord) -> AgentRecord:
    return rec.reshape_flat(2)


def vdn_loss(
    online: QModel, target: QModel, ego: EgoSamples, alt: AltSamples | None
) -> tuple[torch.Tensor, Metrics]:
    """VDN: Q_tot = sum_i Q_i(O_i, A_i) against the team return (joint samples [S, N])."""
    s, n = ego.action.shape
    dev = online.device
    q = _at(online.ego(online.inputs(_flat(ego.obs))), ego.action.reshape(-1)).reshape(s, n)
    q_tot = q.sum(-1)
    with torch.no_grad():
        qn = _at(target.ego(target.inputs(_flat(ego.next_obs))), ego.next_action.reshape(-1))
        y = vdn_target(_t(ego.ret, dev), _t(ego.discount, dev), qn.reshape(s, n))
    loss = F.mse_loss(q_tot, y)
    return loss, {LOSS_EGO: loss.item(), "q_tot": q_tot.mean().item()}


# Keyed by `Method.loss` (poaql_dist/methods.py): the penalty variants share POAQL's and IQL's.
LOSSES: dict[str, LossFn] = {"poaql": poaql_loss, "iql": iql_loss, "vdn": vdn_loss}
