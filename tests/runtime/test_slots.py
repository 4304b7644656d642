"""The compute cap: lock files shared by real processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import socket
import textwrap
import threading
import time
from pathlib import Path

import pytest

from fedcdl.runtime.settings import ConfigError, RunConfig
from fedcdl.runtime.slots import ComputeSlots, Doorbell

ROOT = Path(__file__).resolve().parents[2]

WORKER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {root!r})
    from fedcdl.runtime.slots import ComputeSlots
    folder, slots, me, log, hold_s = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], float(sys.argv[5])
    cap = ComputeSlots(folder, slots, preferred=me)
    for _ in range(2):
        with cap.hold():
            with open(log, "a") as f:
                f.write(f"in {{me}} {{time.monotonic()}}\\n")
            time.sleep(hold_s)
            with open(log, "a") as f:
                f.write(f"out {{me}} {{time.monotonic()}}\\n")
""")


def _script(tmp_path: Path) -> Path:
    path = tmp_path / "worker.py"
    path.write_text(WORKER.format(root=str(ROOT)))
    return path


def _max_overlap(log: Path) -> int:
    events = []
    for line in log.read_text().splitlines():
        what, _, t = line.split()
        events.append((float(t), 0 if what == "out" else 1))
    held = peak = 0
    for _, delta in sorted(events):
        held += 1 if delta else -1
        peak = max(peak, held)
    return peak


@pytest.mark.parametrize("slots", [1, 2])
def test_processes_never_hold_more_than_the_cap(tmp_path: Path, slots: int) -> None:
    script, log = _script(tmp_path), tmp_path / "events.log"
    procs = [subprocess.Popen([sys.executable, str(script), str(tmp_path / "slots"), str(slots), str(i), str(log), "0.15"])
             for i in range(5)]
    assert all(p.wait(timeout=60) == 0 for p in procs)
    lines = log.read_text().splitlines()
    assert len(lines) == 5 * 2 * 2
    assert _max_overlap(log) == slots  # the cap is reached and never exceeded


@pytest.mark.timeout(60)
def test_a_killed_holder_gives_its_slot_back(tmp_path: Path) -> None:
    script, log = _script(tmp_path), tmp_path / "events.log"
    holder = subprocess.Popen([sys.executable, str(script), str(tmp_path / "slots"), "1", "0", str(log), "60"])
    deadline = time.monotonic() + 30
    while not (log.exists() and log.read_text()):
        assert time.monotonic() < deadline
        time.sleep(0.05)
    cap = ComputeSlots(tmp_path / "slots", 1)
    fd = os.open(cap.path(0), os.O_RDWR)
    import fcntl

    with pytest.raises(BlockingIOError):
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=10)
    # The kernel dropped the dead holder's lock with its process: taken at once, no waiting.
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)
    with cap.hold():  # and the cap's own acquisition gets it (the test timeout bounds this)
        pass


