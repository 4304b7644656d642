"""How the summary says each process ended, and what that makes of the run's status."""

from __future__ import annotations

import json

from fedcdl.runtime.report import process_outcomes, run_status
from fedcdl.runtime.settings import RunConfig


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


def test_plots_are_drawn_once_per_content_and_again_when_the_records_change(tmp_path, toy_dataset, monkeypatch):
    """The coordinator and then the launcher finalize a run: the second call must not draw the
    same PNGs again (seconds of CPU), but a changed record must be drawn."""
    from fedcdl.launch.engine import run_memory
    from fedcdl.runtime import report
    from fedcdl.runtime.rundir import RunDir

    monkeypatch.setenv("FEDCDL_PLOTS", "1")
    layout = RunDir(tmp_path / "run").create()
    config = RunConfig().with_overrides(run_id="plots", topology="gaia", silos=3, rounds=2, batch_size=4)
    config.save(layout.config)
    run_memory(config, layout, dataset=toy_dataset(silos=3, per_silo=8, size=32, test=8))
    pngs = sorted(p.name for p in layout.plots.glob("*.png"))
    assert pngs == ["convergence.png", "cycle_time.png", "per_silo.png"]
    (layout.plots / "per_silo.png").unlink()  # the same records, but a PNG gone: drawn again
    report.finalize(layout)
    assert (layout.plots / "per_silo.png").stat().st_size > 1000
    drawn = []
    monkeypatch.setattr(report, "write_plots", lambda *args: drawn.append(args) or [])
    report.finalize(layout)
    assert drawn == []
    assert json.loads(layout.summary.read_text())["status"] == "complete"  # the summary itself is rewritten
    rows = layout.coordinator_records.read_text().splitlines()
    first = json.loads(rows[0])
    first["cycle_time_ms"] = 12345.0
    layout.coordinator_records.write_text("\n".join([json.dumps(first), *rows[1:]]) + "\n")
    report.finalize(layout)
    assert len(drawn) == 1


def test_no_silo_finished_is_failed_and_an_observer_round_missing_is_degraded():
    """Every silo failing (a full disk) is no degraded run but a failed one; a run whose
    coordinator rows skip a round (a resumed observer) is degraded, never complete."""
    failures = {f"silo-{i}": {"exit": 1, "why": "failed (exit 1)"} for i in range(3)}
    outcomes = process_outcomes(_config(), failures, {}, {"0": 2, "1": 2, "2": 2}, True,
                                last_round={"0": 1, "1": 1, "2": 1})
    summary = {"mode": "dfl", "rounds": 8, "rmse": 0.2, "mae": 0.1, "processes": outcomes}
    assert run_status(True, summary, failures, {}) == "failed"
    clean = {"mode": "dfl", "rounds": 8, "rmse": 0.2, "mae": 0.1, "rounds_completed": {"0": 8, "1": 8},
             "processes": {"coordinator": "finished", "silo-0": "finished", "silo-1": "finished"}}
    assert run_status(True, clean, {}, {}) == "complete"
    assert run_status(True, {**clean, "observer_missed_rounds": [3]}, {}, {}) == "degraded"


def test_the_observer_misses_rounds_without_a_row_an_unscored_evaluation_or_no_report():
    from fedcdl.runtime.report import observer_missed_rounds

    config = _config().with_overrides(rounds=4, eval_every=2)
    silo_rows = {0: [{"round": k} for k in range(4)]}
    rows = [{"round": 0, "reported": [0], "curve_rmse": 0.3}, {"round": 1, "reported": []},
            {"round": 2, "reported": [0]}]  # round 1 heard nobody, round 2 unscored, round 3 no row
    assert observer_missed_rounds(config, rows, silo_rows) == [1, 2, 3]
