"""The Ray launcher against the local one: the same run, started by each.

    python bench/bench_ray.py [--rounds 40] [--nodes 3] [--data DIR]
    python bench/bench_ray.py --scale [--silos 200] [--nodes 4] [--rounds 2]

Default: the 11-silo Gaia ring run (CDL-DFL, 64 px synthetic frames) with ``--launcher local``
and with ``--launcher ray`` on a ``--nodes``-node ``ray.cluster_utils.Cluster`` on this host
(started before either run, so neither pays for it). From each run's own records: start-up,
launch to round 0 done by every silo (the silos' ``end_ns``), and the mean round, the time
between successive rounds' last silo, with the CPU seconds a round of the run's own processes,
the launcher and Ray's (sampled 4 times a second). Last line:
``ray start-up X.XXx local, round Y.YYx local`` (goal: <= 2.0x and <= 1.10x).

``--scale``: one ``random:N`` run at 64 px on the Ray cluster, sampling once a second the PSS
of every process this bench started (the cluster's GCS, raylets and workers, the node agents'
fork servers and silos, the driver): peak total PSS (goal <= 16 GB) and first round, launch to
round 0 done by every silo (goal <= 120 s). The ray extra is needed (pip install 'fedcdl[ray]').
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
GB = 1e9


def start_cluster(nodes: int, cpus_per_node: int):
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": cpus_per_node, "include_dashboard": False})
    for _ in range(nodes - 1):
        cluster.add_node(num_cpus=cpus_per_node)
    cluster.wait_for_nodes()
    return cluster


def silo_ends(run_dir: Path) -> dict[int, list[int]]:
    """round -> every silo's end_ns of that round, from the records."""
    ends: dict[int, list[int]] = {}
    for path in (run_dir / "records").glob("silo-*.jsonl"):
        for line in path.read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                ends.setdefault(int(row["round"]), []).append(int(row["end_ns"]))
    return ends


def timings(run_dir: Path, launched_ns: int) -> dict[str, float]:
    """Start-up (launch to round 0 done by every silo) and the mean round, in s."""
    ends = silo_ends(run_dir)
    last = [max(ends[k]) for k in sorted(ends)]
    rounds = [(b - a) / 1e9 for a, b in zip(last, last[1:])]
    return {"startup_s": (last[0] - launched_ns) / 1e9, "round_s": sum(rounds) / len(rounds) if rounds else float("nan"),
            "rounds": len(last)}


def run_fedcdl(args: list[str], out: Path, timeout_s: float) -> tuple[int, int, str]:
    """``fedcdl run ARGS --out OUT``; (exit status, launch time in ns, output tail)."""
    env = dict(os.environ, FEDCDL_PLOTS="0")
    launched = time.time_ns()
    done = subprocess.run([sys.executable, "-m", "fedcdl", "run", *args, "--out", str(out)], env=env,
                          capture_output=True, text=True, timeout=timeout_s)
    return done.returncode, launched, (done.stdout + done.stderr)[-3000:]


def category(cmdline: str) -> str | None:
    """Whose CPU a process's is: the run's own processes (the fork servers and the silos and
    coordinator forked from them keep the server's command line), the launcher (the driver),
    or Ray (GCS, raylets, the node agents' workers, its helpers); None: not this bench's."""
    if "fedcdl.launch.forkserver" in cmdline or "fedcdl silo" in cmdline or "fedcdl coordinator" in cmdline:
        return "run"
    if "fedcdl run" in cmdline:
        return "launcher"
    if "/ray/" in cmdline or "raylet" in cmdline or "gcs_server" in cmdline or "default_worker" in cmdline:
        return "ray"
    return None


