"""Conflict mode `pibt` (CS-PIBT, docs/env.md): PIBT with priority inheritance and
backtracking over each agent's own ranking, on hand-drawn cases with exact outcomes."""

from __future__ import annotations

import numpy as np
import pytest

from poaql_dist.env.batched import WarehouseEnv, fixed_source
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.conflicts import find_conflicts, resolve_bans, resolve_pibt
from poaql_dist.env.rules import DOWN, IDLE, LEFT, LOAD, LOADING, MOVING, RIGHT, STOP, UP
from poaql_dist.policies.selection import rank_actions
from tests.drawing import instance
from tests.test_conflicts import rankings, setup


def test_head_on_in_a_corridor_the_lower_priority_agent_backs_off():
    # Bans: the swap bans one move at random, then the stop it falls back on conflicts with
    # the other's move and one of the two is banned again: both stop in some draws (a step
    # lost to deference), one backs off in others.
    pos, status, valid, shape = setup(". A B .")
    rank = rankings([RIGHT, STOP, LEFT], [LEFT, STOP, RIGHT])
    seen = set()
    for seed in range(200):
        res = resolve_bans(pos, status, valid, rank[:, 0], rank, shape, rng_state=seed)
        seen.add(tuple(res.actions.tolist()))
    assert seen == {(STOP, STOP), (RIGHT, RIGHT), (LEFT, LEFT)}
    # PIBT: the higher priority keeps its move and pushes the other, which may not swap into
    # the pusher's cell nor stay in the cell the pusher reserved: it backs off.
    a_first = resolve_pibt(pos, status, valid, rank, shape, tiebreak=np.array([0.9, 0.1]))
    assert a_first.actions.tolist() == [RIGHT, RIGHT]
    b_first = resolve_pibt(pos, status, valid, rank, shape, tiebreak=np.array([0.1, 0.9]))
    assert b_first.actions.tolist() == [LEFT, LEFT]
    assert a_first.passes == b_first.passes == 0


def test_push_chain():
    # A pushes B, B (which wanted to stay) pushes C into the free cell: all three move.
    pos, status, valid, shape = setup("A B C .")
    rank = rankings([RIGHT, STOP], [STOP, RIGHT, LEFT], [STOP, RIGHT, LEFT])
    res = resolve_pibt(pos, status, valid, rank, shape, tiebreak=np.array([0.9, 0.5, 0.1]))
    assert res.actions.tolist() == [RIGHT, RIGHT, RIGHT]
    # Bans keeps B and C where they are and stops A.
    bans = resolve_bans(pos, status, valid, rank[:, 0], rank, shape, rng_state=0)
    assert bans.actions.tolist() == [STOP, STOP, STOP]


def test_backtracking_when_the_pushed_agent_is_boxed_in():
    # B cannot leave (walls, and A's cell would be a swap): A backtracks to its next choice.
    pos, status, valid, shape = setup(
        """
        A B #
        . # #
        """
    )
    rank = rankings([RIGHT, DOWN, STOP], [LEFT, STOP])
    res = resolve_pibt(pos, status, valid, rank, shape, tiebreak=np.array([0.9, 0.1]))
    assert res.actions.tolist() == [DOWN, STOP]
    assert find_conflicts(pos, res.actions, shape) == []


def test_loading_agents_and_agents_about_to_load_are_never_pushed():
    pos, status, valid, shape = setup("A B C .", statuses={"B": LOADING}, on_goal="C")
    rank = rankings([RIGHT, STOP], [LOAD], [LOAD, RIGHT])
    res = resolve_pibt(pos, status, valid, rank, shape, tiebreak=np.array([0.9, 0.5, 0.1]))
    assert res.actions.tolist() == [STOP, LOAD, LOAD]


def test_idle_agents_plan_after_moving_ones():
    # The idle agent I has the larger tie-break but plans last: A's move wins the free cell.
    pos, status, valid, shape = setup("A . B", statuses={"B": IDLE})
    rank = rankings([RIGHT, STOP], [LEFT, STOP])
    res = resolve_pibt(pos, status, valid, rank, shape, tiebreak=np.array([0.1, 0.9]))
    assert res.actions.tolist() == [RIGHT, STOP]


