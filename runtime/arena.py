"""Shared activation arenas: the silos of one machine step in N shared regions, not a heap each.

A silo process that keeps freed memory (runtime/allocator.py) stays at its step's peak, about
190 MB of activations for DroNet at 200 px and batch 32, so 11 silos on 2 cores hold 11 steps'
memory although only 2 steps run at a time. Giving the memory back after each step costs the
next step ~50 ms of zeroed page faults (1.5x the round, docs/PERFORMANCE.md section 7).

With a compute cap (``[run] max_concurrent_compute = N``) at most N steps run at once, each
holding one of N slots (runtime/slots.py). Here each slot also owns an arena: a region of
shared memory, reserved by the fork server before it forks the silos, into which PyTorch's CPU
allocations of the holder's thread go while it holds the slot. The next holder reuses the
same pages, already zeroed and mapped: no faults, and the machine holds N steps' activations.
Results are bit-identical to the ordinary allocator (tests/runtime/test_arena.py).

The routing is a ``c10::Allocator`` in arena.cpp, compiled once per torch version with the C++
compiler (``$CXX``, else ``g++``) into ``$FEDCDL_CACHE/native`` (default ``~/.cache/fedcdl``)
and loaded with ctypes. Where that is not possible (no compiler, another platform, silos not
forked from one server) the cap releases each step's memory as before, and :func:`unavailable`
says why.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SLOT_BYTES = 1 << 30  # address space an arena may carve (pages are only used as touched)
MIN_BYTES = 64 << 10  # smaller allocations stay with the C allocator
SOURCE = Path(__file__).with_name("arena.cpp")

_lib: ctypes.CDLL | None = None
_why_not: str | None = None
_installed = False


class ArenaUnavailable(RuntimeError):
    """Shared arenas cannot be used in this environment; the message says why."""


def cache_dir() -> Path:
    """Where the compiled library lives: ``native/`` in fedcdl's cache folder (``$FEDCDL_CACHE``,
    default ``~/.cache/fedcdl``, the generated data sets' folder too)."""
    return Path(os.environ.get("FEDCDL_CACHE", Path.home() / ".cache" / "fedcdl")) / "native"


def why_not_here() -> str | None:
    """Without importing torch: why arenas cannot be built on this machine (None: they can)."""
    if not sys.platform.startswith("linux"):
        return f"shared activation arenas need Linux, not {sys.platform}"
    compiler = os.environ.get("CXX") or "g++"
    if shutil.which(compiler) is None:
        return f"shared activation arenas need a C++ compiler: {compiler!r} is not on PATH (set CXX to one)"
    spec = importlib.util.find_spec("torch")
    if spec is None or spec.origin is None or \
            not (Path(spec.origin).parent / "include" / "c10" / "core" / "CPUAllocator.h").exists():
        return "shared activation arenas need torch's C++ headers (torch/include), which this torch lacks"
    return None


def _build_key(torch_module) -> str:
    digest = hashlib.sha256(SOURCE.read_bytes())
    digest.update(f"{torch_module.__version__} {torch_module._C._GLIBCXX_USE_CXX11_ABI} {sys.platform}".encode())
    return digest.hexdigest()[:16]


def build() -> Path:
    """The compiled library for this torch (compiled now if the cache lacks it)."""
    reason = why_not_here()
    if reason:
        raise ArenaUnavailable(reason)
    import torch

    folder = cache_dir()
    target = folder / f"arena-{_build_key(torch)}.so"
    if target.exists():
        return target
    compiler = os.environ.get("CXX") or "g++"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with open(folder / "build.lock", "w") as gate:  # one process compiles, the others wait
            fcntl.flock(gate, fcntl.LOCK_EX)
            if target.exists():
                return target
            torch_dir = Path(torch.__file__).parent
            fd, temporary = tempfile.mkstemp(prefix=".arena-", suffix=".so", dir=folder)
            os.close(fd)
            command = [compiler, "-O2", "-std=c++17", "-shared", "-fPIC",
                       f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}",
                       f"-I{torch_dir / 'include'}", str(SOURCE), "-o", temporary,
                       f"-L{torch_dir / 'lib'}", "-lc10", f"-Wl,-rpath,{torch_dir / 'lib'}"]
            try:
                done = subprocess.run(command, capture_output=True, text=True, timeout=300)
                if done.returncode != 0:
                    lines = [line for line in done.stderr.splitlines() if "error" in line] or done.stderr.splitlines()
                    raise ArenaUnavailable(f"shared activation arenas: compiling {SOURCE.name} with {compiler} failed: "
                                           f"{(lines or ['no output'])[0].strip()}")
                os.replace(temporary, target)
            except subprocess.TimeoutExpired as exc:
                raise ArenaUnavailable(f"shared activation arenas: {compiler} ran past 300 s") from exc
            finally:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(temporary)
    except OSError as exc:
        raise ArenaUnavailable(f"shared activation arenas: cannot write {folder}: {exc.strerror or exc}") from exc
    return target


