"""cli.warm: a command forked from the warm interpreter behaves as the command exec'd."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from fedcdl.launch.warm import WarmFedcdl
from fedcdl.proto.zenoh_bus import free_tcp_port
from fedcdl.runtime.session import STOP_GRACE_S


@pytest.fixture(scope="module")
def warm():
    server = WarmFedcdl()
    yield server
    server.close()


def test_output_exit_status_env_and_cwd_are_the_commands(warm, tmp_path):
    ok = warm.run(["--version"], tmp_path)
    assert ok.returncode == 0 and ok.stdout.startswith("fedcdl ") and ok.stderr == ""
    bad = warm.run(["run", "--no-such-option"], tmp_path)
    assert bad.returncode == 2 and "No such option: --no-such-option" in bad.stderr and bad.stdout == ""
    # its own environment and working directory: a relative config path is read from cwd
    (tmp_path / "bad.toml").write_text("[run]\nrounds = -1\n")
    wrong = warm.run(["run", "--config", "bad.toml", "--bus", "memory"], tmp_path, cwd=tmp_path)
    assert wrong.returncode != 0 and "rounds" in wrong.stdout + wrong.stderr
    # the child's environment is the one sent: rich lays the help out to COLUMNS
    narrow = warm.run(["--help"], tmp_path, env={**os.environ, "COLUMNS": "60"})
    wide = warm.run(["--help"], tmp_path, env={**os.environ, "COLUMNS": "160"})
    assert max(map(len, narrow.stdout.splitlines())) <= 60 < max(map(len, wide.stdout.splitlines()))


def test_a_long_command_is_a_process_that_signals_reach(warm, tmp_path):
    port = free_tcp_port()
    log = tmp_path / "router.log"
    child = warm.start(["router", "--listen", f"tcp/127.0.0.1:{port}"], log)
    assert child.pid > 0 and child.poll() is None
    listening = False
    for _ in range(300):  # bounded: the router listens within a few seconds
        with socket.socket() as sock:
            listening = sock.connect_ex(("127.0.0.1", port)) == 0
        if listening or child.poll() is not None:
            break
        threading.Event().wait(0.05)
    assert listening and child.poll() is None, log.read_text()
    child.send_signal(signal.SIGTERM)
    code = child.wait(30)
    assert code in (0, -signal.SIGTERM), (code, log.read_text())


def _gone(pid: int) -> bool:
    try:
        return "zombie" in Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return True


def test_the_warm_interpreter_and_its_children_die_with_their_harness(tmp_path):
    """`fedcdl compose --run-local` forks its services through a warm interpreter: a kill -9 of
    the launcher must not leave them running (PR_SET_PDEATHSIG), as with exec'd children."""
    started: list[int] = []
    harness = subprocess.Popen([sys.executable, "-c", f"""
import sys, time
from fedcdl.launch.warm import WarmFedcdl
warm = WarmFedcdl()
child = warm.start(["router", "--listen", "tcp/127.0.0.1:{free_tcp_port()}"], {str(tmp_path / 'router.log')!r})
print(warm.pid, child.pid, flush=True)
time.sleep(120)
"""], stdout=subprocess.PIPE, text=True)
    try:
        line = harness.stdout.readline()
        server, child = map(int, line.split())
        started += [child, server]
        assert not _gone(server) and not _gone(child)
        harness.kill()
        harness.wait(10)
        # bounded: the kernel signals them at once, and a process spends at most STOP_GRACE_S in
        # its finally blocks; the rest is slack for a loaded machine (10 s was once too little
        # under the suite plus a results campaign on 2 cores)
        end = time.monotonic() + STOP_GRACE_S + 26.0
        while time.monotonic() < end and not (_gone(server) and _gone(child)):
            threading.Event().wait(0.05)
        assert _gone(server) and _gone(child), (line, (tmp_path / "router.log").read_text())
    finally:
        harness.kill()
        harness.wait()
        for pid in started:  # only if the test failed: end what it started, by pid
            if not _gone(pid):
                os.kill(pid, signal.SIGKILL)
