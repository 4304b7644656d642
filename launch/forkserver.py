"""Start many silo processes of one run cheaply: import once, then fork one child per silo.

    python -m fedcdl.launch.forkserver --run-dir D --ids 0-78 [--coordinator] [--resume]

Each silo is still its own OS process running :func:`silo.process.main` (the code path of
``fedcdl silo --run-dir D --id I``) with its own Zenoh session, opened after the fork; with
``--coordinator`` the first child is the coordinator (:func:`coordinator.process.main`, the
code path of ``fedcdl coordinator --run-dir D``), so a run pays one interpreter in all. What
the fork saves is the start-up: importing torch, zenoh, numpy and the topologies package
costs about 2 s of CPU per interpreter, so 79 fresh interpreters on 2 cores spend over a
minute importing before any silo trains, and each keeps a private copy of what the imports
built. Forked children share those pages copy-on-write, and the overlay (Dijkstra,
Christofides, consensus matrices) is built once here instead of once per silo.

Protocol with the launcher (one line each, on stdout): ``pid <name> <pid>`` when a child
is started, ``exit <name> <status>`` when it has been reaped (status as in
``subprocess``: negative for a signal). SIGTERM is forwarded to every live child. Each
child's stdout and stderr go to ``RUN_DIR/logs/<name><suffix>.log`` and it gets SIGTERM if
this server dies (PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

GRACE_S = 5.0


def parse_ids(text: str) -> list[int]:
    ids: list[int] = []
    for part in text.split(","):
        if "-" in part:
            lo, hi = part.split("-", 1)
            ids.extend(range(int(lo), int(hi) + 1))
        elif part:
            ids.append(int(part))
    return ids


def warm_up(run_dir: Path) -> object:
    """Import what every silo needs and build the run's overlay once, before forking; the
    overlay (None for CLL) goes to each forked silo as an argument."""
    import numpy  # noqa: F401
    import torch  # noqa: F401
    import zenoh  # noqa: F401

    from fedcdl.proto.factory import preload
    from fedcdl.runtime.rundir import RunDir
    from fedcdl.runtime.session import build_run_overlay
    from fedcdl.runtime.settings import RunConfig
    from fedcdl.coordinator import process as coordinator_process, roles as coordinator_roles  # noqa: F401
    from fedcdl.silo import process, roles  # noqa: F401
    from fedcdl.learn.data import open_dataset
    from fedcdl.learn.learner import exchanged_float_count, init_model

    layout = RunDir(run_dir)
    config = RunConfig.load(layout.config)
    preload(config.bus.kind)
    dataset = open_dataset(config.data)
    model = init_model(config.model, dataset.image_size, 0)
    if config.max_concurrent_compute and config.shared_activations:
        from fedcdl.runtime import arena

        arena.reserve(config.max_concurrent_compute)  # before the fork: every silo maps the same arenas
    return build_run_overlay(config, exchanged_float_count(model, config.algo))


def role_named(process_name: str) -> str | None:
    """``"silo"`` or ``"coordinator"`` for the process name a forked child gives itself
    (:func:`forked_child`), None for any other name (say, a child not yet named)."""
    if process_name.startswith("silo-"):
        return "silo"
    return "coordinator" if process_name == "coordinator" else None


def forked_child(setup: Callable[[], None], run: Callable[[], int], name: str | None = None) -> NoReturn:
    """The body of a forked child: die with the server (PR_SET_PDEATHSIG), ``name`` as its
    process name (what ``ps -o comm`` and ``top`` show: ``silo-3``, ``coordinator``; every child
    shares the server's command line), default signal handlers, ``setup`` (its files, its
    world), then ``run``; never returns into the server's loop: exits with ``run``'s status, or
    1 with the traceback in its own log."""
    code = 1
    try:
        with contextlib.suppress(Exception):
            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
            if name:
                libc.prctl(15, ctypes.c_char_p(name.encode()[:15]), 0, 0, 0)  # PR_SET_NAME
        for signum in (signal.SIGTERM, signal.SIGINT, signal.SIGCHLD):
            signal.signal(signum, signal.SIG_DFL)
        setup()
        result = run()
        code = result if isinstance(result, int) else 1
    except SystemExit as exit_:  # a SIGTERM that came before the role's own handling: its status
        code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
    except BaseException:  # noqa: BLE001 - a child must never return into the server loop
        import traceback

        traceback.print_exc()
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def exit_status(raw: int) -> int:
    """A waitpid status as ``subprocess`` reports it: negative for a signal."""
    return -os.WTERMSIG(raw) if os.WIFSIGNALED(raw) else os.WEXITSTATUS(raw)


def _own_log(log_path: Path) -> Callable[[], None]:
    def setup() -> None:
        fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.close(devnull)
        sys.stdout = os.fdopen(1, "w", buffering=1)
        sys.stderr = os.fdopen(2, "w", buffering=1)
    return setup


def _coordinator(run_dir: Path, resume: bool) -> Callable[[], int]:
    def run() -> int:
        from fedcdl.coordinator.process import main

        return main(run_dir, resume)
    return run


def _silo(run_dir: Path, silo_id: int, resume: bool, overlay: object = None) -> Callable[[], int]:
    def run() -> int:
        from fedcdl.silo.process import main

        return main(run_dir, silo_id, resume, overlay)
    return run


HOLD_S = 600.0  # --hold: the longest the warm server waits for its go


def await_go(hold_s: float = HOLD_S) -> bool:
    """--hold: say ``ready`` (stdout), then wait for a ``go`` line on stdin; False when the
    launcher went away (end of input) or said nothing within ``hold_s``."""
    import select

    print("ready", flush=True)
    readable, _, _ = select.select([sys.stdin], [], [], hold_s)
    return bool(readable) and sys.stdin.readline().strip() == "go"


def serve(run_dir: Path, ids: list[int], resume: bool, suffix: str = "", stagger_s: float = 0.0,
          coordinator: bool = False, hold: bool = False) -> int:
    began = time.monotonic()
    overlay = warm_up(run_dir)
    print(f"warm-up {time.monotonic() - began:.2f} s", file=sys.stderr, flush=True)
    if hold and not await_go():
        print("no go from the launcher: forking nothing", file=sys.stderr, flush=True)
        return 1
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    children: dict[int, str] = {}
    stopping: list[int] = []

    def on_term(signum, _frame):
        stopping.append(signum)
        for pid in list(children):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)
                os.kill(pid, signal.SIGCONT)  # a stopped child takes its SIGTERM only once continued

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    out = sys.stdout
    import gc

    gc.collect()
    gc.freeze()  # the children's collector never touches (so never copies) what the imports built
    roles = ([("coordinator", _coordinator(run_dir, resume))] if coordinator else []) + \
        [(f"silo-{silo_id}", _silo(run_dir, silo_id, resume, overlay)) for silo_id in ids]
    for name, run in roles:
        if stopping:
            break
        out.flush()
        pid = os.fork()
        if pid == 0:
            forked_child(_own_log(logs / f"{name}{suffix}.log"), run, name)
        children[pid] = name
        tell(out, f"pid {name} {pid}")
        print(f"forked {name} pid {pid}", file=sys.stderr, flush=True)
        if stagger_s and name != "coordinator":
            time.sleep(stagger_s)
    deadline = None
    while children:
        if stopping and deadline is None:
            deadline = time.monotonic() + GRACE_S
        try:
            pid, raw = os.waitpid(-1, os.WNOHANG if deadline else 0)
        except ChildProcessError:
            break
        except InterruptedError:
            continue
        if pid == 0:
            if deadline and time.monotonic() > deadline:
                for left in list(children):
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(left, signal.SIGKILL)
                deadline = time.monotonic() + GRACE_S
            time.sleep(0.05)
            continue
        name = children.pop(pid, None)
        if name is not None:
            tell(out, f"exit {name} {exit_status(raw)}")
    return 0


def tell(out, line: str) -> None:
    """One protocol line to the launcher; once the launcher is gone (its pipe broken) nobody
    reads them, and the children must still be stopped and reaped here."""
    with contextlib.suppress(OSError, ValueError):
        print(line, file=out, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", type=Path, required=True)
    parser.add_argument("--ids", required=True, help="silo ids, e.g. 0-78 or 0,2,5")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--coordinator", action="store_true", help="fork the coordinator first")
    parser.add_argument("--log-suffix", default="")
    parser.add_argument("--hold", action="store_true", help="warm up, say ready, fork on a go line on stdin "
                        "(several nodes' servers then fork together)")
    args = parser.parse_args(argv)
    return serve(args.run_dir, parse_ids(args.ids), args.resume, args.log_suffix, coordinator=args.coordinator,
                 hold=args.hold)


if __name__ == "__main__":
    sys.exit(main())