def _hold_in_child(folder: Path, slots: int, me: int, log: Path, hold_s: float) -> subprocess.Popen:
    """A process that holds one slot for ``hold_s`` once; 'in' is logged when it has it."""
    code = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(ROOT)!r})
        from fedcdl.runtime.slots import ComputeSlots
        cap = ComputeSlots({str(folder)!r}, {slots}, preferred={me})
        with cap.hold():
            open({str(log)!r}, "a").write("in {me}\\n")
            time.sleep({hold_s})
    """)
    return subprocess.Popen([sys.executable, "-c", code])


def _wait_for_lines(log: Path, n: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not (log.exists() and len(log.read_text().splitlines()) >= n):
        assert time.monotonic() < deadline, log.read_text() if log.exists() else "no log"
        time.sleep(0.02)


@pytest.mark.timeout(60)
def test_a_waiter_takes_whichever_slot_frees_first(tmp_path: Path) -> None:
    """Slot 0 is held for a minute, slot 1 for a moment: a waiter whose preferred slot is 0
    gets slot 1 when it frees, not after the minute (the old cap queued on its preferred slot)."""
    folder, log = tmp_path / "slots", tmp_path / "held.log"
    long = _hold_in_child(folder, 2, 0, log, 60)
    _wait_for_lines(log, 1)
    short = _hold_in_child(folder, 2, 0, log, 0.3)  # slot 0 taken: it gets slot 1
    _wait_for_lines(log, 2)
    try:
        cap = ComputeSlots(folder, 2, preferred=0, release_memory=False)
        start = time.monotonic()
        with cap.hold():
            took = time.monotonic() - start
            assert not cap.overrun
        assert short.wait(timeout=30) == 0
        assert took < 20, f"waited {took:.1f} s for a slot freed after 0.3 s"
        assert cap.waited_s > 0.05  # it did wait for the short holder
    finally:
        long.kill()
        long.wait(timeout=10)


@pytest.mark.timeout(60)
def test_a_release_wakes_the_waiter_at_once_by_its_doorbell(tmp_path: Path) -> None:
    """The waiter sleeps on its doorbell, not on a clock: with a 30 s poll it still takes a slot
    freed after 0.5 s at once (it used to poll every millisecond, 2 % of a core per waiter)."""
    folder, log = tmp_path / "slots", tmp_path / "held.log"
    holder = _hold_in_child(folder, 1, 0, log, 0.5)
    _wait_for_lines(log, 1)
    cap = ComputeSlots(folder, 1, release_memory=False, poll_s=30.0)
    start = time.monotonic()
    with cap.hold():
        took = time.monotonic() - start
    assert holder.wait(timeout=30) == 0
    assert all(path.is_file() for path in folder.iterdir())  # no socket or FIFO in the run dir
    assert took < 10, f"waited {took:.1f} s for a slot freed after 0.5 s"


@pytest.mark.timeout(60)
def test_without_a_doorbell_the_waiter_polls_as_it_did_before_it_had_one(tmp_path: Path) -> None:
    """Where the doorbell's name cannot be bound (here: taken by another socket; elsewhere, a
    platform without the abstract namespace), a slot freed after 0.5 s is still taken within
    moments, not at the next 30 s ``poll_s``."""
    folder, log = tmp_path / "slots", tmp_path / "held.log"
    squatter = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    squatter.bind(Doorbell(folder).address)
    try:
        holder = _hold_in_child(folder, 1, 0, log, 0.5)
        _wait_for_lines(log, 1)
        cap = ComputeSlots(folder, 1, release_memory=False, poll_s=30.0)
        assert not cap.doorbell.listen()
        start = time.monotonic()
        with cap.hold():
            took = time.monotonic() - start
        assert holder.wait(timeout=30) == 0
        assert took < 10, f"waited {took:.1f} s for a slot freed after 0.5 s"
    finally:
        squatter.close()


@pytest.mark.timeout(60)
def test_a_holder_killed_while_others_wait_is_found_without_a_ring(tmp_path: Path) -> None:
    """A holder killed by SIGKILL rings no doorbell: the kernel frees its flock and the
    waiter finds the slot at its next poll."""
    folder, log = tmp_path / "slots", tmp_path / "held.log"
    holder = _hold_in_child(folder, 1, 0, log, 600)
    _wait_for_lines(log, 1)
    killer = threading.Timer(0.5, holder.kill)
    killer.start()
    try:
        cap = ComputeSlots(folder, 1, release_memory=False, poll_s=0.2)
        start = time.monotonic()
        with cap.hold():
            took = time.monotonic() - start
            assert not cap.overrun
        assert 0.3 < took < 15, took
    finally:
        killer.cancel()
        holder.kill()
        holder.wait(timeout=10)


@pytest.mark.timeout(60)
def test_the_wait_for_a_slot_is_bounded(tmp_path: Path) -> None:
    """A holder that never lets go (hung) costs the others max_wait_s, then they step without
    a slot and say so (overrun), instead of stalling the run."""
    folder, log = tmp_path / "slots", tmp_path / "held.log"
    hung = _hold_in_child(folder, 1, 0, log, 60)
    _wait_for_lines(log, 1)
    try:
        cap = ComputeSlots(folder, 1, release_memory=False, max_wait_s=0.5)
        start = time.monotonic()
        with cap.hold():
            assert cap.overrun
        assert 0.5 <= time.monotonic() - start < 10
        # a second waiter queued behind the gate is bounded too
        other = ComputeSlots(folder, 1, release_memory=False, max_wait_s=0.3)
        with other.hold():
            assert other.overrun
    finally:
        hung.kill()
        hung.wait(timeout=10)
    with cap.hold():  # the hung holder's death frees the slot
        assert not cap.overrun


RELAY = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {root!r})
    from fedcdl.runtime.slots import ComputeSlots
    cap = ComputeSlots({folder!r}, 2, preferred=1, release_memory=False)
    for k in range({holds}):
        with cap.hold():  # released and taken again at once: the waiter, polling, rarely wins it
            if k == 0:
                open({log!r}, "a").write("in relay\\n")
            time.sleep({hold_s})
""")


@pytest.mark.timeout(60)
def test_a_queue_that_moves_is_waited_out_past_max_wait(tmp_path: Path) -> None:
    """Slot 0 hung, slot 1 changing hands every 0.25 s for ~1.5 s: a waiter with max_wait_s
    0.5 keeps waiting while slots are taken, and gets one (200 silos on 2 slots queue for longer
    than a round deadline; giving up on a moving queue put them all on the cores at once)."""
    folder, log = tmp_path / "slots", tmp_path / "held.log"
    hung = _hold_in_child(folder, 2, 0, log, 60)
    _wait_for_lines(log, 1)
    relay = subprocess.Popen([sys.executable, "-c", RELAY.format(root=str(ROOT), folder=str(folder), log=str(log),
                                                                 holds=6, hold_s=0.25)])
    _wait_for_lines(log, 2)
    try:
        cap = ComputeSlots(folder, 2, preferred=0, release_memory=False, max_wait_s=0.5)
        with cap.hold():
            assert not cap.overrun, f"gave up after {cap.waited_s:.2f} s on a queue that moved"
        assert relay.wait(timeout=30) == 0
    finally:
        for proc in (hung, relay):
            proc.kill()
            proc.wait(timeout=10)


def test_no_cap_is_a_no_op(tmp_path: Path) -> None:
    cap = ComputeSlots(tmp_path / "none", 0)
    with cap.hold():
        pass
    assert not (tmp_path / "none").exists() and cap.waited_s == 0.0


def test_config_option() -> None:
    assert RunConfig().max_concurrent_compute == 0
    assert RunConfig.from_dict({"run": {"max_concurrent_compute": 2}}).max_concurrent_compute == 2
    with pytest.raises(ConfigError, match="max_concurrent_compute"):
        RunConfig.from_dict({"run": {"max_concurrent_compute": -1}})
