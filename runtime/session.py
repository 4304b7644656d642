"""What a run's processes need to meet on the bus: the overlay, the emulated WAN, start-up limits.

One place for the facts every process of a run agrees on: who listens where and connects
to whom, which overlay (consensus matrices or star) the run uses under the delay model,
how long start-up may take, and the exit status of a process that never joined.
"""

from __future__ import annotations

import signal
from collections.abc import Callable
from typing import Any

from fedcdl.proto.channel import EmulatedWan
from fedcdl.runtime.settings import RunConfig

ROSTER_MARGIN_S = 30.0     # a silo waits this much past the join deadline for the coordinator's roster

# Exit statuses of a run's processes, and what the launcher and the summary call them.
EXIT_STARTUP_FAILED = 3    # never joined (bad config or data, no peers, run aborted)
EXIT_DIVERGED = 4          # its weights stopped being finite; it told the run and left
EXIT_ABSENT = 5            # came up after the join deadline: the roster names it absent
EXIT_BAD_RESULT = 6        # the coordinator's final evaluation is not finite
EXIT_TOO_FEW = 7           # the coordinator: fewer silos than [run] min_silos joined
EXIT_NO_RESULT = 8         # the coordinator: the last round was neither observed nor left on disk
EXIT_REASONS = {EXIT_STARTUP_FAILED: "failed to start", EXIT_DIVERGED: "diverged", EXIT_ABSENT: "absent",
                EXIT_BAD_RESULT: "non-finite result", EXIT_TOO_FEW: "too few silos joined",
                EXIT_NO_RESULT: "no final evaluation"}


def result_status(summary: dict[str, Any]) -> int:
    """The exit status a run's summary earns: 0 for a finite final evaluation, EXIT_NO_RESULT
    for none, EXIT_BAD_RESULT for a non-finite one."""
    import math

    rmse, mae = summary.get("rmse"), summary.get("mae")
    if rmse is None or mae is None:
        return EXIT_NO_RESULT
    if not all(math.isfinite(v) for v in (rmse, mae)):
        return EXIT_BAD_RESULT
    return 0


def exit_reason(code: int) -> str:
    """How a process's exit status reads in a summary: ``diverged``, ``killed (signal 9)``, ..."""
    if code == 0:
        return "finished"
    if code < 0:
        return f"killed (signal {-code})"
    if code in (128 + signal.SIGINT, 128 + signal.SIGTERM):
        return f"stopped (signal {code - 128})"
    return EXIT_REASONS.get(code, f"failed (exit {code})")


def emulated_wan(config: RunConfig, transit_ms: Callable[[str], float]) -> EmulatedWan | None:
    """The run's emulated WAN into one process (None when the run does not emulate one)."""
    bus = config.bus
    if not bus.emulate_wan:
        return None
    return EmulatedWan(transit_ms, bus.wan_extra_latency_ms, bus.wan_loss, config.seed)


def build_run_overlay(config: RunConfig, exchanged_floats: int | None = None) -> Any:
    """The overlay of a run: its consensus matrices (DFL) or the star (SFL), under the delay
    model with the run's real message size; None for CLL."""
    if config.mode == "cll":
        return None
    from fedcdl.topologies import DelayModel, build_overlay

    name = "star" if config.mode == "sfl" else config.overlay
    kwargs: dict[str, Any] = {"seed": config.seed, "matcha_budget": config.matcha_budget}
    if exchanged_floats:
        kwargs["delay"] = DelayModel(model_bits=32.0 * exchanged_floats)
    return build_overlay(config.topology, name, **kwargs)


STOP_GRACE_S = 4.0  # after SIGTERM, the most a process spends in its finally blocks


def exit_on_sigterm(pids_file: Any = None) -> None:
    """Turn SIGTERM into SystemExit, so every ``finally`` (closing the Zenoh session) runs,
    and exit hard if that has not ended the process within STOP_GRACE_S: a session close
    stuck on peers that are going down too must not leave the process behind (after a killed
    launcher nobody else would stop it). When the SIGTERM is its launcher's death
    (PR_SET_PDEATHSIG: the parent is gone), it first continues every process of the run named
    in ``pids_file`` (pids.json): a stopped sibling's SIGTERM stays pending until then."""
    import os

    parent = os.getppid()

    def stop(signum, _frame):
        if pids_file is not None and os.getppid() != parent:
            continue_siblings(pids_file)
        # The kernel's SIGALRM (default action: terminate) needs no Python thread and no GIL,
        # which a close blocked inside the Zenoh binding may be holding.
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.alarm(int(STOP_GRACE_S))
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # one stop: a second SIGTERM must not interrupt it
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)


def continue_siblings(pids_file: Any) -> None:
    """SIGCONT to every process named in a run's pids.json (but this one): harmless to a
    running one, and it lets a stopped one take the signal that ends it."""
    import json
    import os

    try:
        pids = json.loads(open(pids_file).read())
    except (OSError, ValueError):
        return
    for pid in pids.values() if isinstance(pids, dict) else ():
        if isinstance(pid, int) and pid > 1 and pid != os.getpid():
            try:
                os.kill(pid, signal.SIGCONT)
            except OSError:
                pass

