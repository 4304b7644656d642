"""Launch a Zenoh run locally: the coordinator and N silos as separate OS processes.

Each child runs the code path of the very command an operator (or a compose service) runs:
``fedcdl coordinator --run-dir D`` and ``fedcdl silo --run-dir D --id I``, forked from one
``launch.forkserver`` on Linux (one torch import per run), else each a fresh interpreter.
Children die with the launcher (PR_SET_PDEATHSIG on Linux, and SIGTERM on Ctrl-C /
SIGTERM); a child that fails ends the run with a non-zero status naming it.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from fedcdl.runtime.records import JsonlTail
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.session import exit_reason, result_status
from fedcdl.runtime.settings import RunConfig
from fedcdl.runtime.storage import atomic_write_json
from fedcdl.runtime.slots import many_per_core, usable_cores

GRACE_S = 5.0
WATCHDOG_EVERY_S = 1.0  # how often the launcher looks for a hung process (it polls the children every poll_s)
STOPPED_CODES = (128 + signal.SIGINT, 128 + signal.SIGTERM, -signal.SIGTERM)  # a child the launcher stopped


def die_with_parent() -> None:
    """preexec_fn: ask the kernel to SIGTERM this child when the launcher dies (Linux)."""
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def child_setup(nice: int | None = None) -> Callable[[], None]:
    """preexec_fn: :func:`die_with_parent`, and with ``nice`` that niceness (a Ray worker runs
    at 15 and its children would inherit it: the silos then yield to everything else on the
    node). Lowering it needs the privilege to; without it the child keeps its parent's."""
    if nice is None:
        return die_with_parent

    def setup() -> None:
        die_with_parent()
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, 0, nice)
    return setup


FEDCDL = [sys.executable, "-m", "fedcdl"]  # the `fedcdl` console script, in this interpreter


def child_command(role: str, run_dir: Path, silo_id: int | None = None, resume: bool = False) -> list[str]:
    cmd = [*FEDCDL, role, "--run-dir", str(run_dir)]
    if silo_id is not None:
        cmd += ["--id", str(silo_id)]
    if resume:
        cmd.append("--resume")
    return cmd


class ResumeError(ValueError):
    """The run cannot be resumed as asked; the message names who lacks what."""


def plan_resume(run_dir: RunDir, config: RunConfig) -> int:
    """Fix the round a whole run restarts after: the newest round every process can restore.

    Writes resume.json (with the run id, which every process checks) so each loads the same
    round and the run continues as if it had never stopped. Refuses, naming who lacks what,
    when some process has no checkpoint of this run or no round is common to all: a resume
    never starts over from round 0 and never throws away records it cannot replay.
    """
    from fedcdl.runtime.checkpoint import available_rounds

    if config.checkpoint_every == 0:
        raise ResumeError(f"{run_dir.root}: the run kept no checkpoints ([run] checkpoint_every = 0); "
                          "it cannot be resumed")
    roles = [f"silo-{i}" for i in range(config.silos)] + (["coordinator"] if config.mode == "sfl" else [])
    have = {role: available_rounds(run_dir.checkpoints(role), config.run_id) for role in roles}
    lacking = sorted(role for role, rounds in have.items() if not rounds)
    if lacking:
        raise ResumeError(f"{run_dir.root}: no checkpoint of run {config.run_id} for {', '.join(lacking)} "
                          f"(in {run_dir.root / 'checkpoints'}): cannot resume")
    common = set.intersection(*have.values())
    if not common:
        listing = "; ".join(f"{role} has rounds {sorted(rounds)}" for role, rounds in have.items())
        raise ResumeError(f"{run_dir.root}: no round that every process can restore ({listing})")
    last = max(common)
    atomic_write_json(run_dir.resume_plan, {"run_id": config.run_id, "last_completed_round": last,
                                            "planned_at": time.time()})
    return last


