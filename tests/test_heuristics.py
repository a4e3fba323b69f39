"""The egoistic heuristic H_e (policies/selection.py), written once: hand-computed values, the
integer formula on random offsets bit for bit, and the networks' input (features.decode)
reading the same function."""

from __future__ import annotations

import numpy as np
import torch

from poaql_dist.env.rules import ACTION_DELTAS, NUM_ACTIONS
from poaql_dist.policies.features import AgentRecord, decode
from poaql_dist.policies.selection import heuristic_egoistic


def test_hand_computed_values() -> None:
    offsets = np.array([[2, -1], [0, 0], [-3, 0]], dtype=np.int16)  # goal - position
    #         up     down   left   right  stop   load
    assert heuristic_egoistic(offsets).tolist() == [
        [-5.0, -3.0, -3.0, -5.0, -4.0, 0.0],
        [-2.0, -2.0, -2.0, -2.0, -1.0, 0.0],  # on the goal: stop is best, load is 0
        [-3.0, -5.0, -5.0, -5.0, -4.0, 0.0],
    ]


def test_the_integer_formula_bit_for_bit_on_random_offsets() -> None:
    rng = np.random.default_rng(0)
    for high, dtype in ((4, np.int16), (700, np.int16), (32_767, np.int16), (2**22, np.int64)):
        offsets = rng.integers(-high, high + 1, (50, 7, 2)).astype(dtype)
        moved = offsets[..., None, :].astype(np.int64) - ACTION_DELTAS  # [50, 7, 6, 2]
        exact = -(1 + np.abs(moved).sum(-1))
        exact[..., NUM_ACTIONS - 1] = 0
        h = heuristic_egoistic(offsets)
        assert h.dtype == np.float32 and h.shape == (50, 7, NUM_ACTIONS)
        assert np.array_equal(h, exact.astype(np.float32))
        assert np.array_equal(np.signbit(h), exact < 0)  # load is +0.0, never -0.0


def test_the_networks_read_the_same_heuristic() -> None:
    rng = np.random.default_rng(1)
    s, fov = 64, 5
    rec = AgentRecord(
        view=rng.integers(0, 5, (s, fov, fov)).astype(np.uint8),
        obstacle_history=np.zeros((s, 2, 4), dtype=np.uint8),
        action_history=np.full((s, 1), -1, dtype=np.int8),
        goal_offset=rng.integers(-9, 10, (s, 2)).astype(np.int16),
        status=rng.integers(0, 3, s).astype(np.int8),
        position=np.zeros((s, 2), dtype=np.int16),
        valid=np.ones((s, NUM_ACTIONS), dtype=np.bool_),
        goal_dist=np.zeros((s, 5), dtype=np.int16),
    )
    h = decode(rec, fov, 0.9).h_ego
    assert h.dtype == torch.float32
    assert torch.equal(h, torch.from_numpy(heuristic_egoistic(rec.goal_offset)))
