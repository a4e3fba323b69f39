"""The observation spec (env/observation_spec.py) against what it describes: the record types
name its fields in its order, the env's arrays have its dtypes, shapes and value ranges, and
its table at one config, written out here by hand, is what the wire and validation rely on."""

from __future__ import annotations

import numpy as np
import pytest

from poaql_dist.env import observation_spec as spec
from poaql_dist.env.batched import AgentObs, WarehouseEnv
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.observation_spec import ValueRange
from poaql_dist.policies.features import AgentRecord
from poaql_dist.policies.reference import RandomPolicy


def test_the_record_types_hold_the_spec_fields_in_order() -> None:
    assert AgentObs._fields == spec.OBSERVATION_NAMES
    assert AgentRecord._fields == spec.RECORD_NAMES
    assert spec.RECORD_NAMES == tuple(n for n in spec.OBSERVATION_NAMES if n != "neighbors")


# The table at a 6 x 8 map, fov 5, history 3, 4 agents (3 neighbour slots), by hand:
# (dtype, shape per agent, value range: one, or (row, column), or None for any byte).
HAND_TABLE: dict[str, tuple[str, tuple[int, ...], object]] = {
    "view": ("|u1", (5, 5), (0, 4)),  # cell codes empty .. moving
    "obstacle_history": ("|u1", (4, 4), None),  # 3 + 1 views of 25 bits in 4 bytes
    "action_history": ("|i1", (3,), (-1, 5)),
    "goal_offset": ("<i2", (2,), ((-5, 5), (-7, 7))),
    "status": ("|i1", (), (0, 2)),
    "position": ("<i2", (2,), ((0, 5), (0, 7))),
    "valid": ("|b1", (6,), (0, 1)),
    "goal_dist": ("<i2", (5,), (-1, 48)),
    "neighbors": ("<i2", (3,), (-1, 3)),
}
SMALL = EnvConfig(height=6, width=8, fov=5, history=3, num_agents=4)


def _pairs(bounds: spec.Bounds | None) -> object:
    if bounds is None:
        return None
    if isinstance(bounds, ValueRange):
        return (bounds.low, bounds.high)
    return tuple((r.low, r.high) for r in bounds)


def test_the_spec_at_one_config_is_the_hand_table() -> None:
    got = {
        f.name: (f.dtype.str, f.shape(SMALL), _pairs(f.bounds(SMALL) if f.bounds else None))
        for f in spec.OBSERVATION
    }
    assert got == HAND_TABLE
    assert list(got) == list(HAND_TABLE)  # the order too
    # Bytes per record: 25 + 16 + 3 + 4 + 1 + 4 + 6 + 10 (the neighbour list is not in it).
    assert spec.record_bytes(SMALL) == 69
    bits = {f.name: f.bits(SMALL) for f in spec.OBSERVATION if f.bits is not None}
    assert bits == {"obstacle_history": 25}
    assert spec.layout(SMALL, (7,))[-1] == ("goal_dist", "<i2", (7, 5))


def _check(obs: AgentObs, cfg: EnvConfig, batch: int) -> None:
    for f in spec.OBSERVATION:
        a = getattr(obs, f.name)
        assert a.dtype == f.dtype and a.dtype.str == f.dtype.str, f.name
        assert a.shape == (batch, cfg.num_agents, *f.shape(cfg)), f.name
        if f.bits is not None:
            spare = 8 * a.shape[-1] - f.bits(cfg)
            assert not (a[..., -1] & ((1 << spare) - 1)).any(), f.name
        if f.bounds is None:
            continue
        bounds = f.bounds(cfg)
        values = a.view(np.uint8) if a.dtype == np.bool_ else a
        ranges = [(values, bounds)] if isinstance(bounds, ValueRange) else [
            (values[..., k], r) for k, r in enumerate(bounds)]  # fmt: skip
        for v, r in ranges:
            assert r.low <= v.min() and v.max() <= r.high, (f.name, r)


@pytest.mark.parametrize(
    "cfg",
    [
        SMALL,
        EnvConfig(height=10, width=10, density=0.2, num_agents=10),
        EnvConfig(height=5, width=9, fov=7, num_agents=6, max_neighbors=2),
        EnvConfig(height=7, width=7, fov=3, history=1, num_agents=2),
    ],
)
def test_the_env_writes_what_the_spec_says(cfg: EnvConfig) -> None:
    env = WarehouseEnv(cfg, batch=3)
    obs = env.reset(seed=[1, 2, 3])
    policy = RandomPolicy(seed=0)
    for _ in range(2 * cfg.height):  # auto-reset: some episodes end and start again
        _check(obs, cfg, 3)
        res = env.step(*policy.act(env, obs))
        if res.final_obs is not None:
            _check(res.final_obs, cfg, 3)
        obs = res.obs


def test_a_record_takes_its_fields_by_name() -> None:
    arrays = {n: np.full((1, 2), k, np.int16) for k, n in enumerate(spec.OBSERVATION_NAMES)}
    obs = AgentObs(**arrays)
    rec = AgentRecord.of(obs)
    for name in spec.RECORD_NAMES:
        assert getattr(rec, name) is arrays[name]


def test_cast_copies_into_the_spec_dtypes_and_refuses_other_fields() -> None:
    arrays = {n: np.zeros((1, 1, 2), np.int64) for n in spec.OBSERVATION_NAMES}
    out = spec.cast(arrays)
    assert [a.dtype for a in out.values()] == [f.dtype for f in spec.OBSERVATION]
    assert all(out[n] is not arrays[n] for n in arrays)
    with pytest.raises(ValueError, match="expected"):
        spec.cast(dict(reversed(list(arrays.items()))))
    with pytest.raises(ValueError, match="expected"):
        spec.cast({n: a for n, a in arrays.items() if n != "goal_dist"})