def child_environment(config: RunConfig, base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a run's processes: one BLAS/OpenMP thread each, unbuffered output, and
    for a big run glibc settings that hand freed memory back at once (which also tells
    ``runtime.allocator.keep_freed_memory`` to leave the allocator alone)."""
    env = dict(os.environ if base is None else base, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    if big_run(config):
        # glibc: blocks >= 1 MB (activations, messages) are mmapped, so freeing them returns the
        # memory at once instead of leaving every one of 80 processes at its peak; few arenas.
        env.setdefault("MALLOC_MMAP_THRESHOLD_", str(2**20))
        env.setdefault("MALLOC_ARENA_MAX", "2")
    return env


def big_run(config: RunConfig, cores: int | None = None) -> bool:
    """Many more silos than cores (Exodus on a laptop): cap concurrent compute, no shared-memory
    pool per silo."""
    return many_per_core(config.silos, cores)


def arenas_pay(config: RunConfig) -> bool:
    """More silos than cores, forked, no cap asked for and arenas buildable here: the launcher
    caps compute at the cores, and the steps share one activation arena a core (runtime/arena.py).
    Gaia on 2 cores: peak memory 1.99 against 3.79 GB, the round 1.03x (docs/PERFORMANCE.md
    section 7). Without arenas a cap gives each step's memory back, 1.5x the round: no cap then."""
    from fedcdl.runtime import arena

    return (not config.max_concurrent_compute and config.shared_activations and config.silos > usable_cores()
            and fork_silos_wanted(config) and arena.why_not_here() is None)


def fork_silos_wanted(config: RunConfig) -> bool:
    """FEDCDL_LAUNCH=fork|exec forces the choice; otherwise fork on Linux whenever there are two
    or more silos. Forking saves each silo its interpreter's start-up (importing torch is ~2.5 s
    of CPU: a 3-silo run over Zenoh costs 16.2 s of CPU exec'd, 9.3-10.7 s forked,
    docs/PERFORMANCE.md section 6); each silo is still its own process with its own session opened
    after the fork. Elsewhere (macOS: fork after importing torch is unsafe) silos are exec'd."""
    return forking_wanted(config.silos)


def forking_wanted(processes: int = 2) -> bool:
    """Whether to fork ``processes`` `fedcdl` processes from one warm interpreter (see
    :func:`fork_silos_wanted`); FEDCDL_LAUNCH=fork|exec decides, else Linux and two or more."""
    choice = os.environ.get("FEDCDL_LAUNCH", "auto")
    if choice not in ("auto", "fork", "exec"):
        raise ValueError(f"FEDCDL_LAUNCH={choice!r}: use auto, fork or exec")
    if choice != "auto":
        return choice == "fork"
    return sys.platform.startswith("linux") and processes >= 2


class ForkedChild:
    """A silo forked by ``launch.forkserver``: the Popen subset the launcher uses, by pid.

    Its exit status arrives as an ``exit`` line from the fork server (it is the server's
    child, not ours); if the server goes away first, every child without one is reported
    as killed (they get SIGTERM with it)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        while self.returncode is None:
            if end is not None and time.monotonic() >= end:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout or 0.0)
            time.sleep(0.02)
        return self.returncode

    def send_signal(self, signum: int) -> None:
        if self.returncode is None:
            os.kill(self.pid, signum)

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self.send_signal(signal.SIGKILL)


def fresh_log(path: Path) -> Path:
    """``path`` made empty (its folder created): a process's log starts with its start."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"")
    return path


class Children:
    """The processes of one run, by name (``coordinator``, ``silo-<i>``)."""

    def __init__(self, nice: int | None = None) -> None:
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: list[Any] = []
        self._setup = child_setup(nice)  # every process started here: dies with us, at this niceness

    def _log(self, path: Path) -> Any:
        log = open(fresh_log(path), "ab")
        self._logs.append(log)
        return log

    def start(self, name: str, cmd: list[str], log_path: Path, env: dict[str, str]) -> subprocess.Popen:
        log = self._log(log_path)
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=env, preexec_fn=self._setup)
        self.procs[name] = proc
        return proc

    def adopt(self, name: str, child: "ForkedChild") -> "ForkedChild":
        """Count a child someone else forked (a warm ``fedcdl``) as one of this run's processes."""
        self.procs[name] = child  # type: ignore[assignment]
        return child

    def start_forked(self, ids: list[int], run_dir: Path, log_path: Path, env: dict[str, str],
                     resume: bool = False, suffix: str = "", timeout_s: float = 600.0,
                     coordinator: bool = False, hold: bool = False) -> None:
        """Start silos ``ids`` (and first the coordinator, if asked) through one ``launch.forkserver``
        process; returns once all are forked. ``hold``: returns once the server is warm, and
        :meth:`release_forked` has it fork (the Ray launcher's nodes then fork together)."""
        import threading

        log = self._log(log_path)
        cmd = [sys.executable, "-m", "fedcdl.launch.forkserver", "--run-dir", str(run_dir),
               "--ids", ",".join(map(str, ids)), "--log-suffix", suffix] + (["--resume"] if resume else []) + \
            (["--coordinator"] if coordinator else []) + (["--hold"] if hold else [])
        expected = len(ids) + (1 if coordinator else 0)
        server = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log,
                                  stdin=subprocess.PIPE if hold else subprocess.DEVNULL,
                                  env=env, preexec_fn=self._setup)
        self.procs["forkserver"] = server
        started = threading.Event()
        ready = threading.Event()
        forked: dict[str, ForkedChild] = {}

        def read() -> None:
            assert server.stdout is not None
            for line in server.stdout:
                parts = line.decode(errors="replace").split()
                if parts == ["ready"]:
                    ready.set()
                elif len(parts) == 3 and parts[0] == "pid":
                    forked[parts[1]] = self.procs[parts[1]] = ForkedChild(int(parts[2]))
                    if len(forked) == expected:
                        started.set()
                elif len(parts) == 3 and parts[0] == "exit" and parts[1] in forked:
                    forked[parts[1]].returncode = int(parts[2])
            server.wait()
            for child in forked.values():
                if child.returncode is None:
                    child.returncode = -signal.SIGTERM
            ready.set()
            started.set()

        def wait_forked(wait_s: float) -> None:
            if not started.wait(wait_s) or len(forked) != expected:
                raise RuntimeError(f"the fork server started {len(forked)} of {expected} processes"
                                   f"{start_failure(log_path)} (log {log_path})")

        threading.Thread(target=read, name="forkserver-reader", daemon=True).start()
        if not hold:
            wait_forked(timeout_s)
            return
        if not ready.wait(timeout_s) or server.poll() is not None:
            raise RuntimeError(f"the fork server did not warm up{start_failure(log_path)} (log {log_path})")
        self._held = (server, wait_forked)

    def release_forked(self, timeout_s: float = 600.0) -> None:
        """The held fork server (``start_forked(hold=True)``) forks now; returns once all are forked."""
        server, wait_forked = self._held
        assert server.stdin is not None
        server.stdin.write(b"go\n")
        server.stdin.flush()
        server.stdin.close()
        wait_forked(timeout_s)

    def pids(self) -> dict[str, int]:
        return {name: proc.pid for name, proc in self.procs.items()}

    def failed(self) -> list[tuple[str, int]]:
        return [(name, proc.returncode) for name, proc in self.procs.items()
                if proc.returncode is not None and proc.returncode != 0]

    def running(self) -> list[str]:
        return [name for name, proc in self.procs.items() if proc.poll() is None]

    def stop_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
        end = time.monotonic() + GRACE_S
        for proc in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.0, end - time.monotonic()))
        for proc in self.procs.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
                proc.wait()
        for log in self._logs:
            log.close()


