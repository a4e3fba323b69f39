"""Evaluation: fixed-seed cases of SPEC section 8, greedy rollouts, summaries and plots."""
