"""Silos forked by silo.forkserver, with the compute cap on: same run, same weights."""

from __future__ import annotations

import json
import sys

import psutil
import pytest

from fedcdl.launch.launcher import big_run, fork_silos_wanted
from runs_support import ROUNDS, fedcdl, missed_and_logs, run_args, summary_of
from fedcdl.runtime.settings import RunConfig
from fedcdl.launch.forkserver import parse_ids
from fedcdl.runtime import arena


def test_parse_ids():
    assert parse_ids("0-3,7,9-10") == [0, 1, 2, 3, 7, 9, 10]


def test_big_runs_are_exodus_on_a_laptop_not_gaia():
    assert big_run(RunConfig(silos=79), cores=2) and big_run(RunConfig(silos=79), cores=16)
    assert not big_run(RunConfig(silos=11), cores=2) and not big_run(RunConfig(silos=79), cores=32)


def test_big_runs_hand_freed_memory_back_and_the_others_keep_it():
    """A big run's environment tunes glibc, so its silos leave the allocator alone
    (runtime.allocator); an 11-silo run's does not, so its silos keep freed memory."""
    from fedcdl.launch.launcher import child_environment
    from fedcdl.runtime.allocator import tuned_by_environment

    clean = {"PATH": "/usr/bin"}
    big, small = child_environment(RunConfig(silos=200), clean), child_environment(RunConfig(silos=11), clean)
    assert big["MALLOC_MMAP_THRESHOLD_"] == str(2**20) and tuned_by_environment(big)
    assert not tuned_by_environment(small) and small["OMP_NUM_THREADS"] == "1"
    assert child_environment(RunConfig(silos=200), {"MALLOC_MMAP_THRESHOLD_": "4194304"})["MALLOC_MMAP_THRESHOLD_"] \
        == "4194304"  # an operator's own setting wins


def test_a_forked_child_is_named_after_its_role(tmp_path):
    """ps -o comm / top tell a run's forked processes apart (they share the server's command line)."""
    import os
    from pathlib import Path

    from fedcdl.launch.forkserver import exit_status, forked_child

    out = tmp_path / "comm"
    pid = os.fork()
    if pid == 0:
        forked_child(lambda: None, lambda: out.write_text(Path("/proc/self/comm").read_text()) and 0, "silo-7")
    _, status = os.waitpid(pid, 0)
    assert exit_status(status) == 0
    assert out.read_text().strip() == "silo-7"


def test_a_launch_caps_concurrent_steps_at_the_cores_for_more_silos_than_cores(tmp_path, monkeypatch):
    """What the launcher writes into the run's config.toml (the silos read it from there)."""
    from fedcdl.launch import launcher as launch_launcher
    from fedcdl.runtime import slots as runtime_slots
    from fedcdl.launch.launcher import prepare
    from fedcdl.runtime.rundir import RunDir

    for module in (runtime_slots, launch_launcher):
        monkeypatch.setattr(module, "usable_cores", lambda: 2)
    monkeypatch.setenv("FEDCDL_LAUNCH", "fork")
    assert arena.why_not_here() is None  # this machine builds arenas (a compiler, torch's headers)
    # (silos, asked, shared activations, launched here) -> the cap written
    cases = [((79, 0, True, True), 2), ((79, 5, True, True), 5),
             ((11, 0, True, True), 2),  # more silos than cores, forked, arenas: capped at the cores
             ((11, 0, False, True), 0),  # no arenas: a cap would give each step's memory back
             ((11, 0, True, False), 0),  # compose or a hand recipe starts the silos: no shared server
             ((2, 0, True, True), 0)]   # no more silos than cores
    for (silos, asked, shared, here), written in cases:
        run_dir = RunDir(tmp_path / f"run-{silos}-{asked}-{shared}-{here}")
        prepare(run_dir, RunConfig(silos=silos, max_concurrent_compute=asked, shared_activations=shared),
                launched_here=here)
        assert RunConfig.load(run_dir.config).max_concurrent_compute == written, (silos, asked, shared, here)
    monkeypatch.setenv("FEDCDL_LAUNCH", "exec")  # exec'd silos share no fork server
    prepare(RunDir(tmp_path / "exec"), RunConfig(silos=11))
    assert RunConfig.load(RunDir(tmp_path / "exec").config).max_concurrent_compute == 0
    monkeypatch.setenv("FEDCDL_LAUNCH", "fork")
    monkeypatch.setenv("CXX", "no-such-compiler")  # arenas cannot be built: no cap
    prepare(RunDir(tmp_path / "no-cxx"), RunConfig(silos=11))
    assert RunConfig.load(RunDir(tmp_path / "no-cxx").config).max_concurrent_compute == 0


