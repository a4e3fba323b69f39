"""Value-level validation of decoded chunks: every array against what the env can produce.

`wire.py` checks a message's layout (names, dtypes, shapes, byte counts); this module checks
its values, so that a corrupted or forged chunk (a bit flip on the wire, a buggy worker) is
rejected at the replay's front door instead of crashing the learner or poisoning its weights.
Tables drive it, so that a new field is one line:

- `FIELD_RULES`: one range rule per array (record fields by their own name, `view`, `status`,
  ..., wherever they sit: `obs.view`, `next_obs.view`); the record fields' rules are made from
  the observation spec (`env.observation_spec`: each field's value range and padding bits), a
  sample field's is written here;
- `RECORD_RULES` and `SAMPLE_RULES`: rules across fields (a valid mask that agrees with the
  view and the status, goal distances that agree with the goal offset and with each other, a
  goal that stays put between t and t+n, an action valid where taken);
- `META_RULES` and `EPISODE_RULES`: the chunk's metadata and episode statistics.

Range rules run first, so the cross-field rules may index with codes and positions. Every
rule is whole-array numpy (no Python loop over samples). A failure raises `Rejected` with a
short reason code (the rule's name: a fixed vocabulary, so per-reason counters stay small)
and a detail naming the array, the first offending sample and its value. The bounds come from
the config once (`limits_of`), together with the msgpack size limits that keep a forged length
from allocating more than the largest legal array.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from poaql_dist.config import Config
from poaql_dist.env import observation_spec
from poaql_dist.env.config import LIFELONG, PENALTY_MODE, STAY_RULE
from poaql_dist.env.masks import valid_masks_around
from poaql_dist.env.observation_spec import ObsField, ValueRange
from poaql_dist.env.rules import (
    CELL_OBSTACLE,
    IDLE,
    LOAD,
    LOADING,
    MOVING,
    NUM_ACTIONS,
    STATUS_CELL_CODE,
)
from poaql_dist.learning.rollout import Chunk
from poaql_dist.learning.samples import flatten
from poaql_dist.policies.features import AgentRecord

MAX_WORKER_ID = 65_535
"""Worker ids are small (0 serial, 1..workers under Ray); the bound keeps per-worker counters
of a shard from growing with forged ids."""
MAX_POLICY_VERSION = 2**53
MAX_ACT_SECONDS = 86_400.0


class Rejected(ValueError):
    """A chunk whose values no env of this config can produce."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Limits:
    """What a chunk of one config can hold (`limits_of(cfg)`)."""

    height: int
    width: int
    fov: int
    history: int
    num_agents: int
    neighbor_slots: int
    all_neighbors: bool
    """Neighbour lists are never truncated (max_neighbors keeps everyone in view), so a pair
    is `observed` at t+n exactly when j is inside i's view."""
    num_envs: int
    n_step: int
    horizon: int
    lifelong: bool
    """env.tasks = lifelong: many tasks per agent, episodes end at the horizon only."""
    joint: bool
    altruistic: bool
    moving_only: bool
    """Egoistic samples only of agents moving at t (POAQL)."""
    ret_low: float
    ret_high: float
    discounts: tuple[float, ...]
    """Every discount the emitter writes: 0 (terminated) and gamma^n for n in 1..T."""
    max_env_steps: int
    max_ego: int
    max_alt: int
    max_episodes: int
    max_bin: int
    """Bytes of the largest legal array."""
    max_payload: int
    stay: bool = False
    """env.goal_rule = stay: load is never valid; with one-shot tasks nobody is ever idle, an
    episode terminates when every agent stands on its goal, and episodes carry POGEMA's isr
    and csr."""
    returns_end_on_goal: bool = False
    """train.returns_end_on_goal (one-shot stay): discount 0 is also the cut at the agent's
    first arrival on its goal (docs/learning.md "One-shot stay"), whose next_obs is the
    window's end, where the agent may have been pushed off again."""

    @property
    def one_shot_stay(self) -> bool:
        return self.stay and not self.lifelong

    @property
    def radius(self) -> int:
        return self.fov // 2

    def windows(self, env_steps: int) -> int:
        """T-step windows a chunk of `env_steps` can close: each executed step opens one,
        closed T steps later or when its episode ends, so a chunk also closes up to T windows
        per env opened in the chunk before."""
        return env_steps + self.num_envs * self.n_step

    def max_samples(self, kind: str, env_steps: int) -> int:
        w = self.windows(env_steps)
        if kind == "ego":
            return w if self.joint else w * self.num_agents
        return w * self.num_agents * self.neighbor_slots if self.altruistic else 0

    def unpack_limits(self) -> dict[str, int]:
        """Keyword arguments of `msgpack.unpackb`: nothing in a legal message is longer."""
        return {
            "max_bin_len": self.max_bin,
            "max_str_len": 256,
            "max_array_len": max(64, self.max_episodes),
            "max_map_len": 32,
            "max_ext_len": 0,
        }


