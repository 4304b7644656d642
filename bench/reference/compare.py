"""The parity table: the reference's runs and each fedcdl setting, mean ± sample std over seeds,
every seed's value, the CPU time /usr/bin/time measured, and each fedcdl setting's difference
from the reference with its standard error. usage: compare.py SCRATCH [ROUNDS]"""
import glob
import json
import os
import re
import sys

import numpy as np

scratch = sys.argv[1]
rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 300


def cpu_s(path: str) -> float | None:
    try:
        text = open(path).read()
    except OSError:
        return None
    user = re.search(r"User time \(seconds\): ([\d.]+)", text)
    system = re.search(r"System time \(seconds\): ([\d.]+)", text)
    return float(user.group(1)) + float(system.group(1)) if user and system else None


groups: dict[str, list[tuple[int, float, float, float | None]]] = {}
for path in sorted(glob.glob(os.path.join(scratch, "refruns", f"ref-s*-r{rounds}", f"eval_round_{rounds}.json"))):
    seed = int(re.search(r"ref-s(\d+)-r", path).group(1))
    e = json.load(open(path))
    groups.setdefault("reference ResNet-8", []).append(
        (seed, e["rmse"], e["mae"], cpu_s(os.path.join(os.path.dirname(path), "time.txt"))))
for path in sorted(glob.glob(os.path.join(scratch, "fedruns", f"*-s*-r{rounds}", "summary.json"))):
    run = os.path.basename(os.path.dirname(path))
    name, seed = re.match(rf"(.+)-s(\d+)-r{rounds}$", run).groups()
    s = json.load(open(path))
    groups.setdefault(f"fedcdl {name}", []).append(
        (int(seed), s["rmse"], s["mae"], cpu_s(os.path.join(scratch, "fedruns", run + ".time.txt"))))


def pm(values: list[float]) -> str:
    return f"{np.mean(values):.4f} ± {np.std(values, ddof=1):.4f}" if len(values) > 1 else f"{values[0]:.4f}"


print(f"| run ({rounds} rounds) | seeds | RMSE | MAE | RMSE per seed | MAE per seed | CPU min a run |")
print("|---|---|---:|---:|---|---|---:|")
for name, rows in groups.items():
    rows.sort()
    cpu = [c for *_, c in rows if c is not None]
    cpu_min = f"{np.mean(cpu) / 60:.1f}" if cpu else "-"
    print(f"| {name} | {','.join(str(r[0]) for r in rows)} | {pm([r[1] for r in rows])} | {pm([r[2] for r in rows])} | "
          f"{' / '.join(f'{r[1]:.4f}' for r in rows)} | {' / '.join(f'{r[2]:.4f}' for r in rows)} | {cpu_min} |")
# The two codes draw inits and batches differently, so a seed pairs nothing across them: compare
# means, against the seed spread of each side.
ref = groups.get("reference ResNet-8", [])
for name, rows in groups.items():
    if not name.startswith("fedcdl") or len(rows) < 2 or len(ref) < 2:
        continue
    for k, metric in ((1, "RMSE"), (2, "MAE")):
        ours, theirs = [r[k] for r in rows], [r[k] for r in ref]
        diff = np.mean(ours) - np.mean(theirs)
        se = np.sqrt(np.var(ours, ddof=1) / len(ours) + np.var(theirs, ddof=1) / len(theirs))
        print(f"{name} minus reference, {metric}: {diff:+.4f} (standard error of the difference {se:.4f}; "
              f"seed std {np.std(ours, ddof=1):.4f} ours, {np.std(theirs, ddof=1):.4f} theirs)")
