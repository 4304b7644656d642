"""Membership is signed: a process started with another secret is never counted as a silo
of the run, says why it cannot join, and costs its peers no deadline (real processes, real
Zenoh); run ids and key expressions of two runs never coincide."""

from __future__ import annotations

import json
import shutil

import pytest

from fedcdl.launch.launcher import prepare
from fedcdl.runtime.rundir import RunDir
from runs_support import Processes, records, tiny_config

WRONG_SECRET = "every frame from every peer fails its signature: another secret?"


@pytest.mark.process
def test_an_impostor_with_another_secret_is_not_a_member_and_says_so(triangle, tmp_path):
    gml, data = triangle
    deadline_s = 20.0
    run_dir = RunDir(tmp_path / "run")
    prepare(run_dir, tiny_config(gml, data, rounds=3, algo="plain", deadline_s=deadline_s, join_deadline_s=8.0))
    other = RunDir(tmp_path / "other")  # the same run prepared again elsewhere: another secret
    shutil.copytree(run_dir.root, other.root)
    other.write_secret()
    procs, impostor = Processes(run_dir.root), Processes(other.root)
    try:
        procs.start("coordinator", "coordinator")
        procs.start("silo-0", "silo", "--id", "0")
        procs.start("silo-1", "silo", "--id", "1")
        impostor.start("silo-2", "silo", "--id", "2")
        codes = procs.wait_all(240)
        impostor_code = impostor.wait_all(60)["silo-2"]
    finally:
        procs.kill_all()
        impostor.kill_all()
    log = next(other.logs.glob("silo-2.*.log")).read_text()
    assert impostor_code == 3, log  # it never joined: failed to start, not "finished"
    assert WRONG_SECRET in log and "Traceback" not in log, log
    assert codes == {"coordinator": 0, "silo-0": 0, "silo-1": 0}, codes
    coordinator_log = next(run_dir.logs.glob("coordinator.*.log")).read_text()
    assert "2 silos are up" in coordinator_log, coordinator_log
    summary = json.loads(run_dir.summary.read_text())
    assert summary["absent"] == [2] and summary["status"] == "degraded", summary
    for i in (0, 1):  # nobody waits out a deadline for the impostor
        assert all(row["t_wait"] < deadline_s / 2 for row in records(run_dir.root, f"silo-{i}")), i


def test_run_ids_are_unique_and_a_given_one_is_honoured(triangle):
    from fedcdl.cli.common import run_settings
    from fedcdl.launch.runner import new_run_id
    from fedcdl.runtime.settings import RunConfig

    gml, data = triangle
    config = RunConfig(topology=str(gml))
    ids = {new_run_id(config) for _ in range(50)}  # the same second, mostly
    assert len(ids) == 50 and all(len(i) <= 64 for i in ids)
    given = {"topology": str(gml), "data": str(data), "run.run_id": "sweep-lr"}
    assert run_settings(None, given).run_id == "sweep-lr"
    assert run_settings(None, {"topology": str(gml), "data": str(data)}).run_id != "run"


def test_two_runs_given_the_same_id_never_share_a_key_expression(triangle, tmp_path):
    from fedcdl.proto import keys

    gml, data = triangle
    config = tiny_config(gml, data).replace(run_id="same")
    first, second = (prepare(RunDir(tmp_path / name), config) for name in ("a", "b"))
    assert first.run_id == second.run_id == "same" and first.bus_run != second.bus_run
    assert not keys.key_matches(keys.alive_all(first.bus_run), keys.alive(second.bus_run, "silo", "0"))
    assert not keys.key_matches(keys.weights_all(first.bus_run), keys.weights(second.bus_run, "silo-0"))