def _reward_bounds(cfg: Config) -> tuple[float, float]:
    """Bounds of one sample's return: sum_{k<n} gamma^k R^{t+k} for n <= min(T, horizon),
    R per step in [-1, 0] (moving or not) plus the penalty in `penalty` mode, times N for
    the team reward."""
    e, t = cfg.env, cfg.train
    penalty = e.penalty if e.conflict_mode == PENALTY_MODE else 0.0
    r_low, r_high = -1.0 + min(penalty, 0.0), max(penalty, 0.0)
    if cfg.train.descriptor.team_reward:
        r_low, r_high = r_low * e.num_agents, r_high * e.num_agents
    low = high = 0.0
    for k in range(min(t.n_step, e.horizon)):
        w = t.gamma**k
        low += min(0.0, w * r_low, w * r_high)
        high += max(0.0, w * r_low, w * r_high)
    slack = 1e-4 * max(1.0, abs(low), abs(high))  # float32 rounding of the emitter's sums
    return low - slack, high + slack


def limits_of(cfg: Config) -> Limits:
    """The limits of a config, computed once per config (every decode asks)."""
    try:
        return _cached_limits(cfg)
    except TypeError:  # a config that cannot be hashed (a list field, say): no cache
        return _limits(cfg)


@lru_cache(maxsize=16)
def _cached_limits(cfg: Config) -> Limits:
    return _limits(cfg)


def _limits(cfg: Config) -> Limits:
    e, t = cfg.env, cfg.train
    spec = cfg.train.descriptor  # which samples the method's emitter writes
    steps = np.arange(1, min(t.n_step, e.horizon) + 1, dtype=np.float64)
    discounts = sorted({0.0, *(float(np.float32(d)) for d in t.gamma**steps)})
    low, high = _reward_bounds(cfg)
    max_env_steps = t.num_envs * t.chunk_steps
    k = e.neighbor_slots
    n = e.num_agents
    # Largest array: one record field of the largest sample count (the view or the history).
    record_bytes = max(f.nbytes(e) for f in observation_spec.RECORD)
    # All arrays of one sample: two records and the scalars (actions, return, discount; a
    # pair's relatives and flag).
    record = observation_spec.record_bytes(e)
    ego_sample = (n if spec.joint else 1) * (2 * record + 2) + 8
    alt_sample = 2 * record + 2 + 8 + 4 + 4 + 1
    windows = max_env_steps + t.num_envs * t.n_step
    max_ego = windows if spec.joint else windows * n
    max_alt = windows * n * k if spec.altruistic else 0
    max_bin = max(max_ego, max_alt) * record_bytes * (n if spec.joint else 1)
    return Limits(
        height=e.height,
        width=e.width,
        fov=e.fov,
        history=e.history,
        num_agents=n,
        neighbor_slots=k,
        all_neighbors=k >= min(n - 1, e.fov * e.fov - 1),
        num_envs=t.num_envs,
        n_step=t.n_step,
        horizon=e.horizon,
        lifelong=e.tasks == LIFELONG,
        stay=e.goal_rule == STAY_RULE,
        returns_end_on_goal=t.returns_end_on_goal,
        joint=spec.joint,
        altruistic=spec.altruistic,
        moving_only=not spec.all_statuses and not spec.joint,
        ret_low=low,
        ret_high=high,
        discounts=tuple(discounts),
        max_env_steps=max_env_steps,
        max_ego=max_ego,
        max_alt=max_alt,
        max_episodes=max_env_steps,
        max_bin=max_bin,
        # Every array at its largest, 256 bytes per episode's statistics, 64 KiB for the
        # names, dtypes and shapes.
        max_payload=max_ego * ego_sample + max_alt * alt_sample + 256 * max_env_steps + (1 << 16),
    )


# ---- helpers --------------------------------------------------------------------------------
# Rules build elementwise masks and reduce them once over the whole chunk: numpy reductions
# over a short axis (6 actions, 9 cells) cost ~15 ns a row, more than the test itself.
def _fail(reason: str, name: str, bad: np.ndarray, values: np.ndarray, what: str) -> None:
    """Raise `Rejected` if any of `bad` is set; `bad`'s leading axes index `values`, its
    first axis is the sample."""
    if bad.any():
        at = tuple(int(i) for i in np.argwhere(bad)[0])
        value = f"{np.asarray(values[at[: values.ndim]]).tolist()}"[:60]
        raise Rejected(reason, f"{name}[{', '.join(map(str, at))}] = {value}: {what}")


