"""Local-step benchmark: one Adam step per model in fp32/bf16 x contiguous/channels_last.

Run:  python bench/bench_step.py [--models dronet,fadnet|all] [--steps 11] [--warmup 2]
                                 [--batch-size 32] [--image-size 200] [--compile]

One process, one torch thread (``learn.learner.configure_torch``). Each variant is a real
``LocalLearner`` (plain objective, the step every silo takes: batch from the sampler,
forward, MSE, backward, Adam) built from the same seed on the same random frames; its
``[train] precision`` and ``memory_format`` are the variant. The variants of a model step
in turn, one step each, so a busy machine slows them alike; the table shows the median of
``--steps`` steps each (``--warmup`` steps excluded) as wall and thread-CPU seconds, and
speedups against fp32 contiguous (the layout fedcdl used before channels_last became the
default), from wall time and from the thread's CPU time (steadier on a shared machine). ``--compile`` adds torch.compile variants (fp32 and bf16, channels_last); their
first step, which compiles, is reported on its own. The last line is
``step speedup channels_last X.XXx bf16 Y.YYx [compile Z.ZZx]`` for DroNet (bf16 = bf16 + channels_last;
compile = ``[train] compile`` against the default fp32 channels_last step, wall),
or for the first model measured when DroNet is not among them.

``--allocators R`` adds the C allocator's share: R pairs of fresh processes, alternating, each
timing the default step (DroNet, fp32, channels_last) with glibc's default thresholds
(``system``) and with freed memory kept for the next step (``kept``,
``runtime.allocator.keep_freed_memory``, what every fedcdl process that steps does), with
their user and system CPU and minor page faults per step; it prints
``allocator speedup kept X.XXx`` (median wall, system / kept) before the last line.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

VARIANTS = (  # (label, precision, memory_format, compiled)
    ("fp32 contiguous", "fp32", "contiguous", False),
    ("fp32 channels_last", "fp32", "channels_last", False),
    ("bf16 contiguous", "bf16", "contiguous", False),
    ("bf16 channels_last", "bf16", "channels_last", False),
)
COMPILED = (
    ("fp32 channels_last compile", "fp32", "channels_last", True),
    ("bf16 channels_last compile", "bf16", "channels_last", True),
)
FRAMES = 256  # TEST DATA: random frames, enough for several batches without repeats


@dataclass
class Variant:
    label: str
    learner: object
    first_s: float = 0.0
    wall_s: list[float] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)


def build_variants(model: str, args: argparse.Namespace, specs) -> list[Variant]:
    import numpy as np

    from fedcdl.runtime.settings import RunConfig, TrainConfig
    from fedcdl.learn.learner import ArraySplit, LocalLearner

    rng = np.random.default_rng(0)
    size = args.image_size
    images = rng.integers(0, 256, size=(FRAMES, 1, size, size), dtype=np.uint8)
    labels = rng.normal(0.0, 0.2, size=FRAMES).astype(np.float32)
    split = ArraySplit(images, labels)
    base = RunConfig(run_id="bench-step", mode="cll", algo="plain", model=model, silos=1, rounds=1,
                     train=TrainConfig(batch_size=args.batch_size))
    variants = []
    for label, precision, memory_format, compiled in specs:
        config = replace(base, train=replace(base.train, precision=precision, memory_format=memory_format,
                                             compile=compiled)).validate()  # [train] compile, as a run sets it
        learner = LocalLearner(config, split, size, silo_id=0)
        variants.append(Variant(label, learner))
    return variants


def step(variant: Variant) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.thread_time()
    variant.learner.train_round(1, steps=1)
    return time.perf_counter() - wall, time.thread_time() - cpu


def measure(model: str, args: argparse.Namespace, specs) -> list[Variant]:
    variants = build_variants(model, args, specs)
    for variant in variants:  # the first step builds oneDNN primitives (and compiles, with --compile)
        variant.first_s = step(variant)[0]
    for index in range(args.warmup + args.steps):
        for variant in variants:
            wall, cpu = step(variant)
            if index >= args.warmup:
                variant.wall_s.append(wall)
                variant.cpu_s.append(cpu)
        print(f"  {model}: step {index + 1}/{args.warmup + args.steps}", file=sys.stderr, flush=True)
    return variants


def allocator_child(mode: str, args: argparse.Namespace) -> None:
    """One process: the default step with ``mode``'s allocator; prints one JSON line per-step means."""
    import json
    import resource

    from fedcdl.runtime.allocator import use_allocator

    done = use_allocator(mode)
    specs = (("fp32 channels_last", "fp32", "channels_last", False),)
    learner = build_variants("dronet", args, specs)[0].learner
    for _ in range(1 + args.warmup):
        learner.train_round(1, steps=1)
    before, start = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(args.steps):
        learner.train_round(1, steps=1)
    wall, after = time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"mode": mode, "allocator": done, "wall_s": wall / args.steps,
                      "user_s": (after.ru_utime - before.ru_utime) / args.steps,
                      "sys_s": (after.ru_stime - before.ru_stime) / args.steps,
                      "minflt": (after.ru_minflt - before.ru_minflt) / args.steps, "max_rss_mb": after.ru_maxrss / 1024}))


