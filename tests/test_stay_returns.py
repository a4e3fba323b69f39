"""One-shot `stay`: returns that end on the goal (`train.returns_end_on_goal`, docs/learning.md
"One-shot stay"), against a hand-written stream.

Two agents, T = 2, gamma = 1, both moving throughout (no loading under `stay`), each in the
other's view. Agent A never reaches its goal; agent B arrives at step 1, is pushed off at
step 3 and is back at step 4; the episode is truncated after step 4. Observation ids are the
1x1 view (view = t); positions are (agent, t).

  obs t   B on its goal?   rewards of step t  A / B
  0       no               -1 / -1
  1       no               -1 /  0   (B arrives)
  2       yes              -1 /  0
  3       yes              -1 / -1   (B pushed off)
  4       no               -1 /  0   (B back), then truncated
  5       yes              final observation, greedy actions there 1 / 4
"""

from __future__ import annotations

import numpy as np
import pytest

from poaql_dist.chunks import validation
from poaql_dist.config import ConfigError, load_config
from poaql_dist.env.batched import AgentObs, StepResult
from poaql_dist.env.rules import MOVING
from poaql_dist.learning.emitter import EmitterSpec, SampleEmitter
from poaql_dist.learning.methods import emitter_spec
from poaql_dist.learning.rollout import Rollout

B_ON_GOAL = {0: False, 1: False, 2: True, 3: True, 4: False, 5: True}
B_REWARD = {0: -1.0, 1: 0.0, 2: 0.0, 3: -1.0, 4: 0.0}
ACTIONS = {0: (3, 1), 1: (3, 0), 2: (0, 4), 3: (2, 0), 4: (1, 1)}
FINAL_GREEDY = np.array([[1, 4]], np.int8)


def obs_at(t: int) -> AgentObs:
    b_offset = (0, 0) if B_ON_GOAL[t] else (1, 0)
    return AgentObs(
        view=np.full((1, 2, 1, 1), t, np.uint8),
        obstacle_history=np.zeros((1, 2, 2, 1), np.uint8),
        action_history=np.zeros((1, 2, 1), np.int8),
        goal_offset=np.array([[[2, 1], b_offset]], np.int16),
        status=np.array([[MOVING, MOVING]], np.int8),
        position=np.array([[[0, t], [1, t]]], np.int16),
        valid=np.ones((1, 2, 6), bool),
        goal_dist=np.array([[[3] * 5, [0 if B_ON_GOAL[t] else 1] * 5]], np.int16),
        neighbors=np.array([[[1], [0]]], np.int16),
    )


def step(t: int) -> StepResult:
    ended = t == 4
    return StepResult(
        obs=obs_at(0) if ended else obs_at(t + 1),  # auto-reset: the next episode's first
        rewards=np.array([[-1.0, B_REWARD[t]]], np.float32),
        terminated=np.array([False]),
        truncated=np.array([ended]),
        actions=np.array([ACTIONS[t]], np.int8),
        proposed=np.array([ACTIONS[t]], np.int8),
        final_obs=obs_at(5) if ended else None,
        episodes=[],
        conflict_passes=np.zeros(1, np.int32),
    )


def play(cut: bool) -> tuple[set, set]:
    """(agent, t, ret, discount, next t, next action) per egoistic sample, and (i, j, t, ret_j,
    discount, next t) per pair."""
    em = SampleEmitter(
        EmitterSpec(n_step=2, gamma=1.0, radius=4, returns_end_on_goal=cut), obs_at(0)
    )
    egos, alts = set(), set()
    for t in range(5):
        ego, alt = em.add(step(t), np.zeros((1, 2), np.int8), FINAL_GREEDY if t == 4 else None)
        if ego is not None:
            for p, r, d, n, a in zip(
                ego.obs.position, ego.ret, ego.discount, ego.next_obs.position, ego.next_action,
                strict=True,
            ):  # fmt: skip
                egos.add((int(p[0]), int(p[1]), float(r), float(d), int(n[1]), int(a)))
        if alt is not None:
            for k in range(alt.ret.shape[0]):
                j, tj = (int(v) for v in alt.obs.position[k])
                i = j - int(alt.relative[k][0])
                nt = int(alt.next_obs.position[k][1])
                alts.add((i, j, tj, float(alt.ret[k]), float(alt.discount[k]), nt))
    return egos, alts


def test_without_the_cut_an_agent_on_its_goal_bootstraps_on():
    egos, _ = play(cut=False)
    assert sorted(r for r in egos if r[0] == 1) == [
        (1, 0, -1.0, 1.0, 2, 4),  # bootstraps from B on its goal at t = 2
        (1, 1, 0.0, 1.0, 3, 0),
        (1, 2, -1.0, 1.0, 4, 1),
        (1, 3, -1.0, 1.0, 5, 4),  # flushed at the truncation: n = 2, from the final obs
        (1, 4, 0.0, 1.0, 5, 4),  # n = 1
    ]