def test_an_idle_agent_keeps_its_cell_unless_pushed():
    # I (idle) ranks a move into the free cell first; PIBT's idle agents stay: it stops.
    pos, status, valid, shape = setup(". I . #", statuses={"I": IDLE})
    rank = rankings([RIGHT, LEFT, STOP])
    res = resolve_pibt(pos, status, valid, rank, shape, tiebreak=np.array([0.5]))
    assert res.actions.tolist() == [STOP]
    # Pushed, it takes its ranked moves in order: RIGHT first (LEFT would be a swap).
    pos, status, valid, shape = setup("A I . #", statuses={"I": IDLE})
    rank = rankings([RIGHT, STOP], [LEFT, RIGHT, STOP])
    res = resolve_pibt(pos, status, valid, rank, shape, tiebreak=np.array([0.9, 0.1]))
    assert res.actions.tolist() == [RIGHT, RIGHT]


def _lead_case():
    # A (priority 0.9) and B (0.1) both rank stop first; A's goal is two cells right.
    pos, status, valid, shape = setup(". A . . B")
    rank = rankings([STOP, LEFT, RIGHT], [STOP, LEFT, RIGHT])
    maps = np.full((2, *shape), -1, dtype=np.int16)
    maps[0, 0] = [3, 2, 1, 0, 1]  # A's goal at (0, 3)
    maps[1, 0] = [0, 1, 2, 3, 4]  # B's goal at (0, 0)
    return pos, status, valid, rank, shape, maps


def test_pibt_lead_moves_the_first_agent_by_distance():
    pos, status, valid, rank, shape, maps = _lead_case()
    tiebreak = np.array([0.9, 0.1])
    plain = resolve_pibt(pos, status, valid, rank, shape, tiebreak=tiebreak)
    assert plain.actions.tolist() == [STOP, STOP]
    lead = resolve_pibt(
        pos, status, valid, rank, shape, tiebreak=tiebreak, goal_maps=maps, lead=True
    )
    assert lead.actions.tolist() == [RIGHT, STOP]  # only the first agent leaves its ranking
    swapped = resolve_pibt(
        pos, status, valid, rank, shape, np.array([0.1, 0.9]), goal_maps=maps, lead=True
    )
    assert swapped.actions.tolist() == [STOP, LEFT]


def test_pibt_lead_in_the_env_follows_the_config():
    inst = instance(
        """
        . A . . B
        """,
        {"A": (0, 3), "B": (0, 0)},
    )

    class StopFirst:
        def act(self, env, obs):
            values = np.where(obs.valid, 0.0, -np.inf)
            values[..., STOP] = 1.0
            return rank_actions(values, obs.valid)

    trails = {}
    for lead in (False, True):
        cfg = EnvConfig(
            height=1, width=5, num_agents=2, conflict_mode="pibt", pibt_lead=lead, max_steps=8
        )
        env = WarehouseEnv(cfg, batch=1, source=fixed_source([inst]), autoreset=False)
        obs = env.reset(0)
        first = int(np.argmax(env.tiebreak[0]))
        start = env.pos[0, first].tolist()
        obs = env.step(*StopFirst().act(env, obs)).obs
        trails[lead] = (first, start, env.pos[0, first].tolist())
    first, start, after = trails[False]
    assert after == start  # everyone stops
    first, start, after = trails[True]
    goal = (0, 3) if first == 0 else (0, 0)
    assert abs(after[1] - goal[1]) == abs(start[1] - goal[1]) - 1


class DistanceGreedy:
    """Ranks by the BFS distance to the goal (load first where valid): a deterministic
    stand-in for a learned ranking."""

    def act(self, env, obs):
        d = obs.goal_dist.astype(np.float64)
        values = np.full(obs.valid.shape, -np.inf)
        values[..., :5] = np.where(d >= 0, -d, -np.inf)
        values[..., LOAD] = 1.0
        return rank_actions(values, obs.valid)


def play(picture: str, goals: dict, mode: str, steps: int, seed: int = 0, **pibt_flags):
    inst = instance(picture, goals)
    cfg = EnvConfig(
        height=inst.height,
        width=inst.width,
        num_agents=inst.num_agents,
        conflict_mode=mode,
        max_steps=steps,
        **pibt_flags,
    )
    env = WarehouseEnv(cfg, batch=1, source=fixed_source([inst]), autoreset=False)
    obs = env.reset(seed)
    policy = DistanceGreedy()
    trail = [env.pos[0].tolist()]
    rewards = []
    for _ in range(steps):
        if env.done.all():
            break
        res = env.step(*policy.act(env, obs))
        trail.append(env.pos[0].tolist())
        rewards.append(res.rewards[0].tolist())
        obs = res.obs
    return env, trail, rewards


# A (0,0) -> (0,1) and B (0,1) -> (0,0) on a 2 x 2 ring.
SWAP = """
A B
. .
"""
SWAP_GOALS = {"A": (0, 1), "B": (0, 0)}


