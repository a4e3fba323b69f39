"""Turns a stream of batched env steps into T-step egoistic and altruistic samples.

Time convention: O^t is observed, A^t executed, R^t received, then O^{t+1}. The sample of
(O^t, A^t) sums R^t .. R^{t+T-1} and bootstraps from (O^{t+T}, A^{t+T}), so it is emitted when
step t+T has been executed. When an episode ends after step u, the open windows t in
(u-T, u] are emitted with n = u + 1 - t steps, bootstrapping from the final observation
O^{u+1} (discount 0 if terminated; truncation bootstraps). No action is ever executed at a
final observation, so its bootstrap action is the greedy one there (docs/learning.md).

A ring of T+1 slots per env holds records, neighbour lists, actions and rewards; slot of
step t = t mod (T+1). Everything is vectorised over (window, agent, neighbour).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from poaql_dist.env.batched import AgentObs, StepResult
from poaql_dist.env.rules import MOVING
from poaql_dist.learning.samples import AltSamples, EgoSamples, concat
from poaql_dist.learning.targets import bootstrap_discount, n_step_return
from poaql_dist.policies.features import AgentRecord


@dataclass(frozen=True)
class EmitterSpec:
    """What a method needs from the sample stream."""

    n_step: int
    gamma: float
    radius: int
    team_reward: bool = False
    """Returns over the team reward (sum over agents) instead of the agent's own."""
    all_statuses: bool = False
    """Egoistic samples for every agent (IQL); else only agents moving at t (POAQL)."""
    altruistic: bool = True
    """Also emit pair samples (POAQL)."""
    joint: bool = False
    """Emit one joint sample per env step (VDN) instead of per-agent samples."""
    bootstrap_greedy: bool = False
    """Bootstrap from the greedy action at t+T instead of the executed one."""
    lifelong: bool = False
    """env.tasks = lifelong: an agent's returns end with its task (docs/learning.md, "Lifelong
    tasks"): a window is cut at the step that completes the agent's task, whose reward (the
    next task's first -1) and everything after it are left out, and its bootstrap is 0, as
    in a one-shot episode where the agent would now be idle."""
    returns_end_on_goal: bool = False
    """One-shot `stay` (`train.returns_end_on_goal`, docs/learning.md "One-shot stay"): a
    window is cut at the first step that ends with the agent on its goal; that step's reward
    counts, nothing after it does, and its bootstrap is 0. An agent's values are then its cost
    to reach its goal, as under `load`, instead of the off-goal steps until the whole team
    stands on its goals, which have no bound when it never does. POAQL then emits no egoistic
    sample of an agent standing on its goal at t (pairs with it as j stay)."""
    learn_proposed: bool = False
    """Learn the proposed action instead of the executed one (conflict mode `penalty`, see
    docs/learning.md): the -5 belongs to the move that caused the conflict. Recording the
    forced stop instead would charge the penalty to `stop` and teach agents to push on."""


