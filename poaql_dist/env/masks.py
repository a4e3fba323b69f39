"""The valid-action mask of agents known only by their surroundings, by the env's own rule.

The rule (docs/semantics.md §2) is written once, in `kernels.valid_masks`, which the batched env
runs on its maps every step. A chunk keeps no map: each agent's view shows the cells around it.
`valid_masks_around` applies the same kernel to those cells, so the replay's check of a
recorded mask (`chunks.validation`) is the env's rule and not a second copy of it.
"""

from __future__ import annotations

import numpy as np

from poaql_dist.env import kernels
from poaql_dist.env.rules import NUM_ACTIONS


def valid_masks_around(
    blocked: np.ndarray, status: np.ndarray, goal_offset: np.ndarray, stay: bool
) -> np.ndarray:
    """The valid masks of S agents, each alone on the 3 x 3 map of the cells around it.

    blocked bool [S, 3, 3]: obstacles (cells off the map count as obstacles) with the agent at
    the centre; status int8 [S]; goal_offset int [S, 2] = goal - position; `stay`: the goal
    rule `stay` (load never valid). Returns bool [S, 6], what `kernels.valid_masks` writes.
    """
    s = blocked.shape[0]
    pos = np.ones((s, 1, 2), dtype=np.int64)  # the centre of the 3 x 3 map
    goals = pos + goal_offset.reshape(s, 1, 2).astype(np.int64)
    out = np.empty((s, 1, NUM_ACTIONS), dtype=np.bool_)
    kernels.valid_masks(
        np.ascontiguousarray(blocked, dtype=np.bool_),
        np.ones(s, dtype=np.int64),
        pos,
        goals,
        np.ascontiguousarray(status, dtype=np.int8).reshape(s, 1),
        out,
        bool(stay),
    )
    return out.reshape(s, NUM_ACTIONS)
