"""What a test needs from the machine (tests/conftest.py): missing, it skips with the reason;
under CI=true it fails, so CI cannot go green by skipping the browser or MovingAI tests."""

from __future__ import annotations

import pytest

from tests import conftest


def test_a_missing_requirement_skips_here_and_fails_under_ci(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    conftest.require(True, "present: nothing happens")
    monkeypatch.setattr(conftest, "IN_CI", False)
    with pytest.raises(pytest.skip.Exception, match="no chromium"):
        conftest.require(False, "no chromium")
    monkeypatch.setattr(conftest, "IN_CI", True)
    with pytest.raises(pytest.fail.Exception, match=r"no chromium \(CI=true: required"):
        conftest.require(False, "no chromium")


def test_only_the_named_waiver_lets_ci_skip_missing_data(monkeypatch: pytest.MonkeyPatch) -> None:
    """.ci/run sets POAQL_CI_WITHOUT_MOVINGAI=1 (and logs it) only where the maps are absent."""
    monkeypatch.setattr(conftest, "IN_CI", True)
    monkeypatch.delenv("POAQL_CI_WITHOUT_MOVINGAI", raising=False)
    with pytest.raises(pytest.fail.Exception, match="required"):
        conftest.require(False, "no maps", "POAQL_CI_WITHOUT_MOVINGAI")
    monkeypatch.setenv("POAQL_CI_WITHOUT_MOVINGAI", "1")
    with pytest.raises(pytest.skip.Exception, match=r"no maps \(POAQL_CI_WITHOUT_MOVINGAI=1\)"):
        conftest.require(False, "no maps", "POAQL_CI_WITHOUT_MOVINGAI")
    with pytest.raises(pytest.fail.Exception, match="required"):  # other needs stay strict
        conftest.require(False, "no chromium")