def test_swap_through_a_side_cell_bans_also_clears_it():
    # On a ring bans clear it too: after stop is banned, the next choice steps aside.
    env, _, _ = play(SWAP, SWAP_GOALS, "bans", 20)
    assert env.status[0].tolist() == [IDLE, IDLE]


# A corridor with one pocket near each end; A and B start at the two ends, each bound for
# the other's start.
CORRIDOR = """
# . # # . #
A . . . . B
"""
CORRIDOR_GOALS = {"A": (1, 5), "B": (1, 0)}
# A has the priority: it pushes B back into the pocket at (0, 4), passes, and B comes out.
A_PASSES = [
    [[1, 0], [1, 5]],
    [[1, 1], [1, 4]],
    [[1, 2], [1, 3]],
    [[1, 3], [1, 4]],
    [[1, 4], [0, 4]],
    [[1, 5], [1, 4]],
    [[1, 5], [1, 3]],
    [[1, 5], [1, 2]],
    [[1, 5], [1, 1]],
    [[1, 5], [1, 0]],
]


def test_corridor_bans_defer_pibt_clears_in_twelve_steps():
    bans, pibt = [], []
    for seed in range(30):
        env, _, _ = play(CORRIDOR, CORRIDOR_GOALS, "bans", 80, seed)
        assert env.status[0].tolist() == [IDLE, IDLE]
        bans.append(int(env.t[0]))
        env, trail, _ = play(CORRIDOR, CORRIDOR_GOALS, "pibt", 80, seed)
        assert env.status[0].tolist() == [IDLE, IDLE]
        pibt.append(int(env.t[0]))
        if trail[3] == A_PASSES[3]:
            assert trail[: len(A_PASSES)] == A_PASSES
    # Under bans the two defer to each other at random (one backs off a step, both stop, or
    # they meet again): longer in most draws, up to 46 steps in these 30.
    assert pibt == [12] * 30
    assert min(bans) == 12 and sum(b > 12 for b in bans) >= 25 and max(bans) >= 40


def test_swap_through_a_side_cell_pibt_exact_positions():
    # Which agent has the priority depends on the seed (the env's generator, per episode);
    # each way is exact: the pushed agent steps down, goes round the ring onto its goal.
    a_pushes = [[[0, 0], [0, 1]], [[0, 1], [1, 1]], [[0, 1], [1, 0]], [[0, 1], [0, 0]]]
    b_pushes = [[[0, 0], [0, 1]], [[1, 0], [0, 0]], [[1, 1], [0, 0]], [[0, 1], [0, 0]]]
    seen = []
    for seed in range(20):
        env, trail, _ = play(SWAP, SWAP_GOALS, "pibt", 20, seed)
        assert trail[:4] in (a_pushes, b_pushes)
        seen.append(trail[:4] == a_pushes)
        assert env.status[0].tolist() == [IDLE, IDLE]
        assert env.cost[0].tolist() in ([1, 3], [3, 1])
    assert any(seen) and not all(seen)


def test_swap_through_a_side_cell_pibt_rewards():
    for seed in range(20):
        env, trail, rewards = play(SWAP, SWAP_GOALS, "pibt", 20, seed)
        if trail[1] == [[0, 1], [1, 1]]:
            break
    else:
        pytest.fail("no seed gave A the priority")
    # Step 1: A reaches its goal (still moving: -1), B steps aside (-1). Steps 2-4: A loads
    # (0, loading, then idle); B goes round (-1, -1) and starts loading at step 4 (0).
    assert rewards[:4] == [[-1.0, -1.0], [0.0, -1.0], [0.0, -1.0], [0.0, 0.0]]
    assert env.status[0].tolist() == [IDLE, IDLE]


# PIBT with swap (env.pibt_swap). A junction at (1, 1) with a dead end at (1, 2), A's goal.
POCKET = """
# . # #
. A B #
# . # #
"""
# BFS distances to (1, 2) (A's goal) and to (1, 0) (B's, when B is moving).
TO_POCKET = [[-1, 2, -1, -1], [2, 1, 0, -1], [-1, 2, -1, -1]]
TO_EXIT = [[-1, 2, -1, -1], [0, 1, 2, -1], [-1, 2, -1, -1]]