def _zero_pair(a: np.ndarray) -> np.ndarray:
    """[..., 2] -> [...]: both components zero."""
    return (a[..., 0] == 0) & (a[..., 1] == 0)


def _off_map(lim: Limits, rc: np.ndarray) -> np.ndarray:
    """[..., 2] (row, col) -> [...]: off the map."""
    r, c = rc[..., 0], rc[..., 1]
    return (r < 0) | (r >= lim.height) | (c < 0) | (c >= lim.width)


def _in_range(name: str, a: np.ndarray, low: float, high: float, what: str) -> None:
    if a.size and (a.min() < low or a.max() > high):
        _fail(name.rsplit(".", 1)[-1], name, (a < low) | (a > high), a, what)


# ---- one rule per array -----------------------------------------------------------------------
Rule = Callable[[str, np.ndarray, Limits], None]


def _codes(low: int, high: int, what: str) -> Rule:
    def rule(name: str, a: np.ndarray, lim: Limits) -> None:
        _in_range(name, a, low, high, f"{what} outside [{low}, {high}]")

    return rule


def _booleans(name: str, a: np.ndarray, lim: Limits) -> None:
    # A bool array decoded from raw bytes can hold any byte; only 0 and 1 are booleans.
    raw = a.view(np.uint8)
    _in_range(name, raw, 0, 1, "not a boolean byte")


def _spec_rule(field: ObsField) -> Rule:
    """The range rule of a record field, from the observation spec: its padding bits are zero,
    its values (a bool's raw bytes) inside its range, or each component's inside its own."""

    def rule(name: str, a: np.ndarray, lim: Limits) -> None:
        if field.bits is not None:
            spare = 8 * a.shape[-1] - field.bits(lim)
            if spare:
                pad = (1 << spare) - 1
                bad = (a[..., -1] & pad) != 0
                _fail(field.name, name, bad, a[..., -1], "padding bits set")
        if field.bounds is None:
            return
        values = a.view(np.uint8) if a.dtype == np.bool_ else a
        bounds = field.bounds(lim)
        if isinstance(bounds, ValueRange):
            _in_range(name, values, bounds.low, bounds.high, bounds.what)
        else:  # one range per component of the last axis
            for k, r in enumerate(bounds):
                _in_range(name, values[..., k], r.low, r.high, r.what)

    return rule


def _ret(name: str, a: np.ndarray, lim: Limits) -> None:
    if not np.isfinite(a).all():
        _fail("ret", name, ~np.isfinite(a), a, "not finite")
    _in_range(name, a, lim.ret_low, lim.ret_high, f"outside [{lim.ret_low:g}, {lim.ret_high:g}]")


def _discount(name: str, a: np.ndarray, lim: Limits) -> None:
    allowed = np.asarray(lim.discounts, np.float32)
    _fail("discount", name, ~np.isin(a, allowed), a, f"not one of {list(lim.discounts)}")


def _relative(name: str, a: np.ndarray, lim: Limits) -> None:
    r = lim.radius
    _in_range(name, a, -r, r, f"partner outside the field of view (radius {r})")
    _fail("relative", name, _zero_pair(a), a, "partner in the agent's own cell")


def _next_relative(name: str, a: np.ndarray, lim: Limits) -> None:
    _in_range(name, a[..., 0], -(lim.height - 1), lim.height - 1, "row offset off the map")
    _in_range(name, a[..., 1], -(lim.width - 1), lim.width - 1, "column offset off the map")
    _fail("next_relative", name, _zero_pair(a), a, "partner in the agent's own cell")


FIELD_RULES: dict[str, Rule] = {
    # AgentRecord fields, wherever they sit (obs.*, next_obs.*)
    **{f.name: _spec_rule(f) for f in observation_spec.RECORD},
    # sample fields
    "action": _codes(0, NUM_ACTIONS - 1, "action code"),
    "next_action": _codes(0, NUM_ACTIONS - 1, "action code"),
    "ret": _ret,
    "discount": _discount,
    "relative": _relative,
    "next_relative": _next_relative,
    "observed": _booleans,
}


