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
restarted with --resume), ``kill-launcher`` (kill -9 of the launcher: no process outlives it),
``observer-pause`` (SIGSTOP of the DFL observer past the lease, then SIGCONT: it catches up),
``observer-kill-last`` (kill -9 of the observer once every silo has recorded the last round,
restarted with --resume: the result comes from what the silos sent or left on disk),
``impostor`` (one silo started with another secret: it is not a member and says so),
``shared-router`` (two runs given the same run id, started together on one router in client
mode; a silo of the first is killed: its neighbour there waits the grace, not the deadline,
and the second run is untouched), ``stop-kill-launcher`` (a silo SIGSTOPped, then kill -9 of
the launcher: the stopped silo does not outlive it either).

Each row also says whether the summary's status is the one the run's records call for
(``status_ok``): failed when no survivor recorded the last round, degraded when some round
of some silo or of the observer is missing, complete otherwise.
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
    expected_status: str = ""   # what the records call for ("": not judged, the run was cut off)
    problems: list[str] = field(default_factory=list)  # the scenario's own checks that failed
    note: str = ""

    @property
    def status_ok(self) -> bool:
        return not self.expected_status or self.status == self.expected_status

    @property
    def passed(self) -> bool:
        common = self.lost_records == 0 and self.orphans == 0 and not self.problems and self.status_ok
        if self.scenario in CUT_OFF:
            return common
        return common and self.survivors_finished and not self.timed_out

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


def stop_then_kill_launcher(run: Run, rng: random.Random, silos: int, stop: threading.Event,
                            killed: list[int]) -> None:
    """SIGSTOP one silo, then kill -9 of the launcher: the stopped silo must not outlive it."""
    at_round = rng.randrange(1, max(2, run.rounds - 1))
    if _wait(lambda: run.rounds_done("coordinator") >= at_round, 600, stop):
        run.signal(f"silo-{rng.randrange(silos)}", signal.SIGSTOP)
        stop.wait(0.5)
        run.signal("launcher", signal.SIGKILL)


def observer_pause(run: Run, rng: random.Random, silos: int, stop: threading.Event, killed: list[int]) -> None:
    """SIGSTOP of the DFL observer once its records have a line, for 5 s (past the 1 s lease)."""
    if _wait(lambda: run.rounds_done("coordinator") >= 1, 600, stop):
        if run.signal("coordinator", signal.SIGSTOP):
            try:
                stop.wait(5.0)
            finally:
                run.signal("coordinator", signal.SIGCONT)


@dataclass(frozen=True)
class Scenario:
    name: str
    settings: dict[str, Any] = field(default_factory=dict)   # run settings the scenario needs
    inject: Callable[..., None] | None = None
    by_hand: Callable[..., int] | None = None                  # runs the processes itself (no launcher)
    min_rounds: int = 0    # a run at least this long, so the fault lands while the silos still train


CUT_OFF = ("kill-launcher", "stop-kill-launcher")  # runs ended by the fault: only nothing lost, no orphan