def _load() -> ctypes.CDLL:
    global _lib
    if _lib is None:
        lib = ctypes.CDLL(str(build()))
        lib.fedcdl_arena_reserve.argtypes = [ctypes.c_int, ctypes.c_uint64]
        lib.fedcdl_arena_install.argtypes = [ctypes.c_uint64]
        lib.fedcdl_arena_enter.argtypes = [ctypes.c_int]
        lib.fedcdl_arena_held.argtypes = [ctypes.c_int, ctypes.c_int32, ctypes.POINTER(ctypes.c_uint64)]
        lib.fedcdl_arena_held.restype = ctypes.c_uint64
        lib.fedcdl_arena_taken.restype = ctypes.c_uint64
        lib.fedcdl_arena_spilled.restype = ctypes.c_uint64
        _lib = lib
    return _lib


def reserve(slots: int, slot_bytes: int = SLOT_BYTES) -> bool:
    """In the process that forks the silos, before it forks: reserve ``slots`` arenas.
    False (and :func:`unavailable` says why) where arenas cannot be had."""
    global _why_not
    try:
        rc = _load().fedcdl_arena_reserve(int(slots), int(slot_bytes))
    except (ArenaUnavailable, OSError) as exc:
        _why_not = str(exc)
        return False
    if rc != 0:
        _why_not = f"shared activation arenas: reserving {slots} x {slot_bytes >> 20} MiB failed: {os.strerror(rc)}"
        return False
    _why_not = None
    return True


def install(slots: int) -> bool:
    """In a forked silo: route its steps' allocations into the arenas its server reserved,
    if it reserved at least ``slots``. False (with :func:`unavailable`'s reason) otherwise."""
    global _why_not, _installed
    if _installed:
        return True
    if _lib is None or _lib.fedcdl_arena_slots() == 0:
        _why_not = _why_not or "shared activation arenas: this silo was not forked from a server that reserved them"
        return False
    if _lib.fedcdl_arena_slots() < slots:
        _why_not = f"shared activation arenas: {_lib.fedcdl_arena_slots()} reserved, the cap is {slots}"
        return False
    rc = _lib.fedcdl_arena_install(MIN_BYTES)
    if rc != 0:
        _why_not = f"shared activation arenas: installing the allocator failed ({rc}: another allocator is in place)"
        return False
    _installed = True
    return True


def unavailable() -> str | None:
    """Why the last :func:`reserve` or :func:`install` gave no arenas (None if it did)."""
    return _why_not


def spilled() -> int:
    """Allocations made inside an arena scope that did not fit and went to the C allocator."""
    return int(_lib.fedcdl_arena_spilled()) if _lib is not None else 0


@contextlib.contextmanager
def scope(slot: int):
    """Route this thread's CPU allocations into arena ``slot`` for the body; yields a callable
    that says whether any of them spilled to the C allocator (then its memory is the caller's
    to give back)."""
    assert _lib is not None and _installed, "install() first"
    before = spilled()
    if _lib.fedcdl_arena_enter(int(slot)) != 0:
        raise ValueError(f"arena {slot}: not one of the {_lib.fedcdl_arena_slots()} reserved")
    try:
        yield lambda: spilled() > before
    finally:
        _lib.fedcdl_arena_leave()


def usage(slot: int, pid: int = 0) -> tuple[int, int]:
    """Arena ``slot``: (bytes held by ``pid``'s live tensors, 0: by anyone; bytes carved)."""
    if _lib is None:
        return 0, 0
    carved = ctypes.c_uint64()
    held = _lib.fedcdl_arena_held(int(slot), int(pid), ctypes.byref(carved))
    return int(held), int(carved.value)
