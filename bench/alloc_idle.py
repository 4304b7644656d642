"""Where a stepping process's memory goes between steps: one DroNet step (200 px, batch 32, fp32,
channels_last) per round with the C allocator as fedcdl sets it (``kept``), glibc's defaults
(``system``), freed memory handed back after each step (``-trim``: ``malloc_trim(0)``), and with
``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` in the environment (transparent huge pages for malloc's
own mappings). One JSON line: wall and system seconds a step, minor faults a step, max RSS, and
the mean RSS right after each step (what an idle silo holds while it waits).

    python bench/alloc_idle.py kept|system|kept-trim [--steps 10]
    GLIBC_TUNABLES=glibc.malloc.hugetlb=1 python bench/alloc_idle.py kept-trim
"""
import json, os, resource, sys, time, ctypes
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parent)); sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
mode = sys.argv[1]
STEPS = int(sys.argv[sys.argv.index("--steps") + 1]) if "--steps" in sys.argv else 10
import argparse
from fedcdl.runtime.allocator import use_allocator
done = use_allocator("kept" if mode.startswith("kept") else "system")
import bench_step
args = argparse.Namespace(steps=STEPS, warmup=2, batch_size=32, image_size=200, models="dronet", compile=False)
specs = (("fp32 channels_last", "fp32", "channels_last", False),)
learner = bench_step.build_variants("dronet", args, specs)[0].learner
libc = ctypes.CDLL("libc.so.6")
trim = "trim" in mode
def rss():
    for l in open("/proc/self/status"):
        if l.startswith("VmRSS"): return int(l.split()[1]) / 1024
for _ in range(1 + args.warmup):
    learner.train_round(1, steps=1)
    if trim: libc.malloc_trim(0)
idle = []
before, start = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
t_trim = 0.0
for _ in range(args.steps):
    learner.train_round(1, steps=1)
    if trim:
        t0 = time.perf_counter(); libc.malloc_trim(0); t_trim += time.perf_counter() - t0
    idle.append(rss())
wall, after = time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"mode": mode, "tunables": os.environ.get("GLIBC_TUNABLES", ""), "wall_s": wall / args.steps,
    "sys_s": (after.ru_stime - before.ru_stime) / args.steps, "minflt": (after.ru_minflt - before.ru_minflt) / args.steps,
    "max_rss_mb": after.ru_maxrss / 1024, "idle_rss_mb": sum(idle) / len(idle), "trim_ms": 1000 * t_trim / args.steps}))
