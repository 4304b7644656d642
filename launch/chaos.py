"""The chaos suite: real runs over real Zenoh with faults injected while they go.

Each scenario starts a DFL run on the ring (Gaia by default, the built-in synthetic set at
64 px), injects its faults from a seeded random stream while the run goes, and is bounded
in time. What it reports, from the run directory alone:

- rounds completed: the fewest and the most rounds a surviving silo recorded (survivors:
  silos not killed by the scenario), whether every survivor reached the last round, and how
  many rounds survivors skipped (a stopped silo that is continued jumps to its peers' round);
- longest wait: the largest ``t_wait`` any silo recorded (s);
- lost records: lines of any record file that do not parse (a torn write), plus every
  round the coordinator heard a silo report that the silo's own file lacks; must be 0;
- exit status of the launcher (or of the processes the scenario ran by hand).

Scenarios: ``kill90`` (kill -9 of 90 % of the silos at random rounds), ``stop-storm``
(SIGSTOP / SIGCONT of random silos for random spells, some past the lease), ``loss10`` and
``loss50`` (the emulated WAN loses that share of weight messages), ``latency5s`` (5 s
one-way latency added to every link), ``coordinator-restart`` (kill -9 of the coordinator,
restarted with --resume), ``kill-launcher`` (kill -9 of the launcher: no process outlives it).
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from fedcdl.launch.launcher import FEDCDL
from fedcdl.runtime.rundir import RunDir


@dataclass
class Outcome:
    """One scenario's line of the chaos table."""

    scenario: str
    seed: int
    silos: int
    rounds: int
    killed: list[int] = field(default_factory=list)
    survivor_rounds_min: int = 0
    survivor_rounds_max: int = 0
    survivors_finished: bool = False   # every survivor recorded the last round
    skipped_rounds: int = 0            # rounds survivors did not record (stopped, then caught up)
    longest_wait_s: float = 0.0
    lost_records: int = 0
    exit_status: int | None = None
    timed_out: bool = False
    orphans: int = 0            # processes of the run still alive after it ended (must be 0)
    wall_s: float = 0.0
    status: str = ""            # the summary's status
    note: str = ""

    @property
    def passed(self) -> bool:
        return (self.survivors_finished and self.lost_records == 0 and not self.timed_out and self.orphans == 0) \
            if self.scenario != "kill-launcher" else (self.lost_records == 0 and self.orphans == 0)

    def as_row(self) -> dict[str, Any]:
        return {**asdict(self), "passed": self.passed}


class Run:
    """The run a scenario works on: its directory, its processes, its records."""

    def __init__(self, out: Path, rounds: int) -> None:
        self.root = out
        self.layout = RunDir(out)
        self.rounds = rounds
        self.procs: dict[str, subprocess.Popen] = {}

    def pids(self) -> dict[str, int]:
        try:
            return {k: v for k, v in json.loads(self.layout.pids.read_text()).items() if isinstance(v, int)}
        except (FileNotFoundError, ValueError):
            return {}

    def rows(self, name: str) -> list[dict]:
        """The record lines of ``name`` that parse (a torn line is counted by _measure)."""
        return [row for row in map(_parse, _lines(self.layout.records / f"{name}.jsonl")) if row is not None]

    def rounds_done(self, name: str) -> int:
        return len(self.rows(name))

    def signal(self, name: str, signum: int) -> bool:
        pid = self.pids().get(name)
        if pid is None:
            return False
        try:
            os.kill(pid, signum)
            return True
        except ProcessLookupError:
            return False