def rule_of(name: str) -> Rule:
    """The range rule of a flattened array name (`obs.view` -> the `view` rule)."""
    rule = FIELD_RULES.get(name) or FIELD_RULES.get(name.rsplit(".", 1)[-1])
    if rule is None:  # a programming error, caught by tests/test_validation.py
        raise LookupError(f"validation: no rule for array {name!r}; add one to FIELD_RULES")
    return rule


# ---- rules across the fields of one record ------------------------------------------------------
RecordRule = Callable[[str, AgentRecord, Limits], None]


def _view_centre(name: str, rec: AgentRecord, lim: Limits) -> None:
    r = lim.radius
    centre = rec.view[:, r, r]
    bad = centre != STATUS_CELL_CODE[rec.status]
    _fail("view_centre", f"{name}.view", bad, centre, "centre does not show the agent's status")


@lru_cache(maxsize=8)
def _off_map_cells(fov: int) -> np.ndarray:
    """bool [(r+1)^4, F*F]: the view cells off the map of an agent whose view sticks out by
    (top, bottom, left, right) cells, each in 0..r, at row ((top*(r+1) + bottom)*(r+1) + left)
    *(r+1) + right. A lookup, because broadcasting over 9-cell axes is slow in numpy."""
    m = fov // 2 + 1
    k = np.arange(fov)
    edge = np.arange(m)
    top, bottom, left, right = np.ix_(edge, edge, edge, edge)
    rows = (k < top[..., None]) | (k >= fov - bottom[..., None])  # [m, m, 1, 1, F]
    cols = (k < left[..., None]) | (k >= fov - right[..., None])  # [1, 1, m, m, F]
    cells = rows[..., :, None] | cols[..., None, :]
    return np.ascontiguousarray(cells.reshape(m**4, fov * fov))


def _view_edge(name: str, rec: AgentRecord, lim: Limits) -> None:
    """Cells outside the map read as obstacles."""
    r, m = lim.radius, lim.radius + 1
    row, col = rec.position[:, 0].astype(np.intp), rec.position[:, 1].astype(np.intp)
    top, left = np.maximum(r - row, 0), np.maximum(r - col, 0)
    bottom = np.maximum(row + r - (lim.height - 1), 0)
    right = np.maximum(col + r - (lim.width - 1), 0)
    key = ((np.minimum(top, r) * m + np.minimum(bottom, r)) * m + np.minimum(left, r)) * m
    key += np.minimum(right, r)
    off = np.take(_off_map_cells(lim.fov), key, axis=0)
    bad = off & (rec.view.reshape(off.shape) != CELL_OBSTACLE)
    _fail("view_edge", f"{name}.view", bad, rec.view.reshape(off.shape),
          "a cell off the map is not an obstacle")  # fmt: skip


def _obstacle_view(name: str, rec: AgentRecord, lim: Limits) -> None:
    """History slot 0 is the current view's obstacles, packed."""
    s = rec.view.shape[0]
    now = np.packbits(rec.view.reshape(s, -1) == CELL_OBSTACLE, axis=-1)
    bad = now != rec.obstacle_history[:, 0]
    _fail("obstacle_view", f"{name}.obstacle_history", bad, rec.obstacle_history[:, 0],
          "slot 0 differs from the view's obstacles")  # fmt: skip


def _action_history(name: str, rec: AgentRecord, lim: Limits) -> None:
    """-1 (none yet) only after the oldest real action; a loading agent loaded last."""
    h = rec.action_history
    gap = (h[:, :-1] < 0) & (h[:, 1:] >= 0)
    _fail("action_history", f"{name}.action_history", gap, h, "an action after a 'none'")
    bad = (rec.status == LOADING) & (h[:, 0] != LOAD)
    _fail("action_history", f"{name}.action_history", bad, h, "loading but did not load")


def _goal(name: str, rec: AgentRecord, lim: Limits) -> None:
    """The goal lies on the map; a loading agent stands on it."""
    goal = rec.position + rec.goal_offset.astype(np.int32)
    _fail("goal", f"{name}.goal_offset", _off_map(lim, goal), rec.goal_offset, "goal off the map")
    away = (rec.status == LOADING) & ~_zero_pair(rec.goal_offset)
    _fail("goal", f"{name}.goal_offset", away, rec.goal_offset, "loading away from the goal")


@lru_cache(maxsize=8)
def _around_cells(fov: int) -> np.ndarray:
    """The flat indices of the 3 x 3 view cells around the centre of a F x F view, row-major."""
    r = fov // 2
    return np.array([(r + dr) * fov + r + dc for dr in (-1, 0, 1) for dc in (-1, 0, 1)])


