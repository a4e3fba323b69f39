"""Policies: action values to actions (selection), heuristics, and non-learned references."""
