"""A DFL run's result does not depend on the observer seeing every round: paused (SIGSTOP /
SIGCONT) or killed and restarted, it catches up from what the silos published or left on
disk; rounds it did not see are missing, never "non-finite" (real processes, real Zenoh)."""

from __future__ import annotations

import json
import math
import os
import signal
import time

import pytest

from fedcdl.launch.launcher import prepare
from fedcdl.runtime.rundir import RunDir
from runs_support import Launched, Processes, records, tiny_config, wait_for

pytestmark = pytest.mark.process


def _has_a_result(summary: dict) -> None:
    assert isinstance(summary["rmse"], float) and math.isfinite(summary["rmse"]), summary
    assert all(value is not None and math.isfinite(value) for _, value in summary["rmse_curve"]), summary["rmse_curve"]
    why = {key: summary.get(key) for key in ("status", "processes", "failed", "absent", "rounds_completed",
                                             "missed_rounds_by_silo", "observer_missed_rounds")}
    assert summary["status"] == ("degraded" if summary.get("observer_missed_rounds") else "complete"), why


def test_a_paused_observer_catches_up_and_the_run_keeps_its_result(triangle, tmp_path):
    gml, data = triangle
    out = tmp_path / "run"
    rounds = 8
    args = ["run", "--mode", "dfl", "--algo", "plain", "--topology", str(gml), "--rounds", str(rounds),
            "--batch-size", "8", "--data", str(data), "--bus", "zenoh", "--deadline", "10",
            "--set", "bus.lease_ms=1000", "--out", str(out)]
    launcher = Launched(args, tmp_path / "launcher.log")
    try:
        wait_for(lambda: len(records(out, "coordinator", torn_last_ok=True)) >= 1, 180, "a coordinator record")
        pid = json.loads((out / "pids.json").read_text())["coordinator"]
        os.kill(pid, signal.SIGSTOP)
        try:  # the silos run on (and finish) without it; its links go through the lease
            wait_for(lambda: len(records(out, "silo-0", torn_last_ok=True)) >= rounds, 120, "the silos' last round")
            time.sleep(2.0)
        finally:
            os.kill(pid, signal.SIGCONT)
        output, _ = launcher.communicate(timeout=240)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["processes"]["coordinator"] == "finished", output
    assert "non-finite" not in output, output
    _has_a_result(summary)
    assert RunDir(out).global_backbone.exists()
    assert launcher.returncode == (1 if summary["status"] == "degraded" else 0), output


def test_an_observer_killed_at_the_last_round_and_restarted_gives_the_result(triangle, tmp_path):
    gml, data = triangle
    rounds = 4
    run_dir = RunDir(tmp_path / "run")
    prepare(run_dir, tiny_config(gml, data, rounds=rounds, algo="plain", deadline_s=10.0, lease_ms=1000))
    procs = Processes(run_dir.root)
    try:
        procs.start_run(3)
        # every silo at its last round: it has recorded it (the observer may or may not have it)
        wait_for(lambda: all(len(records(run_dir.root, f"silo-{i}", torn_last_ok=True)) >= rounds for i in range(3)),
                 240, "every silo's last round")
        procs.procs["coordinator"].kill()
        procs.procs["coordinator"].wait(timeout=10)
        procs.start("coordinator", "coordinator", "--resume")
        codes = procs.wait_all(240)
    finally:
        procs.kill_all()
    assert codes == {"coordinator": 0, "silo-0": 0, "silo-1": 0, "silo-2": 0}, codes
    summary = json.loads(run_dir.summary.read_text())
    _has_a_result(summary)
    assert run_dir.global_backbone.exists() and summary["global_hash"]


def test_a_run_stopped_between_its_model_and_its_summary_gets_its_summary_on_resume(triangle, tmp_path):
    """The coordinator writes records/run.json, then the run's model (which marks the run
    finished), then summary.json: one stopped after the model is resumed into writing the summary
    from the records, by the coordinator alone or by `fedcdl run --resume`, and exits 0 (it once
    exited 0 with no summary: "finished, nothing to resume")."""
    import subprocess
    import sys

    gml, data = triangle
    out = tmp_path / "run"
    subprocess.run([sys.executable, "-m", "fedcdl", "run", "--mode", "dfl", "--algo", "plain", "--topology", str(gml),
                    "--rounds", "3", "--batch-size", "8", "--data", str(data), "--bus", "zenoh", "--deadline", "20",
                    "--out", str(out)],
                   check=True, capture_output=True, timeout=240)
    layout = RunDir(out)
    whole = json.loads(layout.summary.read_text())
    assert layout.finished() and (out / "records" / "run.json").exists()
    for command in (["coordinator", "--run-dir", str(out), "--resume"], ["run", "--resume", str(out)]):
        layout.summary.unlink()
        done = subprocess.run([sys.executable, "-m", "fedcdl", *command], capture_output=True, text=True, timeout=240)
        assert done.returncode == 0, done.stdout + done.stderr
        again = json.loads(layout.summary.read_text())
        assert again["rmse"] == whole["rmse"] and again["backbone_hashes"] == whole["backbone_hashes"], command
