"""Benchmarks that print their figures as JSON (speed goals live here, not in timed tests)."""
