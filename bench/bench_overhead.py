"""Framework overhead: an 11-silo Gaia CDL-DFL round over Zenoh vs the same local steps alone.

    python bench/bench_overhead.py [--rounds 25] [--data DIR]

Three phases, interleaved so all see the same (shared, noisy) machine:

1. plain A: the same local steps with no framework: ``--workers`` (default: the core count)
   processes, each owning every ``workers``-th silo's :class:`learn.learner.LocalLearner`
   (the Siamese ResNet-8 pair, Adam, the sampler, the CDL objective: exactly the step a
   silo runs) and running one step per silo per round, rounds back to back, no messages,
   no mixing, no records, one torch thread each.
2. fedcdl: ``fedcdl run --bus zenoh --topology gaia --overlay ring --rounds R`` (12 OS
   processes: 11 silos + the coordinator), evaluation only at the last round
   (``--eval-every R``, since the plain loop evaluates nothing), default checkpoints.
3. plain B: as 1.

Per-round wall-clock, rounds ``--first``..R-1 (default 2, as bench_flower: round 0 runs no
sub-network forward and includes the start, and round 1 shares the cores with the coordinator's
evaluation of global model 0, the first point of the learning curve, about 3.4 CPU-s here, work
the plain loop does not do; the ratios from round 1 are printed too): fedcdl: max over silos of
the round's ``end_ns`` minus the previous round's max;
plain: each worker's round time, the round's time being the slower worker's (the "2
workers" baseline, 6 + 5 silos), and the balanced ideal: the sum of both workers' step
time / workers (what perfect scheduling of the same steps on these cores would take).
The ratio fedcdl / plain uses the mean of A and B. Targets: fedcdl <= 1.10 x plain (the 2
workers), and <= 1.05 x the balanced ideal.
"""

from __future__ import annotations

import argparse
import datetime
import json
import multiprocessing as mp
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def plain_worker(data: str, silos: list[int], rounds: int, seed: int, conn, algo: str = "cdl",
                 allocator: str = "kept", start=None) -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    from fedcdl.runtime.allocator import use_allocator
    from fedcdl.runtime.settings import RunConfig
    from fedcdl.learn.data import open_dataset
    from fedcdl.learn.learner import LocalLearner, configure_torch

    configure_torch()
    use_allocator(allocator)
    dataset = open_dataset(data)
    config = RunConfig(silos=11, rounds=rounds, seed=seed, data=data, algo=algo)
    learners = [LocalLearner(config, dataset.train(i), dataset.image_size, i) for i in silos]
    if start is not None:  # every worker built: they step together, as a round's silos do
        start.wait(300)
    times = []
    for k in range(rounds):
        start = time.perf_counter()
        for learner in learners:
            learner.train_round(k)
        times.append(time.perf_counter() - start)
    conn.send(times)
    conn.close()


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def plain(data: str, rounds: int, workers: int, silos: int = 11, algo: str = "cdl", allocator: str = "kept") -> dict:
    """The same local steps with no framework (module docstring, phase 1); ``algo`` picks the
    objective (``cdl``: the Siamese pair; ``plain``: one backbone, FedAvg's local step);
    ``allocator``: ``kept``, glibc keeps freed memory for the next step, as in a fedcdl silo;
    ``system``, glibc's defaults, as in any other PyTorch process (runtime.allocator)."""
    cpu0 = _children_cpu()
    ctx = mp.get_context("spawn")
    pipes, procs = [], []
    start = ctx.Barrier(workers)
    for w in range(workers):
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=plain_worker, args=(data, list(range(w, silos, workers)), rounds, 0, child, algo,
                                                         allocator, start))
        proc.start()
        pipes.append(parent)
        procs.append(proc)
    per_worker = [p.recv() for p in pipes]
    for proc in procs:
        proc.join()
    measured = range(1, rounds)
    slowest = [max(w[k] for w in per_worker) for k in measured]
    balanced = [sum(w[k] for w in per_worker) / workers for k in measured]
    return {"slowest": slowest, "balanced": balanced, "cpu_s": _children_cpu() - cpu0}


def silo_records(out: Path) -> dict[str, list[dict]]:
    """Every silo's round records of the run in ``out``: ``{"silo-3": [row, ...], ...}``."""
    rows = {}
    for path in sorted((out / "records").glob("silo-*.jsonl")):
        rows[path.stem] = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return rows


def round_ends_ns(rows: dict[str, list[dict]], rounds: int) -> list[int]:
    """When each round 0..rounds-1 ended: the last silo's ``end_ns`` of that round."""
    ends = []
    for k in range(rounds):
        stamps = [r["end_ns"] for rr in rows.values() for r in rr if r["round"] == k]
        if not stamps:
            raise ValueError(f"no silo recorded round {k}")
        ends.append(max(stamps))
    return ends


def round_times(rows: dict[str, list[dict]], rounds: int) -> list[float]:
    """Wall-clock seconds of rounds 1..rounds-1: each round's end minus the previous round's
    (round 0 holds the start and is left out)."""
    ends = round_ends_ns(rows, rounds)
    return [(ends[k] - ends[k - 1]) / 1e9 for k in range(1, rounds)]