def _around(rec: AgentRecord, lim: Limits) -> np.ndarray:
    """bool [S, 3, 3]: the obstacles around each agent (itself at the centre), as its view
    shows them (off-map cells as obstacles)."""
    if lim.fov >= 3:  # a take of 9 columns: twice as fast as a strided 3 x 3 slice
        cells = np.take(rec.view.reshape(rec.view.shape[0], -1), _around_cells(lim.fov), axis=1)
        return (cells == CELL_OBSTACLE).reshape(-1, 3, 3)
    # A 1x1 view does not show the neighbours: trust the recorded moves (blocked where the
    # move is not valid), so that the rule checks stop, load and loading alone.
    blocked = np.zeros((rec.valid.shape[0], 3, 3), dtype=np.bool_)
    moves = ~rec.valid[:, :4]
    blocked[:, 0, 1], blocked[:, 2, 1], blocked[:, 1, 0], blocked[:, 1, 2] = moves.T
    return blocked


def _valid_mask(name: str, rec: AgentRecord, lim: Limits) -> None:
    """The mask is the env's (`env.masks`: docs/semantics.md §2) on the cells around the
    agent: loading -> only load; else a move is valid iff its cell is no obstacle, stop
    always, load iff moving on the goal (never under the goal rule `stay`)."""
    v = rec.valid
    expected = valid_masks_around(_around(rec, lim), rec.status, rec.goal_offset, lim.stay)
    _fail("valid_mask", f"{name}.valid", expected != v, v,
          "mask disagrees with the view and status")  # fmt: skip


# goal_dist: BFS distances (static obstacles only) from the cells up, down, left, right and the
# own cell (index 4, `OWN`); -1 where the cell is an obstacle or off the map.
OWN = 4


def _goal_dist_cell(name: str, rec: AgentRecord, lim: Limits) -> None:
    """The agent stands on a free cell from which its goal is reachable."""
    own = rec.goal_dist[:, OWN]
    _fail("goal_dist_cell", f"{name}.goal_dist", own < 0, rec.goal_dist,
          "own cell has no goal distance (an obstacle, or the goal unreachable)")  # fmt: skip


def _goal_dist_zero(name: str, rec: AgentRecord, lim: Limits) -> None:
    """Distance 0 exactly on the goal."""
    bad = (rec.goal_dist[:, OWN] == 0) != _zero_pair(rec.goal_offset)
    _fail("goal_dist_zero", f"{name}.goal_dist", bad, rec.goal_dist,
          "own-cell distance is 0 exactly when the goal offset is (0, 0)")  # fmt: skip


def _goal_dist_manhattan(name: str, rec: AgentRecord, lim: Limits) -> None:
    """No path is shorter than the Manhattan distance."""
    off = rec.goal_offset.astype(np.int32)
    manhattan = np.abs(off[:, 0]) + np.abs(off[:, 1])
    bad = rec.goal_dist[:, OWN] < manhattan
    _fail("goal_dist_manhattan", f"{name}.goal_dist", bad, rec.goal_dist,
          "own-cell distance below the Manhattan distance to the goal")  # fmt: skip


def _goal_dist_step(name: str, rec: AgentRecord, lim: Limits) -> None:
    """On a 4-connected grid with reversible moves, a free neighbour (reachable, since the
    own cell is) is exactly one step nearer or farther: |d_k - d_own| == 1, or -1 if blocked."""
    d = rec.goal_dist.astype(np.int32)
    near = d[:, :OWN]
    bad = (near != -1) & (np.abs(near - d[:, OWN : OWN + 1]) != 1)
    _fail("goal_dist_step", f"{name}.goal_dist", bad, rec.goal_dist,
          "a neighbour's distance is neither -1 nor one step from the own cell's")  # fmt: skip


RECORD_RULES: dict[str, RecordRule] = {
    "view_centre": _view_centre,
    "view_edge": _view_edge,
    "obstacle_view": _obstacle_view,
    "action_history": _action_history,
    "goal": _goal,
    "valid_mask": _valid_mask,
    # In this order: a forged own-cell distance often breaks the later rules too; the most
    # specific reason comes first.
    "goal_dist_cell": _goal_dist_cell,
    "goal_dist_zero": _goal_dist_zero,
    "goal_dist_manhattan": _goal_dist_manhattan,
    "goal_dist_step": _goal_dist_step,
}


# ---- rules across the fields of one sample --------------------------------------------------
SampleRule = Callable[[str, Any, Limits], None]


def _flat(rec: AgentRecord, joint: bool) -> AgentRecord:
    return rec.reshape_flat(2) if joint else rec