def prepare(run_dir: RunDir, config: RunConfig, launched_here: bool = True) -> RunConfig:
    """Pick the ports, write config.toml and the secret: everything a child needs to start.
    ``launched_here``: this launcher starts the processes (not compose or a hand recipe later)."""
    bus = config.bus
    if bus.zenoh_mode == "peer" and bus.base_port == 0:
        from fedcdl.proto.ports import free_port_range

        bus = dataclasses.replace(bus, base_port=free_port_range(config.silos + 1, bus.host))
    import secrets

    bus = dataclasses.replace(bus, kind="zenoh", key_nonce=bus.key_nonce or secrets.token_hex(4))
    config = dataclasses.replace(config, bus=bus).validate()
    if big_run(config):
        # many silos per core: N steps at a time (peak memory N steps' working sets, not 80), and
        # no Zenoh shared-memory pool in each of 80 processes (every peer maps every pool it
        # receives from: /dev/shm and page tables grow with the pairs). Fewer silos a core (Gaia
        # on 2 cores) get the cap only where their steps can share arenas (arenas_pay).
        if not config.max_concurrent_compute:
            config = dataclasses.replace(config, max_concurrent_compute=usable_cores())
        config = dataclasses.replace(config, bus=dataclasses.replace(config.bus, shared_memory=False))
    elif launched_here and arenas_pay(config):
        config = dataclasses.replace(config, max_concurrent_compute=usable_cores())
    run_dir.create()
    config.save(run_dir.config)
    run_dir.write_secret()
    return config