def fedcdl(data: str, rounds: int, out: Path, first: int = 1) -> dict:
    if out.exists():
        shutil.rmtree(out)
    exe = shutil.which("fedcdl") or "fedcdl"
    cmd = [exe, "run", "--bus", "zenoh", "--topology", "gaia", "--overlay", "ring", "--rounds", str(rounds),
           "--data", data, "--out", str(out), "--eval-every", str(rounds)]
    t0, cpu0 = time.monotonic(), _children_cpu()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall, cpu = time.monotonic() - t0, _children_cpu() - cpu0
    rows = silo_records(out)
    per_round = round_times(rows, rounds)
    parts = {}
    for col in ("t_train", "t_train_cpu", "cpu_s", "t_encode", "t_publish", "t_wait", "t_mix"):
        parts[col] = statistics.mean(r[col] for rr in rows.values() for r in rr if r["round"] >= first)
    coord = [json.loads(x) for x in (out / "records" / "coordinator.jsonl").read_text().splitlines() if x.strip()]
    cycle = [r["cycle_time_ms"] / 1e3 for r in coord if r.get("round", 0) >= first and r.get("cycle_time_ms")]
    return {"per_round": per_round, "parts": parts, "cycle_s": cycle, "wall_s": wall, "cpu_s": cpu, "command": " ".join(cmd)}


def summary(xs: list[float]) -> str:
    return f"mean {statistics.mean(xs):7.3f} s  p50 {statistics.median(xs):7.3f} s  (n={len(xs)})"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=25)
    parser.add_argument("--first", type=int, default=2, help="the first round measured (module docstring)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--data", default=str(Path.home() / ".cache/fedcdl/synthetic-small-11silos-200px-seed0"))
    parser.add_argument("--out", type=Path, default=Path("/tmp/fedcdl-bench/overhead-run"))
    args = parser.parse_args()
    if not Path(args.data, "manifest.json").exists():
        subprocess.run([shutil.which("fedcdl") or "fedcdl", "data", "synth", "--preset", "small", "--out", args.data],
                       check=True)
    if not 1 <= args.first < args.rounds:
        parser.error(f"--first must be in 1..{args.rounds - 1}")
    a = plain(args.data, args.rounds, args.workers)
    f = fedcdl(args.data, args.rounds, args.out, args.first)
    b = plain(args.data, args.rounds, args.workers)
    skip = args.first - 1  # every list holds rounds 1..R-1
    slowest = a["slowest"][skip:] + b["slowest"][skip:]
    balanced = a["balanced"][skip:] + b["balanced"][skip:]
    fed = f["per_round"][skip:]
    stamp = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    print(f"framework overhead, {stamp}, {platform.node()}, {os.cpu_count()} CPUs; Gaia 11 silos, CDL, "
          f"Siamese ResNet-8 200x200, batch 32, u=1, {args.rounds} rounds (rounds {args.first}..{args.rounds - 1} measured)")
    print(f"  plain, {args.workers} workers (slowest)  {summary(slowest)}   [A {statistics.mean(a['slowest'][skip:]):.3f}, "
          f"B {statistics.mean(b['slowest'][skip:]):.3f}]")
    print(f"  plain, balanced ideal     {summary(balanced)}")
    print(f"  fedcdl over Zenoh         {summary(fed)}   (launch to exit {f['wall_s']:.1f} s)")
    if f["cycle_s"]:
        print(f"  coordinator cycle_time    {summary(f['cycle_s'])}")
    print("  silo means per round: " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in f["parts"].items()))
    for label, base in (("plain (workers)", slowest), ("balanced ideal", balanced)):
        print(f"  ratio fedcdl / {label:16} mean {statistics.mean(fed) / statistics.mean(base):.3f}  "
              f"p50 {statistics.median(fed) / statistics.median(base):.3f}")
    if args.first > 1:
        every = a["balanced"] + b["balanced"]
        print(f"  from round 1 (with the coordinator's evaluation of round 0): fedcdl / balanced ideal mean "
              f"{statistics.mean(f['per_round']) / statistics.mean(every):.3f}")
    parts = f["parts"]
    bottom_up = (parts["t_encode"] + parts["t_publish"] + parts["t_mix"]) / parts["t_train"]
    print(f"  bottom-up: silo time in encode+publish+mix / time in local steps = {bottom_up:.3f}")
    print(f"  CPU seconds, whole phase incl. start-up: plain A {a['cpu_s']:.1f}, fedcdl {f['cpu_s']:.1f}, "
          f"plain B {b['cpu_s']:.1f} (fedcdl / plain {f['cpu_s'] / ((a['cpu_s'] + b['cpu_s']) / 2):.3f})")
    ideal_step = statistics.mean(balanced) * args.workers / 11
    print(f"  CPU a silo-round: every thread of a silo {parts['cpu_s'] * 1e3:.1f} ms, its step's thread "
          f"{parts['t_train_cpu'] * 1e3:.1f} ms; the ideal's step {ideal_step * 1e3:.1f} ms (balanced ideal x "
          f"{args.workers} workers / 11 silos); a silo's CPU / the ideal's step {parts['cpu_s'] / ideal_step:.3f}")
    print("targets: fedcdl / plain (workers) <= 1.10; fedcdl / balanced ideal <= 1.05")
    print(f"rerun: python bench/bench_overhead.py --rounds {args.rounds} --first {args.first} --workers {args.workers} "
          f"--data {args.data}")
    print(f"fedcdl command: {f['command']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
