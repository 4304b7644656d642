"""What a user sees when a run is stopped or cannot start: one line, the right status, the
way to go on; and no process of a run outlives its launcher, stopped or not (real processes)."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from fedcdl.launch.launcher import prepare
from fedcdl.runtime.rundir import RunDir
from runs_support import Launched, records, tiny_config, wait_for

pytestmark = pytest.mark.process


def _run_args(gml, data, out: Path, rounds: int) -> list[str]:
    return ["run", "--mode", "dfl", "--algo", "plain", "--topology", str(gml), "--rounds", str(rounds),
            "--batch-size", "8", "--data", str(data), "--bus", "zenoh", "--deadline", "20",
            "--set", "bus.emulate_wan=true", "--set", "bus.wan_extra_latency_ms=150.0", "--out", str(out)]


def _running(pid: int) -> bool:
    """Whether ``pid`` is a process that has not exited (a zombie has; a stopped one has not)."""
    try:
        with open(f"/proc/{pid}/status") as status:
            return "zombie" not in status.read()
    except FileNotFoundError:
        return False


def test_a_stopped_silo_does_not_outlive_a_killed_launcher(triangle, tmp_path):
    gml, data = triangle
    out = tmp_path / "run"
    launcher = Launched(_run_args(gml, data, out, 500), tmp_path / "launcher.log")
    pids: dict[str, int] = {}
    try:
        wait_for(lambda: len(records(out, "silo-1", torn_last_ok=True)) >= 2, 180, "two rounds")
        pids = {k: v for k, v in json.loads((out / "pids.json").read_text()).items() if k != "launcher"}
        os.kill(pids["silo-1"], signal.SIGSTOP)
        time.sleep(0.5)
        launcher.kill()
        launcher.wait(timeout=10)
        end = time.monotonic() + 30
        while time.monotonic() < end and any(_running(pid) for pid in pids.values()):
            time.sleep(0.2)
        left = {name: pid for name, pid in pids.items() if _running(pid)}
    finally:
        for pid in pids.values():  # whatever is left, ours to end
            if _running(pid):
                for signum in (signal.SIGCONT, signal.SIGKILL):
                    os.kill(pid, signum)
        if launcher.poll() is None:
            launcher.kill()
    assert not left, f"still running after the launcher was killed: {left}"


def test_ctrl_c_says_how_to_resume_and_names_no_process_failed(triangle, tmp_path):
    gml, data = triangle
    out = tmp_path / "run"
    launcher = Launched(_run_args(gml, data, out, 500), tmp_path / "launcher.log")
    try:
        wait_for(lambda: len(records(out, "coordinator", torn_last_ok=True)) >= 1, 180, "a round")
        launcher.send_signal(signal.SIGINT)
        output, _ = launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert launcher.returncode == 130, output
    assert f"fedcdl run --resume {out}" in output, output
    assert "failed (exit 143)" not in output and "failed processes" not in output, output


def test_a_bad_secret_is_one_line_not_a_traceback(triangle, tmp_path):
    gml, data = triangle
    run_dir = RunDir(tmp_path / "run")
    prepare(run_dir, tiny_config(gml, data, rounds=1))
    run_dir.secret.write_text("not a hex key\n")
    # the silo process as the launcher's fork server runs it (`fedcdl silo` checks the run
    # directory before, as a usage error)
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-c", "import sys; from fedcdl.silo.process import main; "
                             f"sys.exit(main({str(run_dir.root)!r}, 0))"], capture_output=True, text=True, timeout=180)
    text = result.stdout + result.stderr
    assert result.returncode == 3, text
    assert f"{run_dir.secret}: not a hex key" in text and "Traceback" not in text, text


def test_a_child_stopped_before_its_own_handler_reports_143_without_a_traceback(tmp_path):
    """The SIGTERM race in a forked child: SystemExit(143) raised before the role's main
    catches it is its exit status, not exit 1 and a traceback."""
    from fedcdl.launch.forkserver import exit_status, forked_child

    log = tmp_path / "child.log"

    def setup() -> None:
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 2)
        os.close(fd)

    def run() -> int:
        raise SystemExit(143)

    pid = os.fork()
    if pid == 0:
        forked_child(setup, run)
    _, raw = os.waitpid(pid, 0)
    assert exit_status(raw) == 143
    assert "Traceback" not in log.read_text()


def test_the_watchdog_takes_a_stopped_process_for_hung_but_not_a_busy_one(tmp_path):
    """A process that writes nothing but spends CPU (the coordinator drawing its plots on a
    loaded machine) is working; one that is SIGSTOPped is hung."""
    import subprocess
    import sys
    from types import SimpleNamespace

    from fedcdl.launch.launcher import Children, Watchdog
    from fedcdl.runtime.settings import RunConfig

    watchdog = Watchdog(RunDir(tmp_path), RunConfig(), "")
    watchdog.after_s = 2.0
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    stopped = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        os.kill(stopped.pid, signal.SIGSTOP)
        children = Children()
        children.procs = {"silo-0": SimpleNamespace(pid=0, returncode=0, poll=lambda: 0),  # one silo finished
                          "coordinator": busy, "silo-1": stopped}
        flagged: set[str] = set()
        end = time.monotonic() + 8.0
        while time.monotonic() < end and "silo-1" not in flagged:
            flagged |= set(watchdog.hung(children))
            time.sleep(0.25)
        flagged |= set(watchdog.hung(children))
    finally:
        for proc in (busy, stopped):
            os.kill(proc.pid, signal.SIGCONT)
            proc.kill()
            proc.wait()
    assert "silo-1" in flagged and "coordinator" not in flagged, flagged