def _lines(path: Path) -> list[str]:
    try:
        return [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    except FileNotFoundError:
        return []


def _parse(line: str) -> dict | None:
    try:
        row = json.loads(line)
    except ValueError:
        return None
    return row if isinstance(row, dict) and isinstance(row.get("round"), int) else None


def _wait(predicate: Callable[[], bool], timeout_s: float, stop: threading.Event) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not stop.is_set():
        if predicate():
            return True
        time.sleep(0.1)
    return False


# -- the faults ---------------------------------------------------------------------------------
def kill_share(share: float) -> Callable[[Run, random.Random, int, threading.Event, list[int]], None]:
    def inject(run: Run, rng: random.Random, silos: int, stop: threading.Event, killed: list[int]) -> None:
        victims = rng.sample(range(silos), max(1, int(round(share * silos))))
        plan = sorted((rng.randrange(1, max(2, run.rounds - 2)), v) for v in victims)
        for at_round, victim in plan:
            if not _wait(lambda: run.rounds_done(f"silo-{victim}") >= at_round, 600, stop):
                return
            if run.signal(f"silo-{victim}", signal.SIGKILL):
                killed.append(victim)
    return inject


def stop_storm(run: Run, rng: random.Random, silos: int, stop: threading.Event, killed: list[int]) -> None:
    lease_s = 1.0
    _wait(lambda: run.rounds_done("coordinator") >= 1, 600, stop)
    while not stop.is_set() and run.rounds_done("coordinator") < run.rounds - 2:
        victims = rng.sample(range(silos), max(1, silos // 4))
        for v in victims:
            run.signal(f"silo-{v}", signal.SIGSTOP)
        stop.wait(rng.uniform(0.5, 3.0 * lease_s))
        for v in victims:
            run.signal(f"silo-{v}", signal.SIGCONT)
        stop.wait(rng.uniform(0.5, 2.0))


def kill_launcher(run: Run, rng: random.Random, silos: int, stop: threading.Event, killed: list[int]) -> None:
    at_round = rng.randrange(1, max(2, run.rounds - 1))
    if _wait(lambda: run.rounds_done("coordinator") >= at_round, 600, stop):
        run.signal("launcher", signal.SIGKILL)


@dataclass(frozen=True)
class Scenario:
    name: str
    settings: dict[str, Any] = field(default_factory=dict)   # run settings the scenario needs
    inject: Callable[..., None] | None = None
    by_hand: bool = False                                      # run the processes itself (no launcher)
    min_rounds: int = 0    # a run at least this long, so the fault lands while the silos still train


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("kill90", {"deadline_s": 20.0}, kill_share(0.9)),
    Scenario("stop-storm", {"deadline_s": 20.0, "lease_ms": 1000}, stop_storm),
    Scenario("loss10", {"emulate_wan": True, "wan_loss": 0.1, "deadline_s": 3.0}),
    Scenario("loss50", {"emulate_wan": True, "wan_loss": 0.5, "deadline_s": 3.0}),
    Scenario("latency5s", {"emulate_wan": True, "wan_extra_latency_ms": 5000.0, "deadline_s": 30.0}),
    Scenario("coordinator-restart", {"deadline_s": 20.0}, by_hand=True, min_rounds=120),
    Scenario("kill-launcher", {"deadline_s": 20.0}, kill_launcher),
)}


# -- running one ------------------------------------------------------------------------------------
def _settings(topology: str, rounds: int, seed: int, data: Path, extra: dict[str, Any]) -> dict[str, Any]:
    return {"mode": "dfl", "algo": "plain", "topology": topology, "overlay": "ring", "rounds": rounds,
            "seed": seed, "data": str(data), "batch_size": 8, "eval_every": max(1, rounds // 4),
            "checkpoint_every": 1, "bus.kind": "zenoh", **extra}


def _flags(settings: dict[str, Any]) -> list[str]:
    out = []
    for key, value in settings.items():
        out += ["--set", f"{key}={json.dumps(value)}"]
    return out


def run_scenario(scenario: Scenario, out: Path, data: Path, topology: str = "gaia", rounds: int = 8,
                 seed: int = 0, timeout_s: float = 900.0) -> Outcome:
    from fedcdl.launch.data import topology_silos

    silos = topology_silos(topology)
    rounds = max(rounds, scenario.min_rounds)
    outcome = Outcome(scenario.name, seed, silos, rounds)
    run = Run(out, rounds)
    rng = random.Random(f"{scenario.name}/{seed}")
    stop = threading.Event()
    started = time.monotonic()
    settings = _settings(topology, rounds, seed, data, scenario.settings)
    out.parent.mkdir(parents=True, exist_ok=True)
    if scenario.by_hand:
        outcome.exit_status = _coordinator_restart(run, settings, rng, stop, timeout_s, outcome)
    else:
        log = open(out.parent / f"{out.name}.launcher.log", "wb")
        launcher = subprocess.Popen([*FEDCDL, "run", "--out", str(out), *_flags(settings)], stdout=log,
                                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        injector = None
        if scenario.inject is not None:
            injector = threading.Thread(target=scenario.inject, args=(run, rng, silos, stop, outcome.killed),
                                        name=f"chaos-{scenario.name}", daemon=True)
            injector.start()
        try:
            outcome.exit_status = launcher.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            outcome.timed_out = True
            launcher.kill()
            outcome.exit_status = launcher.wait()
        finally:
            stop.set()
            if injector is not None:
                injector.join(timeout=10)
            log.close()
    outcome.wall_s = time.monotonic() - started
    outcome.orphans = _reap_orphans(run)
    _measure(run, silos, outcome)
    return outcome


def _coordinator_restart(run: Run, settings: dict[str, Any], rng: random.Random, stop: threading.Event,
                         timeout_s: float, outcome: Outcome) -> int:
    """Processes started by hand (as on several hosts): kill -9 of the coordinator at a random
    round, restarted with --resume; the silos never stop."""
    from fedcdl.launch.launcher import prepare
    from fedcdl.launch.runner import resolve
    from fedcdl.runtime.settings import RunConfig

    prepare(run.layout, resolve(RunConfig().with_overrides(where=f"chaos {outcome.scenario}", **settings)))
    logs = run.layout.logs
    logs.mkdir(parents=True, exist_ok=True)

    def start(name: str, *args: str) -> None:
        log = open(logs / f"{name}.{len(run.procs)}.log", "wb")
        run.procs[name] = subprocess.Popen([*FEDCDL, *args, "--run-dir", str(run.root)], stdout=log,
                                           stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    start("coordinator", "coordinator")
    for i in range(outcome.silos):
        start(f"silo-{i}", "silo", "--id", str(i))
    end = time.monotonic() + timeout_s
    at_round = rng.randrange(1, max(2, run.rounds // 12))  # early: the restart (~20 s) lands mid-run
    if _wait(lambda: run.rounds_done("coordinator") >= at_round, timeout_s, stop):
        run.procs["coordinator"].kill()
        run.procs["coordinator"].wait(timeout=10)
        start("coordinator", "coordinator", "--resume")
    codes = {}
    for name, proc in run.procs.items():
        try:
            codes[name] = proc.wait(timeout=max(1.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            outcome.timed_out = True
    for proc in run.procs.values():
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return max((abs(code) for code in codes.values()), default=1)


def _reap_orphans(run: Run) -> int:
    """Processes of the run still alive once it is over (killed here, counted)."""
    from fedcdl.runtime.session import STOP_GRACE_S

    time.sleep(STOP_GRACE_S + 1.0)  # PR_SET_PDEATHSIG's SIGTERM, then at most the stop grace
    alive = 0
    for name, pid in run.pids().items():
        if name == "launcher":
            continue
        try:
            with open(f"/proc/{pid}/status") as status:
                if "zombie" in status.read():
                    continue
            os.kill(pid, signal.SIGKILL)
            alive += 1
        except (FileNotFoundError, ProcessLookupError):
            continue
    return alive


def _measure(run: Run, silos: int, outcome: Outcome) -> None:
    survivors = [i for i in range(silos) if i not in outcome.killed]
    rows = {i: run.rows(f"silo-{i}") for i in range(silos)}  # each record file read once
    recorded = {i: {r["round"] for r in rows[i]} for i in range(silos)}
    done = [len(recorded[i]) for i in survivors] or [0]
    outcome.survivor_rounds_min, outcome.survivor_rounds_max = min(done), max(done)
    outcome.survivors_finished = all(run.rounds - 1 in recorded[i] for i in survivors)
    outcome.skipped_rounds = sum(run.rounds - len(recorded[i]) for i in survivors)
    outcome.longest_wait_s = max((float(r.get("t_wait", 0.0)) for i in range(silos) for r in rows[i]), default=0.0)
    lost = sum(_parse(line) is None for path in run.layout.records.glob("*.jsonl") for line in _lines(path))
    for row in run.rows("coordinator"):
        lost += sum(1 for i in row.get("reported", []) if row["round"] not in recorded.get(i, set()))
    outcome.lost_records = lost
    try:
        outcome.status = json.loads(run.layout.summary.read_text()).get("status", "")
    except (FileNotFoundError, ValueError):
        outcome.status = "no summary"
