"""A role's checkpoint: fedcdl's writer against ``safetensors.torch.save``, in one run.

    python bench/bench_checkpoint.py [--saves 12] [--algos cdl,plain] [--out /tmp/fedcdl-bench/checkpoints]

For each objective, a silo's :class:`learn.learner.LocalLearner` at 32 px (the checkpoint's size
does not depend on the image size: DroNet's weights, the optimiser moments, the step counts,
the RNG states) after two rounds, then ``--saves`` checkpoints of its state by each writer,
interleaved (new, old, new, old, ...), into folders under ``--out``:

- new: :func:`runtime.checkpoint.save_checkpoint`, the file laid out by fedcdl, every tensor's
  bytes hashed and written from its own memory;
- old: the writer before it, the same header through ``safetensors.torch.save`` (a clone of
  every tensor, then one bytes object of the whole file), written with the same atomic write.

Each save's CPU time (this thread's: the fsyncs included, since the kernel writes the pages in
the caller's time) and wall-clock time are printed as medians, the first two saves of each left
out. Both writers' files are loaded back by :func:`runtime.checkpoint.load_checkpoint`
(safetensors reads them, checksum checked) and must give the same tensors: a mismatch exits 1.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def old_save(folder: Path, round_k: int, tensors: dict, meta: dict) -> Path:
    """The writer before: clone, safetensors.torch.save, one bytes object, atomic write, prune."""
    from safetensors.torch import save

    from fedcdl.runtime import checkpoint as ck
    from fedcdl.runtime.storage import atomic_write_bytes

    ck.remove_stale_temporaries(folder)
    clean = {name: t.detach().cpu().contiguous().clone() for name, t in tensors.items()}
    header = {"format": ck.FORMAT, "round": str(round_k), "sha256": ck._digest(clean),
              "meta": json.dumps(meta, sort_keys=True)}
    path = atomic_write_bytes(folder / f"round-{round_k:06d}.safetensors", save(clean, metadata=header))
    for old in [p for p in ck.list_checkpoints(folder) if ck._run_of(p) == meta["run_id"]][ck.KEEP:]:
        old.unlink(missing_ok=True)
    return path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--saves", type=int, default=12)
    parser.add_argument("--algos", default="cdl,plain")
    parser.add_argument("--out", type=Path, default=Path("/tmp/fedcdl-bench/checkpoints"))
    args = parser.parse_args()

    import numpy as np

    from fedcdl.learn.learner import ArraySplit, LocalLearner, configure_torch
    from fedcdl.runtime.checkpoint import load_checkpoint, save_checkpoint
    from fedcdl.runtime.settings import RunConfig, TrainConfig

    configure_torch()
    rng = np.random.default_rng(0)
    split = ArraySplit(rng.integers(0, 256, (64, 1, 32, 32), dtype=np.uint8), rng.uniform(-1, 1, 64).astype(np.float32))
    print(f"checkpoint writers, {time.strftime('%Y-%m-%d %H:%M:%S %Z')}, {args.saves} saves each, interleaved "
          f"(medians of saves 3..{args.saves}); folder {args.out}")
    failed = False
    for algo in args.algos.split(","):
        learner = LocalLearner(RunConfig(silos=1, rounds=2, seed=0, algo=algo, train=TrainConfig(batch_size=16)), split, 32)
        learner.train_round(0)
        learner.train_round(1)
        tensors, meta = learner.checkpoint_state()
        meta = {**meta, "run_id": "bench"}
        size = sum(t.numel() * t.element_size() for t in tensors.values())
        times: dict[str, list[tuple[float, float]]] = {"new": [], "old": []}
        folders = {name: args.out / algo / name for name in times}
        for folder in folders.values():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir(parents=True)
        for k in range(args.saves):
            for name, write in (("new", save_checkpoint), ("old", old_save)):
                cpu, wall = time.thread_time(), time.perf_counter()
                write(folders[name], k, tensors, meta)
                times[name].append((time.thread_time() - cpu, time.perf_counter() - wall))
        loaded = {name: load_checkpoint(folder / f"round-{args.saves - 1:06d}.safetensors")
                  for name, folder in folders.items()}
        same = loaded["new"].tensors.keys() == loaded["old"].tensors.keys() and all(
            loaded["new"].tensors[n].dtype == loaded["old"].tensors[n].dtype
            and bool((loaded["new"].tensors[n] == loaded["old"].tensors[n]).all()) for n in loaded["new"].tensors)
        failed |= not same
        med = {name: (statistics.median(c for c, _ in t[2:]), statistics.median(w for _, w in t[2:]))
               for name, t in times.items()}
        print(f"  {algo:6} {len(tensors)} tensors, {size / 1e6:.2f} MB: new {med['new'][0] * 1e3:6.2f} ms CPU "
              f"({med['new'][1] * 1e3:6.2f} wall), old {med['old'][0] * 1e3:6.2f} ms CPU ({med['old'][1] * 1e3:6.2f} "
              f"wall); old/new CPU {med['old'][0] / med['new'][0]:.2f}x; same tensors loaded back: {same}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
