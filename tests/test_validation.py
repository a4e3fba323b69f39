"""Value-level chunk validation (chunks/validation.py, called by wire.decode_chunk): real
chunks of every method are accepted; each kind of value no env can produce (a code out of
range, a NaN return, a valid mask that disagrees with the view, goal distances that disagree
with the goal or each other, a goal that moves, forged metadata, forged msgpack lengths) is a
`WireError` with its reason code."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
import torch

from poaql_dist.chunks import validation
from poaql_dist.chunks.wire import WireError, decode_chunk, encode_chunk, expected_layout
from poaql_dist.config import METHODS, Config, load_config
from poaql_dist.env.rules import CELL_EMPTY, CELL_IDLE, CELL_OBSTACLE, IDLE, LOAD, STOP
from poaql_dist.learning.rollout import Chunk, Rollout
from poaql_dist.learning.samples import flatten, unflatten
from tests.conftest import TINY

torch.set_num_threads(1)  # a shared machine: extra threads only slow these tests down

R = 4  # radius of the default 9x9 view


def _cfg(method: str = "poaql", *extra: str) -> Config:
    return load_config(None, [*TINY, f"train.method={method}", *extra])


def _chunks(cfg: Config, count: int, steps: int = 6, worker: int = 3) -> list[Chunk]:
    rollout = Rollout(cfg, worker=worker)
    return [rollout.collect(steps, 0.8 if k % 2 else 0.3) for k in range(count)]


@pytest.fixture(scope="module")
def poaql() -> tuple[Config, Chunk]:
    cfg = _cfg("poaql", "env.max_steps=12")
    chunk = max(_chunks(cfg, 4), key=lambda c: c.alt.ret.shape[0] if c.alt is not None else 0)
    assert chunk.ego is not None and chunk.alt is not None and chunk.alt.ret.shape[0] >= 20
    return cfg, chunk


def _reason(cfg: Config, payload: bytes) -> str:
    with pytest.raises(WireError) as info:
        decode_chunk(cfg, payload)
    assert len(str(info.value)) < 300, str(info.value)  # one short line for the log
    return info.value.reason


def _edit(chunk: Chunk, kind: str, name: str, fn: Callable[[np.ndarray], Any]) -> Chunk:
    """A copy of `chunk` whose array `kind.name` went through `fn` (which edits in place)."""
    samples = getattr(chunk, kind)
    arrays = []
    for n, a in flatten(samples):
        a = a.copy()
        if n == name:
            fn(a)
        arrays.append(a)
    return dataclasses.replace(chunk, **{kind: unflatten(type(samples), arrays)})


def _set(index: Any, value: Any) -> Callable[[np.ndarray], None]:
    def fn(a: np.ndarray) -> None:
        a[index] = value

    return fn


def _set_byte(index: Any, value: int) -> Callable[[np.ndarray], None]:
    def fn(a: np.ndarray) -> None:
        a.view(np.uint8)[index] = value

    return fn


# ---- clean chunks ---------------------------------------------------------------------------
VARIANTS = [
    ("poaql", []),
    ("poaql-penalty", ["env.num_agents=6"]),
    ("iql-team", []),
    ("iql-penalty", []),
    ("vdn", ["env.max_steps=5"]),
    ("poaql", ["env.max_steps=4", "env.max_neighbors=1", "env.num_agents=5"]),
    ("poaql", ["env.fov=3", "train.gamma=0.9", "env.loading_steps=1"]),
    ("poaql", ["env.height=5", "env.width=9", "env.fov=7", "train.bootstrap=greedy"]),
    ("poaql", ["env.height=8", "env.width=8", "env.density=0.3"]),  # detours: BFS > Manhattan
    ("iql-team", ["env.fov=1"]),  # a view of the own cell: the moves are trusted
]


@pytest.mark.parametrize(("method", "extra"), VARIANTS)
def test_real_chunks_of_every_method_are_accepted(method: str, extra: list[str]) -> None:
    cfg = _cfg(method, *extra)
    for chunk in _chunks(cfg, 6, steps=16):
        back = decode_chunk(cfg, encode_chunk(chunk))
        assert back.env_steps == chunk.env_steps and back.worker == 3


def test_a_full_size_chunk_is_accepted_and_validation_is_cheap() -> None:
    cfg = load_config("configs/local.yaml")
    chunk = Rollout(cfg, worker=1).collect(cfg.train.chunk_steps, 0.8)
    payload = encode_chunk(chunk)
    lim = validation.limits_of(cfg)
    assert len(payload) < lim.max_payload
    largest = max(len(a.tobytes()) for s in (chunk.ego, chunk.alt) for _, a in flatten(s))
    assert largest <= lim.max_bin
    decode_chunk(cfg, payload)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        validation.check_chunk(lim, chunk)
        times.append(time.perf_counter() - t0)
    n = chunk.ego.ret.shape[0] + chunk.alt.ret.shape[0]  # type: ignore[union-attr]
    print(f"\nvalidation of a local.yaml chunk ({n} samples, {len(payload) / 1e6:.1f} MB): "
          f"{min(times) * 1e3:.2f} ms")  # fmt: skip
    assert min(times) < 0.1  # ~2 ms on one core; a generous bound for a loaded machine


def test_every_array_of_every_method_has_a_rule() -> None:
    """The rules are a table: a new record or sample field needs one line in FIELD_RULES."""
    for method in METHODS:
        cfg = load_config(None, [*TINY, f"train.method={method}"])
        for kind in ("ego", "alt"):
            for name, _, _ in expected_layout(cfg, kind):
                validation.rule_of(name)
    with pytest.raises(LookupError, match="FIELD_RULES"):
        validation.rule_of("obs.new_field")


def test_limits_follow_the_config() -> None:
    lim = validation.limits_of(_cfg("poaql"))
    assert lim.discounts == (0.0, 1.0)
    assert lim.ret_low == pytest.approx(-3.0, abs=1e-3) and lim.ret_high == pytest.approx(
        0.0, abs=1e-3
    )
    assert lim.max_env_steps == 2 * 16 and lim.horizon == 60
    pen = validation.limits_of(_cfg("poaql-penalty"))
    assert pen.ret_low == pytest.approx(-18.0, abs=1e-2)  # T = 3 steps of -1 - 5
    team = validation.limits_of(_cfg("iql-team"))
    assert team.ret_low == pytest.approx(-9.0, abs=1e-2)  # 3 agents x 3 steps
    assert not team.altruistic and not team.moving_only
    short = validation.limits_of(_cfg("poaql", "train.gamma=0.5", "env.max_steps=2"))
    assert short.discounts == (0.0, 0.25, 0.5)  # n <= min(T, horizon) = 2
    assert short.ret_low == pytest.approx(-1.5, abs=1e-3)
    limits = lim.unpack_limits()
    assert set(limits) == {"max_bin_len", "max_str_len", "max_array_len", "max_map_len",
                           "max_ext_len"}  # fmt: skip
    assert limits["max_bin_len"] == lim.max_bin < 2**22  # kilobytes for this config, not GB


# ---- one range rule per array -----------------------------------------------------------------
RANGE_CASES = [
    ("ego", "obs.view", _set((0, 0, 0), 5), "view"),
    ("alt", "next_obs.view", _set((-1, 4, 4), 255), "view"),
    ("ego", "obs.obstacle_history", _set((0, 3, -1), 0b1), "obstacle_history"),  # padding bit
    ("ego", "obs.action_history", _set((0, 0), 6), "action_history"),
    ("alt", "obs.action_history", _set((0, -1), -2), "action_history"),
    ("ego", "obs.goal_offset", _set((0, 0), 6), "goal_offset"),
    ("alt", "next_obs.goal_offset", _set((0, 1), -32768), "goal_offset"),
    ("ego", "obs.status", _set(0, 3), "status"),
    ("alt", "next_obs.status", _set(-1, -1), "status"),
    ("ego", "next_obs.position", _set((0, 1), -1), "position"),
    ("alt", "obs.position", _set((0, 0), 6), "position"),
    ("ego", "obs.valid", _set_byte((0, 4), 2), "valid"),
    ("ego", "obs.goal_dist", _set((0, 0), -2), "goal_dist"),  # -1 is the only negative
    ("alt", "next_obs.goal_dist", _set((-1, 4), 37), "goal_dist"),  # > 6 x 6 cells
    ("ego", "next_obs.goal_dist", _set((0, 2), 32767), "goal_dist"),
    ("alt", "obs.goal_dist", _set((0, 1), -32768), "goal_dist"),
    ("alt", "observed", _set_byte(0, 7), "observed"),
    ("ego", "action", _set(0, 6), "action"),
    ("alt", "action", _set(0, -1), "action"),
    ("ego", "next_action", _set(0, 9), "next_action"),
    ("alt", "next_action", _set(-1, 127), "next_action"),
    ("ego", "ret", _set(0, np.nan), "ret"),
    ("ego", "ret", _set(0, np.inf), "ret"),
    ("alt", "ret", _set(0, -np.inf), "ret"),
    ("ego", "ret", _set(0, 1e30), "ret"),
    ("alt", "ret", _set(-1, -1e30), "ret"),
    ("ego", "ret", _set(0, 0.5), "ret"),  # rewards are never positive
    ("ego", "ret", _set(0, -3.5), "ret"),  # T = 3 steps of -1 at most
    ("ego", "discount", _set(0, 0.5), "discount"),  # gamma = 1: 0 or 1 only
    ("alt", "discount", _set(0, np.nan), "discount"),
    ("ego", "discount", _set(0, 2.0), "discount"),
    ("alt", "relative", _set(0, 0), "relative"),  # i in j's cell
    ("alt", "relative", _set((0, 0), R + 1), "relative"),  # outside i's view
    ("alt", "next_relative", _set((0, 0), 6), "next_relative"),  # off any 6x6 map
    ("alt", "next_relative", _set(0, 0), "next_relative"),
]


@pytest.mark.parametrize(("kind", "name", "fn", "reason"), RANGE_CASES)
def test_a_value_out_of_range_is_rejected(poaql, kind: str, name: str, fn, reason: str) -> None:
    cfg, chunk = poaql
    assert _reason(cfg, encode_chunk(_edit(chunk, kind, name, fn))) == reason


# ---- rules across fields ------------------------------------------------------------------------
def _first(mask: np.ndarray) -> int:
    hits = np.flatnonzero(mask)
    assert hits.size, "the chunk has no sample to edit for this case"
    return int(hits[0])


def test_the_view_centre_shows_the_agent(poaql) -> None:
    cfg, chunk = poaql
    edited = _edit(chunk, "ego", "obs.view", _set((0, R, R), CELL_IDLE))  # a moving agent
    assert _reason(cfg, encode_chunk(edited)) == "view_centre"


def test_cells_off_the_map_are_obstacles(poaql) -> None:
    cfg, chunk = poaql
    s = _first(chunk.ego.obs.position[:, 0] < R)  # its top view row lies off the 6x6 map
    edited = _edit(chunk, "ego", "obs.view", _set((s, 0, R), CELL_EMPTY))
    assert _reason(cfg, encode_chunk(edited)) == "view_edge"


def test_history_slot_0_matches_the_view(poaql) -> None:
    cfg, chunk = poaql
    view = chunk.alt.obs.view
    far = np.ones((9, 9), bool)
    far[R - 1 : R + 2, R - 1 : R + 2] = False  # away from the centre and the moves' cells
    s, r, c = (int(i) for i in np.argwhere((view == CELL_EMPTY) & far)[0])
    edited = _edit(chunk, "alt", "obs.view", _set((s, r, c), CELL_OBSTACLE))
    assert _reason(cfg, encode_chunk(edited)) == "obstacle_view"
    bit = r * 9 + c
    flip = _edit(chunk, "alt", "obs.obstacle_history", _set((s, 0, bit // 8), 128 >> (bit % 8)))
    assert _reason(cfg, encode_chunk(flip)) == "obstacle_view"


def test_action_history_has_no_gaps_and_loading_agents_loaded(poaql) -> None:
    cfg, chunk = poaql
    s = _first(chunk.ego.obs.action_history[:, 1] >= 0)
    gap = _edit(chunk, "ego", "obs.action_history", _set((s, 0), -1))
    assert _reason(cfg, encode_chunk(gap)) == "action_history"


def test_the_valid_mask_agrees_with_view_status_and_goal(poaql) -> None:
    cfg, chunk = poaql
    no_stop = _edit(chunk, "ego", "obs.valid", _set((0, STOP), False))
    assert _reason(cfg, encode_chunk(no_stop)) == "valid_mask"
    away = ~(chunk.ego.next_obs.goal_offset == 0).all(-1)
    s = _first(away)
    load = _edit(chunk, "ego", "next_obs.valid", _set((s, LOAD), True))  # not on its goal
    assert _reason(cfg, encode_chunk(load)) == "valid_mask"
    # A move into an obstacle (or off the map) marked valid.
    blocked = chunk.alt.obs.view[:, R - 1, R] == CELL_OBSTACLE
    s = _first(blocked)
    up = _edit(chunk, "alt", "obs.valid", _set((s, 0), True))
    assert _reason(cfg, encode_chunk(up)) == "valid_mask"


def test_a_one_cell_view_trusts_the_moves_and_checks_the_rest() -> None:
    cfg = _cfg("iql-team", "env.fov=1")
    chunk = _chunks(cfg, 1)[0]
    assert chunk.ego is not None
    valid = chunk.ego.obs.valid
    # A sample with a valid move that stood still: its moves flipped pass (the view shows
    # nothing to check them against), a mask without stop or with load off the goal does not.
    s = _first((valid[:, 0] | valid[:, 1]) & (chunk.ego.action >= STOP))
    moves = _edit(chunk, "ego", "obs.valid", _set((s, slice(0, 4)), ~valid[s, :4]))
    assert decode_chunk(cfg, encode_chunk(moves)).env_steps == chunk.env_steps
    no_stop = _edit(chunk, "ego", "obs.valid", _set((s, STOP), False))
    assert _reason(cfg, encode_chunk(no_stop)) == "valid_mask"
    s = _first(~(chunk.ego.obs.goal_offset == 0).all(-1))
    load = _edit(chunk, "ego", "obs.valid", _set((s, LOAD), True))  # not on its goal
    assert _reason(cfg, encode_chunk(load)) == "valid_mask"


def test_the_goal_is_on_the_map(poaql) -> None:
    cfg, chunk = poaql
    pos = chunk.ego.obs.position
    s = _first(pos[:, 0] <= 4)  # an offset of -(row + 1) is in range but points off the map
    edited = _edit(chunk, "ego", "obs.goal_offset", _set((s, 0), -(int(pos[s, 0]) + 1)))
    assert _reason(cfg, encode_chunk(edited)) == "goal"


# ---- goal distances ------------------------------------------------------------------------------
def test_real_goal_distances_exercise_every_rule(poaql) -> None:
    """The clean chunk has what the rules tell apart: blocked neighbours (-1), agents on their
    goal (0) and off it, neighbours one step nearer and one step farther."""
    cfg, chunk = poaql
    for samples in (chunk.ego, chunk.alt):
        for rec in (samples.obs, samples.next_obs):
            d = rec.goal_dist
            assert d.dtype == np.int16 and d.shape[1:] == (5,)
            on_goal = (rec.goal_offset == 0).all(-1)
            assert ((d[:, 4] == 0) == on_goal).all() and (d[:, 4] >= 0).all()
            assert (d[:, 4] >= np.abs(rec.goal_offset.astype(int)).sum(-1)).all()
            near = d[:, :4].astype(int)
            assert ((near == -1) | (np.abs(near - d[:, 4:].astype(int)) == 1)).all()
    d = np.concatenate([chunk.ego.obs.goal_dist, chunk.alt.obs.goal_dist]).astype(int)
    assert (d[:, :4] == -1).any() and (d[:, 4] == 0).any() and (d[:, 4] > 0).any()
    assert (d[:, :4] == d[:, 4:] - 1).any() and (d[:, :4] == d[:, 4:] + 1).any()
    validation.check_chunk(validation.limits_of(cfg), chunk)


def test_the_agent_stands_on_a_free_cell(poaql) -> None:
    cfg, chunk = poaql
    for kind, name in (("ego", "obs.goal_dist"), ("alt", "next_obs.goal_dist")):
        edited = _edit(chunk, kind, name, _set((0, 4), -1))
        assert _reason(cfg, encode_chunk(edited)) == "goal_dist_cell"


def test_the_distance_is_0_exactly_on_the_goal(poaql) -> None:
    cfg, chunk = poaql
    rec = chunk.ego.next_obs
    on_goal = (rec.goal_offset == 0).all(-1)
    away = _first(~on_goal)
    edited = _edit(chunk, "ego", "next_obs.goal_dist", _set((away, 4), 0))
    assert _reason(cfg, encode_chunk(edited)) == "goal_dist_zero"
    alt_on_goal = (chunk.alt.next_obs.goal_offset == 0).all(-1)
    recs = [("ego", "next_obs", on_goal), ("alt", "next_obs", alt_on_goal)]
    kind, part, mask = next((k, p, m) for k, p, m in recs if m.any())
    edited = _edit(chunk, kind, f"{part}.goal_dist", _set((_first(mask), 4), 1))
    assert _reason(cfg, encode_chunk(edited)) == "goal_dist_zero"


def test_no_path_is_shorter_than_manhattan(poaql) -> None:
    """Every distance of the record one step from the goal (as if a shortcut existed): the
    neighbours stay one step apart, only Manhattan catches it."""
    cfg, chunk = poaql
    rec = chunk.alt.obs
    manhattan = np.abs(rec.goal_offset.astype(int)).sum(-1)
    s = _first(manhattan >= 2)
    shift = int(rec.goal_dist[s, 4]) - 1

    def fn(a: np.ndarray) -> None:
        a[s] = np.where(a[s] >= 0, a[s] - shift, -1)

    edited = _edit(chunk, "alt", "obs.goal_dist", fn)
    assert _reason(cfg, encode_chunk(edited)) == "goal_dist_manhattan"


def test_a_neighbour_is_one_step_nearer_or_farther(poaql) -> None:
    cfg, chunk = poaql
    d = chunk.ego.obs.goal_dist
    s, k = (int(i) for i in np.argwhere(d[:, :4] >= 0)[0])
    for value in (int(d[s, 4]), int(d[s, 4]) + 3):  # the same distance, or three steps more
        edited = _edit(chunk, "ego", "obs.goal_dist", _set((s, k), value))
        assert _reason(cfg, encode_chunk(edited)) == "goal_dist_step"
    # VDN's joint samples: the rule sees every agent of the [S, N] record.
    vdn = _cfg("vdn")
    vchunk = _chunks(vdn, 1)[0]
    dv = vchunk.ego.next_obs.goal_dist  # [S, N, 5]: the joint layout flattens agents
    s, n, k = (int(i) for i in np.argwhere(dv[..., :4] >= 0)[-1])
    edited = _edit(vchunk, "ego", "next_obs.goal_dist", _set((s, n, k), int(dv[s, n, 4]) + 2))
    assert _reason(vdn, encode_chunk(edited)) == "goal_dist_step"


def test_obs_and_next_obs_are_one_agent(poaql) -> None:
    cfg, chunk = poaql
    nxt = chunk.ego.next_obs
    goal_row = nxt.position[:, 0] + nxt.goal_offset[:, 0]
    # Move the goal one row down where it stays on the map and off the agent's cell.
    ok = (goal_row + 1 <= 5) & ~((nxt.goal_offset[:, 0] == -1) & (nxt.goal_offset[:, 1] == 0))
    s = _first(ok)
    edited = _edit(chunk, "ego", "next_obs.goal_offset", _set((s, 0), nxt.goal_offset[s, 0] + 1))
    assert _reason(cfg, encode_chunk(edited)) == "same_agent"


def test_actions_are_valid_where_taken(poaql) -> None:
    cfg, chunk = poaql
    invalid = ~chunk.ego.obs.valid
    s, a = (int(i) for i in np.argwhere(invalid)[0])
    assert _reason(cfg, encode_chunk(_edit(chunk, "ego", "action", _set(s, a)))) == "action"
    invalid = ~chunk.ego.next_obs.valid
    s, a = (int(i) for i in np.argwhere(invalid)[0])
    edited = _edit(chunk, "ego", "next_action", _set(s, a))
    assert _reason(cfg, encode_chunk(edited)) == "next_action"


def test_discount_0_means_every_agent_is_idle(poaql) -> None:
    cfg, chunk = poaql
    s = _first((chunk.ego.discount == 1) & (chunk.ego.next_obs.status != IDLE))
    edited = _edit(chunk, "ego", "discount", _set(s, 0.0))
    assert _reason(cfg, encode_chunk(edited)) == "terminal"


def test_pairs_agree_with_the_views(poaql) -> None:
    cfg, chunk = poaql
    alt = chunk.alt
    in_view = (np.abs(alt.next_relative) <= R).all(-1)
    s = _first(alt.observed & in_view)  # all neighbours kept: observed == in view
    edited = _edit(chunk, "alt", "observed", _set(s, False))
    assert _reason(cfg, encode_chunk(edited)) == "partner"
    # i moved to a cell of j's view that shows no agent.
    view = alt.obs.view
    for s in range(alt.ret.shape[0]):
        empty = np.argwhere(view[s] == CELL_EMPTY)
        if empty.size:
            r, c = (int(i) for i in empty[0])
            rel = np.array([R - r, R - c], np.int16)
            edited = _edit(chunk, "alt", "relative", _set(s, rel))
            assert _reason(cfg, encode_chunk(edited)) == "partner"
            return
    raise AssertionError("no empty cell in any view")


# ---- counts, metadata, episodes ----------------------------------------------------------------
def test_sample_counts_must_fit_the_env_steps_and_the_method(poaql) -> None:
    cfg, chunk = poaql
    lim = validation.limits_of(cfg)

    def repeated(k: int) -> Chunk:
        arrays = [np.concatenate([a] * k) for _, a in flatten(chunk.ego)]
        return dataclasses.replace(chunk, ego=unflatten(type(chunk.ego), arrays))

    most = lim.max_samples("ego", chunk.env_steps)  # (12 env steps + 2 envs x T) x 3 agents
    assert most == 54
    assert _reason(cfg, encode_chunk(repeated(most // chunk.ego.ret.shape[0] + 1))) == "count"
    assert _reason(cfg, encode_chunk(repeated(40))) == "size"  # longer than any legal array
    one = dataclasses.replace(chunk, ego=unflatten(
        type(chunk.ego), [a[:1] for _, a in flatten(chunk.ego)]))  # fmt: skip
    assert _reason(cfg, encode_chunk(one)) == "count"  # more pairs than one j allows
    vdn = _cfg("vdn")
    vdn_chunk = _chunks(vdn, 1)[0]
    with_pairs = dataclasses.replace(vdn_chunk, alt=chunk.alt)
    assert _reason(vdn, encode_chunk(with_pairs)) == "count"


def _with_meta(chunk: Chunk, **meta: Any) -> bytes:
    message = msgpack.unpackb(encode_chunk(chunk), raw=False)
    for key, value in meta.items():
        if value is KeyError:
            del message["meta"][key]
        else:
            message["meta"][key] = value
    return msgpack.packb(message, use_bin_type=True)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("env_steps", -2),
        ("env_steps", 3),  # not a whole number of batched steps (2 envs)
        ("env_steps", 10**9),
        ("env_steps", 12.0),
        ("env_steps", True),
        ("policy_version", -2),
        ("policy_version", 2**60),
        ("policy_version", "3"),
        ("worker", -1),
        ("worker", 70_000),
        ("worker", None),
        ("act_seconds", float("nan")),
        ("act_seconds", float("inf")),
        ("act_seconds", -1.0),
        ("act_seconds", "0.5"),
        ("episodes", "none"),
        ("episodes", [1]),
        ("extra", 1),
        ("worker", KeyError),
    ],
)
def test_insane_metadata_is_rejected(poaql, field: str, value: Any) -> None:
    cfg, chunk = poaql
    reason = _reason(cfg, _with_meta(chunk, **{field: value}))
    assert reason in ("meta", "episodes"), reason


def test_the_worker_id_travels_with_a_rejection(poaql) -> None:
    cfg, chunk = poaql
    with pytest.raises(WireError) as info:
        decode_chunk(cfg, encode_chunk(_edit(chunk, "ego", "ret", _set(0, np.nan))))
    assert info.value.worker == 3
    with pytest.raises(WireError) as info:
        decode_chunk(cfg, _with_meta(chunk, worker=-5))
    assert info.value.worker is None
    with pytest.raises(WireError) as info:
        decode_chunk(cfg, b"junk")
    assert info.value.worker is None and info.value.reason == "msgpack"


def _episode(**edit: Any) -> dict[str, Any]:
    e = {"env_index": 1, "length": 12, "soc": 20, "complete_rate": 2 / 3, "success": False,
         "makespan": 12, "lower_bound": 9, "terminated": False, "agents": 3,
         "tasks": 2}  # fmt: skip
    e.update(edit)
    return e


@pytest.mark.parametrize(
    "episode",
    [
        _episode(length=0),
        _episode(length=13),  # the horizon is 12
        _episode(length=7),  # truncated before the horizon
        _episode(complete_rate=0.5),  # not a whole number of 3 agents
        _episode(complete_rate=1.2),
        _episode(complete_rate=1.0),  # all complete but no success
        _episode(complete_rate=1.0, success=True),  # success without termination
        _episode(terminated=True, length=5),  # terminated without success
        _episode(soc=37),  # more than 3 agents x 12 steps
        _episode(agents=2, soc=25),  # more than its 2 agents x 12 steps
        _episode(agents=2),  # 2/3 is not a whole number of 2 agents
        _episode(agents=4),  # more than the env's 3 slots
        _episode(agents=0),
        _episode(tasks=3),  # one-shot: one task per complete agent (2 of 3)
        _episode(tasks=-1),
        _episode(makespan=13),
        _episode(env_index=2),  # 2 envs
        _episode(soc="20"),
        _episode(extra=1),
        {"length": 12},
    ],
)
def test_insane_episode_statistics_are_rejected(poaql, episode: dict[str, Any]) -> None:
    cfg, chunk = poaql
    assert decode_chunk(cfg, _with_meta(chunk, episodes=[_episode()]))  # the template is sane
    assert _reason(cfg, _with_meta(chunk, episodes=[episode])) == "episodes"


def test_more_episodes_than_env_steps_are_rejected(poaql) -> None:
    cfg, chunk = poaql
    payload = _with_meta(chunk, episodes=[_episode()] * (chunk.env_steps + 1))
    assert _reason(cfg, payload) == "episodes"


# ---- forged msgpack lengths ------------------------------------------------------------------
@pytest.mark.parametrize(
    "header",
    [
        b"\xc6\x7f\xff\xff\xff",  # bin 32 of 2 GiB
        b"\xdd\xff\xff\xff\xff",  # array 32 of 4 G entries
        b"\xdf\xff\xff\xff\xff",  # map 32
        b"\xdb\x7f\xff\xff\xff",  # str 32
        b"\xc9\x7f\xff\xff\xff\x01",  # ext 32
        b"\xd4\x01\x00",  # any ext: none in a chunk
    ],
)
def test_forged_lengths_allocate_nothing(poaql, header: bytes) -> None:
    cfg, _ = poaql
    t0 = time.perf_counter()
    assert _reason(cfg, header + b"\x00" * 64) in ("size", "msgpack")
    assert time.perf_counter() - t0 < 0.5


def test_a_forged_array_length_inside_a_real_message_is_rejected(poaql) -> None:
    cfg, chunk = poaql
    payload = encode_chunk(chunk)
    view = chunk.ego.obs.view.tobytes()
    at = payload.index(view)  # the raw bytes follow their bin header
    header_at = at - 5 if payload[at - 5] == 0xC6 else at - 3  # bin 32 or bin 16
    assert payload[header_at] in (0xC5, 0xC6)
    forged = payload[:header_at] + b"\xc6\x7f\xff\xff\xff" + payload[at:]
    assert _reason(cfg, forged) == "msgpack"  # 2 GiB announced, the payload ends first
    key = b"\xa6arrays\xdc"  # the egoistic list of 20 arrays (array 16)
    at = payload.index(key) + len(key)
    forged = payload[:at] + b"\xff\xff" + payload[at + 2 :]  # a list of 65,535
    assert _reason(cfg, forged) == "size"
    lim = validation.limits_of(cfg)
    assert _reason(cfg, b"\x00" * (lim.max_payload + 1)) == "size"


@pytest.mark.parametrize("method", ["poaql", "iql-penalty"])
def test_lifelong_chunks_pass_and_a_goal_change_without_the_cut_is_rejected(method: str) -> None:
    """Lifelong tasks: samples cut at a task's completion (discount 0) show the next task in
    next_obs, a new goal and moving again; the validator accepts exactly those."""
    cfg = _cfg(method, "env.tasks=lifelong", "env.max_steps=40", "env.loading_steps=1")
    chunks = _chunks(cfg, 12)
    cut = 0
    for chunk in chunks:
        decode_chunk(cfg, encode_chunk(chunk))  # every real chunk is accepted
        ego = chunk.ego
        assert ego is not None
        goal = ego.obs.position + ego.obs.goal_offset
        next_goal = ego.next_obs.position + ego.next_obs.goal_offset
        moved = (goal != next_goal).any(-1)
        assert (ego.discount[moved] == 0).all()  # a new goal only where the window was cut
        cut += int(moved.sum())
    assert cut > 0

    # A cut sample whose next_obs shows a new goal, its discount forged back to 1: rejected.
    def moved(c: Chunk) -> np.ndarray:
        assert c.ego is not None
        goal = c.ego.obs.position + c.ego.obs.goal_offset
        return (goal != c.ego.next_obs.position + c.ego.next_obs.goal_offset).any(-1)

    chunk = next(c for c in chunks if moved(c).any())
    assert chunk.ego is not None
    chunk.ego.discount[int(np.flatnonzero(moved(chunk))[0])] = 1.0
    assert _reason(cfg, encode_chunk(chunk)) == "same_agent"
