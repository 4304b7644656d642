"""Fault injection with real processes over real Zenoh: crashes, hangs, a server restart, a rogue.

Every test starts the run's processes itself (as an operator or `fedcdl run` would), injects
one fault, and checks the run's records and final weights.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fedcdl.launch.launcher import prepare
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import RunConfig
from fedcdl.proto import keys
from fedcdl.proto.wire import Message, encode
from runs_support import Launched, Processes, fedcdl, records, tiny_config, wait_for

pytestmark = pytest.mark.process  # every test here starts real fedcdl processes


@contextlib.contextmanager
def _launched(args: list[str]):
    """`fedcdl ARGS` as a launcher process with its output captured; killed at the end if still running."""
    out = Path(args[args.index("--out") + 1])
    out.parent.mkdir(parents=True, exist_ok=True)
    launcher = Launched(args, out.parent / f"{out.name}.launcher.log")
    try:
        yield launcher
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()


def _plain_triangle(gml, data, out, rounds: int, *extra: str) -> list[str]:
    return ["run", "--mode", "dfl", "--algo", "plain", "--topology", str(gml), "--rounds", str(rounds),
            "--batch-size", "8", "--data", str(data), "--bus", "zenoh", *extra, "--out", str(out)]


def _memory_hashes(config, tmp_path: Path) -> dict:
    """The same run on the in-memory bus: the clean reference."""
    import dataclasses

    from fedcdl.launch.engine import run_memory

    clean = dataclasses.replace(config, processes="one", bus=dataclasses.replace(config.bus, kind="memory"))
    run_dir = RunDir(tmp_path / "clean").create()
    clean.save(run_dir.config)
    return run_memory(clean, run_dir)["backbone_hashes"]


FAULT_SEED = int(os.environ.get("FEDCDL_FAULT_SEED", "0"))  # replay a failure: FEDCDL_FAULT_SEED=<seed in its message>


def test_kill_9_of_a_silo_mid_run_the_others_finish_and_the_summary_names_it(triangle, tmp_path):
    gml, data = triangle
    rounds = 10  # a kill after round 1-3 leaves rounds in which the victim must be seen "dead"
    chance = random.Random(FAULT_SEED)
    victim, kill_round = chance.randrange(3), chance.randrange(1, 4)
    seed_note = f"FEDCDL_FAULT_SEED={FAULT_SEED}: silo {victim} killed after round {kill_round}"
    out = tmp_path / "run"
    args = ["run", "--mode", "dfl", "--algo", "cdl", "--topology", str(gml), "--overlay", "ring", "--rounds",
            str(rounds), "--batch-size", "8", "--data", str(data), "--bus", "zenoh", "--deadline", "20",
            "--out", str(out)]
    with _launched(args) as launcher:
        wait_for(lambda: (out / "pids.json").exists(), 60, "pids.json")
        pid = json.loads((out / "pids.json").read_text())[f"silo-{victim}"]
        wait_for(lambda: len(records(out, f"silo-{victim}", torn_last_ok=True)) >= kill_round, 180, f"round {kill_round}")
        os.kill(pid, signal.SIGKILL)
        output, _ = launcher.communicate(timeout=240)
    assert launcher.returncode != 0 and f"silo-{victim}" in output, seed_note  # the launcher names who failed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed"] == {f"silo-{victim}": "killed (signal 9)"}, seed_note
    assert summary["status"] == "degraded" and summary["processes"][f"silo-{victim}"] == "killed (signal 9)"
    assert str(victim) in summary["missed_rounds_by_silo"], seed_note
    for i in range(3):
        if i == victim:
            continue
        rows = records(out, f"silo-{i}")
        assert [r["round"] for r in rows] == list(range(rounds)), f"silo {i} did not finish every round; {seed_note}"
        assert max(r["t_wait"] for r in rows) <= 20 + 1.0, seed_note
    assert sorted(summary["backbone_hashes"]) == sorted(str(i) for i in range(3) if i != victim), seed_note
    # Who waits for the victim (its round-0 backbone was heard) records it exactly: not missed
    # while it ran, "dead" from the round after its last possible publish; nobody else names it.
    done = len(records(out, f"silo-{victim}", torn_last_ok=True))  # rounds it completed (killed mid-write?)
    assert done + 1 < rounds, seed_note  # at least one round must be checked for "dead"
    listeners = [i for i in range(3) if i != victim and victim in records(out, f"silo-{i}")[0]["heard"]]
    assert listeners, seed_note
    for i in range(3):
        if i == victim:
            continue
        for row in records(out, f"silo-{i}"):
            reason = row["missed"].get(str(victim))
            if i not in listeners or row["round"] < done:
                assert reason is None, (i, row["round"], reason, seed_note)
            elif row["round"] > done:  # round `done` itself may have been published before the kill
                assert reason == "dead", (i, row["round"], reason, seed_note)
            else:
                assert reason in (None, "dead"), (i, row["round"], reason, seed_note)


def test_a_silo_that_cannot_start_is_absent_and_the_run_goes_on(triangle, tmp_path):
    """Silo 1's port is taken: it exits 3 before joining. The launcher tells the coordinator at
    once (records/failures.json), the roster names it absent, and the others run every round
    without it; the summary says so, the exit status is non-zero."""
    import socket

    from fedcdl.launch.launcher import launch
    from fedcdl.proto.zenoh_bus import free_port_range

    gml, data = triangle
    base = free_port_range(4)
    config = tiny_config(gml, data, rounds=4, base_port=base, join_deadline_s=600.0)  # cut short, never waited out
    squatter = socket.socket()
    squatter.bind(("127.0.0.1", base + 2))  # silo 1 listens on base + 1 + 1
    squatter.listen()
    said: list[str] = []
    try:
        code, summary = launch(RunDir(tmp_path / "run"), config, say=said.append)
    finally:
        squatter.close()
    # the operator is told who failed, how, and the tail of its log (the reason is in it)
    told = "\n".join(said)
    assert "silo-1: failed to start" in told and "(exit 3," in told, told
    assert any(line.startswith("  silo-1| ") and "Address already in use" in line for line in said), told
    assert code == 1 and summary["status"] == "degraded"
    assert summary["absent"] == [1] and summary["processes"]["silo-1"] == "failed to start"
    assert summary["rounds_completed"] == {"0": 4, "2": 4}
    failures = json.loads((tmp_path / "run" / "records" / "failures.json").read_text())
    assert failures["silo-1"] == {"exit": 3, "why": "failed to start"}
    log = (tmp_path / "run" / "logs" / "silo-1.log").read_text()
    assert "failed to start" in log and "Address already in use" in log
    # On the directed ring exactly one of the others receives from fedcdl.silo 1: it names silo 1 dead
    # in every round (the roster came before round 0); the other never names it.
    missed = {i: [row["missed"] for row in records(tmp_path / "run", f"silo-{i}")] for i in (0, 2)}
    listeners = [i for i in (0, 2) if missed[i] == [{"1": "dead"}] * 4]
    others = [i for i in (0, 2) if missed[i] == [{}] * 4]
    assert len(listeners) == 1 and len(others) == 1, missed


def test_a_silo_killed_during_start_up_is_absent_and_the_run_finishes(triangle, tmp_path):
    """The issue's stall: a silo SIGKILLed right after launch, before it joins. Its peers no
    longer sit in start-up for 10 minutes: the run finishes with it absent."""
    gml, data = triangle
    for attempt in range(3):  # the kill races the fork server: a forked silo can join within ~0.1 s
        out = tmp_path / f"run-{attempt}"
        with _launched(_plain_triangle(gml, data, out, 3, "--deadline", "30", "--set", "bus.join_deadline_s=600")) \
                as launcher:
            wait_for(lambda: (out / "pids.json").exists(), 60, "pids.json")
            os.kill(json.loads((out / "pids.json").read_text())["silo-2"], signal.SIGKILL)
            output, _ = launcher.communicate(timeout=240)
        summary = json.loads((out / "summary.json").read_text())
        if summary["absent"]:  # killed before it joined: the case under test
            break
    assert launcher.returncode == 1 and "silo-2" in output, output
    assert summary["absent"] == [2] and summary["processes"]["silo-2"] == "killed (signal 9)"
    assert summary["status"] == "degraded" and summary["rounds_completed"] == {"0": 3, "1": 3}
    membership = json.loads((out / "records" / "membership.json").read_text())
    assert membership["absent"] == [2] and membership["out"] == {"2": "absent"}


def test_a_silo_stopped_for_good_is_stopped_as_hung_and_the_run_ends(triangle, tmp_path):
    """SIGSTOP and never SIGCONT: the others finish; the launcher's watchdog stops the silent
    process and the run ends non-zero with a summary that says hung."""
    gml, data = triangle
    out = tmp_path / "run"
    with _launched(_plain_triangle(gml, data, out, 8, "--deadline", "4", "--set", "bus.lease_ms=1000")) as launcher:
        wait_for(lambda: len(records(out, "silo-1", torn_last_ok=True)) >= 2, 180, "two rounds")
        os.kill(json.loads((out / "pids.json").read_text())["silo-1"], signal.SIGSTOP)
        output, _ = launcher.communicate(timeout=240)
    summary = json.loads((out / "summary.json").read_text())
    assert launcher.returncode == 1 and "silo-1: hung" in output, output
    assert summary["processes"]["silo-1"] == "hung" and summary["failed"]["silo-1"] == "hung"
    assert summary["rounds_completed"]["0"] == 8 and summary["rounds_completed"]["2"] == 8
    assert summary["status"] == "degraded"


def test_weights_that_go_non_finite_are_announced_and_the_run_fails(triangle, tmp_path):
    """--lr 1e12: every silo's weights leave the finite range; each says so on the control
    stream and leaves, nobody waits out a deadline for it, and the run is never exit 0."""
    gml, data = triangle
    out = tmp_path / "run"
    result = fedcdl("run", "--mode", "dfl", "--algo", "plain", "--topology", str(gml), "--rounds", "6",
                    "--batch-size", "8", "--lr", "1e12", "--data", str(data), "--bus", "zenoh", "--deadline", "60",
                    "--out", str(out))
    assert result.returncode != 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed"
    assert {summary["processes"][f"silo-{i}"] for i in range(3)} == {"diverged"}
    for i in range(3):
        rows = records(out, f"silo-{i}")
        assert len(rows) < 6 and all(row["t_wait"] < 30 for row in rows)
        assert "weights are not finite" in (out / "logs" / f"silo-{i}.log").read_text()


def test_a_silo_that_cannot_write_its_records_fails_alone_and_says_where(triangle, tmp_path):
    """A full disk, as far as one process can tell (RLIMIT_FSIZE: its record file may not
    grow past 1.5 kB): that silo exits with one line naming its records file; the others run
    every round; the summary counts only the rounds on disk."""

    gml, data = triangle
    run_dir = RunDir(tmp_path / "run")
    # no Zenoh shared memory: its 64 MB pool is a file too, and would be refused first
    prepare(run_dir, tiny_config(gml, data, rounds=5, checkpoint_every=0, shared_memory=False))
    procs = Processes(run_dir.root)

    try:
        procs.start("coordinator", "coordinator")
        procs.start("silo-0", "silo", "--id", "0")
        procs.start("silo-1", "silo", "--id", "1", fsize_limit=1500)  # SIGXFSZ ignored: EFBIG
        procs.start("silo-2", "silo", "--id", "2")
        codes = procs.wait_all(240)
    finally:
        procs.kill_all()
    assert codes["silo-1"] != 0 and codes["silo-0"] == codes["silo-2"] == codes["coordinator"] == 0
    log = next(run_dir.logs.glob("silo-1.*.log")).read_text()
    assert f"{run_dir.silo_records(1)}: file too large" in log
    assert [r["round"] for r in records(run_dir.root, "silo-0")] == list(range(5))
    summary = json.loads(run_dir.summary.read_text())
    assert summary["rounds_completed"]["1"] == len(records(run_dir.root, "silo-1", torn_last_ok=True)) < 5


@contextlib.contextmanager
def _triangle_run_three_rounds_in(triangle, tmp_path):
    """A long triangle DFL run (1 s lease) as separate processes, three rounds in; every
    process is killed on the way out (SIGKILL ends a stopped one too). 2,000 rounds of at
    least 150 ms outlast any restart by far, and the tests end the run once they have seen
    what they look for."""
    gml, data = triangle
    run_dir = RunDir(tmp_path / "run")
    # every message held 150 ms (the emulated WAN): the silos idle most of each round instead
    # of training flat out for as long as the test watches (a third of the suite's fault CPU)
    prepare(run_dir, tiny_config(gml, data, rounds=2000, lease_ms=1000, local_steps=1, algo="plain",
                                 checkpoint_every=1, **{"bus.emulate_wan": True, "bus.wan_extra_latency_ms": 150.0}))
    procs = Processes(run_dir.root)
    try:
        procs.start_run(3)
        wait_for(lambda: len(records(run_dir.root, "silo-1", torn_last_ok=True)) >= 3, 180, "three rounds")
        yield run_dir, procs
    finally:
        procs.kill_all()


def _heard_from(run_dir: RunDir, silo: int, after_round: int, torn_last_ok: bool = True) -> list[int]:
    """Rounds after ``after_round`` in which an out-neighbour mixed silo ``silo``'s weights."""
    return [r["round"] for name in ("silo-0", "silo-2") for r in records(run_dir.root, name, torn_last_ok)
            if r["round"] > after_round and silo in r["heard"]]


