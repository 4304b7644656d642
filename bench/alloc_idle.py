"""Where a stepping process's memory goes between steps: one DroNet step (200 px, batch 32, fp32,
channels_last) per round with the C allocator as fedcdl sets it (``kept``), glibc's defaults
(``system``), freed memory handed back after each step (``-trim``: ``malloc_trim(0)``), and with
``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` in the environment (transparent huge pages for malloc's
own mappings). One JSON line: wall and system seconds a step, minor faults a step, max RSS, and
the mean RSS right after each step (what an idle silo holds while it waits).

    python bench/alloc_idle.py kept|system|kept-trim|system-trim [--steps 10]
    GLIBC_TUNABLES=glibc.malloc.hugetlb=1 python bench/alloc_idle.py kept-trim
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MODES = ("kept", "system", "kept-trim", "system-trim")


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=MODES)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    cli = parser.parse_args()

    from fedcdl.runtime.allocator import use_allocator

    use_allocator(cli.mode.split("-")[0])
    import bench_step

    args = argparse.Namespace(steps=cli.steps, warmup=cli.warmup, batch_size=32, image_size=200, models="dronet",
                              compile=False)
    learner = bench_step.build_variants("dronet", args, (("fp32 channels_last", "fp32", "channels_last", False),))[0].learner
    trim = ctypes.CDLL("libc.so.6").malloc_trim if cli.mode.endswith("-trim") else None

    def step() -> float:
        """One round's step, then the hand-back if the mode has one; returns the hand-back's seconds."""
        learner.train_round(1, steps=1)
        if trim is None:
            return 0.0
        start = time.perf_counter()
        trim(0)
        return time.perf_counter() - start

    for _ in range(1 + cli.warmup):
        step()
    idle, trim_s = [], 0.0
    before, start = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(cli.steps):
        trim_s += step()
        idle.append(rss_mb())
    wall, after = time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"mode": cli.mode, "tunables": os.environ.get("GLIBC_TUNABLES", ""), "wall_s": wall / cli.steps,
                      "sys_s": (after.ru_stime - before.ru_stime) / cli.steps,
                      "minflt": (after.ru_minflt - before.ru_minflt) / cli.steps, "max_rss_mb": after.ru_maxrss / 1024,
                      "idle_rss_mb": sum(idle) / len(idle), "trim_ms": 1000 * trim_s / cli.steps}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
