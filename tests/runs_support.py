"""Helpers for tests that launch real fedcdl processes (imported by test_zenoh_runs / test_faults)."""

from __future__ import annotations

import atexit
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROUNDS = 3

_WARM: list = []


def warm():
    """This test process's warm `fedcdl` (cli.warm, started on first use): each command a
    forked child of one interpreter that imported torch once, not a fresh interpreter paying
    ~2 s of CPU; the command, its argv, environment, files and process are the same."""
    if not _WARM:
        from fedcdl.launch.warm import WarmFedcdl

        _WARM.append(WarmFedcdl())
        atexit.register(_WARM[0].close)
    return _WARM[0]


def fedcdl(*args: str, timeout: float = 240, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``fedcdl ARGS`` in a child process to its end; ``env``: variables added to this one's environment."""
    return warm().run(list(args), tempfile.gettempdir(), timeout=timeout,
                      env=None if env is None else {**os.environ, **env})


class Launched:
    """A `fedcdl` command started through the warm server, its stdout and stderr in one file:
    the subset of Popen the tests use (pid, poll, wait, send_signal, kill, communicate)."""

    def __init__(self, args: list[str], output: Path, env: dict[str, str] | None = None,
                 fsize_limit: int | None = None) -> None:
        self.output = output
        self._child = warm().start(args, output, env=env, fsize_limit=fsize_limit)
        self.pid = self._child.pid

    @property
    def returncode(self) -> int | None:
        return self._child.returncode

    def poll(self) -> int | None:
        return self._child.poll()

    def wait(self, timeout: float | None = None) -> int:
        return self._child.wait(timeout)

    def send_signal(self, signum: int) -> None:
        self._child.send_signal(signum)

    def kill(self) -> None:
        self._child.kill()

    def communicate(self, timeout: float | None = None) -> tuple[str, None]:
        self.wait(timeout)
        return self.output.read_text(errors="replace"), None


def run_args(data: Path, out: Path, mode: str, bus: str, *extra: str) -> list[str]:
    return ["run", "--mode", mode, "--algo", "cdl", "--topology", "gaia", "--overlay", "ring",
            "--rounds", str(ROUNDS), "--seed", "3", "--batch-size", "8", "--data", str(data), "--bus", bus,
            "--deadline", "60", "--out", str(out), *extra]


def triangle_gml(d01: float, d12: float, d02: float) -> str:
    """A 3-node Topology-Zoo-style underlay with the given link distances (km)."""
    return ("graph [\n"
            '  node [ id 0 label "A" ]\n  node [ id 1 label "B" ]\n  node [ id 2 label "C" ]\n'
            f"  edge [ source 0 target 1 distance {d01:.1f} ]\n"
            f"  edge [ source 1 target 2 distance {d12:.1f} ]\n"
            f"  edge [ source 0 target 2 distance {d02:.1f} ]\n"
            "]\n")


def summary_of(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def missed_and_logs(out: Path, lines: int = 12) -> str:
    """For a failure message: the run's missed rounds, and the log tail of every silo named in
    them and of every silo that missed one (Zenoh's own warnings are in those logs)."""
    summary = summary_of(out)
    missed = summary.get("missed_rounds_by_silo") or {}
    names = set(missed)
    for path in sorted((out / "records").glob("silo-*.jsonl")):
        if any(row.get("missed") for row in records(out, path.stem, torn_last_ok=True)):
            names.add(path.stem.split("-")[1])
    tails = []
    for name in sorted(names, key=int):
        log = out / "logs" / f"silo-{name}.log"
        text = log.read_text(errors="replace").splitlines()[-lines:] if log.exists() else ["(no log)"]
        tails.append(f"--- silo-{name}.log\n" + "\n".join(text))
    return f"missed rounds by silo: {missed}\n" + "\n".join(tails)


def memory_twin(run: Path, twin: Path) -> dict:
    """The run recorded in ``run`` (its config.toml, same run id and seed) again on the in-memory
    bus, in this process; returns the twin's summary. In-process because pytest already holds
    torch: a subprocess would pay its import again for nothing the comparison needs."""
    from fedcdl.launch.runner import execute
    from fedcdl.runtime.rundir import RunDir
    from fedcdl.runtime.settings import RunConfig

    config = RunConfig.load(run / "config.toml").with_overrides(**{"bus.kind": "memory", "bus.emulate_wan": False})
    code, summary = execute(config, RunDir(twin), say=lambda *_: None)
    assert code == 0, f"the in-memory twin of {run} exited {code}"
    return summary


def wait_for(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")




def tiny_config(topology: str, data: Path, mode: str = "dfl", rounds: int = 6, **changes):
    """A small Zenoh run's config, built the way `fedcdl run` builds it (``changes``: any settings)."""
    from fedcdl.launch.runner import resolve
    from fedcdl.runtime.settings import RunConfig

    given = dict(mode=mode, algo="cdl", topology=str(topology), overlay="ring", rounds=rounds, seed=5,
                 data=str(data), batch_size=8, deadline_s=20.0, checkpoint_every=1, **{"bus.kind": "zenoh"})
    given.update(changes)
    return resolve(RunConfig().with_overrides(**given))


class Processes:
    """A run's processes started by the test itself, as an operator would; all killed at the end."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self.procs: dict[str, Launched] = {}

    def start(self, name: str, *args: str, fsize_limit: int | None = None) -> Launched:
        """``fedcdl ARGS --run-dir D`` as process ``name`` (``fsize_limit``: RLIMIT_FSIZE, bytes)."""
        log = self.run_dir / "logs" / f"{name}.{len(self.procs)}.log"
        proc = Launched([*args, "--run-dir", str(self.run_dir)], log, fsize_limit=fsize_limit)
        self.procs[name] = proc
        return proc

    def start_run(self, silos: int) -> None:
        """The coordinator and every silo of the run, as separate processes."""
        self.start("coordinator", "coordinator")
        for i in range(silos):
            self.start(f"silo-{i}", "silo", "--id", str(i))

    def wait_all(self, timeout: float) -> dict[str, int]:
        end = time.monotonic() + timeout
        for name, proc in self.procs.items():
            proc.wait(timeout=max(1.0, end - time.monotonic()))
        return {name: proc.returncode for name, proc in self.procs.items()}

    def kill_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)


def records(run_dir: Path, name: str, torn_last_ok: bool = False) -> list[dict]:
    """The rows of ``records/<name>.jsonl``; every line must parse (a truncated record is a
    bug, not noise). ``torn_last_ok``: the writer is still going (a run in progress) or was cut
    off mid-write (a write past its file-size limit), so the LAST line may be incomplete and is
    left out when it does not parse; no other line may fail."""
    path = run_dir / "records" / f"{name}.jsonl"
    if not path.exists():
        return []
    text = path.read_text()
    lines = text.split("\n")
    last = lines.pop()  # "" when the file ends in a newline, else a line without its newline
    rows = [json.loads(line) for line in lines]  # complete lines: a parse error fails the test
    if last:
        if not torn_last_ok:
            raise AssertionError(f"{path}: the last record has no newline: {last[:80]!r}")
        try:
            rows.append(json.loads(last))
        except json.JSONDecodeError:
            pass  # being written right now
    return rows
