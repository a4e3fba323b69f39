"""The T-step sample emitter against a hand-written episode (Acme-style golden transitions).

Two agents, T = 2, gamma = 1. Observation ids are written into the 1x1 view (view = t) and
positions are (agent, t), so every stored record names its agent and time.

  t  status A/B        A sees B?  B sees A?  actions A/B  rewards A/B
  0  moving/moving     yes        yes        3 / 1        -1 / -1
  1  moving/moving     yes        yes        3 / 5        -1 /  0   (B starts loading)
  2  moving/loading    no         yes        0 / 5        -1 /  0
  3  moving/loading    yes        yes        2 / 5        -1 /  0   then truncated (or terminated)
  4  final observation: moving/loading, both see each other; greedy actions there 1 / 5
"""

from __future__ import annotations

import numpy as np
import pytest

from poaql_dist.env.batched import AgentObs, StepResult
from poaql_dist.env.rules import LOADING, MOVING, STOP
from poaql_dist.learning.emitter import EmitterSpec, SampleEmitter

STATUS = {
    0: (MOVING, MOVING),
    1: (MOVING, MOVING),
    2: (MOVING, LOADING),
    3: (MOVING, LOADING),
    4: (MOVING, LOADING),
}
SEES = {0: (True, True), 1: (True, True), 2: (False, True), 3: (True, True), 4: (True, True)}
ACTIONS = {0: (3, 1), 1: (3, 5), 2: (0, 5), 3: (2, 5)}
REWARDS = {0: (-1, -1), 1: (-1, 0), 2: (-1, 0), 3: (-1, 0)}
FINAL_GREEDY = np.array([[1, 5]])


def obs_at(t: int, episode: int = 0) -> AgentObs:
    tid = t + 10 * episode
    sees = SEES[t]
    return AgentObs(
        view=np.full((1, 2, 1, 1), tid, np.uint8),
        obstacle_history=np.zeros((1, 2, 2, 1), np.uint8),
        action_history=np.zeros((1, 2, 1), np.int8),
        goal_offset=np.ones((1, 2, 2), np.int16),
        status=np.array([STATUS[t]], np.int8),
        position=np.array([[[0, tid], [1, tid]]], np.int16),
        valid=np.ones((1, 2, 6), bool),
        goal_dist=np.full((1, 2, 5), 2, np.int16),
        neighbors=np.array([[[1 if sees[0] else -1], [0 if sees[1] else -1]]], np.int16),
    )


def step(t: int, end: str | None = None, episode: int = 0) -> StepResult:
    ended = end is not None
    return StepResult(
        obs=obs_at(0, episode + 1) if ended else obs_at(t + 1, episode),
        rewards=np.array([REWARDS[t]], np.float32),
        terminated=np.array([end == "terminated"]),
        truncated=np.array([end == "truncated"]),
        actions=np.array([ACTIONS[t]], np.int8),
        proposed=np.array([ACTIONS[t]], np.int8),
        final_obs=obs_at(t + 1, episode) if ended else None,
        episodes=[],
        conflict_passes=np.zeros(1, np.int32),
    )


def ego_rows(ego):
    """(agent, t, ret, discount, next t, next action) per egoistic sample."""
    if ego is None:
        return set()
    return {
        (int(p[0]), int(p[1]), float(r), float(d), int(n[1]), int(a))
        for p, r, d, n, a in zip(
            ego.obs.position,
            ego.ret,
            ego.discount,
            ego.next_obs.position,
            ego.next_action,
            strict=True,
        )
    }


def alt_rows(alt):
    """(observer i, neighbour j, t, ret_j, discount, observed, next t, next action, rel) per pair."""
    if alt is None:
        return set()
    rows = set()
    for k in range(alt.ret.shape[0]):
        j, t = (int(v) for v in alt.obs.position[k])
        i = j - int(alt.relative[k][0])
        rows.add(
            (
                i,
                j,
                t,
                float(alt.ret[k]),
                float(alt.discount[k]),
                bool(alt.observed[k]),
                int(alt.next_obs.position[k][1]),
                int(alt.next_action[k]),
                int(alt.next_relative[k][0]),
            )
        )
    return rows


def run(end: str):
    em = SampleEmitter(EmitterSpec(n_step=2, gamma=1.0, radius=4), obs_at(0))
    out = []
    for t in range(4):
        res = step(t, end if t == 3 else None)
        greedy = np.zeros((1, 2), np.int8)
        out.append(em.add(res, greedy, FINAL_GREEDY if t == 3 else None))
    return em, out


