"""A cross-process cap on how many silos compute at once: a pool of lock files.

``[run] max_concurrent_compute = N`` (0: no cap) makes every silo process of a run hold one
of N ``flock`` locks on ``RUN_DIR/slots/compute-<k>.lock`` around its local steps. On a
machine with fewer cores than silos (79 Exodus silos on 2 cores) this keeps N steps
running at full speed instead of 79 steps time-slicing, each with its activations
resident: peak memory is N steps' working sets, not 79.

The kernel releases a ``flock`` when its holder exits or is killed, so a crashed silo never
keeps a slot. Locks are advisory and local to one machine (a multi-host run leaves the cap
at 0).
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import gc
import os
import time
from collections.abc import Iterator
from pathlib import Path


def _malloc_trim() -> None:
    """Give freed heap pages back to the OS (glibc); a no-op elsewhere."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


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


class ComputeSlots:
    """``with slots.hold(): ...`` runs the body while holding one of ``slots`` lock files."""

    def __init__(self, folder: str | os.PathLike, slots: int, preferred: int = 0,
                 release_memory: bool = True) -> None:
        if slots < 0:
            raise ValueError(f"slots must be >= 0, got {slots}")
        self.folder = Path(folder)
        self.slots = slots
        self.preferred = preferred
        self.release_memory = release_memory
        self.waited_s = 0.0  # time spent waiting for a slot by the last hold()
        if slots:
            self.folder.mkdir(parents=True, exist_ok=True)

    def path(self, index: int) -> Path:
        return self.folder / f"compute-{index}.lock"

    def _open(self, index: int) -> int:
        return os.open(self.path(index), os.O_RDWR | os.O_CREAT, 0o600)

    def acquire(self) -> int:
        """Take a free slot (try each without blocking, then block on the preferred one); returns its fd."""
        order = [(self.preferred + k) % self.slots for k in range(self.slots)]
        for index in order:
            fd = try_lock(self.path(index))
            if fd is not None:
                return fd
        fd = self._open(order[0])
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)  # releases the GIL while it waits
        except BaseException:
            os.close(fd)
            raise
        return fd

    release = staticmethod(release_lock)

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        if not self.slots:
            self.waited_s = 0.0
            yield
            return
        start = time.perf_counter()
        fd = self.acquire()
        self.waited_s = time.perf_counter() - start
        try:
            yield
        finally:
            if self.release_memory:  # free the step's activations before the next silo runs
                gc.collect(0)
                _malloc_trim()
            self.release(fd)
