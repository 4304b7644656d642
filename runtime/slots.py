"""A cross-process cap on how many silos compute at once: a pool of lock files.

``[run] max_concurrent_compute = N`` (0: no cap) makes every silo process of a run hold one
of N ``flock`` locks on ``RUN_DIR/slots/compute-<k>.lock`` around its local steps. On a
machine with fewer cores than silos (79 Exodus silos on 2 cores) this keeps N steps
running at full speed instead of 79 steps time-slicing, each with its activations
resident: peak memory is N steps' working sets, not 79.

A one-machine launch of many more silos than cores (``many_per_core``) sets the cap to the
cores.

The kernel releases a ``flock`` when its holder exits or is killed, so a crashed silo never
keeps a slot; a hung one is waited for at most ``max_wait_s``. Locks are advisory and local
to one machine (a multi-host run leaves the cap at 0).
"""

from __future__ import annotations

import contextlib
import fcntl
import gc
import os
import time
from collections.abc import Iterator
from pathlib import Path

from runtime.allocator import release_freed_memory


def try_lock(path: str | os.PathLike, note: str = "") -> int | None:
    """An exclusive ``flock`` on ``path`` taken without waiting: its fd, or None if another
    open file holds it. ``note`` (say, our pid) is written into the file for whoever finds it
    held; release with ``release_lock``."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    if note:
        os.ftruncate(fd, 0)
        os.pwrite(fd, note.encode(), 0)
    return fd


def release_lock(fd: int) -> None:
    try:
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, e.g. a container's cpuset)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def many_per_core(silos: int, cores: int | None = None) -> bool:
    """Many more silos than cores (Exodus on a laptop): the launcher caps concurrent compute."""
    cores = cores or usable_cores()
    return silos > max(16, 4 * cores)


class ComputeSlots:
    """``with slots.hold(): ...`` runs the body while holding one of ``slots`` lock files.

    A waiter takes whichever slot frees first: the waiters queue on one gate lock, and the one
    holding the gate polls the slots every ``poll_s``, the others the gate every 10 ``poll_s``
    (a slot's ``flock`` cannot be waited on together with the others). ``max_wait_s`` bounds the wait: past it the body runs without a
    slot (the cap is advisory; a hung holder must not stall every other silo), and
    ``overrun`` says so. ``release_memory`` frees the step's activations after each hold, so
    that 79 silos hold N steps' memory, not 79."""

    def __init__(self, folder: str | os.PathLike, slots: int, preferred: int = 0,
                 release_memory: bool = True, poll_s: float = 0.001, max_wait_s: float | None = None) -> None:
        if slots < 0:
            raise ValueError(f"slots must be >= 0, got {slots}")
        self.folder = Path(folder)
        self.slots = slots
        self.preferred = preferred % slots if slots else 0
        self.release_memory = release_memory
        self.poll_s = poll_s
        self.max_wait_s = max_wait_s
        self.waited_s = 0.0  # time spent waiting for a slot by the last hold()
        self.overrun = False  # the last hold() gave up waiting and ran without a slot
        self._fds: list[int] = []
        self._gate = -1
        if slots:
            self.folder.mkdir(parents=True, exist_ok=True)

    def path(self, index: int) -> Path:
        return self.folder / f"compute-{index}.lock"

    def _open(self) -> None:
        """The slot files and the gate, opened once and kept: a poll is then one flock a slot."""
        if not self._fds:
            self._fds = [os.open(self.path(i), os.O_RDWR | os.O_CREAT, 0o600) for i in range(self.slots)]
            self._gate = os.open(self.folder / "gate.lock", os.O_RDWR | os.O_CREAT, 0o600)

    def close(self) -> None:
        for fd in self._fds + ([self._gate] if self._gate >= 0 else []):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._fds, self._gate = [], -1

    def _try_any(self) -> int | None:
        for k in range(self.slots):
            index = (self.preferred + k) % self.slots
            try:
                fcntl.flock(self._fds[index], fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                continue
            return index
        return None

    def acquire(self) -> int | None:
        """Take the first slot free (its index), or None once ``max_wait_s`` has passed."""
        self._open()
        index = self._try_any()
        if index is not None:
            return index
        give_up = None if self.max_wait_s is None else time.monotonic() + self.max_wait_s
        if not self._take_gate(give_up):
            return None
        try:
            while True:
                index = self._try_any()
                if index is not None:
                    return index
                if give_up is not None and time.monotonic() >= give_up:
                    return None
                time.sleep(self.poll_s)
        finally:
            fcntl.flock(self._gate, fcntl.LOCK_UN)

    def _take_gate(self, give_up: float | None) -> bool:
        if give_up is None:
            fcntl.flock(self._gate, fcntl.LOCK_EX)  # releases the GIL while it waits
            return True
        while True:  # bounded: poll the gate too, but 10x less often than the gate's holder polls
            try:     # the slots (77 Exodus waiters at 1 ms would be 77k wake-ups a second)
                fcntl.flock(self._gate, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return True
            except BlockingIOError:
                if time.monotonic() >= give_up:
                    return False
                time.sleep(10 * self.poll_s)

    def release(self, index: int) -> None:
        fcntl.flock(self._fds[index], fcntl.LOCK_UN)

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        self.overrun = False
        if not self.slots:
            self.waited_s = 0.0
            yield
            return
        start = time.perf_counter()
        index = self.acquire()
        self.waited_s = time.perf_counter() - start
        self.overrun = index is None
        try:
            yield
        finally:
            if self.release_memory:  # free the step's activations before the next silo runs
                gc.collect(0)
                release_freed_memory()
            if index is not None:
                self.release(index)