def test_returns_end_at_the_first_step_on_the_goal():
    egos, alts = play(cut=True)
    # B: the window from t = 0 ends with step 1 (its arrival, reward 0 counted), no bootstrap;
    # t = 1 ends at once; t = 2 and 3 start on the goal: no egoistic sample; t = 4 (pushed
    # off at step 3) ends with its return at step 4.
    assert sorted(r for r in egos if r[0] == 1) == [
        (1, 0, -1.0, 0.0, 2, 4),
        (1, 1, 0.0, 0.0, 3, 0),
        (1, 4, 0.0, 0.0, 5, 4),
    ]
    # A never arrives: its samples are those without the cut.
    assert sorted(r[1:4] for r in egos if r[0] == 0) == [
        (0, -2.0, 1.0), (1, -2.0, 1.0), (2, -2.0, 1.0), (3, -2.0, 1.0), (4, -1.0, 1.0)
    ]  # fmt: skip
    # A's pairs about B keep B on its goal as j (pushing it off is what they learn) and end
    # with B's returns: at t = 3 A pushed B off, which costs B one step before it is back.
    assert sorted(r[2:5] for r in alts if (r[0], r[1]) == (0, 1)) == [
        (0, -1.0, 0.0), (1, 0.0, 0.0), (2, 0.0, 0.0), (3, -1.0, 0.0), (4, 0.0, 0.0)
    ]  # fmt: skip
    # B's pairs about A are A's uncut returns.
    assert sorted(r[2:5] for r in alts if (r[0], r[1]) == (1, 0)) == [
        (0, -2.0, 1.0), (1, -2.0, 1.0), (2, -2.0, 1.0), (3, -2.0, 1.0), (4, -1.0, 1.0)
    ]  # fmt: skip


STAY = ["env.goal_rule=stay", "env.tasks=one_shot"]


def test_the_key_is_one_shot_stay_only_and_per_agent():
    assert emitter_spec(load_config(None, STAY)).returns_end_on_goal is False
    assert emitter_spec(
        load_config(None, [*STAY, "train.returns_end_on_goal=true"])
    ).returns_end_on_goal
    with pytest.raises(ConfigError, match=r"needs env\.goal_rule=stay and env\.tasks=one_shot"):
        load_config(None, ["train.returns_end_on_goal=true"])
    with pytest.raises(ConfigError, match="got stay and lifelong"):
        load_config(
            None, ["env.goal_rule=stay", "env.tasks=lifelong", "train.returns_end_on_goal=true"]
        )
    with pytest.raises(ConfigError, match="learns the team reward"):
        load_config(None, [*STAY, "train.method=iql-team", "train.returns_end_on_goal=true"])


SMALL = [
    "env.height=8",
    "env.width=8",
    "env.density=0.0",
    "env.num_agents=12",
    "env.max_steps=20",
    "train.num_envs=2",
    "train.epsilon_start=0.5",
]


def test_real_stay_play_never_bootstraps_from_an_agent_on_its_goal():
    cfg = load_config(None, [*STAY, "train.returns_end_on_goal=true", *SMALL])
    chunk = Rollout(cfg).collect(40, 0.5)
    ego, alt = chunk.ego, chunk.alt
    assert ego is not None and alt is not None
    # No egoistic sample starts on the goal; a pair's j may stand on it.
    assert (ego.obs.goal_offset != 0).any(-1).all()
    assert (alt.obs.goal_offset == 0).all(-1).any()
    # A window that ends on the goal never bootstraps: its discount is 0.
    for s in (ego, alt):
        ends_on_goal = (s.next_obs.goal_offset == 0).all(-1)
        assert ends_on_goal.any() and (s.discount[ends_on_goal] == 0).all()
        assert (s.discount[~ends_on_goal] > 0).any()
    # A cut at an arrival whose agent is pushed off again before the window ends has
    # discount 0 and an off-goal next_obs; the replay's checks take it (the Ray path).
    cut_off_goal = (ego.discount == 0) & (ego.next_obs.goal_offset != 0).any(-1)
    assert cut_off_goal.any()
    validation.check_chunk(validation.limits_of(cfg), chunk)
    # Without the key that sample could only be a termination, which the checks refuse.
    plain = load_config(None, [*STAY, *SMALL])
    with pytest.raises(validation.Rejected, match="terminal"):
        validation.check_chunk(validation.limits_of(plain), chunk)