@pytest.mark.parametrize("b_status", ["idle", "moving"])
def test_pibt_swap_steps_back_and_pulls_the_agent_out_of_a_dead_end(b_status):
    # A ranks its goal first; B stands on it, in a dead end, idle or moving out (it ranks the
    # exit, A's cell, first). Plain PIBT: B cannot leave (the only exit is a swap with A), so
    # A backtracks to its next choice, stop, every step: nobody ever moves. With the swap, A
    # steps back from its goal (its cells farthest from the goal first: up, down and left tie
    # at 2, in its ranking's order) and pulls B after it into the junction.
    pos, status, valid, shape = setup(POCKET, statuses={"B": IDLE} if b_status == "idle" else {})
    rank = rankings([RIGHT, STOP, UP, DOWN, LEFT], [LEFT, STOP])
    maps = np.array([TO_POCKET, TO_POCKET if b_status == "idle" else TO_EXIT], dtype=np.int16)
    tiebreak = np.array([0.9, 0.1])
    plain = resolve_pibt(pos, status, valid, rank, shape, tiebreak, goal_maps=maps)
    assert plain.actions.tolist() == [STOP, STOP]
    swap = resolve_pibt(pos, status, valid, rank, shape, tiebreak, goal_maps=maps, swap=True)
    assert swap.actions.tolist() == [UP, LEFT]
    assert swap.passes == 0 and find_conflicts(pos, swap.actions, shape) == []


def test_pibt_swap_by_ranking_still_swaps_head_on():
    # The pocket with B moving out, ranking A's cell first: a head-on meeting, so the
    # ranking test (env.pibt_swap_test: ranking) swaps as the distance test does.
    pos, status, valid, shape = setup(POCKET)
    rank = rankings([RIGHT, STOP, UP, DOWN, LEFT], [LEFT, STOP])
    maps = np.array([TO_POCKET, TO_EXIT], dtype=np.int16)
    res = resolve_pibt(
        pos, status, valid, rank, shape, np.array([0.9, 0.1]), maps, swap=True, swap_ranked=True
    )
    assert res.actions.tolist() == [UP, LEFT]


def test_pibt_swap_by_ranking_lets_an_agent_that_is_leaving_go():
    # The jam of warehouse_large (docs/env.md, PIBT mode), drawn small. A follows B east; A's
    # goal is the dead end (1, 3) past B; B's distance map says west (its goal is (1, 0)),
    # but its ranking (learned, guided, a plan) sends it east. The distance test reads the
    # maps: a swap is required (the corridor ahead ends in A's goal, and B is closer to its
    # goal from A's cell), so A steps back up and pulls B west, against B's own first choice;
    # in the fleet the pair then did the same the next step, and the next, for 800 steps.
    # The ranking test sees that B does not want A's cell: no swap, A pushes B on, both go
    # east.
    pos, status, valid, shape = setup(
        """
        # . # # #
        . A B . #
        """
    )
    rank = rankings([RIGHT, STOP, UP, LEFT], [RIGHT, STOP, LEFT])
    to_a = [[-1, 3, -1, -1, -1], [3, 2, 1, 0, -1]]
    to_b = [[-1, 2, -1, -1, -1], [0, 1, 2, 3, -1]]
    maps = np.array([to_a, to_b], dtype=np.int16)
    tiebreak = np.array([0.9, 0.1])
    by_distance = resolve_pibt(pos, status, valid, rank, shape, tiebreak, maps, swap=True)
    assert by_distance.actions.tolist() == [UP, LEFT]
    by_ranking = resolve_pibt(
        pos, status, valid, rank, shape, tiebreak, maps, swap=True, swap_ranked=True
    )
    assert by_ranking.actions.tolist() == [RIGHT, RIGHT]
    plain = resolve_pibt(pos, status, valid, rank, shape, tiebreak, maps)
    assert plain.actions.tolist() == [RIGHT, RIGHT]


def test_pibt_swap_test_is_checked():
    with pytest.raises(ValueError, match="pibt_swap_test"):
        EnvConfig(pibt_swap_test="bfs")


def test_pibt_swap_no_swap_where_the_corridor_has_room():
    # The same, except the corridor goes on past B: pushing B ahead works, no step back.
    pos, status, valid, shape = setup(
        """
        # . # # #
        . A B . #
        # . # # #
        """,
        statuses={"B": IDLE},
    )
    rank = rankings([RIGHT, STOP, UP, DOWN, LEFT], [STOP, RIGHT, LEFT])
    to_goal = [[-1, 2, -1, -1, -1], [2, 1, 0, 1, -1], [-1, 2, -1, -1, -1]]
    maps = np.array([to_goal, to_goal], dtype=np.int16)
    res = resolve_pibt(pos, status, valid, rank, shape, np.array([0.9, 0.1]), maps, swap=True)
    assert res.actions.tolist() == [RIGHT, RIGHT]