def _same_agent(kind: str, s: Any, lim: Limits) -> None:
    """obs and next_obs are one agent n <= T steps apart in one episode: same goal, a status
    that never goes back (moving -> loading -> idle), at most T moves. Under lifelong tasks a
    window that holds the completion of the agent's task is cut there (discount 0, no
    bootstrap; docs/learning.md): its next_obs shows the next task, a new goal and moving
    again, so only uncut samples must keep the goal and the status order."""
    a, b = _flat(s.obs, lim.joint), _flat(s.next_obs, lim.joint)
    goal_a = a.position + a.goal_offset.astype(np.int32)
    goal_b = b.position + b.goal_offset.astype(np.int32)
    same_task = np.ones(len(a.status), bool)
    if lim.lifelong:  # (joint samples never are: team-reward methods are refused there)
        same_task = np.asarray(s.discount) > 0
    _fail("same_agent", f"{kind}.next_obs.goal_offset", (goal_a != goal_b) & same_task[:, None],
          goal_b, "the goal moved between t and t+n")  # fmt: skip
    _fail("same_agent", f"{kind}.next_obs.status", (b.status < a.status) & same_task, b.status,
          "status went back")  # fmt: skip
    d = b.position - a.position.astype(np.int32)
    steps = np.abs(d[:, 0]) + np.abs(d[:, 1])
    _fail("same_agent", f"{kind}.next_obs.position", steps > lim.n_step, b.position,
          f"more than T = {lim.n_step} moves")  # fmt: skip


def _taken(valid: np.ndarray, action: np.ndarray) -> np.ndarray:
    return np.take_along_axis(valid, action.astype(np.int64)[..., None], -1)[..., 0]


def _actions_valid(kind: str, s: Any, lim: Limits) -> None:
    """Every policy picks among the valid mask and the env executes only valid actions, so
    the action at t is valid at O^t and the bootstrap action at O^{t+n} (for a pair: i's
    action, checkable only where its bootstrap is j's own, eq. 5)."""
    if kind == "ego":
        bad = ~_taken(s.obs.valid, s.action)
        _fail("action", "ego.action", bad, s.action, "invalid at O^t")
        bad = ~_taken(s.next_obs.valid, s.next_action)
        _fail("next_action", "ego.next_action", bad, s.next_action, "invalid at O^{t+n}")
    else:
        bad = ~s.observed & ~_taken(s.next_obs.valid, s.next_action)
        _fail("next_action", "alt.next_action", bad, s.next_action, "invalid at O_j^{t+n}")


def _terminal(kind: str, s: Any, lim: Limits) -> None:
    """Discount 0 means the episode terminated: every agent is idle at t+n (under the goal
    rule `stay`, one-shot: every agent stands on its goal). (Not under lifelong tasks, which
    never terminate: there discount 0 is the cut at a task's end, and the agent moves on to
    the next task; nor where returns end on the goal, where it is also the cut at an agent's
    arrival, which its next_obs at the window's end need not show.)"""
    if lim.returns_end_on_goal:
        return
    if lim.discounts[1:] and lim.discounts[1] > 0 and not lim.lifelong:
        if lim.one_shot_stay:
            off = s.next_obs.goal_offset.reshape(s.discount.shape[0], -1, 2) != 0
            bad = (s.discount == 0)[:, None] & off.any(-1)
            _fail("terminal", f"{kind}.next_obs.goal_offset", bad, off,
                  "discount 0 (terminated) but an agent is off its goal at t+n")  # fmt: skip
            return
        status = s.next_obs.status.reshape(s.discount.shape[0], -1)
        bad = (s.discount == 0)[:, None] & (status != IDLE)
        _fail("terminal", f"{kind}.next_obs.status", bad, status,
              "discount 0 (terminated) but an agent is not idle at t+n")  # fmt: skip


def _moving(kind: str, s: Any, lim: Limits) -> None:
    """POAQL keeps egoistic samples of moving agents and pairs whose j moves at t."""
    if kind == "alt" or lim.moving_only:
        _fail("moving", f"{kind}.obs.status", s.obs.status != MOVING, s.obs.status,
              "sample of an agent that is not moving at t")  # fmt: skip