class CpuSampler:
    """CPU seconds used so far by each category of process, sampled every ``every_s``; the
    per-round CPU of each is read off the samples between two instants."""

    def __init__(self, every_s: float = 0.25) -> None:
        self.every_s = every_s
        self.samples: list[tuple[int, dict[str, float]]] = []  # (time_ns, category -> CPU s so far)
        self._seen: dict[int, tuple[str, float]] = {}  # pid -> (category, CPU s last seen): exits keep theirs
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        me = os.getpid()
        while not self._stop.wait(self.every_s):
            for proc in psutil.process_iter(["cmdline"]):
                if proc.pid == me:
                    continue
                try:
                    kind = category(" ".join(proc.info["cmdline"] or []))
                    if kind is not None:
                        times = proc.cpu_times()
                        self._seen[proc.pid] = (kind, times.user + times.system)
                except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                    pass
            totals: dict[str, float] = {}
            for kind, cpu in self._seen.values():
                totals[kind] = totals.get(kind, 0.0) + cpu
            self.samples.append((time.time_ns(), totals))

    def __enter__(self) -> "CpuSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def between(self, start_ns: int, end_ns: int) -> dict[str, float]:
        """CPU s each category used between two instants (the nearest samples)."""
        def at(t: int) -> dict[str, float]:
            return min(self.samples, key=lambda s: abs(s[0] - t))[1] if self.samples else {}
        a, b = at(start_ns), at(end_ns)
        return {k: round(b.get(k, 0.0) - a.get(k, 0.0), 3) for k in sorted(set(a) | set(b))}


def round_window(run_dir: Path) -> tuple[int, int, int]:
    """(first measured round's end, last round's end, rounds between), ns: the mean round's span."""
    ends = silo_ends(run_dir)
    last = [max(ends[k]) for k in sorted(ends)]
    return last[0], last[-1], len(last) - 1


def tree_pss(root: psutil.Process) -> int:
    from bench_scale import pss_of, tree

    return sum(pss_of(tree(root)).values())


def compare(args: argparse.Namespace, work: Path) -> int:
    from fedcdl.learn.data import synthesize

    data = args.data or work / "gaia11"
    if not Path(data).exists():
        synthesize(data, silos=11, per_silo=48, seed=0, image_size=args.image_size, test_size=64, val_fraction=0.25)
    common = ["--mode", "dfl", "--algo", "cdl", "--topology", "gaia", "--overlay", "ring", "--rounds", str(args.rounds),
              "--seed", "0", "--batch-size", "8", "--data", str(data), "--bus", "zenoh"]
    began = time.monotonic()
    cluster = start_cluster(args.nodes, args.cpus_per_node)
    print(f"{args.nodes}-node Ray cluster up in {time.monotonic() - began:.1f} s at {cluster.address}", flush=True)
    results = {}
    try:
        for launcher in ("local", "ray"):
            extra = ["--launcher", "ray", "--ray-address", cluster.address] if launcher == "ray" else []
            out = work / launcher
            with CpuSampler() as cpu:
                code, launched, tail = run_fedcdl(common + extra, out, args.timeout)
            if code != 0:
                print(f"{launcher}: exit {code}\n{tail}")
                return 1
            results[launcher] = timings(out, launched)
            start_ns, end_ns, spans = round_window(out)
            per_round = {k: round(v / spans, 4) for k, v in cpu.between(start_ns, end_ns).items()} if spans else {}
            results[launcher]["cpu_s_per_round"] = per_round  # where the round's CPU went, by whose process
            print(f"{launcher}: start-up {results[launcher]['startup_s']:.2f} s, mean round "
                  f"{results[launcher]['round_s']:.3f} s over {results[launcher]['rounds']} rounds; CPU s a round: "
                  + ", ".join(f"{k} {v:.3f}" for k, v in per_round.items()), flush=True)
            if launcher == "ray" and (out / "placement.json").exists():
                steps = json.loads((out / "placement.json").read_text()).get("startup_s", {})
                results["ray"]["startup_steps_s"] = steps  # where the launcher's own start-up went
                print("ray: start-up steps " + ", ".join(f"{k} {v:.2f} s" for k, v in steps.items()), flush=True)
    finally:
        cluster.shutdown()
    same = json.loads((work / "local" / "summary.json").read_text())["backbone_hashes"] == \
        json.loads((work / "ray" / "summary.json").read_text())["backbone_hashes"]
    print(json.dumps({"machine": platform.node(), "cpus": os.cpu_count(), "nodes": args.nodes,
                      "rounds": args.rounds, "image_size": args.image_size, "same_hashes": same, **results}))
    print(f"ray start-up {results['ray']['startup_s'] / results['local']['startup_s']:.2f}x local, "
          f"round {results['ray']['round_s'] / results['local']['round_s']:.2f}x local")
    return 0