def test_a_stopped_silo_rejoins_after_sigcont_and_a_killed_one_after_resume(triangle, tmp_path):
    """One long run, two faults in turn on silo 1 (a run's start-up is most of what a test costs):
    SIGSTOP drops it through the lease and SIGCONT brings it back within two rounds; then kill -9
    and `fedcdl silo --resume` bring it back from its checkpoint within two rounds."""
    with _triangle_run_three_rounds_in(triangle, tmp_path) as (run_dir, procs):
        procs.procs["silo-1"].send_signal(signal.SIGSTOP)
        stopped_at = len(records(run_dir.root, "silo-2", torn_last_ok=True))
        # the others go on without it: its out-neighbour marks it missing (dead once the lease expires)
        wait_for(lambda: any(r["missed"] for r in records(run_dir.root, "silo-2", torn_last_ok=True)[stopped_at:]), 60, "silo 1 missed")
        wait_for(lambda: len(records(run_dir.root, "silo-2", torn_last_ok=True)) >= stopped_at + 3, 60, "rounds without silo 1")
        procs.procs["silo-1"].send_signal(signal.SIGCONT)
        resumed_at = max(r["round"] for r in records(run_dir.root, "silo-2", torn_last_ok=True))
        wait_for(lambda: _heard_from(run_dir, 1, resumed_at), 120, "silo 1 heard again after SIGCONT")
        assert min(_heard_from(run_dir, 1, resumed_at)) <= resumed_at + 2, "SIGCONT: silo 1 did not rejoin within two rounds"
        rows = records(run_dir.root, "silo-1", torn_last_ok=True)
        assert len({r["round"] for r in rows}) == len(rows), "SIGCONT: a round recorded twice"
        assert [r["round"] for r in rows] == sorted(r["round"] for r in rows)

        procs.procs["silo-1"].kill()
        procs.procs["silo-1"].wait(timeout=10)
        killed_at = len(records(run_dir.root, "silo-2", torn_last_ok=True))
        wait_for(lambda: len(records(run_dir.root, "silo-2", torn_last_ok=True)) >= killed_at + 3, 60, "rounds without silo 1")
        new_log = run_dir.root / "logs" / f"silo-1.{len(procs.procs)}.log"  # Processes' naming
        procs.start("silo-1", "silo", "--id", "1", "--resume")
        wait_for(lambda: new_log.exists() and "joined run" in new_log.read_text(), 120, "silo 1 to rejoin")
        back_at = max(r["round"] for r in records(run_dir.root, "silo-2", torn_last_ok=True))
        wait_for(lambda: _heard_from(run_dir, 1, back_at), 120, "silo 1 heard again after --resume")
        assert "resumed from" in new_log.read_text()
    assert min(_heard_from(run_dir, 1, back_at, torn_last_ok=False)) <= back_at + 2, \
        "--resume: silo 1 did not rejoin within two rounds"
    rows = records(run_dir.root, "silo-1")
    assert len({r["round"] for r in rows}) == len(rows), "--resume: a round recorded twice"


