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
import hashlib
import os
import select
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from fedcdl.runtime import arena
from fedcdl.runtime.allocator import release_freed_memory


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


UNHEARD_POLL_S = 0.001  # the gate holder's poll where no doorbell can be bound


class Doorbell:
    """A wake-up for the one process waiting at a slots folder's gate: an abstract-namespace
    Unix datagram socket named after the folder (Linux; no file, so a run directory stays plain
    files). The gate holder binds it (``listen``) and sleeps in ``wait``; ``ring`` sends it one
    empty datagram, a no-op when no one listens. Where the name cannot be bound (not Linux, or
    another network namespace) the waiter polls instead: a doorbell is a speed-up, never what
    correctness rests on."""

    def __init__(self, folder: str | os.PathLike) -> None:
        digest = hashlib.blake2b(os.fsencode(os.path.abspath(folder)), digest_size=12).hexdigest()
        self.address = b"\0fedcdl-slots-" + digest.encode()
        self._listener: socket.socket | None = None
        self._sender: socket.socket | None = None

    def listen(self) -> bool:
        """Bind the doorbell (the caller holds the gate); False where it cannot be."""
        if self._listener is None:
            try:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            except (AttributeError, OSError):
                return False
            try:
                sock.bind(self.address)
            except OSError:
                sock.close()
                return False
            sock.setblocking(False)
            self._listener = sock
        return True

    def wait(self, timeout_s: float) -> None:
        """Until a ring or ``timeout_s``; the rings that came are drained. Not listening (the
        name could not be bound), at most ``UNHEARD_POLL_S``: the poll the gate holder kept
        before it had a doorbell, not one a ``poll_s`` meant for dead holders only."""
        sock = self._listener
        if sock is None:
            time.sleep(min(timeout_s, UNHEARD_POLL_S))
            return
        ready, _, _ = select.select([sock], [], [], timeout_s)
        while ready:
            try:
                sock.recv(16)
            except (BlockingIOError, OSError):
                break

    def stop(self) -> None:
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def ring(self) -> None:
        try:
            if self._sender is None:
                self._sender = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._sender.setblocking(False)
            self._sender.sendto(b"", self.address)
        except (AttributeError, OSError):  # no one listening (ECONNREFUSED), a full queue
            pass

    def close(self) -> None:
        self.stop()
        if self._sender is not None:
            self._sender.close()
            self._sender = None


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

    A waiter takes whichever slot frees first: the waiters queue on one gate lock (a blocking
    ``flock``, no CPU while they wait), and the one holding the gate sleeps on a wake-up socket
    (:class:`Doorbell`) to which every release sends a datagram, trying the slots when one comes
    (a slot's ``flock`` cannot be waited on together with the others). A holder that dies sends
    nothing: the kernel frees its ``flock`` and the gate holder finds it within ``poll_s``. (The
    gate holder polled every millisecond before: 2-3 % of a core for each wait, a wake-up that
    preempted a stepping silo each time.)
    ``max_wait_s`` bounds a wait that makes no progress: when no process has taken a slot for
    that long (every holder hung), the body runs without a slot (the cap is advisory: a hung
    holder must not stall every other silo) and ``overrun`` says so. A long queue that moves is
    waited out: 200 silos on 2 slots queue for longer than a round deadline, and giving up on
    them put every silo back on the cores at once (2026-12-21: 156 of 200 overran). Each
    acquisition stamps ``progress`` (its mtime). ``release_memory`` frees the step's
    activations after each hold, so that 79 silos hold N steps' memory, not 79; with
    ``arenas`` (runtime/arena.py, installed in this process) the body allocates in the slot's
    shared arena instead, and only what spilled out of it is given back."""

    def __init__(self, folder: str | os.PathLike, slots: int, preferred: int = 0,
                 release_memory: bool = True, poll_s: float = 0.05, max_wait_s: float | None = None,
                 arenas: bool = False) -> None:
        if slots < 0:
            raise ValueError(f"slots must be >= 0, got {slots}")
        self.folder = Path(folder)
        self.slots = slots
        self.preferred = preferred % slots if slots else 0
        self.release_memory = release_memory
        self.poll_s = poll_s
        self.max_wait_s = max_wait_s
        self.arenas = arenas
        self.waited_s = 0.0  # time spent waiting for a slot by the last hold()
        self.overrun = False  # the last hold() gave up waiting and ran without a slot
        self._fds: list[int] = []
        self._progress = -1
        self.doorbell = Doorbell(self.folder)
        if slots:
            self.folder.mkdir(parents=True, exist_ok=True)

    def path(self, index: int) -> Path:
        return self.folder / f"compute-{index}.lock"

    def _open(self) -> None:
        """The slot files and the progress stamp, opened once and kept: a poll is then one
        flock a slot."""
        if not self._fds:
            self._fds = [os.open(self.path(i), os.O_RDWR | os.O_CREAT, 0o600) for i in range(self.slots)]
            self._progress = os.open(self.folder / "progress", os.O_RDWR | os.O_CREAT, 0o600)

    def close(self) -> None:
        for fd in self._fds + ([self._progress] if self._progress >= 0 else []):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._fds, self._progress = [], -1
        self.doorbell.close()

    def _took(self, index: int) -> int:
        """Stamp the progress file (a slot changed hands) and return ``index``."""
        with contextlib.suppress(OSError):
            os.utime(self._progress)
        return index

    def _stalled(self, since: float) -> bool:
        """True when this wait began ``max_wait_s`` ago and no slot was taken in that long."""
        if self.max_wait_s is None:
            return False
        now = time.time()
        try:
            last = os.fstat(self._progress).st_mtime
        except OSError:
            last = since
        return now - since >= self.max_wait_s and now - last >= self.max_wait_s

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
        """Take the first slot free (its index), or None once no slot has been taken by anyone
        for ``max_wait_s`` (and this wait is that old)."""
        self._open()
        index = self._try_any()
        if index is not None:
            return self._took(index)
        since = time.time()
        gate = self._take_gate(since)
        if gate is None:
            return None
        self.doorbell.listen()  # before the first try: no release is missed
        try:
            while True:
                index = self._try_any()
                if index is not None:
                    return self._took(index)
                if self._stalled(since):
                    return None
                self.doorbell.wait(self.poll_s)
        finally:
            self.doorbell.stop()
            with contextlib.suppress(OSError):
                fcntl.flock(gate, fcntl.LOCK_UN)
            os.close(gate)

    def _take_gate(self, since: float) -> int | None:
        """The gate, on a descriptor of its own (closed by the caller), or None when the wait
        stalled. The blocking ``flock`` runs in a helper thread (it releases the GIL and takes no
        CPU; 198 waiters polling the gate every 10 ms took a core from the 2 that stepped); this
        thread looks at the progress stamp once a second. A gate the helper gets after we gave
        up is released at once."""
        gate = os.open(self.folder / "gate.lock", os.O_RDWR | os.O_CREAT, 0o600)
        if self.max_wait_s is None:
            fcntl.flock(gate, fcntl.LOCK_EX)
            return gate
        got, guard, state = threading.Event(), threading.Lock(), {"abandoned": False}

        def take() -> None:
            try:
                fcntl.flock(gate, fcntl.LOCK_EX)
            except OSError:
                return
            with guard:
                if not state["abandoned"]:
                    got.set()
                    return
            with contextlib.suppress(OSError):
                fcntl.flock(gate, fcntl.LOCK_UN)
                os.close(gate)

        threading.Thread(target=take, name="compute-gate", daemon=True).start()
        while not got.wait(min(1.0, self.max_wait_s)):
            if self._stalled(since):
                with guard:
                    if got.is_set():
                        return gate
                    state["abandoned"] = True  # the helper closes the descriptor
                return None
        return gate

    def release(self, index: int) -> None:
        fcntl.flock(self._fds[index], fcntl.LOCK_UN)
        self.doorbell.ring()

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
        spilled = None
        try:
            if self.arenas and index is not None:
                with arena.scope(index) as spilled:
                    yield
            else:
                yield
        finally:
            if self.release_memory and (spilled is None or spilled()):
                gc.collect(0)  # free the step's activations before the next silo runs
                release_freed_memory()
            if index is not None:
                self.release(index)
