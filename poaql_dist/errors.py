"""The user-error type: the bottom floor, so every layer may raise it (docs/architecture.md)."""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""