def test_nothing_before_t_plus_T():
    _, out = run("truncated")
    assert out[0] == (None, None)
    assert out[1] == (None, None)


def test_full_window_at_step_two():
    _, out = run("truncated")
    ego, alt = out[2]
    # Window t=0: both moving; bootstrap from O^2 with the actions executed at t=2.
    assert ego_rows(ego) == {(0, 0, -2.0, 1.0, 2, 0), (1, 0, -1.0, 1.0, 2, 5)}
    assert alt_rows(alt) == {
        # A observes B at 0; B left A's view at 2 -> eq. 5 with B's own action at 2.
        (0, 1, 0, -1.0, 1.0, False, 2, 5, 1),
        # B observes A at 0 and still at 2 -> eq. 4 with B's (the observer's) action at 2.
        (1, 0, 0, -2.0, 1.0, True, 2, 5, -1),
    }


def test_window_whose_neighbour_starts_loading():
    _, out = run("truncated")
    ego, alt = out[3][0], out[3][1]
    rows = ego_rows(ego)
    # Window t=1 (full): B's rewards 0, 0; its bootstrap record shows it loading (masked later).
    assert (0, 1, -2.0, 1.0, 3, 2) in rows and (1, 1, 0.0, 1.0, 3, 5) in rows
    assert (0, 1, 1, 0.0, 1.0, True, 3, 2, 1) in alt_rows(alt)
    assert (1, 0, 1, -2.0, 1.0, True, 3, 5, -1) in alt_rows(alt)


def test_truncation_flushes_shorter_windows_with_bootstrap():
    _, out = run("truncated")
    ego, alt = out[3]
    flushed = {r for r in ego_rows(ego) if r[1] >= 2}
    # t=2: two steps left (-1, -1); t=3: one step (-1). B is loading: no egoistic sample.
    # Both bootstrap from the final observation with the greedy action there.
    assert flushed == {(0, 2, -2.0, 1.0, 4, 1), (0, 3, -1.0, 1.0, 4, 1)}
    pairs = {r for r in alt_rows(alt) if r[2] >= 2}
    # A sees nobody at 2, and B is loading from 2 on, so only B's pairs about A remain.
    assert pairs == {(1, 0, 2, -2.0, 1.0, True, 4, 5, -1), (1, 0, 3, -1.0, 1.0, True, 4, 5, -1)}
    assert len(ego_rows(ego)) == 4 and len(alt_rows(alt)) == 4


def test_termination_zeroes_the_bootstrap():
    _, out = run("terminated")
    ego, _ = out[3]
    flushed = {r for r in ego_rows(ego) if r[1] >= 2}
    assert flushed == {(0, 2, -2.0, 0.0, 4, 1), (0, 3, -1.0, 0.0, 4, 1)}
    # The full window t=1 ended before the termination: it keeps its bootstrap.
    assert (0, 1, -2.0, 1.0, 3, 2) in ego_rows(ego)


def test_no_window_spans_two_episodes():
    em, _ = run("truncated")
    # Next episode (ids 10, 11, ...): windows open again only from its own step T on.
    assert em.add(step(0, episode=1), np.zeros((1, 2), np.int8), None) == (None, None)
    assert em.add(step(1, episode=1), np.zeros((1, 2), np.int8), None) == (None, None)
    ego, _ = em.add(step(2, episode=1), np.zeros((1, 2), np.int8), None)
    assert {r[1] for r in ego_rows(ego)} == {10}
    assert {r[4] for r in ego_rows(ego)} == {12}


@pytest.mark.parametrize("team", [False, True])
def test_team_reward_and_all_statuses_for_iql(team):
    spec = EmitterSpec(
        n_step=2, gamma=1.0, radius=4, team_reward=team, all_statuses=True, altruistic=False
    )
    em = SampleEmitter(spec, obs_at(0))
    for t in range(2):
        em.add(step(t), np.zeros((1, 2), np.int8), None)
    ego, alt = em.add(step(2), np.zeros((1, 2), np.int8), None)
    assert alt is None
    rets = {int(p[0]): float(r) for p, r in zip(ego.obs.position, ego.ret, strict=True)}
    assert rets == ({0: -3.0, 1: -3.0} if team else {0: -2.0, 1: -1.0})


