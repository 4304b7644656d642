"""Scale: many silo processes + coordinator, CDL-DFL over Zenoh on one machine.

    python bench/bench_scale.py [--rounds 20] [--data DIR] [--out RUN_DIR] [--timeout 3600]
    python bench/bench_scale.py --silos 200 --rounds 3          (random:200 underlay, 64 px)

Exodus (79 silos, 200x200) by default; ``--silos N`` other than 79 runs the synthetic
``random:N`` underlay (topologies.underlay.random_underlay) at ``--image-size`` 64 unless given.

Runs ``fedcdl run --bus zenoh --topology exodus`` (Siamese ResNet-8 at 200x200, batch 32)
as a child and samples once a second the system used memory (/proc/meminfo MemTotal -
MemAvailable, minus what was used before the launch) and every ``--pss-every`` seconds
(default 5) the PSS of every process of the run (psutil ``memory_full_info().pss``). A PSS
sample is not free: the kernel walks every page each process maps, ~1.4 CPU-s of system time
for Exodus's 82 processes in their shared arenas and ~0.2 s for Gaia's 14 (2026-12-25), so
sampled each second it took 20 % of the 2 cores from the run it measured; the result gives
what the sampler itself used (``sampler_cpu_s``). Reports: completed or not, peak total PSS, the
largest single-process PSS, the peak system used-memory delta, time from fedcdl.launch to round
0 done by every silo (target <= 60 s for Exodus, <= 90 s for 200 silos), and total wall time.
Peak target: <= 16 GB.

The data defaults to a synthetic 79-silo cache (made first if missing:
``fedcdl data synth --preset small --silos 79 --out DIR``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
GB = 1e9
PSS_EVERY_S = 5.0  # seconds between PSS samples: each costs the kernel a walk of every mapped page


def used_memory() -> int:
    info = {}
    for line in Path("/proc/meminfo").read_text().splitlines():
        key, value = line.split(":", 1)
        info[key] = int(value.split()[0]) * 1024
    return info["MemTotal"] - info["MemAvailable"]


def role_of(proc: psutil.Process, launcher_pid: int) -> str | None:
    """launcher, forkserver, coordinator or silo; None for a forked child not named yet."""
    from fedcdl.launch.forkserver import role_named

    if proc.pid == launcher_pid:
        return "launcher"
    named = role_named(proc.name())  # forked children name themselves just after the fork
    if named is not None:
        return named
    cmdline = " ".join(proc.cmdline()) + " "
    if "launch.forkserver" in cmdline and proc.ppid() == launcher_pid:
        return "forkserver"
    for role in ("silo", "coordinator"):  # exec'd (FEDCDL_LAUNCH=exec): `fedcdl silo|coordinator ...`
        if f" {role} " in cmdline:
            return role
    return None


def tree(root: psutil.Process) -> list[psutil.Process]:
    try:
        return [root] + root.children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def sampler_cpu() -> float:
    """CPU seconds (user + system) this benchmark process has used: what its sampling costs."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def pss_of(procs: list[psutil.Process]) -> dict[int, int]:
    out = {}
    for proc in procs:
        try:
            out[proc.pid] = proc.memory_full_info().pss
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            pass
    return out