def _partner(kind: str, s: Any, lim: Limits) -> None:
    """Agent i sits at pos_j - relative: on the map, shown in j's view at t (and at t+n when
    observed), at most T moves apart, and `observed` agrees with the view when the neighbour
    lists keep everyone."""
    if kind != "alt":
        return
    r = lim.radius
    pos_i = s.obs.position - s.relative.astype(np.int32)
    pos_i_next = s.next_obs.position - s.next_relative.astype(np.int32)
    for when, pos in (("t", pos_i), ("t+n", pos_i_next)):
        _fail("partner", f"alt.relative at {when}", _off_map(lim, pos), pos, "agent i off the map")
    seen = s.observed.view(np.bool_)
    rel_n = s.next_relative
    in_view = (np.abs(rel_n[:, 0]) <= r) & (np.abs(rel_n[:, 1]) <= r)
    _fail("partner", "alt.observed", seen & ~in_view, rel_n,
          "observed at t+n but outside the field of view")  # fmt: skip
    if lim.all_neighbors:
        _fail("partner", "alt.observed", ~seen & in_view, rel_n,
              "inside the field of view at t+n but not observed")  # fmt: skip
    idx = np.arange(s.relative.shape[0])
    shown = s.obs.view[idx, r - s.relative[:, 0], r - s.relative[:, 1]]
    _fail("partner", "alt.obs.view", shown < STATUS_CELL_CODE.min(), shown,
          "agent i missing from j's view at t")  # fmt: skip
    k = np.flatnonzero(seen)
    shown_n = s.next_obs.view[k, r - rel_n[k, 0], r - rel_n[k, 1]]
    _fail("partner", "alt.next_obs.view", shown_n < STATUS_CELL_CODE.min(), shown_n,
          "agent i missing from j's view at t+n")  # fmt: skip
    d = pos_i_next - pos_i
    steps = np.abs(d[:, 0]) + np.abs(d[:, 1])
    _fail("partner", "alt.next_relative", steps > lim.n_step, rel_n,
          f"agent i made more than T = {lim.n_step} moves")  # fmt: skip


SAMPLE_RULES: dict[str, SampleRule] = {
    "same_agent": _same_agent,
    "actions": _actions_valid,
    "terminal": _terminal,
    "moving": _moving,
    "partner": _partner,
}


# ---- metadata ---------------------------------------------------------------------------------
def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (isinstance(v, int | float) and not isinstance(v, bool)) and math.isfinite(v)


def _int_in(low: int, high: int) -> Callable[[Any], bool]:
    return lambda v: _is_int(v) and low <= v <= high


_sane_worker = _int_in(0, MAX_WORKER_ID)
_sane_version = _int_in(-1, MAX_POLICY_VERSION)

META_RULES: dict[str, Callable[[Any, Limits], bool]] = {
    "env_steps": lambda v, lim: (
        _is_int(v) and 0 <= v <= lim.max_env_steps and v % lim.num_envs == 0
    ),
    "policy_version": lambda v, lim: _sane_version(v),
    "worker": lambda v, lim: _sane_worker(v),
    "act_seconds": lambda v, lim: _is_number(v) and 0.0 <= v <= MAX_ACT_SECONDS,
    "episodes": lambda v, lim: isinstance(v, list) and len(v) <= lim.max_episodes,
}


def worker_of(meta: Any) -> int | None:
    """The worker id of a message's metadata, when it is there and sane."""
    if isinstance(meta, dict) and _sane_worker(meta.get("worker")):
        return int(meta["worker"])
    return None


def check_meta(lim: Limits, meta: dict[str, Any]) -> None:
    """The raw (msgpack) metadata map: exactly the known keys, each of its type and range."""
    if set(meta) != set(META_RULES):
        missing, extra = set(META_RULES) - set(meta), set(meta) - set(META_RULES)
        raise Rejected("meta", f"keys: missing {sorted(missing)}, unknown {sorted(extra)}")
    for key, ok in META_RULES.items():
        if not ok(meta[key], lim):
            raise Rejected("meta", f"{key} = {meta[key]!r:.80} is not a sane value")
    for k, e in enumerate(meta["episodes"]):
        check_episode(lim, k, e)
    if len(meta["episodes"]) > meta["env_steps"]:
        raise Rejected(
            "episodes", f"{len(meta['episodes'])} episodes in {meta['env_steps']} env steps"
        )


def _episode_fields(lim: Limits) -> dict[str, Callable[[Any], bool]]:
    n, h = lim.num_agents, lim.horizon
    return {
        "env_index": _int_in(0, lim.num_envs - 1),
        "length": _int_in(1, h),
        "soc": _int_in(0, n * h),
        "complete_rate": lambda v: _is_number(v) and 0.0 <= v <= 1.0,
        "success": lambda v: isinstance(v, bool),
        "makespan": _int_in(0, h),
        "lower_bound": _int_in(0, n * lim.height * lim.width),
        "terminated": lambda v: isinstance(v, bool),
        "agents": _int_in(1, n),
        "tasks": _int_in(0, n * h),
        "isr": lambda v: v is None or (_is_number(v) and 0.0 <= v <= 1.0),
        "csr": lambda v: v is None or (_is_number(v) and v in (0.0, 1.0)),
    }


