"""Hand-drawn maps for tests: '#' obstacle, '.' free, 'A'..'Z' agent starts, 'a'..'z' goals.

Agent k is the k-th capital letter present (A = 0, B = 1, ...); its goal is the same letter in
lower case. Cells are separated by spaces so the pictures stay readable.
"""

from __future__ import annotations

import numpy as np

from poaql_dist.env.instance import Instance


def parse(picture: str) -> tuple[np.ndarray, dict[str, tuple[int, int]]]:
    rows = [line.split() for line in picture.strip().splitlines()]
    width = len(rows[0])
    assert all(len(r) == width for r in rows), "ragged drawing"
    obstacles = np.array([[ch == "#" for ch in row] for row in rows], dtype=bool)
    marks = {ch: (r, c) for r, row in enumerate(rows) for c, ch in enumerate(row) if ch.isalpha()}
    return obstacles, marks


def instance(picture: str, goals: dict[str, tuple[int, int]] | None = None) -> Instance:
    """Build an Instance; goals missing from the drawing may be given explicitly."""
    obstacles, marks = parse(picture)
    letters = sorted(ch for ch in marks if ch.isupper())
    goals = dict(goals or {})
    for ch in letters:
        if ch not in goals:  # (setdefault would look the lower-case mark up regardless)
            goals[ch] = marks[ch.lower()]
    starts = np.array([marks[ch] for ch in letters], dtype=np.int64)
    goal_arr = np.array([goals[ch] for ch in letters], dtype=np.int64)
    return Instance(obstacles, starts, goal_arr, name="drawn")
