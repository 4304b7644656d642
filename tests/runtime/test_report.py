"""How the summary says each process ended, and what that makes of the run's status."""

from __future__ import annotations

from runtime.report import process_outcomes, run_status
from runtime.settings import RunConfig


def _config() -> RunConfig:
    return RunConfig().with_overrides(mode="dfl", silos=3, rounds=8, topology="gaia")


def test_a_silo_that_caught_up_finished_with_rounds_skipped_and_one_that_stopped_did_not():
    outcomes = process_outcomes(_config(), {}, {}, {"0": 8, "1": 7, "2": 5}, True,
                                last_round={"0": 7, "1": 7, "2": 4})
    assert outcomes == {"coordinator": "finished", "silo-0": "finished",
                        "silo-1": "finished, 1 of 8 rounds skipped (caught up)",
                        "silo-2": "stopped after 5 of 8 rounds"}


def test_failures_and_membership_name_the_outcome_before_the_counts():
    failures = {"silo-1": {"exit": -9, "why": "killed (signal 9)"}}
    membership = {"out": {"2": "absent"}, "absent": [2]}
    outcomes = process_outcomes(_config(), failures, membership, {"0": 8, "1": 3, "2": 0}, True,
                                last_round={"0": 7, "1": 2, "2": -1})
    assert outcomes["silo-1"] == "killed (signal 9)" and outcomes["silo-2"] == "absent"
    summary = {"rmse": 0.2, "mae": 0.1, "processes": outcomes}
    assert run_status(True, summary, failures, membership) == "degraded"
    assert run_status(False, summary, failures, membership) == "failed"
    assert run_status(True, {**summary, "rmse": float("nan")}, {}, {}) == "failed"
    clean = {"rmse": 0.2, "mae": 0.1, "processes": {"coordinator": "finished", "silo-0": "finished"}}
    assert run_status(True, clean, {}, {}) == "complete"
    skipped = {**clean, "processes": {**clean["processes"], "silo-1": "finished, 1 of 8 rounds skipped (caught up)"}}
    assert run_status(True, skipped, {}, {}) == "degraded"