def test_joint_samples_for_vdn():
    spec = EmitterSpec(
        n_step=2, gamma=1.0, radius=4, team_reward=True, altruistic=False, joint=True
    )
    em = SampleEmitter(spec, obs_at(0))
    for t in range(2):
        em.add(step(t), np.zeros((1, 2), np.int8), None)
    ego, _ = em.add(step(2), np.zeros((1, 2), np.int8), None)
    assert ego.action.shape == (1, 2) and ego.ret.tolist() == [-3.0]
    assert ego.next_action.tolist() == [[0, 5]]


@pytest.mark.parametrize("learn_proposed", [False, True])
def test_penalty_mode_learns_the_proposed_action(learn_proposed):
    """Under `penalty` the sample's action is the move that was penalised, not the forced stop;
    under `bans` it is the executed (resolved) action."""
    spec = EmitterSpec(
        n_step=1, gamma=1.0, radius=4, all_statuses=True, altruistic=False,
        learn_proposed=learn_proposed,
    )  # fmt: skip
    em = SampleEmitter(spec, obs_at(0))
    forced = step(0)._replace(
        actions=np.array([[STOP, STOP]], np.int8), proposed=np.array([[3, 1]], np.int8)
    )
    em.add(forced, np.zeros((1, 2), np.int8), None)
    ego, _ = em.add(step(1), np.zeros((1, 2), np.int8), None)
    by_agent = {int(p[0]): int(a) for p, a in zip(ego.obs.position, ego.action, strict=True)}
    assert by_agent == ({0: 3, 1: 1} if learn_proposed else {0: STOP, 1: STOP})


def test_emitter_spec_learns_proposals_only_in_penalty_mode():
    from poaql_dist.config import load_config
    from poaql_dist.learning.methods import emitter_spec

    for method, mode in [
        ("poaql", "bans"),
        ("iql-penalty", "penalty"),
        ("poaql-penalty", "penalty"),
    ]:
        cfg = load_config(None, [f"train.method={method}", f"env.conflict_mode={mode}"])
        assert emitter_spec(cfg).learn_proposed is (mode == "penalty")


@pytest.mark.parametrize("lifelong", [False, True])
def test_lifelong_returns_end_with_the_agent_task(monkeypatch, lifelong):
    # The table above, lifelong: B's second load (step 2) completes its task and B is moving
    # again at once, bound for a new goal, so step 2 pays B -1 and B moves at t = 3.
    monkeypatch.setitem(STATUS, 3, (MOVING, MOVING))
    monkeypatch.setitem(STATUS, 4, (MOVING, MOVING))
    monkeypatch.setitem(REWARDS, 2, (-1, -1))
    monkeypatch.setitem(REWARDS, 3, (-1, -1))
    em = SampleEmitter(EmitterSpec(n_step=2, gamma=1.0, radius=4, lifelong=lifelong), obs_at(0))
    egos, alts = set(), set()
    for t in range(4):
        res = step(t, "truncated" if t == 3 else None)._replace(
            task_done=np.array([[False, t == 2]])
        )
        ego, alt = em.add(res, np.zeros((1, 2), np.int8), FINAL_GREEDY if t == 3 else None)
        egos |= ego_rows(ego)
        alts |= alt_rows(alt)
    b_rows = sorted(r for r in egos if r[0] == 1)
    # (agent, t, ret, discount, next t, next action). t = 1: the window [1, 2] holds the step
    # that completes B's task; lifelong cuts it there: the return is R^1 = 0 alone (step 2's
    # -1 is the next task's) and there is no bootstrap. One-shot readings of the same stream
    # would charge the -1 and bootstrap from t = 3. t = 3 starts the new task.
    cut = (1, 1, 0.0, 0.0, 3, 5) if lifelong else (1, 1, -1.0, 1.0, 3, 5)
    assert b_rows == [(1, 0, -1.0, 1.0, 2, 5), cut, (1, 3, -1.0, 1.0, 4, 5)]
    # A's own returns never cut: its task goes on.
    assert sorted(r[1:4] for r in egos if r[0] == 0) == [
        (0, -2.0, 1.0), (1, -2.0, 1.0), (2, -2.0, 1.0), (3, -1.0, 1.0)
    ]  # fmt: skip
    # A's altruistic samples about B (i = 0, j = 1) use B's returns, cut the same way.
    about_b = sorted((r[2], r[3], r[4]) for r in alts if (r[0], r[1]) == (0, 1))
    assert about_b == [
        (0, -1.0, 1.0),
        (1, 0.0, 0.0) if lifelong else (1, -1.0, 1.0),
        (3, -1.0, 1.0),
    ]