def allocators(args: argparse.Namespace) -> float:
    """``args.allocators`` alternating pairs of child processes; prints the table, returns system / kept wall."""
    import json
    import subprocess

    rows: dict[str, list[dict]] = {"system": [], "kept": []}
    for rep in range(args.allocators):
        for mode in ("system", "kept"):
            cmd = [sys.executable, str(Path(__file__).resolve()), "--allocator-child", mode, "--steps", str(args.steps),
                   "--warmup", str(args.warmup), "--batch-size", str(args.batch_size), "--image-size", str(args.image_size)]
            env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
            out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
            rows[mode].append(json.loads(out.strip().splitlines()[-1]))
            print(f"  allocator {mode}: run {rep + 1}/{args.allocators}", file=sys.stderr, flush=True)
    print(f"# allocator: DroNet fp32 channels_last, {args.allocators} alternating pairs of processes, per-step means "
          f"of {args.steps} steps each; medians over the processes")
    print(f"{'allocator':<10} {'wall s/step':>12} {'user s':>8} {'sys s':>8} {'minor faults':>13} {'max RSS MB':>11} "
          f"{'speedup':>8}")
    med = {mode: {key: statistics.median(r[key] for r in rs) for key in ("wall_s", "user_s", "sys_s", "minflt",
                                                                        "max_rss_mb")} for mode, rs in rows.items()}
    for mode in ("system", "kept"):
        m = med[mode]
        print(f"{mode:<10} {m['wall_s']:>12.4f} {m['user_s']:>8.4f} {m['sys_s']:>8.4f} {m['minflt']:>13.0f} "
              f"{m['max_rss_mb']:>11.0f} {med['system']['wall_s'] / m['wall_s']:>7.2f}x")
    if rows["kept"][0]["allocator"] != "kept":
        print(f"# note: keep_freed_memory() said {rows['kept'][0]['allocator']!r} here: not glibc, or the "
              "environment tunes malloc")
    return med["system"]["wall_s"] / med["kept"]["wall_s"]


def machine() -> str:
    from fedcdl.learn.precision import bf16_support, cpu_flags

    name = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                 if line.startswith("model name")), platform.processor()) if Path("/proc/cpuinfo").exists() else ""
    flags = cpu_flags()
    wanted = [f for f in ("avx512f", "avx512_bf16", "amx_bf16", "amx_tile") if f in flags]
    support = bf16_support("cpu")
    return f"{name}, {os.cpu_count()} CPUs, flags {' '.join(wanted) or '-'}; bf16: {support.kind} ({support.reason})"


def main() -> None:
    from fedcdl.runtime.allocator import ALLOCATORS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default="dronet", help="comma-separated model names, or 'all'")
    parser.add_argument("--steps", type=int, default=11, help="measured steps per variant (median)")
    parser.add_argument("--warmup", type=int, default=2, help="steps per variant before measuring")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--image-size", type=int, default=200)
    parser.add_argument("--compile", action="store_true", help="add torch.compile variants (slow to compile)")
    parser.add_argument("--allocators", type=int, default=0, metavar="R",
                        help="also time the default step with glibc's defaults vs freed memory kept, R process pairs")
    parser.add_argument("--allocator-child", choices=ALLOCATORS, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    from fedcdl.learn.learner import configure_torch
    from fedcdl.learn.models import MODELS

    configure_torch()
    if args.allocator_child is not None:
        allocator_child(args.allocator_child, args)
        return
    models = list(MODELS) if args.models == "all" else [m.strip() for m in args.models.split(",") if m.strip()]
    unknown = [m for m in models if m not in MODELS]
    if unknown:
        parser.error(f"--models: unknown {unknown}; choose from {sorted(MODELS)} or 'all'")
    if args.steps < 1 or args.warmup < 0:
        parser.error("--steps must be >= 1 and --warmup >= 0")
    specs = VARIANTS + (COMPILED if args.compile else ())
    from fedcdl.learn.precision import bf16_support

    support = bf16_support("cpu")
    if support.kind == "none":  # [train] precision = "bf16" is refused here: nothing to time
        specs = tuple(s for s in specs if s[1] != "bf16")

    print(f"# bench_step {time.strftime('%Y-%m-%d %H:%M:%S %Z')}  torch {torch.__version__}, "
          f"{torch.get_num_threads()} thread")
    print(f"# {machine()}")
    print(f"# Adam step, plain objective, batch {args.batch_size}, 1x{args.image_size}x{args.image_size}, "
          f"median of {args.steps} steps (+{args.warmup} warm-up), variants interleaved")
    if support.kind == "none":
        print(f"# bf16 variants left out: {support.reason}")
    print(f"{'model':<13} {'variant':<27} {'first s':>8} {'wall s/step':>12} {'cpu s/step':>11} {'speedup':>8} "
          f"{'cpu speedup':>12}")
    headline = None
    for model in models:
        variants = measure(model, args, specs)
        base = statistics.median(variants[0].wall_s)
        base_cpu = statistics.median(variants[0].cpu_s)
        for variant in variants:
            wall, cpu = statistics.median(variant.wall_s), statistics.median(variant.cpu_s)
            print(f"{model:<13} {variant.label:<27} {variant.first_s:>8.2f} {wall:>12.4f} {cpu:>11.4f} "
                  f"{base / wall:>7.2f}x {base_cpu / cpu:>11.2f}x", flush=True)
        if headline is None or model == "dronet":
            by_label = {v.label: statistics.median(v.wall_s) for v in variants}
            bf16 = by_label.get("bf16 channels_last")
            compiled = by_label.get("fp32 channels_last compile")  # [train] compile against the default step
            headline = (model, base / by_label["fp32 channels_last"], None if bf16 is None else base / bf16,
                        None if compiled is None else by_label["fp32 channels_last"] / compiled)
        del variants
    if args.allocators > 0:
        print(f"allocator speedup kept {allocators(args):.2f}x")
    model, channels_last, bf16, compiled = headline
    note = "" if model == "dronet" else f" ({model})"
    print(f"step speedup channels_last {channels_last:.2f}x bf16 {'n/a' if bf16 is None else f'{bf16:.2f}x'}"
          + ("" if compiled is None else f" compile {compiled:.2f}x") + note)


if __name__ == "__main__":
    main()