def test_run_resume_continues_a_stopped_run_with_no_round_lost(triangle, tmp_path):
    gml, data = triangle
    out = tmp_path / "run"
    args = ["run", "--mode", "dfl", "--algo", "cdl", "--topology", str(gml), "--overlay", "ring", "--rounds", "8",
            "--seed", "4", "--batch-size", "8", "--data", str(data), "--bus", "zenoh", "--deadline", "30",
            "--checkpoint-every", "1", "--out", str(out)]
    first = Launched(args, tmp_path / "first.log")
    try:
        wait_for(lambda: len(records(out, "coordinator", torn_last_ok=True)) >= 3, 180, "three rounds")
        first.send_signal(signal.SIGTERM)  # an operator's Ctrl-C: every process of the run stops
        first.wait(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode != 0
    assert json.loads((out / "summary.json").read_text())["status"] == "failed"  # what completed, said plainly
    stopped_after = len(records(out, "coordinator"))
    assert stopped_after < 8
    resumed = fedcdl("run", "--resume", str(out), timeout=240)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert [r["round"] for r in records(out, "coordinator")] == list(range(8))  # every round once
    for i in range(3):
        assert [r["round"] for r in records(out, f"silo-{i}")] == list(range(8)), f"silo {i}"
    summary = json.loads((out / "summary.json").read_text())
    config = RunConfig.load(out / "config.toml")
    assert summary["backbone_hashes"] == _memory_hashes(config, tmp_path)  # as if never stopped


def test_kill_9_of_the_sfl_server_and_a_resumed_restart_lose_no_round(triangle, tmp_path):
    gml, data = triangle
    rounds = 8
    config = tiny_config(gml, data, mode="sfl", rounds=rounds)
    run_dir = RunDir(tmp_path / "run")
    prepare(run_dir, config)
    procs = Processes(run_dir.root)
    try:
        procs.start_run(3)
        first = procs.procs["coordinator"]
        wait_for(lambda: len(records(run_dir.root, "coordinator", torn_last_ok=True)) >= 3, 180, "three server rounds")
        first.kill()
        first.wait(timeout=10)
        procs.start("coordinator", "coordinator", "--resume")
        codes = procs.wait_all(240)
    finally:
        procs.kill_all()
    assert codes == {"coordinator": 0, "silo-0": 0, "silo-1": 0, "silo-2": 0}
    rows = records(run_dir.root, "coordinator")
    assert [r["round"] for r in rows] == list(range(rounds))  # every round once, none lost
    summary = json.loads(run_dir.summary.read_text())
    assert summary["backbone_hashes"] == _memory_hashes(config, tmp_path)  # as if never interrupted


def _rogue(config, secret: bytes, stop_after_s: float, run_root: Path | None = None,
           ready: str | None = None) -> None:
    """Connect to every silo and publish forged, garbage, NaN and wrong-shape weights on their keys;
    with the insider key also weights of another run, of a round beyond the horizon, and (once
    every silo's records are past round 1: the silos must not be in it) of round 0, now stale."""
    from fedcdl.proto.zenoh_bus import ZenohBus, ZenohConfig
    from fedcdl.learn.learner import init_model, state_arrays

    good = state_arrays(init_model(config.model, 64, 0))
    nan = {k: np.full_like(v, np.nan) for k, v in good.items()}
    wrong = {k: np.zeros(v.size + 1, np.float32) for k, v in good.items()}
    endpoints = tuple(config.bus.silo_endpoint(i) for i in range(config.silos))
    bus = ZenohBus(ZenohConfig(mode="peer", connect=endpoints, connect_timeout_ms=240_000))
    try:
        if ready is not None:  # connected: tell the test (atomically: the file appears whole)
            Path(ready + ".tmp").write_text("connected\n")
            os.replace(ready + ".tmp", ready)
        end = time.monotonic() + stop_after_s
        while time.monotonic() < end:
            for i in range(config.silos):
                sender = keys.silo_name(i)
                key = keys.weights(config.bus_run, sender)
                for round_k in range(config.rounds):
                    def msg(tensors):
                        return Message(kind="weights", run=config.bus_run, round=round_k, sender=sender,
                                       clock_ns=time.time_ns(), samples=10**6, tensors=tensors)
                    bus.publish(key, encode(msg(good), b"not the run secret"))   # forged
                    bus.publish(key, os.urandom(512))                           # garbage
                    bus.publish(key, encode(msg(nan), secret))                  # non-finite (insider key)
                    bus.publish(key, encode(msg(wrong), secret))                # wrong shape
                far = Message(kind="weights", run=config.bus_run, round=config.rounds + 10_000, sender=sender,
                              clock_ns=time.time_ns(), samples=10**6, tensors=good)
                bus.publish(key, encode(far, secret))                                   # far future
                other = Message(kind="weights", run=config.bus_run + "-other", round=0, sender=sender,
                                clock_ns=time.time_ns(), samples=10**6, tensors=good)
                bus.publish(key, encode(other, secret))                                 # another run
                if run_root is not None and _all_past_round(run_root, config.silos, 1):
                    stale = Message(kind="weights", run=config.bus_run, round=0, sender=sender,
                                    clock_ns=time.time_ns(), samples=10**6, tensors=good)
                    bus.publish(key, encode(stale, secret))                             # stale
            time.sleep(0.2)
    finally:
        bus.close()


def _all_past_round(run_root: Path, silos: int, round_k: int) -> bool:
    return all(any(r["round"] > round_k for r in records(run_root, f"silo-{i}", torn_last_ok=True))
               for i in range(silos))


def test_a_rogue_publisher_changes_nothing(triangle, tmp_path):
    gml, data = triangle
    config = tiny_config(gml, data, rounds=6)
    run_dir = RunDir(tmp_path / "run")
    prepare(run_dir, config)
    procs = Processes(run_dir.root)
    ready = tmp_path / "rogue.ready"
    rogue = None
    try:
        # The silos first, then the rogue, and the coordinator only once the rogue is connected and
        # publishing: the silos wait for the coordinator's token, so every round is under attack.
        for i in range(3):
            procs.start(f"silo-{i}", "silo", "--id", str(i))
        rogue = subprocess.Popen([sys.executable, "-c", (
            f"import sys; sys.path[:0] = [{str(Path(__file__).parent)!r}, {str(Path(__file__).parents[1])!r}]; "
            "from test_faults import _rogue; "
            "from fedcdl.runtime.settings import RunConfig; from fedcdl.runtime.rundir import RunDir; "
            f"d = RunDir(__import__('pathlib').Path({str(run_dir.root)!r})); "
            f"_rogue(RunConfig.load(d.config), d.read_secret(), 120, d.root, {str(ready)!r})")])
        wait_for(ready.exists, 240, "the rogue to connect to every silo")
        procs.start("coordinator", "coordinator")
        codes = procs.wait_all(240)
    finally:
        if rogue is not None:
            rogue.kill()
            rogue.wait(timeout=10)
        procs.kill_all()
    assert codes == {"coordinator": 0, "silo-0": 0, "silo-1": 0, "silo-2": 0}
    summary = json.loads(run_dir.summary.read_text())
    rejected = summary["rejected_messages"]
    for reason in ("bad_signature", "malformed", "non_finite", "wrong_shape", "wrong_run", "future_round",
                   "stale_round"):
        assert rejected.get(reason, 0) > 0, (reason, rejected)
    assert summary["backbone_hashes"] == _memory_hashes(config, tmp_path)


@pytest.mark.parametrize("role", ["silo", "coordinator"])
def test_a_process_refuses_a_world_readable_secret_before_it_joins(triangle, tmp_path, role):
    """docs/DESIGN.md, Security: "the processes refuse a group- or world-readable one": a silo or coordinator
    started on a run directory whose secret is mode 0644 exits non-zero, naming the file."""
    gml, data = triangle
    run_dir = RunDir(tmp_path / "run")
    prepare(run_dir, tiny_config(gml, data, rounds=1))
    run_dir.secret.chmod(0o644)
    args = ["--id", "0"] if role == "silo" else []
    result = fedcdl(role, "--run-dir", str(run_dir.root), *args, timeout=120)
    assert result.returncode != 0
    assert f"{run_dir.secret}: must not be readable by group or others" in result.stdout + result.stderr