def scale(args: argparse.Namespace, work: Path) -> int:
    from fedcdl.learn.data import synthesize

    data = args.data or work / f"random{args.silos}"
    if not Path(data).exists():
        synthesize(data, silos=args.silos, per_silo=24, seed=0, image_size=args.image_size, test_size=64,
                   val_fraction=0.25)
    me = psutil.Process()
    peak = {"pss": 0}
    stop = threading.Event()

    from bench_scale import PSS_EVERY_S  # a PSS sample of 200 processes costs the kernel seconds of CPU

    def sample() -> None:
        while not stop.wait(PSS_EVERY_S):
            peak["pss"] = max(peak["pss"], tree_pss(me))

    began = time.monotonic()
    cluster = start_cluster(args.nodes, args.cpus_per_node)
    print(f"{args.nodes}-node Ray cluster up in {time.monotonic() - began:.1f} s", flush=True)
    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        out = work / "scale"
        code, launched, tail = run_fedcdl(
            ["--mode", "dfl", "--algo", "cdl", "--topology", f"random:{args.silos}", "--overlay", "ring",
             "--rounds", str(args.rounds), "--seed", "0", "--batch-size", "8", "--data", str(data), "--bus", "zenoh",
             "--launcher", "ray", "--ray-address", cluster.address], out, args.timeout)
        wall_s = (time.time_ns() - launched) / 1e9
    finally:
        stop.set()
        sampler.join()
        cluster.shutdown()
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    result = {"silos": args.silos, "nodes": args.nodes, "exit": code, "status": summary.get("status"),
              "backbone_hashes": len(summary.get("backbone_hashes", {})),  # every silo's: the run directory whole
              "peak_total_pss_gb": round(peak["pss"] / GB, 2), "wall_s": round(wall_s, 1),
              "first_round_s": round(timings(out, launched)["startup_s"], 1) if silo_ends(out) else None}
    print(json.dumps(result))
    if code != 0:
        print(tail)
        kept = Path(tempfile.gettempdir()) / f"bench-ray-scale-{time.strftime('%Y%m%d-%H%M%S')}"
        shutil.copytree(out, kept, ignore=shutil.ignore_patterns("backbones", "checkpoints"))
        print(f"the run directory, kept for its logs and records (no weights): {kept}")
    print(f"ray {args.silos} silos on {args.nodes} nodes: peak PSS {result['peak_total_pss_gb']} GB, "
          f"first round {result['first_round_s']} s, {result['backbone_hashes']} backbone hashes in summary.json")
    return 0 if code == 0 else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=40, help="rounds a run [default: 40: fewer do not resolve 10 %%; --scale 2]")
    parser.add_argument("--nodes", type=int, default=None, help="Ray nodes [default: 3, --scale 4]")
    parser.add_argument("--cpus-per-node", type=int, default=4, help="each node's CPUs, as Ray counts them")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--data", type=Path, default=None, help="dataset cache [default: a synthetic one, made here]")
    parser.add_argument("--scale", action="store_true", help="one random:N run on the cluster, with peak PSS")
    parser.add_argument("--silos", type=int, default=200, help="--scale: silos")
    parser.add_argument("--timeout", type=float, default=1800.0, help="longest a run may take, s")
    args = parser.parse_args()
    if args.scale and args.rounds == 40:
        args.rounds = 2
    args.nodes = args.nodes or (4 if args.scale else 3)
    with tempfile.TemporaryDirectory(prefix="bench-ray-") as work:
        return scale(args, Path(work)) if args.scale else compare(args, Path(work))


if __name__ == "__main__":
    sys.exit(main())