def test_pibt_swap_a_pushed_idle_agent_steps_out_of_the_way():
    # A (moving, bound for (1, 3)) pushes the idle B, which ranks right (ahead of A) first.
    # Plain PIBT: B takes its ranking's move and runs ahead of A. With the swap rule's make-way
    # an idle agent pushed by a moving one takes its cells farthest from that agent's goal
    # first: up, into the side cell (3 from A's goal, where right is 1).
    pos, status, valid, shape = setup(
        """
        # . # #
        A B . .
        """,
        statuses={"B": IDLE},
    )
    rank = rankings([RIGHT, STOP], [RIGHT, UP, STOP])
    to_goal = [[-1, 3, -1, -1], [3, 2, 1, 0]]
    maps = np.array([to_goal, to_goal], dtype=np.int16)
    tiebreak = np.array([0.9, 0.1])
    plain = resolve_pibt(pos, status, valid, rank, shape, tiebreak, goal_maps=maps)
    assert plain.actions.tolist() == [RIGHT, RIGHT]
    swap = resolve_pibt(pos, status, valid, rank, shape, tiebreak, goal_maps=maps, swap=True)
    assert swap.actions.tolist() == [RIGHT, UP]


def test_pibt_swap_needs_the_goal_maps():
    pos, status, valid, shape = setup(". A")
    with pytest.raises(ValueError, match="goal_maps"):
        resolve_pibt(pos, status, valid, rankings([STOP]), shape, np.array([0.5]), swap=True)


# B finishes next to its start, inside the dead end (1, 3)-(1, 4) that A is bound for. A
# pushes the idle B deeper, onto A's goal, where plain PIBT leaves them forever.
DEAD_END = """
# # . # #
A . . . B
# # . # #
"""
DEAD_END_GOALS = {"A": (1, 4), "B": (1, 3)}
# With the swap: B walks onto its goal and loads (steps 1-4, A waits at the junction from
# step 2); A steps back up (5) pulling B into the junction, comes down pushing B aside (6:
# B takes the cell farthest from A's goal, down), and walks in (7, 8).
PULLED_OUT = [
    [[1, 0], [1, 4]],
    [[1, 1], [1, 3]],
    [[1, 2], [1, 3]],
    [[1, 2], [1, 3]],
    [[1, 2], [1, 3]],
    [[0, 2], [1, 2]],
    [[1, 2], [2, 2]],
    [[1, 3], [2, 2]],
    [[1, 4], [2, 2]],
]


def test_pibt_swap_clears_a_dead_end_plain_pibt_never_does():
    env, trail, _ = play(DEAD_END, DEAD_END_GOALS, "pibt", 30)
    assert trail[5] == [[1, 3], [1, 4]]  # B pushed onto A's goal, A in front of it ...
    assert trail[-1] == trail[5] and env.status[0].tolist() == [MOVING, IDLE]  # ... forever
    assert int(env.t[0]) == 30  # the horizon
    env, trail, rewards = play(DEAD_END, DEAD_END_GOALS, "pibt", 30, pibt_swap=True)
    assert trail[: len(PULLED_OUT)] == PULLED_OUT
    assert env.status[0].tolist() == [IDLE, IDLE]
    assert int(env.t[0]) == 11 and env.cost[0].tolist() == [8, 1]
    # A pays -1 for every step it is moving after it, the step back and the wait included.
    assert [r[0] for r in rewards] == [-1.0] * 8 + [0.0] * 3


def test_tiebreaks_are_drawn_only_under_pibt():
    # The other modes' random streams are unchanged by the new mode: no tie-break drawn.
    inst = instance(SWAP, SWAP_GOALS)
    for mode, drawn in (("bans", False), ("pibt", True)):
        cfg = EnvConfig(height=2, width=2, num_agents=2, conflict_mode=mode)
        env = WarehouseEnv(cfg, batch=1, source=fixed_source([inst]), autoreset=False)
        env.reset(5)
        assert bool(env.tiebreak.any()) is drawn


def test_rankings_must_be_permutations():
    # PIBT keeps at most five cells per agent; a repeated action would overflow its table.
    pos, status, valid, shape = setup("A . .")
    bad = np.array([[0, 0, 1, 1, 2, 3]])
    with pytest.raises(ValueError, match="permutation"):
        resolve_pibt(pos, status, valid, bad, shape, tiebreak=np.zeros(1))
    inst = instance("A . a")
    cfg = EnvConfig(height=1, width=3, num_agents=1, conflict_mode="pibt")
    env = WarehouseEnv(cfg, batch=1, source=fixed_source([inst]), autoreset=False)
    env.reset(0)
    with pytest.raises(ValueError, match="permutation"):
        env.step(np.array([[STOP]]), bad[None])