Say = Callable[[str], None]
"""Where the launcher's lines for the operator go (rich markup; the CLI prints them)."""


def launch(run_dir: RunDir, config: RunConfig, progress: Callable[[int, Any], None] | None = None,
           say: Say = print, poll_s: float = 0.2, resume: bool = False) -> tuple[int, dict[str, Any]]:
    """Run every process of a Zenoh run to completion; returns (exit status, summary).

    ``progress(k, record)`` is called for each coordinator record as it lands on disk.
    A silo that dies, or never joins, does not stop the run: the coordinator declares it
    absent (this launcher tells it at once, through records/failures.json) and its peers
    stop waiting for it. The coordinator dying does stop it. A process that makes no
    progress once the others are done is ``hung`` and stopped (the watchdog). Whatever
    happens, a summary of what completed is written; the exit status is non-zero and names
    who failed and why.
    """
    if resume and run_dir.finished():
        if not run_dir.summary.exists():  # stopped between writing its model and its summary
            from fedcdl.runtime.report import finalize

            say(f"{run_dir.root}: the run's model is there but not its summary: written now from the records")
            summary = finalize(run_dir)
            return result_status(summary), summary
        say(f"{run_dir.root}: the run is finished (its model is {run_dir.global_backbone}): nothing to resume, "
            "nothing changed; a new run needs another --out, or --force to move this one aside")
        return 0, run_dir.read_summary()
    if resume:
        last = plan_resume(run_dir, config)
        say(f"resuming {run_dir.root} after round {last}")
    else:
        config = prepare(run_dir, config)
    env = child_environment(config)
    children = Children()
    interrupted: list[int] = []

    def on_signal(signum, _frame):
        interrupted.append(signum)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    suffix = f".resume-{int(time.time())}" if resume else ""
    hung: set[str] = set()
    try:
        atomic_write_json(run_dir.failures, {})  # a stale one must not tell the coordinator who is gone
        if fork_silos_wanted(config):  # the coordinator too: one interpreter (one torch import) per run
            children.start_forked(list(range(config.silos)), run_dir.root, run_dir.logs / f"forkserver{suffix}.log",
                                  env, resume=resume, suffix=suffix, coordinator=True)
        else:
            children.start("coordinator", child_command("coordinator", run_dir.root, resume=resume),
                           run_dir.logs / f"coordinator{suffix}.log", env)
            for i in range(config.silos):
                children.start(f"silo-{i}", child_command("silo", run_dir.root, i, resume=resume),
                               run_dir.logs / f"silo-{i}{suffix}.log", env)
        atomic_write_json(run_dir.pids, {"launcher": os.getpid(), **children.pids()})
        watchdog = Watchdog(run_dir, config, suffix)
        reported: set[str] = set()
        coordinator_rows = JsonlTail(run_dir.coordinator_records)
        next_look = 0.0
        while True:
            if interrupted:
                say(f"[yellow]signal {interrupted[0]}: stopping every process of the run[/]")
                code = 128 + interrupted[0]
                break
            failed = dict(children.failed())
            if set(failed) - reported:
                atomic_write_json(run_dir.failures, _failure_facts(failed, hung))
            for name in sorted(set(failed) - reported):
                reported.add(name)
                log_path = run_dir.logs / f"{name}{suffix}.log"
                stops = name == "coordinator"
                say(f"[bold red]{name}: {exit_reason(failed[name])}[/] (exit {failed[name]}, log {log_path})"
                    + (": stopping the run" if stops else ": the run goes on without it"))
                for line in _log_tail(log_path):
                    say(f"  {name}| " + line.replace("[", "\\["))
            if "coordinator" in failed:
                code = 1
                break
            if time.monotonic() >= next_look:  # its limit is tens of seconds: a look a second will do
                next_look = time.monotonic() + WATCHDOG_EVERY_S
                for name in watchdog.hung(children):
                    hung.add(name)
                    say(f"[bold red]{name}: hung[/] (no progress for {watchdog.after_s:.0f} s while the others are "
                        "done): stopping it")
                    children.procs[name].kill()
            if progress is not None:
                for row in coordinator_rows.new_rows():
                    progress(row["round"], SimpleNamespace(**row))
            if not children.running():
                break
            time.sleep(poll_s)
    finally:
        children.stop_all()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        # the plan was for the processes started above; a silo restarted by hand later
        # (fedcdl silo --resume) must load its own newest checkpoint, not this round
        run_dir.resume_plan.unlink(missing_ok=True)
    failed = dict(children.failed())
    atomic_write_json(run_dir.failures, _failure_facts(failed, hung))
    from fedcdl.runtime.report import finalize

    summary = finalize(run_dir)  # what completed, with who failed and why: always written
    if interrupted:
        say(f"[yellow]stopped by signal {interrupted[0]}: every process of the run has ended. Continue it with:[/] "
            f"fedcdl run --resume {run_dir.root}")
        failed = {name: rc for name, rc in failed.items() if rc not in STOPPED_CODES}
    if failed:
        say(f"[bold red]failed processes:[/] " + ", ".join(f"{n} ({why['why']})" for n, why in
                                                          _failure_facts(failed, hung).items()))
    if code == 0 and (failed or summary.get("status") != "complete"):
        code = 1
    return code, summary


