"""The harness side of a warm `fedcdl` (:mod:`cli.warm`): start ``python -m fedcdl.cli.warm`` once,
then each `fedcdl ARGV` is a process forked from it, not exec'd (no interpreter start-up).

`fedcdl compose --run-local` starts its services this way; the test harness its runs.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
from typing import Any


class WarmFedcdl:
    """The harness side: start ``python -m fedcdl.cli.warm`` once, then start commands through it.

    ``start`` returns the child as a :class:`launch.launcher.ForkedChild` (poll, wait, signals,
    by pid), ``run`` waits for it and returns what ``subprocess.run(capture_output=True)``
    would. Safe to call from several threads (a request is written whole, under the lock)."""

    def __init__(self, env: dict[str, str] | None = None) -> None:
        import subprocess
        import threading

        from fedcdl.launch.launcher import die_with_parent

        # it dies with its harness (and its children with it), as an exec'd child would
        self._server = subprocess.Popen([sys.executable, "-m", "fedcdl.cli.warm"], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, env=env, preexec_fn=die_with_parent)
        self._children: dict[str, Any] = {}
        self._forked: dict[str, threading.Event] = {}
        self._lock = threading.Lock()
        self._count = 0
        threading.Thread(target=self._read, name="warm-fedcdl-reader", daemon=True).start()

    @property
    def pid(self) -> int:
        """The warm interpreter's own pid."""
        return self._server.pid

    def _read(self) -> None:
        assert self._server.stdout is not None
        for line in self._server.stdout:
            parts = line.decode(errors="replace").split()
            if len(parts) != 3:
                continue
            with self._lock:
                child = self._children.get(parts[1])
            if child is None:
                continue
            if parts[0] == "pid":
                child.pid = int(parts[2])
                self._forked[parts[1]].set()
            elif parts[0] == "exit":
                child.returncode = int(parts[2])
        self._server.wait()
        with self._lock:
            for token, child in self._children.items():
                if child.returncode is None:
                    child.returncode = -signal.SIGTERM
                self._forked[token].set()

    def start(self, argv: list[str], stdout: str | os.PathLike, stderr: str | os.PathLike | None = None,
              env: dict[str, str] | None = None, cwd: str | os.PathLike | None = None,
              fsize_limit: int | None = None, timeout_s: float = 60.0):
        """Fork ``fedcdl ARGV`` (output appended to ``stdout`` / ``stderr``); returns once it runs."""
        import threading

        from fedcdl.launch.launcher import ForkedChild

        assert self._server.stdin is not None
        with self._lock:
            self._count += 1
            token = f"c{self._count}"
            child = self._children[token] = ForkedChild(-1)
            self._forked[token] = threading.Event()
            request = {"token": token, "argv": [str(a) for a in argv],
                       "env": dict(os.environ if env is None else env), "cwd": str(cwd or os.getcwd()),
                       "stdout": str(stdout), "stderr": None if stderr is None else str(stderr),
                       "fsize_limit": fsize_limit}
            self._server.stdin.write((json.dumps(request) + "\n").encode())
            self._server.stdin.flush()
        if not self._forked[token].wait(timeout_s) or child.pid < 0:
            raise RuntimeError(f"the warm fedcdl did not start {argv!r} (exit {self._server.poll()})")
        return child

    def run(self, argv: list[str], workdir: str | os.PathLike, timeout: float = 240.0,
            env: dict[str, str] | None = None, cwd: str | os.PathLike | None = None):
        """``fedcdl ARGV`` to completion: a CompletedProcess with its stdout and stderr as text."""
        import subprocess
        import tempfile

        with tempfile.TemporaryDirectory(dir=workdir) as tmp:
            out, err = os.path.join(tmp, "stdout"), os.path.join(tmp, "stderr")
            child = self.start(argv, out, err, env=env, cwd=cwd)
            try:
                child.wait(timeout)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait(10)
                raise
            with open(out, errors="replace") as o, open(err, errors="replace") as e:
                return subprocess.CompletedProcess(["fedcdl", *argv], child.returncode, o.read(), e.read())

    def close(self) -> None:
        """Close stdin (the server ends once its children have) and wait for it, bounded."""
        import subprocess

        with contextlib.suppress(OSError, ValueError):
            assert self._server.stdin is not None
            self._server.stdin.close()
        try:
            self._server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self._server.kill()
            self._server.wait()