def _scenarios() -> dict[str, Scenario]:
    return {s.name: s for s in (
        Scenario("kill90", {"deadline_s": 20.0}, kill_share(0.9)),
        Scenario("stop-storm", {"deadline_s": 20.0, "lease_ms": 1000}, stop_storm),
        Scenario("loss10", {"emulate_wan": True, "wan_loss": 0.1, "deadline_s": 3.0}),
        Scenario("loss50", {"emulate_wan": True, "wan_loss": 0.5, "deadline_s": 3.0}),
        Scenario("latency5s", {"emulate_wan": True, "wan_extra_latency_ms": 5000.0, "deadline_s": 30.0}),
        Scenario("coordinator-restart", {"deadline_s": 20.0}, by_hand=_coordinator_restart, min_rounds=120),
        Scenario("kill-launcher", {"deadline_s": 20.0}, kill_launcher),
        Scenario("observer-pause", {"deadline_s": 20.0, "lease_ms": 1000}, observer_pause, min_rounds=30),
        Scenario("observer-kill-last", {"deadline_s": 20.0, "lease_ms": 1000}, by_hand=_observer_kill_last),
        Scenario("impostor", {"deadline_s": 20.0}, by_hand=_impostor),  # the default join deadline: fresh interpreters
        Scenario("shared-router", {"deadline_s": 20.0, "lease_ms": 1000}, by_hand=_shared_router, min_rounds=20),
        Scenario("stop-kill-launcher", {"deadline_s": 20.0}, stop_then_kill_launcher),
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
    if scenario.by_hand is not None:
        outcome.exit_status = scenario.by_hand(run, settings, rng, stop, timeout_s, outcome)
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
    if scenario.name not in CUT_OFF:
        outcome.expected_status = expected_status(run, silos, outcome)
    return outcome


def expected_status(run: Run, silos: int, outcome: Outcome) -> str:
    """The status the rules give this run, read from its records (not from its summary)."""
    recorded = {i: {r["round"] for r in run.rows(f"silo-{i}")} for i in range(silos)}
    if not any(run.rounds - 1 in rounds for rounds in recorded.values()):
        return "failed"
    observed = {r["round"] for r in run.rows("coordinator") if r.get("reported")}
    if outcome.killed or any(len(rounds) < run.rounds for rounds in recorded.values()) or \
            observed != set(range(run.rounds)):
        return "degraded"
    return "complete"


def _prepared(run: Run, settings: dict[str, Any], outcome: Outcome) -> None:
    from fedcdl.launch.launcher import prepare
    from fedcdl.launch.runner import resolve
    from fedcdl.runtime.settings import RunConfig

    prepare(run.layout, resolve(RunConfig().with_overrides(where=f"chaos {outcome.scenario}", **settings)))
    run.layout.logs.mkdir(parents=True, exist_ok=True)


def _start(run: Run, name: str, *args: str, run_dir: Path | None = None) -> None:
    """``fedcdl ARGS --run-dir D`` as process ``name`` of the scenario (its log in D/logs)."""
    root = run.root if run_dir is None else run_dir
    (root / "logs").mkdir(parents=True, exist_ok=True)
    log = open(root / "logs" / f"{name}.{len(run.procs)}.log", "wb")
    run.procs[name] = subprocess.Popen([*FEDCDL, *args, "--run-dir", str(root)], stdout=log,
                                       stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def _coordinator_restart(run: Run, settings: dict[str, Any], rng: random.Random, stop: threading.Event,
                         timeout_s: float, outcome: Outcome) -> int:
    """Processes started by hand (as on several hosts): kill -9 of the coordinator at a random
    round, restarted with --resume; the silos never stop."""
    _prepared(run, settings, outcome)
    _start(run, "coordinator", "coordinator")
    for i in range(outcome.silos):
        _start(run, f"silo-{i}", "silo", "--id", str(i))
    end = time.monotonic() + timeout_s
    at_round = rng.randrange(1, max(2, run.rounds // 12))  # early: the restart (~20 s) lands mid-run
    if _wait(lambda: run.rounds_done("coordinator") >= at_round, timeout_s, stop):
        run.procs["coordinator"].kill()
        run.procs["coordinator"].wait(timeout=10)
        _start(run, "coordinator", "coordinator", "--resume")
    return _wait_all(run, end, outcome)


def _observer_kill_last(run: Run, settings: dict[str, Any], rng: random.Random, stop: threading.Event,
                        timeout_s: float, outcome: Outcome) -> int:
    """By hand: kill -9 of the DFL observer once every silo has recorded the last round, then
    ``fedcdl coordinator --resume``; the run must still end with its result."""
    _prepared(run, settings, outcome)
    _start(run, "coordinator", "coordinator")
    for i in range(outcome.silos):
        _start(run, f"silo-{i}", "silo", "--id", str(i))
    end = time.monotonic() + timeout_s
    if _wait(lambda: all(run.rounds_done(f"silo-{i}") >= run.rounds for i in range(outcome.silos)), timeout_s, stop):
        run.procs["coordinator"].kill()
        run.procs["coordinator"].wait(timeout=10)
        _start(run, "coordinator", "coordinator", "--resume")
    code = _wait_all(run, end, outcome)
    summary = run.layout.read_summary()
    if not isinstance(summary.get("rmse"), float) or not run.layout.global_backbone.exists():
        outcome.problems.append("no final result after the observer's restart")
    return code


def _impostor(run: Run, settings: dict[str, Any], rng: random.Random, stop: threading.Event,
              timeout_s: float, outcome: Outcome) -> int:
    """By hand: one silo is started from a copy of the run directory with another secret (the
    run prepared twice). It must exit non-zero with one line, never count as a member; the
    run goes on without it (absent) and nobody waits out a deadline for it."""
    import shutil

    from fedcdl.runtime.rundir import RunDir

    _prepared(run, settings, outcome)
    victim = rng.randrange(outcome.silos)
    other = RunDir(run.root.with_name(run.root.name + ".impostor"))
    shutil.rmtree(other.root, ignore_errors=True)
    shutil.copytree(run.root, other.root)
    other.write_secret()
    _start(run, "coordinator", "coordinator")
    for i in range(outcome.silos):
        if i == victim:
            _start(run, "impostor", "silo", "--id", str(i), run_dir=other.root)
        else:
            _start(run, f"silo-{i}", "silo", "--id", str(i))
    outcome.killed.append(victim)  # never a member: not a survivor
    end = time.monotonic() + timeout_s
    codes = _codes(run, end, outcome)
    impostor_log = "\n".join(p.read_text(errors="replace") for p in other.logs.glob("impostor.*.log"))
    if codes.get("impostor") != 3 or "another secret?" not in impostor_log or "Traceback" in impostor_log:
        outcome.problems.append(f"the impostor exited {codes.get('impostor')} without the one line")
    if run.layout.read_summary().get("absent") != [victim]:
        outcome.problems.append("the impostor was not absent from the run")
    deadline = float(settings["deadline_s"])
    if any(float(r.get("t_wait", 0.0)) >= deadline / 2 for i in range(outcome.silos) if i != victim
           for r in run.rows(f"silo-{i}")):
        outcome.problems.append("a silo waited half a deadline or more for the impostor")
    outcome.note = f"impostor as silo {victim}"
    return max((abs(code) for name, code in codes.items() if name != "impostor"), default=1)


def _shared_router(run: Run, settings: dict[str, Any], rng: random.Random, stop: threading.Event,
                   timeout_s: float, outcome: Outcome) -> int:
    """Two runs given the same run id start together on one router (client mode); a silo of
    the first is killed mid-run. Its neighbour there must wait the dead grace, not the
    deadline, and the second run must be complete: their keys never mix."""
    from fedcdl.proto.ports import free_port_range

    port = free_port_range(1)
    router = subprocess.Popen([*FEDCDL, "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    second = Run(run.root.with_name(run.root.name + ".second"), run.rounds)
    shared = {**settings, "run_id": "shared-router", "zenoh_mode": "client", "routers": [f"tcp/127.0.0.1:{port}"]}
    launchers = []
    try:
        time.sleep(1.0)  # the router listens
        for each in (run, second):
            log = open(each.root.parent / f"{each.root.name}.launcher.log", "wb")
            launchers.append(subprocess.Popen([*FEDCDL, "run", "--out", str(each.root), *_flags(shared)], stdout=log,
                                              stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL))
        victim = rng.randrange(outcome.silos)
        if _wait(lambda: run.rounds_done(f"silo-{victim}") >= 3, timeout_s, stop) and \
                run.signal(f"silo-{victim}", signal.SIGKILL):
            outcome.killed.append(victim)
        end = time.monotonic() + timeout_s
        codes = []
        for launcher in launchers:
            try:
                codes.append(launcher.wait(timeout=max(1.0, end - time.monotonic())))
            except subprocess.TimeoutExpired:
                outcome.timed_out = True
                launcher.kill()
                codes.append(launcher.wait())
    finally:
        for launcher in launchers:
            if launcher.poll() is None:
                launcher.kill()
                launcher.wait()
        router.terminate()
        try:
            router.wait(timeout=10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait()
    other = second.layout.read_summary()
    if other.get("status") != "complete":
        outcome.problems.append(f"the second run on the router is {other.get('status')!r}, not complete")
    deadline = float(settings["deadline_s"])
    waits = [float(r.get("t_wait", 0.0)) for i in range(outcome.silos) if i not in outcome.killed
             for r in run.rows(f"silo-{i}")]
    if waits and max(waits) >= deadline / 2:
        outcome.problems.append(f"a survivor waited {max(waits):.1f} s for the killed silo (deadline {deadline:.0f} s)")
    outcome.orphans += _reap_orphans(second)
    outcome.note = f"second run {other.get('run_id')}: {other.get('status')}"
    return codes[0] if codes else 1


def _codes(run: Run, end: float, outcome: Outcome) -> dict[str, int]:
    """The exit status of every process the scenario started (killed past ``end``)."""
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
    return codes


def _wait_all(run: Run, end: float, outcome: Outcome) -> int:
    return max((abs(code) for code in _codes(run, end, outcome).values()), default=1)


SCENARIOS: dict[str, Scenario] = _scenarios()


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