class SampleEmitter:
    def __init__(self, spec: EmitterSpec, first_obs: AgentObs) -> None:
        self.spec = spec
        self.slots = spec.n_step + 1
        b, n = first_obs.status.shape
        self.batch, self.agents = b, n
        rec = AgentRecord.of(first_obs)
        self.rec = AgentRecord(*(np.zeros((self.slots, *a.shape), a.dtype) for a in rec))
        self.neighbors = np.zeros((self.slots, *first_obs.neighbors.shape), np.int16)
        self.action = np.zeros((self.slots, b, n), np.int8)
        self.greedy = np.zeros((self.slots, b, n), np.int8)
        self.reward = np.zeros((self.slots, b, n), np.float32)
        self.task_done = np.zeros((self.slots, b, n), np.bool_)
        self.on_goal = np.zeros((self.slots, b, n), np.bool_)
        """Whether the step of each slot ended with the agent on its goal (returns_end_on_goal)."""
        self.step = np.zeros(b, np.int64)  # steps executed in the current episode
        self._store_obs(np.arange(b), first_obs)

    def _store_obs(self, envs: np.ndarray, obs: AgentObs) -> None:
        slot = self.step[envs] % self.slots
        for ring, a in zip(self.rec, AgentRecord.of(obs), strict=True):
            ring[slot, envs] = a[envs]
        self.neighbors[slot, envs] = obs.neighbors[envs]

    # ----------------------------------------------------------------------------------------
    def add(
        self, res: StepResult, greedy: np.ndarray, final_greedy: np.ndarray | None
    ) -> tuple[EgoSamples | None, AltSamples | None]:
        """Record one executed step and return the samples it completes.

        greedy int [B, N]: greedy actions at the observations acted on (for `bootstrap_greedy`);
        final_greedy int [B, N]: greedy actions at `res.final_obs` (needed when an env ended).
        """
        spec, b_all = self.spec, np.arange(self.batch)
        slot = self.step % self.slots
        self.action[slot, b_all] = res.proposed if spec.learn_proposed else res.actions
        self.greedy[slot, b_all] = greedy
        self.reward[slot, b_all] = res.rewards
        self.task_done[slot, b_all] = False if res.task_done is None else res.task_done
        if spec.returns_end_on_goal:
            self.on_goal[slot, b_all] = _on_goal_after(res)
        parts: list[tuple[EgoSamples | None, AltSamples | None]] = []

        # Full windows: t = u - T, bootstrapping from (O^u, A^u) in the ring.
        full = np.flatnonzero(self.step >= spec.n_step)
        if full.size:
            u_slot = slot[full]
            boot_rec = self.rec.select(u_slot, full)
            boot_nb = self.neighbors[u_slot, full]
            ring_actions = self.greedy if spec.bootstrap_greedy else self.action
            boot_act = ring_actions[u_slot, full]
            steps = np.full(full.size, spec.n_step)
            discount = bootstrap_discount(steps, np.zeros(full.size, bool), spec.gamma)
            start = self.step[full] - spec.n_step
            parts.append(self._windows(full, start, steps, boot_rec, boot_nb, boot_act, discount))

        # Episodes that ended after this step: flush their open windows from the final obs.
        ended = np.flatnonzero(res.terminated | res.truncated)
        if ended.size:
            assert res.final_obs is not None and final_greedy is not None
            final = AgentRecord.of(res.final_obs)
            for b in ended:
                u = int(self.step[b])
                start = np.arange(max(0, u - spec.n_step + 1), u + 1)
                w = start.size
                envs = np.full(w, b)
                boot_rec = AgentRecord(*(np.repeat(a[b][None], w, 0) for a in final))
                boot_nb = np.repeat(res.final_obs.neighbors[b][None], w, 0)
                boot_act = np.repeat(final_greedy[b][None].astype(np.int8), w, 0)
                steps = u + 1 - start
                discount = bootstrap_discount(
                    steps, np.full(w, bool(res.terminated[b])), spec.gamma
                )
                parts.append(
                    self._windows(envs, start, steps, boot_rec, boot_nb, boot_act, discount)
                )

        self.step += 1
        self.step[ended] = 0
        self._store_obs(b_all, res.obs)
        egos = [p[0] for p in parts if p[0] is not None]
        alts = [p[1] for p in parts if p[1] is not None]
        return (concat(egos) if egos else None, concat(alts) if alts else None)

    # ----------------------------------------------------------------------------------------
    def _windows(
        self,
        envs: np.ndarray,
        start: np.ndarray,
        steps: np.ndarray,
        boot_rec: AgentRecord,
        boot_nb: np.ndarray,
        boot_act: np.ndarray,
        discount: np.ndarray,
    ) -> tuple[EgoSamples | None, AltSamples | None]:
        """Samples of R windows: envs, start step, length in steps, and their bootstrap
        records [R, N, ...], neighbour lists [R, N, K], actions [R, N], discounts [R]."""
        spec, t_len = self.spec, self.spec.n_step
        s_slot = start % self.slots
        rec = self.rec.select(s_slot, envs)  # [R, N, ...]
        act = self.action[s_slot, envs]  # [R, N]
        k = np.arange(t_len)
        r_slots = (start[:, None] + k[None, :]) % self.slots  # [R, T]
        rewards = self.reward[r_slots, envs[:, None]]  # [R, T, N]
        r, n = rewards.shape[0], self.agents
        # Steps of each (window, agent) that count, and its bootstrap discount: [R, N].
        agent_steps = np.repeat(steps[:, None], n, 1)
        agent_discount = np.repeat(discount[:, None], n, 1)
        if spec.lifelong:  # cut at the step that completes the agent's task
            done = self.task_done[r_slots, envs[:, None]] & (k[None, :] < steps[:, None])[..., None]
            cut = done.any(1)
            agent_steps = np.where(cut, done.argmax(1), agent_steps)
            agent_discount = np.where(cut, 0.0, agent_discount).astype(np.float32)
        if spec.returns_end_on_goal:  # cut after the first step that ends on the goal
            arrived = (
                self.on_goal[r_slots, envs[:, None]] & (k[None, :] < steps[:, None])[..., None]
            )
            cut = arrived.any(1)
            agent_steps = np.where(cut, arrived.argmax(1) + 1, agent_steps)
            agent_discount = np.where(cut, 0.0, agent_discount).astype(np.float32)
        rewards = np.where(k[None, :, None] < agent_steps[:, None, :], rewards, 0.0)
        if spec.team_reward:
            rewards = np.repeat(rewards.sum(-1, keepdims=True), self.agents, -1)
        # Returns per (window, agent): [R, N].
        flat = rewards.transpose(0, 2, 1).reshape(r * n, t_len)
        ret = n_step_return(flat, agent_steps.reshape(-1), spec.gamma).reshape(r, n)

        if spec.joint:
            ego = EgoSamples(
                obs=rec,
                action=act,
                ret=ret[:, 0].astype(np.float32),
                discount=discount,
                next_obs=boot_rec,
                next_action=boot_act,
            )
            return ego, None

        moving = rec.status == MOVING
        # IQL learns every agent, but not the empty slots of an episode with fewer agents than
        # the env has slots (their position is (-1, -1); docs/env.md, "Agent slots").
        ego_mask = rec.position[..., 0] >= 0 if spec.all_statuses else moving
        if spec.returns_end_on_goal and not spec.all_statuses:
            # An agent on its goal at t: no target ever bootstraps from its values (every
            # window reaching it was cut), and the shield holds it: nothing to learn there.
            ego_mask = ego_mask & (rec.goal_offset != 0).any(-1)
        w_idx, i_idx = np.nonzero(ego_mask)
        ego = EgoSamples(
            obs=rec.select(w_idx, i_idx),
            action=act[w_idx, i_idx],
            ret=ret[w_idx, i_idx],
            discount=agent_discount[w_idx, i_idx],
            next_obs=boot_rec.select(w_idx, i_idx),
            next_action=boot_act[w_idx, i_idx],
        )
        if not spec.altruistic:
            return ego, None

        nb = self.neighbors[s_slot, envs].astype(np.int64)  # [R, N, K]
        j_moving = moving[np.arange(r)[:, None, None], np.maximum(nb, 0)]
        pair = (nb >= 0) & j_moving
        w_idx, i_idx, k_idx = np.nonzero(pair)
        j_idx = nb[w_idx, i_idx, k_idx]
        pos = rec.position.astype(np.int64)
        next_pos = boot_rec.position.astype(np.int64)
        observed = (boot_nb[w_idx, i_idx] == j_idx[:, None]).any(-1)
        next_action = np.where(observed, boot_act[w_idx, i_idx], boot_act[w_idx, j_idx])
        alt = AltSamples(
            obs=rec.select(w_idx, j_idx),
            relative=(pos[w_idx, j_idx] - pos[w_idx, i_idx]).astype(np.int16),
            action=act[w_idx, i_idx],
            ret=ret[w_idx, j_idx],
            discount=agent_discount[w_idx, j_idx],
            next_obs=boot_rec.select(w_idx, j_idx),
            next_relative=(next_pos[w_idx, j_idx] - next_pos[w_idx, i_idx]).astype(np.int16),
            observed=observed,
            next_action=next_action.astype(np.int8),
        )
        return ego, alt


def _on_goal_after(res: StepResult) -> np.ndarray:
    """bool [B, N]: the agents standing on their goal after the step (goal offset (0, 0)), read
    from the final observation where an env ended (its `obs` is then the next episode's)."""
    offset = res.obs.goal_offset
    if res.final_obs is not None:
        ended = res.terminated | res.truncated
        offset = np.where(ended[:, None, None], res.final_obs.goal_offset, offset)
    return (offset == 0).all(-1)