def test_silos_are_forked_on_linux_unless_exec_is_asked_for(monkeypatch):
    monkeypatch.delenv("FEDCDL_LAUNCH", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert fork_silos_wanted(RunConfig(silos=3)) and fork_silos_wanted(RunConfig(silos=79))
    assert not fork_silos_wanted(RunConfig(silos=1))
    monkeypatch.setattr(sys, "platform", "darwin")
    assert not fork_silos_wanted(RunConfig(silos=11))
    monkeypatch.setenv("FEDCDL_LAUNCH", "fork")
    assert fork_silos_wanted(RunConfig(silos=1))
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setenv("FEDCDL_LAUNCH", "exec")
    assert not fork_silos_wanted(RunConfig(silos=11))
    monkeypatch.setenv("FEDCDL_LAUNCH", "spawn")
    with pytest.raises(ValueError, match="FEDCDL_LAUNCH='spawn'"):
        fork_silos_wanted(RunConfig(silos=3))


@pytest.mark.process
def test_forked_capped_run_matches_the_in_memory_run(gaia_tiny, tmp_path):
    base = tmp_path / "base.toml"
    base.write_text("[run]\nmax_concurrent_compute = 1\n")
    forked = fedcdl(*run_args(gaia_tiny, tmp_path / "fork", "dfl", "zenoh", "--config", str(base)),
                    timeout=300, env={"FEDCDL_LAUNCH": "fork"})
    assert forked.returncode == 0, forked.stdout + forked.stderr
    memory = fedcdl(*run_args(gaia_tiny, tmp_path / "memory", "dfl", "memory"), timeout=300)
    assert memory.returncode == 0, memory.stdout + memory.stderr
    f, m = summary_of(tmp_path / "fork"), summary_of(tmp_path / "memory")
    assert len(f["backbone_hashes"]) == 11
    assert f["backbone_hashes"] == m["backbone_hashes"], missed_and_logs(tmp_path / "fork")
    pids = json.loads((tmp_path / "fork" / "pids.json").read_text())
    assert "forkserver" in pids and len({pids[f"silo-{i}"] for i in range(11)}) == 11
    # the coordinator too is a child of the fork server (one interpreter, one torch import per run)
    forked_log = (tmp_path / "fork" / "logs" / "forkserver.log").read_text()
    assert f"forked coordinator pid {pids['coordinator']}\n" in forked_log, forked_log
    assert not any(psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
                   for name, pid in pids.items() if name != "launcher")
    for i in range(11):  # not a big run: every silo keeps freed memory for its next step
        text = (tmp_path / "fork" / "logs" / f"silo-{i}.log").read_text()
        assert "freed memory: kept" in text
        assert "compute slots: 1, each with a shared activation arena" in text  # the bit-identity above holds with them
    assert (tmp_path / "fork" / "slots" / "compute-0.lock").exists()
    assert not (tmp_path / "fork" / "slots" / "compute-1.lock").exists()  # the cap is 1
    rows = []
    for i in range(11):
        mine = [json.loads(x) for x in (tmp_path / "fork" / "records" / f"silo-{i}.jsonl").read_text().splitlines()]
        assert [r["round"] for r in mine] == list(range(ROUNDS))
        assert all("t_queue" in r and r["t_queue"] >= 0 for r in mine)
        # a step's own CPU is part of its wall-clock, and of its process's CPU for the round
        assert all(0 < r["t_train_cpu"] <= r["t_train"] + 0.005 for r in mine), [(r["t_train_cpu"], r["t_train"]) for r in mine]
        assert all(r["cpu_s"] >= r["t_train_cpu"] for r in mine), [(r["cpu_s"], r["t_train_cpu"]) for r in mine]
        rows += mine
    # The cap held: 11 silos start round 0 together on one slot, so some silo waited for it at
    # least as long as the shortest local step (uncapped, a wait is a failed non-blocking
    # flock: microseconds; a lock file that merely exists would not show this).
    shortest = min(r["t_train"] for r in rows)
    assert max(r["t_queue"] for r in rows) >= shortest, \
        sorted((r["t_queue"], r["t_train"]) for r in rows)[-3:]


@pytest.mark.process
def test_a_capped_run_without_arenas_says_why_once_and_gives_memory_back(gaia_tiny, tmp_path):
    base = tmp_path / "base.toml"
    base.write_text("[run]\nmax_concurrent_compute = 1\n")
    done = fedcdl(*run_args(gaia_tiny, tmp_path / "run", "sfl", "zenoh", "--config", str(base)), timeout=300,
                  env={"FEDCDL_LAUNCH": "fork", "CXX": "no-such-compiler", "FEDCDL_CACHE": str(tmp_path / "cache")})
    assert done.returncode == 0, done.stdout + done.stderr
    logs = [(tmp_path / "run" / "logs" / f"silo-{i}.log").read_text() for i in range(11)]
    why = "shared activation arenas need a C++ compiler: 'no-such-compiler' is not on PATH"
    assert f"{why} (set CXX to one); each step's memory is given back after it instead" in logs[0]
    assert not any(why in text for text in logs[1:])  # one line for the run
    assert not any("shared activation arena" in text for text in logs[1:])
    assert summary_of(tmp_path / "run")["status"] == "complete"