class Watchdog:
    """Notices a process that has stopped making progress (its records and log unchanged, and
    no CPU time spent) once some silo has finished: deadlines bound every wait of a live
    process, so one that is silent and idle for two deadlines plus two leases after the others
    are done is hung (SIGSTOP, a deadlock). The CPU time keeps a process that is working
    slowly (the coordinator drawing its plots on a machine shared with much else) from being
    taken for hung."""

    def __init__(self, run_dir: RunDir, config: RunConfig, suffix: str) -> None:
        self.run_dir, self.suffix = run_dir, suffix
        self.after_s = 2.0 * (config.bus.deadline_s + config.bus.lease_ms / 1e3) + 10.0
        self.last: dict[str, tuple[float, float]] = {}  # name -> (last seen signature, when it changed)

    def _signature(self, name: str, pid: int | None = None) -> float:
        records = self.run_dir.coordinator_records if name == "coordinator" else \
            self.run_dir.silo_records(int(name.split("-")[1])) if name.startswith("silo-") else None
        total = float(cpu_ticks(pid)) if pid is not None else 0.0
        for path in (records, self.run_dir.logs / f"{name}{self.suffix}.log"):
            with contextlib.suppress(OSError, TypeError):
                info = os.stat(path)
                total += info.st_mtime_ns + info.st_size
        return total

    def hung(self, children: "Children") -> list[str]:
        now = time.monotonic()
        finished = any(p.returncode == 0 for n, p in children.procs.items() if n.startswith("silo-"))
        out = []
        for name, proc in children.procs.items():
            if proc.poll() is not None or name == "forkserver":
                continue
            signature = self._signature(name, proc.pid)
            previous = self.last.get(name)
            if previous is None or previous[0] != signature:
                self.last[name] = (signature, now)
            elif finished and now - previous[1] > self.after_s:
                out.append(name)
        return out


def cpu_ticks(pid: int) -> int:
    """User + system CPU time of a process, in clock ticks (Linux /proc; 0 where unreadable)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            fields = stat.read().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])  # utime, stime: fields 14 and 15 of stat(5)
    except (OSError, IndexError, ValueError):
        return 0


def _failure_facts(failed: dict[str, int], hung: set[str]) -> dict[str, dict[str, Any]]:
    """records/failures.json: who exited non-zero, with the exit status and what it means."""
    return {name: {"exit": rc, "why": "hung" if name in hung else exit_reason(rc)} for name, rc in sorted(failed.items())}


def start_failure(log_path: Path) -> str:
    """Why a start failed, as the log's last line says it (a traceback ends in its error), for
    the console: ``": ValueError: ..."``, or "" when the log says nothing."""
    tail = _log_tail(log_path, lines=1)
    return f": {tail[0].strip()}" if tail else ""


def _log_tail(path: Path, lines: int = 6) -> list[str]:
    """The last lines of a child's log, so a failure is readable without opening it."""
    try:
        with open(path, "rb") as log:
            log.seek(0, os.SEEK_END)
            log.seek(max(0, log.tell() - 8192))
            text = log.read().decode(errors="replace")
    except OSError:
        return []
    return [line for line in text.splitlines() if line.strip()][-lines:]
