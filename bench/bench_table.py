"""Experiments per hour: a fixed slice of a results table run by one `fedcdl table` process and
by ``--jobs N`` processes sharing out its rows, one after the other in this one run.

    python bench/bench_table.py [--file experiments/methods.toml] [--rows dronet,fedavg,fedbn,moon-dfl]
                                [--seeds 100,101] [--scale small] [--jobs 2]

Both passes run the same (row, seed) runs into fresh folders (the datasets are built first, so
neither pays for them), and their summaries must agree: same backbone hashes, run by run. Last
line: ``table runs per hour jobs=N X.XXx jobs=1`` (goal: >= 1.5x on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_pass(args: argparse.Namespace, out: Path, jobs: int) -> float:
    command = [sys.executable, "-m", "fedcdl", "table", str(args.file), "--scale", args.scale, "--seeds", args.seeds,
               "--only", args.rows, "--out", str(out), "--jobs", str(jobs)]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "COLUMNS": "200"})
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"jobs={jobs}: exit {done.returncode}\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    return wall


def hashes(out: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text())["backbone_hashes"] for p in sorted(out.rglob("summary.json"))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--file", type=Path, default=ROOT / "experiments" / "methods.toml")
    parser.add_argument("--rows", default="dronet,fedavg,fedbn,moon-dfl")
    parser.add_argument("--seeds", default="100,101")
    parser.add_argument("--scale", default="small")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-table-") as work:
        work = Path(work)
        warm = work / "warm"  # builds the datasets into the cache, runs one row: neither pass pays for start-up
        run_pass(argparse.Namespace(**{**vars(args), "seeds": "999", "rows": args.rows.split(",")[0]}), warm, 1)
        walls = {1: run_pass(args, work / "jobs1", 1), args.jobs: run_pass(args, work / f"jobs{args.jobs}", args.jobs)}
        one, many = hashes(work / "jobs1"), hashes(work / f"jobs{args.jobs}")
    runs = len(one)
    if not runs or one != many:
        print(f"the passes disagree: {runs} runs alone, {len(many)} with --jobs {args.jobs}, same hashes {one == many}")
        return 1
    per_hour = {jobs: runs / wall * 3600 for jobs, wall in walls.items()}
    print(json.dumps({"machine": platform.node(), "cpus": os.cpu_count(), "file": str(args.file), "rows": args.rows,
                      "seeds": args.seeds, "scale": args.scale, "runs": runs, "same_hashes": True,
                      "wall_s": {str(k): round(v, 1) for k, v in walls.items()},
                      "runs_per_hour": {str(k): round(v, 1) for k, v in per_hour.items()}}))
    print(f"table runs per hour jobs={args.jobs} {per_hour[args.jobs] / per_hour[1]:.2f}x jobs=1")
    return 0


if __name__ == "__main__":
    sys.exit(main())
