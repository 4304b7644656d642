"""runtime.allocator: freed memory is kept for the next step, unless the environment says otherwise.

Each case runs in a fresh interpreter (the allocator is per process) and counts the minor page
faults of allocating (glibc malloc), writing and freeing a 48 MB block eight times: above glibc's largest
dynamic mmap threshold (32 MB), as DroNet's first activations at 200 px are (41 MB).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROBE = """
import ctypes, json, resource, sys
from fedcdl.runtime.allocator import keep_freed_memory
done = keep_freed_memory() if sys.argv[1] == "keep" else "untouched"
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype, libc.malloc.argtypes, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_size_t], [ctypes.c_void_p]
SIZE = 48_000_000  # malloc'd, every page written, freed: as torch's CPU allocator does with a tensor
def cycle():
    block = libc.malloc(SIZE)
    ctypes.memset(block, 1, SIZE)
    libc.free(block)
cycle()  # the first one faults in whatever the heap needs
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(8):
    cycle()
print(json.dumps({"done": done, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""
PAGES = 48_000_000 // 4096  # a buffer's pages: faulted in again on every allocation when unmapped on free

glibc = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                           reason="glibc's allocator only")


def probe(mode: str, **env: str) -> dict:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    out = subprocess.run([sys.executable, "-c", PROBE, mode], cwd=ROOT, env={**clean, "PYTHONPATH": str(ROOT), **env},
                         capture_output=True, text=True, timeout=60, check=True).stdout
    return json.loads(out)


@glibc
def test_the_default_allocator_faults_a_large_buffer_in_on_every_allocation():
    result = probe("none")
    assert result["faults"] >= 8 * PAGES * 0.9, result


@glibc
def test_kept_memory_is_reused_without_page_faults():
    result = probe("keep")
    assert result["done"] == "kept"
    assert result["faults"] < PAGES / 10, result  # eight buffers served from the same heap pages


@glibc
@pytest.mark.parametrize("env", [{"MALLOC_MMAP_THRESHOLD_": str(2**20)}, {"MALLOC_TRIM_THRESHOLD_": "0"},
                                 {"GLIBC_TUNABLES": "glibc.malloc.mmap_threshold=1048576"}])
def test_an_environment_that_tunes_malloc_is_left_alone(env):
    """Big runs give their silos a 1 MB mmap threshold so freed activations go back at once."""
    result = probe("keep", **env)
    assert result["done"] == "environment"
    assert result["faults"] >= 8 * PAGES * 0.9, result