# Episode keys a message may leave out (read as None): POGEMA's rates, one-shot `stay` only.
OPTIONAL_EPISODE_KEYS = ("isr", "csr")

# Relations between one episode's statistics (docs/semantics.md §3.7).
EPISODE_RULES: dict[str, Callable[[dict[str, Any], Limits], bool]] = {
    "whole agents": lambda e, lim: abs(e["complete_rate"] * e["agents"]
                                       - round(e["complete_rate"] * e["agents"])) < 1e-6,
    "success = all complete": lambda e, lim: e["success"] == (e["complete_rate"] == 1.0),
    # One-shot: a task per agent, and all done ends the episode. Lifelong: every agent that
    # completed one task or more counts; the horizon alone ends an episode.
    "tasks = complete agents": lambda e, lim: lim.lifelong or e["tasks"] == round(
        e["complete_rate"] * e["agents"]),
    "tasks >= complete agents": lambda e, lim: e["tasks"] >= round(
        e["complete_rate"] * e["agents"]),
    "terminated = success": lambda e, lim: (not e["terminated"]) if lim.lifelong
                                          else e["terminated"] == e["success"],
    "truncated at the horizon": lambda e, lim: e["terminated"] or e["length"] == lim.horizon,
    # One-shot `stay`: POGEMA's rates are the complete rate and success, and only there.
    "isr, csr under one-shot stay only": lambda e, lim: (
        (e["isr"] == e["complete_rate"] and e["csr"] == float(e["success"]))
        if lim.one_shot_stay else (e["isr"] is None and e["csr"] is None)
    ),
    "makespan <= length <= soc bound": lambda e, lim: (
        e["makespan"] <= e["length"] and e["makespan"] <= e["soc"] <= e["agents"] * e["length"]
    ),
}  # fmt: skip


def check_episode(lim: Limits, k: int, e: Any) -> None:
    fields = _episode_fields(lim)
    required = set(fields) - set(OPTIONAL_EPISODE_KEYS)
    if not isinstance(e, dict) or not required <= set(e) <= set(fields):
        raise Rejected("episodes", f"episode {k}: not a map of {sorted(fields)}")
    e = {**dict.fromkeys(OPTIONAL_EPISODE_KEYS), **e}
    for key, ok in fields.items():
        if not ok(e[key]):
            raise Rejected("episodes", f"episode {k}: {key} = {e[key]!r:.40} out of range")
    for what, holds in EPISODE_RULES.items():
        if not holds(e, lim):
            raise Rejected("episodes", f"episode {k}: not {what}")


# ---- samples --------------------------------------------------------------------------------------
def check_samples(lim: Limits, kind: str, samples: Any) -> None:
    """Range rules on every array, then the record and sample rules."""
    for name, a in flatten(samples):
        rule_of(name)(f"{kind}.{name}", a, lim)
    for part in ("obs", "next_obs"):
        rec = _flat(getattr(samples, part), lim.joint)
        for rule in RECORD_RULES.values():
            rule(f"{kind}.{part}", rec, lim)
    for sample_rule in SAMPLE_RULES.values():
        sample_rule(kind, samples, lim)


def check_chunk(lim: Limits, chunk: Chunk) -> None:
    """Sample counts against the env steps and the method, then every sample's values."""
    n_ego = 0 if chunk.ego is None else int(chunk.ego.ret.shape[0])
    n_alt = 0 if chunk.alt is None else int(chunk.alt.ret.shape[0])
    most_ego = lim.max_samples("ego", chunk.env_steps)
    if n_ego > most_ego:
        raise Rejected("count", f"{n_ego} egoistic samples, at most {most_ego} in "
                                f"{chunk.env_steps} env steps")  # fmt: skip
    if n_alt and not lim.altruistic:
        raise Rejected("count", f"{n_alt} altruistic samples for a method without them")
    # Every pair (i, j) has j moving at t, so j's own egoistic sample is there too.
    most_alt = min(lim.max_samples("alt", chunk.env_steps), n_ego * (lim.num_agents - 1))
    if n_alt > most_alt:
        raise Rejected("count", f"{n_alt} altruistic samples for {n_ego} egoistic ones, "
                                f"at most {most_alt}")  # fmt: skip
    if chunk.ego is not None:
        check_samples(lim, "ego", chunk.ego)
    if chunk.alt is not None:
        check_samples(lim, "alt", chunk.alt)
