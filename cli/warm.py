"""A warm `fedcdl`: one interpreter that has imported what every command needs, forking one
child per command line it is sent.

    python -m fedcdl.cli.warm        # then one JSON request per line on stdin

Each child runs ``fedcdl ARGV`` exactly as the console script would (the same typer app, the
same argv, its own environment, working directory and output files) in its own OS process;
what it skips is the interpreter's start-up, about 2 s of CPU for torch, zenoh and numpy.
That is what a harness starting dozens of `fedcdl silo` / `fedcdl run` processes pays most
of its time for (the test suite: ~45 of them). Nothing here is a different code path: a
child is the command, forked instead of exec'd, as :mod:`launch.forkserver` forks silos.

The harness side is :class:`launch.warm.WarmFedcdl`. Request (one line): ``{"token": T,
"argv": [...], "env": {...}, "cwd": D, "stdout": PATH, "stderr": PATH | null (= stdout),
"fsize_limit": BYTES | null}``. Replies on stdout: ``pid T
PID`` once forked, ``exit T STATUS`` once reaped (negative: killed by that signal). A child
gets SIGTERM when this server dies (PR_SET_PDEATHSIG); the server ends when stdin closes and
its children have exited.
"""

from __future__ import annotations

import json
import os
import resource
import select
import signal
import sys
from collections.abc import Callable
from typing import Any

from fedcdl.launch.forkserver import exit_status, forked_child


def warm_up() -> None:
    """Import what the commands need, so that every child finds it loaded."""
    import numpy  # noqa: F401
    import torch  # noqa: F401
    import zenoh  # noqa: F401

    import fedcdl.cli.app  # noqa: F401
    from fedcdl.coordinator import process as coordinator_process, roles as coordinator_roles  # noqa: F401
    from fedcdl.launch import launcher, runner  # noqa: F401
    from fedcdl.proto import zenoh_bus  # noqa: F401
    from fedcdl.runtime import report  # noqa: F401
    from fedcdl.silo import process, roles  # noqa: F401
    import fedcdl.topologies  # noqa: F401


def _redirect(fd: int, path: str, flags: int) -> None:
    opened = os.open(path, flags, 0o644)
    os.dup2(opened, fd)
    os.close(opened)


def _setup(request: dict[str, Any]) -> Callable[[], None]:
    """The request's world in the forked child: its files, limit, directory, env and argv."""
    def setup() -> None:
        _redirect(0, os.devnull, os.O_RDONLY)
        out = os.O_WRONLY | os.O_CREAT | os.O_APPEND
        _redirect(1, request["stdout"], out)
        if request.get("stderr"):
            _redirect(2, request["stderr"], out)
        else:
            os.dup2(1, 2)
        sys.stdin = open(0, closefd=False)
        sys.stdout = os.fdopen(1, "w", buffering=1)
        sys.stderr = os.fdopen(2, "w", buffering=1)
        if request.get("fsize_limit") is not None:  # a full disk, as the process sees it
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past it fails with EFBIG
            limit = int(request["fsize_limit"])
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
        os.chdir(request.get("cwd") or os.getcwd())
        os.environ.clear()
        os.environ.update(request["env"])
        sys.argv = ["fedcdl", *request["argv"]]
    return setup


def _command(argv: list[str]) -> Callable[[], int]:
    def run() -> int:
        from fedcdl.cli.app import app

        try:
            app(args=list(argv), prog_name="fedcdl")
            return 0
        except SystemExit as exit_:
            return exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
    return run


def serve() -> int:
    warm_up()
    import gc

    gc.collect()
    gc.freeze()  # children never copy what the imports built just to scan it
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the harness ends us by closing stdin
    children: dict[int, str] = {}
    pending = b""
    stdin_open = True
    out = sys.stdout
    while stdin_open or children:
        if stdin_open:
            ready, _, _ = select.select([0], [], [], 0.05)
            if ready:
                chunk = os.read(0, 65536)
                if not chunk:
                    stdin_open = False
                pending += chunk
                while b"\n" in pending:
                    line, pending = pending.split(b"\n", 1)
                    if not line.strip():
                        continue
                    request = json.loads(line)
                    out.flush()
                    pid = os.fork()
                    if pid == 0:
                        forked_child(_setup(request), _command(request["argv"]))
                    children[pid] = str(request["token"])
                    print(f"pid {request['token']} {pid}", file=out, flush=True)
        else:
            select.select([], [], [], 0.05)
        while children:
            try:
                pid, raw = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                children.clear()
                break
            if pid == 0:
                break
            token = children.pop(pid, None)
            if token is not None:
                print(f"exit {token} {exit_status(raw)}", file=out, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(serve())
