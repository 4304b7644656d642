"""The C allocator of a process that steps: keep freed memory for the next step.

glibc hands blocks above its mmap threshold (dynamic, at most 32 MB) out as fresh ``mmap``s
and unmaps them when freed. DroNet's first activations at 200 px and batch 32 are 41 MB, so
every local step faulted ~150 MB of zeroed pages back in: ~37,000 minor faults and 0.13 s of
system time in a 0.40 s step on a 2-core EPYC VM (2026-12-21, ``bench/bench_step.py
--allocators``). With both thresholds raised the step reuses the pages it freed: no faults, the
same peak (max RSS 466 vs 469 MB), but a process stays at its peak between steps.

Every fedcdl process that trains or evaluates calls :func:`keep_freed_memory` once. It leaves
the allocator alone when the environment already tunes it (``MALLOC_MMAP_THRESHOLD_``,
``MALLOC_TRIM_THRESHOLD_``, or ``glibc.malloc`` in ``GLIBC_TUNABLES``): big runs (80+ silos on
a few cores) set a 1 MB threshold so freed activations go back to the system at once, and an
operator can do the same for a silo on a small machine. Elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import os

M_TRIM_THRESHOLD = -1  # glibc mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
KEEP_BYTES = 2**30  # blocks below 1 GiB come from the heap, and a free top below 1 GiB is kept
ENV_KEYS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")


def _libc():
    with contextlib.suppress(OSError):
        libc = ctypes.CDLL("libc.so.6")
        if hasattr(libc, "mallopt"):
            return libc
    return None


def tuned_by_environment(env: dict[str, str] | None = None) -> bool:
    env = os.environ if env is None else env
    return any(key in env for key in ENV_KEYS) or "glibc.malloc" in env.get("GLIBC_TUNABLES", "")


def keep_freed_memory() -> str:
    """Raise glibc's mmap and trim thresholds for this process; returns what was done:
    ``"kept"``, ``"environment"`` (the environment tunes malloc: left alone) or
    ``"unsupported"`` (not glibc)."""
    if tuned_by_environment():
        return "environment"
    libc = _libc()
    if libc is None:
        return "unsupported"
    # the trim threshold first: setting either fixes both (glibc stops adjusting them)
    if not (libc.mallopt(M_TRIM_THRESHOLD, KEEP_BYTES) and libc.mallopt(M_MMAP_THRESHOLD, KEEP_BYTES)):
        return "unsupported"
    return "kept"


ALLOCATORS = ("kept", "system")  # the benchmarks' choice: fedcdl's setting, or glibc's defaults


def use_allocator(name: str) -> str:
    """``"kept"``: :func:`keep_freed_memory` (what it returns); ``"system"``: leave glibc's
    defaults (returns ``"system"``). For benchmarks that compare the two."""
    if name not in ALLOCATORS:
        raise ValueError(f"allocator: expected one of {ALLOCATORS}, got {name!r}")
    return keep_freed_memory() if name == "kept" else "system"


def release_freed_memory() -> None:
    """Give freed heap pages back to the OS now (glibc ``malloc_trim``); a no-op elsewhere."""
    libc = _libc()
    if libc is not None:
        with contextlib.suppress(Exception):
            libc.malloc_trim(0)
