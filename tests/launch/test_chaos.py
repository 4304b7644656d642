"""The chaos suite's own machinery, in real processes over real Zenoh on a 3-silo underlay:
the faults are injected, the outcome is read from the run directory, and a broken run is
seen as broken."""

from __future__ import annotations

import json

import pytest

from fedcdl.launch.chaos import SCENARIOS, Scenario, kill_share, run_scenario

pytestmark = pytest.mark.process


def test_kill_of_two_of_three_silos_leaves_the_survivor_finishing_every_round(triangle, tmp_path):
    gml, data = triangle
    scenario = Scenario("kill67", {"deadline_s": 20.0}, kill_share(0.67))
    outcome = run_scenario(scenario, tmp_path / "chaos" / "run", data, str(gml), rounds=6, seed=1, timeout_s=240)  # parent made
    assert len(outcome.killed) == 2, outcome
    assert outcome.survivors_finished and outcome.survivor_rounds_min == 6 and outcome.skipped_rounds == 0, outcome
    assert outcome.lost_records == 0 and outcome.orphans == 0 and not outcome.timed_out, outcome
    assert outcome.passed
    summary = json.loads((tmp_path / "chaos" / "run" / "summary.json").read_text())
    assert summary["status"] in ("degraded", "failed")  # two silos were killed: never "complete"


def test_a_killed_launcher_leaves_no_process_behind(triangle, tmp_path):
    gml, data = triangle
    outcome = run_scenario(SCENARIOS["kill-launcher"], tmp_path / "run", data, str(gml), rounds=40, seed=0,
                           timeout_s=240)
    assert outcome.exit_status == -9, outcome  # the launcher was killed, not finished
    assert outcome.orphans == 0 and outcome.lost_records == 0, outcome
    assert outcome.passed


def test_lost_records_are_counted(triangle, tmp_path):
    """The measure must see a torn record line and a round the coordinator heard of that a
    silo's file lacks, or every chaos row would pass whatever happened."""
    from fedcdl.launch.chaos import Outcome, Run, _measure

    run_dir = tmp_path / "run"
    records = run_dir / "records"
    records.mkdir(parents=True)
    (records / "silo-0.jsonl").write_text('{"round": 0, "t_wait": 0.5}\n{"round": 1, "t_w')
    (records / "silo-1.jsonl").write_text('{"round": 0}\n{"round": 1}\n')
    (records / "coordinator.jsonl").write_text('{"round": 0, "reported": [0, 1]}\n{"round": 1, "reported": [1, 0]}\n')
    outcome = Outcome("probe", 0, 2, 2)
    _measure(Run(run_dir, 2), 2, outcome)
    assert outcome.lost_records == 2  # the torn line, and round 1 of silo 0
    assert outcome.longest_wait_s == 0.5 and not outcome.survivors_finished and outcome.skipped_rounds == 1


def test_the_expected_status_follows_the_rules(tmp_path):
    """failed: no survivor recorded the last round; degraded: some round of some silo or of
    the observer missing; complete: every round of every process recorded."""
    from fedcdl.launch.chaos import Outcome, Run, expected_status

    records = tmp_path / "run" / "records"
    records.mkdir(parents=True)

    def write(name: str, rows: list[dict]) -> None:
        (records / f"{name}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))

    run = Run(tmp_path / "run", 2)
    write("silo-0", [{"round": 0}, {"round": 1}])
    write("silo-1", [{"round": 0}, {"round": 1}])
    write("coordinator", [{"round": 0, "reported": [0, 1]}, {"round": 1, "reported": [0, 1]}])
    assert expected_status(run, 2, Outcome("probe", 0, 2, 2)) == "complete"
    write("coordinator", [{"round": 0, "reported": [0, 1]}, {"round": 1, "reported": []}])
    assert expected_status(run, 2, Outcome("probe", 0, 2, 2)) == "degraded"  # the observer missed round 1
    write("silo-0", [{"round": 0}])
    write("silo-1", [{"round": 0}])
    assert expected_status(run, 2, Outcome("probe", 0, 2, 2)) == "failed"


def test_every_scenario_of_the_issue_is_in_the_registry():
    assert {"observer-pause", "observer-kill-last", "impostor", "shared-router", "stop-kill-launcher"} <= set(SCENARIOS)