def rounds_done(run_dir: Path, silos: int) -> int:
    """The newest round every silo has recorded (-1: not all have finished round 0)."""
    newest = []
    for i in range(silos):
        path = run_dir / "records" / f"silo-{i}.jsonl"
        if not path.exists():
            return -1
        lines = [line for line in path.read_text().splitlines() if line.strip()]
        if not lines:
            return -1
        try:
            newest.append(int(json.loads(lines[-1])["round"]))
        except (ValueError, KeyError):
            return -1
    return min(newest)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--topology", default=None, help="default: exodus for 79 silos, else random:N")
    parser.add_argument("--silos", type=int, default=79)
    parser.add_argument("--image-size", type=int, default=None, help="default: 200 for Exodus, else 64")
    parser.add_argument("--data", type=Path, default=None, help="default: /tmp/fedcdl-bench/<topology>-<px>-data")
    parser.add_argument("--out", type=Path, default=None, help="default: /tmp/fedcdl-bench/<topology>-<px>-run")
    parser.add_argument("--timeout", type=float, default=3600.0)
    parser.add_argument("--extra", default="", help="extra arguments for fedcdl run, space separated")
    parser.add_argument("--pss-every", type=float, default=PSS_EVERY_S, metavar="S",
                        help="seconds between PSS samples (each costs the kernel a walk of every mapped page)")
    args = parser.parse_args()
    exodus = args.silos == 79 and args.topology in (None, "exodus")
    args.topology = args.topology or ("exodus" if exodus else f"random:{args.silos}")
    args.image_size = args.image_size or (200 if exodus else 64)
    tag = f"{args.topology.replace(':', '')}-{args.image_size}"
    args.data = args.data or Path(f"/tmp/fedcdl-bench/{tag}-data")
    args.out = args.out or Path(f"/tmp/fedcdl-bench/{tag}-run")
    target_first_round_s = 60 if exodus else 90
    exe = shutil.which("fedcdl") or "fedcdl"
    if not (args.data / "manifest.json").exists():
        print(f"making the data cache {args.data} ...", flush=True)
        subprocess.run([exe, "data", "synth", "--preset", "small", "--silos", str(args.silos),
                        "--image-size", str(args.image_size), "--out", str(args.data)], check=True)
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [exe, "run", "--bus", "zenoh", "--topology", args.topology, "--rounds", str(args.rounds),
           "--data", str(args.data), "--out", str(args.out), "--batch-size", "32"] + args.extra.split()
    base_used = used_memory()
    samples = []
    first_round_s = None
    t0 = time.monotonic()
    with open(args.out.parent / "bench_scale.launcher.log", "wb") as log:
        launcher = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    root = psutil.Process(launcher.pid)
    peak = {"total_pss": 0, "max_pss": 0, "max_pss_pid": None, "used_delta": 0, "procs": 0, "roles": {}}
    roles: dict[int, str] = {}
    timed_out = False
    pss: dict[int, int] = {}
    last_pss = -float("inf")
    cpu0 = sampler_cpu()
    while launcher.poll() is None:
        now = time.monotonic() - t0
        if now > args.timeout:
            timed_out = True
            launcher.terminate()
            launcher.wait(30)
            break
        procs = tree(root)
        sampled = now - last_pss >= args.pss_every
        if sampled:
            pss, last_pss = pss_of(procs), now
        used = used_memory() - base_used
        total = sum(pss.values())
        for proc in procs:
            if proc.pid not in roles:
                try:
                    role = role_of(proc, launcher.pid)
                except psutil.Error:
                    continue
                if role is not None:  # else not named yet: look again at the next sample
                    roles[proc.pid] = role
        for pid, value in pss.items():
            role = roles.get(pid, "?")
            peak["roles"][role] = max(peak["roles"].get(role, 0), value)
        if pss:
            pid, biggest = max(pss.items(), key=lambda kv: kv[1])
            if biggest > peak["max_pss"]:
                peak["max_pss"], peak["max_pss_pid"] = biggest, pid
        peak["total_pss"] = max(peak["total_pss"], total)
        peak["used_delta"] = max(peak["used_delta"], used)
        peak["procs"] = max(peak["procs"], len(pss))
        done = rounds_done(args.out, args.silos) if args.out.exists() else -1
        if first_round_s is None and done >= 0:
            first_round_s = now
        samples.append({"t": round(now, 2), "procs": len(procs), "pss": total if sampled else None,
                        "used_delta": used, "round": done})
        time.sleep(max(0.0, 1.0 - ((time.monotonic() - t0) - now)))
    wall = time.monotonic() - t0
    sampler_cpu_s = sampler_cpu() - cpu0
    code = launcher.returncode
    done = rounds_done(args.out, args.silos) if args.out.exists() else -1
    per_round = []
    rows = {}
    for i in range(args.silos):
        path = args.out / "records" / f"silo-{i}.jsonl"
        if path.exists():
            rows[i] = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    if rows:
        for k in range(1, args.rounds):
            ends = [r["end_ns"] for rr in rows.values() for r in rr if r["round"] == k]
            prev = [r["end_ns"] for rr in rows.values() for r in rr if r["round"] == k - 1]
            if len(ends) == args.silos and len(prev) == args.silos:
                per_round.append((max(ends) - max(prev)) / 1e9)
        train = sorted(r["t_train"] for rr in rows.values() for r in rr if r["round"] > 0)
        queue = sorted(r.get("t_queue", 0.0) for rr in rows.values() for r in rr if r["round"] > 0)
    else:
        train = queue = []
    stamp = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    result = {
        "date": stamp, "machine": f"{platform.node()} {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, {psutil.virtual_memory().total / GB:.1f} GB RAM",
        "command": "python bench/bench_scale.py " + " ".join(sys.argv[1:]),
        "run_command": " ".join(cmd), "exit": code, "timed_out": timed_out,
        "completed": code == 0 and done == args.rounds - 1, "rounds_done": done + 1,
        "wall_s": round(wall, 1), "first_round_s": None if first_round_s is None else round(first_round_s, 1),
        "peak_total_pss_gb": round(peak["total_pss"] / GB, 2), "peak_max_process_pss_mb": round(peak["max_pss"] / 1e6, 1),
        "peak_processes": peak["procs"],
        "peak_pss_mb_by_role": {k: round(v / 1e6, 1) for k, v in peak["roles"].items()},
        "biggest_role": roles.get(peak["max_pss_pid"]), "peak_used_delta_gb": round(peak["used_delta"] / GB, 2),
        "round_s_mean": round(sum(per_round) / len(per_round), 2) if per_round else None,
        "round_s_p50": round(sorted(per_round)[len(per_round) // 2], 2) if per_round else None,
        "t_train_p50_s": round(train[len(train) // 2], 3) if train else None,
        "t_queue_p50_s": round(queue[len(queue) // 2], 3) if queue else None,
        "pss_every_s": args.pss_every, "sampler_cpu_s": round(sampler_cpu_s, 1),
    }
    (args.out.parent / "bench_scale.samples.json").write_text(json.dumps(samples))
    (args.out.parent / "bench_scale.result.json").write_text(json.dumps(result, indent=2))
    print(f"scale run, {args.topology}, {args.silos} silos at {args.image_size} px, {stamp}, {result['machine']}")
    for key in ("completed", "rounds_done", "exit", "wall_s", "first_round_s", "peak_total_pss_gb",
                "peak_max_process_pss_mb", "biggest_role", "peak_pss_mb_by_role", "peak_processes", "peak_used_delta_gb", "round_s_mean", "round_s_p50",
                "t_train_p50_s", "t_queue_p50_s", "pss_every_s", "sampler_cpu_s"):
        print(f"  {key:24} {result[key]}")
    print(f"targets: peak total PSS <= 16 GB, first round <= {target_first_round_s} s after launch")
    print(f"rerun: {result['command']}")
    return 0 if result["completed"] else 1


if __name__ == "__main__":
    sys.exit(main())
