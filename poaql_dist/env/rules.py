"""Actions, statuses and observation codes of the warehouse MAPF environment
(docs/semantics.md §2, §4).

These are the project's vocabulary: every other module imports them from here.
"""

from __future__ import annotations

import numpy as np

# Action indices (docs/semantics.md §2).
UP, DOWN, LEFT, RIGHT, STOP, LOAD = 0, 1, 2, 3, 4, 5
NUM_ACTIONS = 6
ACTION_NAMES = ("up", "down", "left", "right", "stop", "load")
# Row/col displacement of each action; stop and load stay in place.
ACTION_DELTAS = np.array([[-1, 0], [1, 0], [0, -1], [0, 1], [0, 0], [0, 0]], dtype=np.int64)

# Agent statuses.
MOVING, LOADING, IDLE = 0, 1, 2
NUM_STATUSES = 3
STATUS_NAMES = ("moving", "loading", "idle")

# Cell codes of a stored local view (uint8) and the values the network decodes them to.
CELL_EMPTY, CELL_OBSTACLE, CELL_IDLE, CELL_LOADING, CELL_MOVING = 0, 1, 2, 3, 4
CELL_VALUES = np.array([0.0, 1.0, 0.3, 0.7, 2.0], dtype=np.float32)
# Cell code an agent of each status shows in a view, indexed by status.
STATUS_CELL_CODE = np.array([CELL_MOVING, CELL_LOADING, CELL_IDLE], dtype=np.uint8)

# The names of the env's rules (conflict modes, penalty rules, task modes, goal rules) are
# typed once in env/config.py, beside the keys that take them.
