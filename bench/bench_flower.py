"""Flower, back to back: the same FedAvg round in fedcdl over Zenoh and in Flower's simulation runtime.

    python bench/bench_flower.py [--rounds 20] [--data DIR] [--flower-python /work/flower-venv/bin/python]

Flower is an optional extra, never a fedcdl dependency: it lives in a virtual environment of its
own, outside the repository, made once with

    python3 -m venv /work/flower-venv
    /work/flower-venv/bin/pip install "torch==2.13.0"              # the CPU wheel first: a bare torch pulls CUDA
    /work/flower-venv/bin/pip install "flwr[simulation]==1.42.0"   # Ray comes with it
    /work/flower-venv/bin/pip install tomli-w opencv-python-headless   # what learn.learner / learn.data import
    /work/flower-venv/bin/pip install --no-deps -e .                    # fedcdl itself, for its model, step and data

The Flower side imports fedcdl's model, step and data (learn.learner, learn.data, learn.evaluate,
runtime.settings: none of them touches Zenoh, proto/ or the coordinator), so both frameworks run
the same ResNet-8 (DroNet) at 200x200, the same :class:`learn.learner.LocalLearner` step (algo
``plain``, Adam 1e-3, batch 32, u = 1) on the same silo train splits; only the framework differs.

The phases, one after the other in this one run, all on the same machine:

1. plain A, twice: the same 11 clients' steps with no framework (bench_overhead.plain, algo
   ``plain``): one process per core, each owning every ``workers``-th client's LocalLearner, one
   step per client per round. The *ideal* round is the balanced one: the sum of the workers'
   step time / workers (perfect scheduling of the same steps on these cores). Once with freed
   memory kept for the next step (``runtime.allocator.keep_freed_memory``, what every fedcdl
   process that steps does) and once with the system allocator's defaults (what any other
   PyTorch process does, Flower's workers included): glibc's defaults fault a step's large
   activations back in every step. Then (``--per-silo-ideal``, on by default) the same steps in
   one plain process a silo, 11 processes time-sliced on the cores as fedcdl's silos are, memory
   kept: what a process per silo costs before any framework (its round: the last process to
   finish). Every worker builds its learners first and they start together (a barrier).
2. fedcdl: ``fedcdl run --mode sfl --algo plain --bus zenoh --topology gaia --rounds R
   --batch-size 32 --local-steps 1 --eval-every R`` (11 silo processes + the coordinator, fedcdl's
   defaults otherwise). Round k ends when the last silo has published its round-k update.
3. Flower: ``flwr.simulation.run_simulation`` (Ray backend) with 11 virtual SuperNodes, the
   Message-API ``FedAvg`` (fraction_train 1.0, no client-side evaluation), client resources
   ``num_cpus=1`` (so two ClientApps run at once on two cores), the global model scored on the
   test split only after the last round (as fedcdl's ``--eval-every R``). Client ``i`` trains on
   silo ``i``'s train split (``partition-id``); each Ray worker keeps the LocalLearner of every
   client it has run (model, Adam moments, sampler), as a fedcdl silo keeps its own -- a Flower
   client that a different worker picks up in a later round continues from that worker's copy,
   so the steps cost the same but are not bit-identical to fedcdl's. Round k ends when the
   server's strategy has aggregated round k (the centralised-evaluation hook it calls next).
   It runs under ``--flower-python`` as a child (``--flower-side``), its stamps back as JSON.
   ``--flower-allocator kept`` gives Flower's workers fedcdl's allocator setting (default
   ``system``: Flower as it comes).
4. plain B: as 1, in the reverse order.

Round time: each round's end minus the previous one's, over rounds 2..R-1 (fedcdl numbering;
``--first``): round 0 holds the start, and fedcdl's round 1 also waits for its coordinator's
evaluation of global model 1 (the coordinator always scores round 0, the first point of the
learning curve: 256 test frames and every silo's validation frames, about 3 s here), work Flower's
run does not do; the result also gives both frameworks' means from round 1. Overhead ratio: mean
round / mean ideal round (A and B pooled) with the framework's own allocator setting; the result
also gives each against both ideals.
Start-up: launch of the run's command to the end of round 0. Peak memory: the largest sum of
PSS over the launched process tree (psutil, sampled every 5 s, as bench_scale does: each
sample costs the kernel a walk of every mapped page; Ray's GCS, raylet and workers are
descendants of the Flower driver); this process's own CPU while it watched is reported as
the sampler's. CPU a round: every process's
CPU time (psutil, same samples) by role, between the samples bracketing the measured rounds.
``--fedcdl-extra`` adds arguments to the fedcdl run (the default is its defaults); each ``--variant
NAME=ARGS`` is another fedcdl run, and with variants fedcdl runs default, variants, variants
reversed, default again, so that each variant is also given against the default over both runs
of each (a run's place in the sitting alone moved its round by up to 23 % on these VMs). Target (issue 18): fedcdl's round
at most 0.90x Flower's, and its overhead ratio below Flower's.

Writes ``<out-dir>/bench_flower.result.json`` (default /tmp/fedcdl-bench/); the data cache is
made first if missing (``fedcdl data synth --preset small --silos 11 --out DIR``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH = Path(__file__).resolve().parent
for _path in (str(ROOT), str(BENCH)):
    if _path not in sys.path:
        sys.path.insert(0, _path)

SILOS = 11
GB = 1e9


# -- the Flower side (runs under --flower-python; imported as module bench_flower there so that
#    Ray workers unpickle the ClientApp's functions by reference) -------------------------------
_LEARNERS: dict = {}


def _learner(data: str, partition: int, rounds: int, seed: int, allocator: str = "system"):
    """This worker process's LocalLearner of client ``partition`` (built on first use)."""
    key = (data, partition)
    if key not in _LEARNERS:
        from fedcdl.runtime.allocator import use_allocator
        from fedcdl.runtime.settings import RunConfig
        from fedcdl.learn.data import open_dataset
        from fedcdl.learn.learner import LocalLearner, configure_torch

        configure_torch()
        use_allocator(allocator)  # "system" by default: Flower as it comes
        dataset = open_dataset(data)
        config = RunConfig(mode="sfl", algo="plain", silos=SILOS, rounds=rounds, seed=seed, data=data)
        _LEARNERS[key] = LocalLearner(config, dataset.train(partition), dataset.image_size, partition)
    return _LEARNERS[key]


def flower_train(msg, context):
    """The ClientApp's train: load the global model, u local steps, reply with the weights."""
    from flwr.app import ArrayRecord, Message, MetricRecord, RecordDict
    from fedcdl.learn.learner import exchanged_names

    cfg = msg.content["config"]
    learner = _learner(str(cfg["data"]), int(context.node_config["partition-id"]), int(cfg["rounds"]),
                       int(cfg["seed"]), str(cfg["allocator"]))
    names = exchanged_names(learner.backbone)
    t0 = time.perf_counter()
    learner.load_backbone(dict(zip(names, msg.content["arrays"].to_numpy_ndarrays())))
    t1, c1 = time.perf_counter(), time.process_time()
    learner.train_round(int(cfg["server-round"]) - 1)
    t2, c2 = time.perf_counter(), time.process_time()
    state = learner.backbone_arrays()
    arrays = ArrayRecord([state[n] for n in names])
    # the client's own split of its time (means over the round's clients reach the server as
    # FedAvg's aggregated train metrics; every client holds the same number of frames)
    metrics = {"num-examples": int(learner.samples), "t_load": t1 - t0, "t_train": t2 - t1,
               "t_train_cpu": c2 - c1, "t_pack": time.perf_counter() - t2}
    return Message(RecordDict({"arrays": arrays, "metrics": MetricRecord(metrics)}), reply_to=msg)


def _client_app():
    from flwr.clientapp import ClientApp

    app = ClientApp()
    app.train()(flower_train)
    return app


def flower_side(data: str, rounds: int, seed: int, result_path: Path, allocator: str = "system") -> int:
    """Run the FedAvg simulation; write the per-round stamps and the final score to ``result_path``."""
    import flwr
    import ray
    from flwr.app import ArrayRecord, ConfigRecord, MetricRecord
    from flwr.serverapp import ServerApp
    from flwr.serverapp.strategy import FedAvg
    from flwr.simulation import run_simulation

    from fedcdl.runtime.settings import RunConfig
    from fedcdl.learn.data import open_dataset
    from fedcdl.learn.evaluate import evaluate_state
    from fedcdl.learn.learner import configure_torch, exchanged_names, init_model, model_recipe, state_arrays

    configure_torch()
    imported_ns = time.time_ns()
    config = RunConfig(mode="sfl", algo="plain", silos=SILOS, rounds=rounds, seed=seed, data=data)
    dataset = open_dataset(data)
    model = init_model(config.model, dataset.image_size, seed, model_recipe(config.train))
    names = exchanged_names(model)
    initial = state_arrays(model)
    stamps: dict[int, int] = {}
    final: dict = {}

    def evaluate_fn(server_round: int, arrays) -> MetricRecord | None:
        stamps[server_round] = time.time_ns()  # strategy.start calls this right after round's aggregation
        if server_round == rounds:
            scores = evaluate_state(model, dict(zip(names, arrays.to_numpy_ndarrays())), dataset.test())
            final.update(scores.as_dict())
            final["eval_s"] = (time.time_ns() - stamps[server_round]) / 1e9
            return MetricRecord({"rmse": float(scores.rmse)})
        return None

    server = ServerApp()

    client_means: dict = {}

    @server.main()
    def main(grid, context) -> None:
        strategy = FedAvg(fraction_train=1.0, fraction_evaluate=0.0, min_train_nodes=SILOS,
                          min_available_nodes=SILOS)
        outcome = strategy.start(grid=grid, initial_arrays=ArrayRecord([initial[n] for n in names]), num_rounds=rounds,
                       train_config=ConfigRecord({"data": data, "rounds": rounds, "seed": seed,
                                                           "allocator": allocator}),
                       evaluate_fn=evaluate_fn)
        for key in ("t_load", "t_train", "t_train_cpu", "t_pack"):
            values = [float(m[key]) for k, m in outcome.train_metrics_clientapp.items() if k >= 2 and key in m]
            client_means[key] = statistics.mean(values) if values else None

    run_simulation(server_app=server, client_app=_client_app(), num_supernodes=SILOS,
                   backend_config={"client_resources": {"num_cpus": 1, "num_gpus": 0.0}})
    result = {"flwr": flwr.__version__, "ray": ray.__version__, "imported_ns": imported_ns,
              "stamps_ns": {str(k): v for k, v in sorted(stamps.items())}, "final": final,
              "client_means_s": client_means}
    result_path.write_text(json.dumps(result, indent=2))
    return 0 if len(stamps) == rounds + 1 else 1


# -- the measuring side (the fedcdl virtual environment) --------------------------------------
ROLE_WORDS = ("coordinator", "launch.forkserver", "log_monitor", "dashboard", "monitor.py", "default_worker")


def role_of(proc, root_pid: int) -> str:
    """What a process of a run is: launcher/driver, coordinator, forkserver, silo, raylet, ray::... ."""
    if proc.pid == root_pid:
        return "launcher"
    name = proc.name()
    if name.startswith("ray::") or name in ("raylet", "gcs_server"):
        return name
    from fedcdl.launch.forkserver import role_named

    forked = role_named(name)  # fedcdl's forked children name themselves
    if forked is not None:
        return forked
    cmdline = " ".join(proc.cmdline())
    for word in ROLE_WORDS:
        if word in cmdline:
            if word == "launch.forkserver":
                return "forkserver" if proc.ppid() == root_pid else "silo"
            return word
    return name


def watch(cmd: list[str], env: dict, log_path: Path, timeout_s: float, pss_every_s: float | None = None) -> dict:
    """Run ``cmd`` to its end, sampling its process tree: each process's CPU seconds (user +
    system) every second, summed by role (:func:`role_of`), and the PSS (peak of the sum) every
    ``pss_every_s``: a PSS sample of fedcdl's 14 processes in their shared arenas costs the kernel
    ~0.2 CPU-s (a walk of every mapped page), once a second 9 % of 2 cores taken from the run
    measured. ``sampler_cpu_s``: what this process used meanwhile."""
    import psutil

    from bench_scale import PSS_EVERY_S, pss_of, sampler_cpu, tree

    pss_every_s = PSS_EVERY_S if pss_every_s is None else pss_every_s

    launch_ns, t0 = time.time_ns(), time.monotonic()
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    root = psutil.Process(proc.pid)
    peak, peak_procs, names = 0, 0, {}
    roles: dict[int, str] = {}
    cpu_samples: list[tuple[int, dict[str, float]]] = []
    timed_out = False
    last_pss, cpu0 = -float("inf"), sampler_cpu()
    while proc.poll() is None:
        now = time.monotonic() - t0
        if now > timeout_s:
            timed_out = True
            proc.terminate()
            proc.wait(30)
            break
        procs = tree(root)
        cpu: dict[str, float] = {}
        for p in procs:
            try:
                if p.pid not in roles:
                    roles[p.pid] = role_of(p, root.pid)
                times = p.cpu_times()
                cpu[roles[p.pid]] = cpu.get(roles[p.pid], 0.0) + times.user + times.system
            except psutil.Error:
                pass
        cpu_samples.append((time.time_ns(), cpu))
        if now - last_pss >= pss_every_s:
            pss, last_pss = pss_of(procs), now
            if sum(pss.values()) > peak:
                names = {}
                for pid in pss:
                    names[roles.get(pid, "?")] = names.get(roles.get(pid, "?"), 0) + 1
            peak, peak_procs = max(peak, sum(pss.values())), max(peak_procs, len(pss))
        time.sleep(max(0.0, 1.0 - ((time.monotonic() - t0) - now)))
    return {"launch_ns": launch_ns, "wall_s": time.monotonic() - t0, "exit": proc.returncode,
            "timed_out": timed_out, "peak_pss_bytes": peak, "peak_processes": peak_procs,
            "peak_process_names": names, "cpu_samples": cpu_samples, "command": " ".join(cmd), "log": str(log_path),
            "sampler_cpu_s": sampler_cpu() - cpu0, "pss_every_s": pss_every_s}


def cpu_between(samples: list[tuple[int, dict[str, float]]], start_ns: int, end_ns: int) -> tuple[float, dict]:
    """Seconds of wall time and CPU seconds by role between the first sample at or after
    ``start_ns`` and the last at or before ``end_ns`` (processes alive throughout)."""
    inside = [s for s in samples if start_ns <= s[0] <= end_ns]
    if len(inside) < 2:
        return 0.0, {}
    (t_a, a), (t_b, b) = inside[0], inside[-1]
    return (t_b - t_a) / 1e9, {role: b[role] - a.get(role, 0.0) for role in b}


def fedcdl_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


def run_fedcdl(data: str, rounds: int, out: Path, timeout_s: float, extra: list[str] | None = None) -> dict:
    """One fedcdl run; leading ``KEY=VALUE`` words of ``extra`` (upper-case keys) go to its environment."""
    from bench_overhead import round_ends_ns, silo_records

    if out.exists():
        shutil.rmtree(out)
    cmd = [sys.executable, "-m", "fedcdl", "run", "--mode", "sfl", "--algo", "plain", "--bus", "zenoh",
           "--topology", "gaia", "--rounds", str(rounds), "--batch-size", "32", "--local-steps", "1",
           "--eval-every", str(rounds), "--data", data, "--out", str(out)]
    env = fedcdl_env()
    words = list(extra or [])
    while words and "=" in words[0] and words[0].split("=", 1)[0].isupper():
        key, value = words.pop(0).split("=", 1)
        env[key] = value
    cmd += words
    watched = watch(cmd, env, out.parent / f"bench_flower.{out.name.removeprefix('bench_flower-')}.log", timeout_s)
    if watched["exit"] != 0:
        raise RuntimeError(f"fedcdl run failed (exit {watched['exit']}), see {watched['log']}")
    rows = silo_records(out)
    ends = round_ends_ns(rows, rounds)
    coord = [json.loads(x) for x in (out / "records" / "coordinator.jsonl").read_text().splitlines() if x.strip()]
    last = next(r for r in reversed(coord) if r.get("round") == rounds - 1)
    parts = {col: statistics.mean(r[col] for rr in rows.values() for r in rr if r["round"] >= 1)
             for col in ("t_train", "t_train_cpu", "cpu_s", "t_encode", "t_publish", "t_wait", "t_mix")}
    evals = [float(r.get("t_eval") or 0.0) for r in coord if "round" in r]
    return {**watched, "round_ends_ns": ends, "final_rmse": last.get("rmse"), "silo_parts_s": parts,
            "coordinator_eval_s": evals}


def run_flower(python: str, data: str, rounds: int, seed: int, out_dir: Path, timeout_s: float,
               allocator: str = "system") -> dict:
    result_path = out_dir / "bench_flower.flower-side.json"
    result_path.unlink(missing_ok=True)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(BENCH)  # not the source tree: its fedcdl/ is the bare name, the roles come installed
    env.pop("VIRTUAL_ENV", None)
    probe = subprocess.run([python, "-c", "import fedcdl.learn.learner"], env=env, capture_output=True, text=True)
    if probe.returncode != 0:
        raise RuntimeError(f"{python} cannot import fedcdl.learn.learner: install fedcdl into it with "
                           f"`{Path(python).parent / 'pip'} install --no-deps -e {ROOT}` (this file's docstring)")
    env["RAY_DEDUP_LOGS"] = "0"
    cmd = [python, str(Path(__file__).resolve()), "--flower-side", str(result_path), "--data", data,
           "--rounds", str(rounds), "--seed", str(seed), "--flower-allocator", allocator]
    watched = watch(cmd, env, out_dir / "bench_flower.flower.log", timeout_s)
    if watched["exit"] != 0 or not result_path.exists():
        raise RuntimeError(f"Flower run failed (exit {watched['exit']}), see {watched['log']}")
    side = json.loads(result_path.read_text())
    stamps = side["stamps_ns"]
    ends = [stamps[str(k)] for k in range(1, rounds + 1)]  # Flower's round k+1 is fedcdl's round k
    return {**watched, "round_ends_ns": ends, "final_rmse": side["final"].get("rmse"), "flwr": side["flwr"],
            "ray": side["ray"], "imported_s": (side["imported_ns"] - watched["launch_ns"]) / 1e9,
            "final_eval_s": side["final"].get("eval_s"), "client_means_s": side.get("client_means_s", {})}


def per_round(ends_ns: list[int], first: int = 1) -> list[float]:
    """Seconds of rounds ``first``..R-1 from the end stamps of rounds 0..R-1."""
    return [(ends_ns[k] - ends_ns[k - 1]) / 1e9 for k in range(max(1, first), len(ends_ns))]


def framework_summary(run: dict, ideal_s: float, first: int, ideals_s: dict[str, float] | None = None) -> dict:
    """Round times, overhead against ``ideal_s`` (the ideal with this framework's allocator) and
    against each of ``ideals_s``, start-up, memory and CPU of one framework's run."""
    rounds = per_round(run["round_ends_ns"], first)
    every = per_round(run["round_ends_ns"], 1)
    span_s, cpu = cpu_between(run["cpu_samples"], run["round_ends_ns"][first - 1], run["round_ends_ns"][-1])
    per_round_cpu = {role: round(v / span_s * statistics.mean(rounds), 3) for role, v in sorted(cpu.items())
                     if v > 0} if span_s else {}
    return {"round_ms_mean": round(statistics.mean(rounds) * 1e3, 1),
            "round_ms_p50": round(statistics.median(rounds) * 1e3, 1),
            "round_ms_stdev": round(statistics.stdev(rounds) * 1e3, 1) if len(rounds) > 1 else 0.0,
            "overhead_vs_ideal": round(statistics.mean(rounds) / ideal_s, 3),
            **{f"overhead_vs_ideal_{name}": round(statistics.mean(rounds) / s, 3) for name, s in (ideals_s or {}).items()},
            "round_ms_mean_from_round_1": round(statistics.mean(every) * 1e3, 1),
            "overhead_vs_ideal_from_round_1": round(statistics.mean(every) / ideal_s, 3),
            "startup_s": round((run["round_ends_ns"][0] - run["launch_ns"]) / 1e9, 2),
            "wall_s": round(run["wall_s"], 1), "peak_pss_gb": round(run["peak_pss_bytes"] / GB, 2),
            "peak_processes": run["peak_processes"], "peak_process_names": run["peak_process_names"],
            "final_rmse": run["final_rmse"], "rounds_s": [round(x, 3) for x in every],
            "cpu_s_per_round": round(sum(per_round_cpu.values()), 3), "cpu_s_per_round_by_role": per_round_cpu,
            "cores_busy": round(sum(cpu.values()) / span_s, 2) if span_s else None,
            "sampler_cpu_s_per_s": round(run["sampler_cpu_s"] / run["wall_s"], 3) if run["wall_s"] else None}


def load_average() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "?"


def main() -> int:
    from fedcdl.runtime.allocator import ALLOCATORS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="plain-PyTorch processes")
    parser.add_argument("--data", default="/tmp/fedcdl-bench/flower-data", help="an 11-silo data cache")
    parser.add_argument("--out-dir", type=Path, default=Path("/tmp/fedcdl-bench"))
    parser.add_argument("--flower-python", default="/work/flower-venv/bin/python",
                        help="the Python of Flower's own virtual environment")
    parser.add_argument("--first", type=int, default=2,
                        help="first measured round (fedcdl numbering); 2 leaves out fedcdl's round 1, which "
                             "waits for the coordinator's round-0 evaluation")
    parser.add_argument("--timeout", type=float, default=1800.0, help="per framework run, seconds")
    parser.add_argument("--fedcdl-extra", default="",
                        help="extra arguments for fedcdl run, space separated (e.g. '--set max_concurrent_compute=2'); "
                             "the default measures fedcdl's defaults")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=ARGS",
                        help="another fedcdl run in the same sitting (e.g. 'cap2=--set max_concurrent_compute=2'); "
                             "its round and memory against Flower's are printed too. With variants, fedcdl runs "
                             "default, variants, variants reversed, default, and each variant's round is also "
                             "given against the default's over both its runs (the order alone moves a round here)")
    parser.add_argument("--flower-allocator", choices=ALLOCATORS, default="system",
                        help="Flower's workers with the system allocator's defaults (Flower's own) or with "
                             "fedcdl's kept freed memory (runtime/allocator.py), to see what that setting is worth there")
    parser.add_argument("--per-silo-ideal", action=argparse.BooleanOptionalAction, default=True,
                        help="also time one plain-PyTorch process a silo, time-sliced like fedcdl's silos "
                             "(what a process per silo costs before any framework)")
    parser.add_argument("--flower-side", type=Path, default=None, metavar="RESULT_JSON",
                        help="internal: run only the Flower simulation (under --flower-python), stamps to RESULT_JSON")
    args = parser.parse_args()
    if args.flower_side is not None:
        import bench_flower  # by its module name: Ray workers unpickle the ClientApp's functions from it

        return bench_flower.flower_side(args.data, args.rounds, args.seed, args.flower_side, args.flower_allocator)
    if not 1 <= args.first <= args.rounds - 2:
        parser.error(f"--first: 1..rounds-2 (two measured rounds at least), got {args.first} with "
                     f"--rounds {args.rounds}")
    if not Path(args.flower_python).exists():
        parser.error(f"--flower-python {args.flower_python} does not exist: make Flower's environment "
                     "first (this file's docstring)")
    from bench_overhead import plain

    args.out_dir.mkdir(parents=True, exist_ok=True)
    if not Path(args.data, "manifest.json").exists():
        print(f"making the data cache {args.data} ...", flush=True)
        subprocess.run([sys.executable, "-m", "fedcdl", "data", "synth", "--preset", "small", "--silos", str(SILOS),
                        "--out", args.data], check=True, env=fedcdl_env())
    loads = {"start": load_average()}
    # the ideal twice: with freed memory kept (as in a fedcdl silo) and with the system allocator
    # (as in any other PyTorch process, Flower's workers by default), A before and B after
    ideals = {"kept": [], "system": []}
    phases = []

    def ideal_phase(name: str, allocator: str) -> None:
        print(f"plain {name}, {allocator} ... (load {load_average()})", flush=True)
        ideals[allocator].append(plain(args.data, args.rounds, args.workers, SILOS, algo="plain", allocator=allocator))
        phases.append(f"{name}, {allocator}")

    # and one plain-PyTorch process a silo, time-sliced as fedcdl's silos are (memory kept): what a
    # process per silo costs before any framework (its round: the last process to finish)
    per_silo_ideal: list[dict] = []

    def per_silo_phase(name: str) -> None:
        if args.per_silo_ideal:
            print(f"plain {name}, one process a silo ... (load {load_average()})", flush=True)
            per_silo_ideal.append(plain(args.data, args.rounds, SILOS, SILOS, algo="plain", allocator="kept"))

    ideal_phase("A", "kept")
    ideal_phase("A", "system")
    per_silo_phase("A")
    print("fedcdl ...", flush=True)
    f = run_fedcdl(args.data, args.rounds, args.out_dir / "bench_flower-fedcdl-run", args.timeout,
                   args.fedcdl_extra.split())
    def run_variant(spec: str, again: str = "") -> tuple[str, str, dict]:
        name, _, extra = spec.partition("=")
        print(f"fedcdl, variant {name}{' again' if again else ''} ...", flush=True)
        return name, extra, run_fedcdl(args.data, args.rounds, args.out_dir / f"bench_flower-fedcdl-{name}{again}",
                                       args.timeout, extra.split())

    variants = {name: (extra, run) for name, extra, run in map(run_variant, args.variant)}
    # and back again, so that each setting has a run early and a run late in the sitting: on these
    # VMs a variant run after the default looked 2-23 % faster by its place alone (2026-12-25)
    again = {name: run for name, _, run in (run_variant(spec, "-again") for spec in reversed(args.variant))}
    f_again = None
    if args.variant:
        print("fedcdl again ...", flush=True)
        f_again = run_fedcdl(args.data, args.rounds, args.out_dir / "bench_flower-fedcdl-run-again", args.timeout,
                             args.fedcdl_extra.split())
    loads["after_fedcdl"] = load_average()
    print("Flower ...", flush=True)
    w = run_flower(args.flower_python, args.data, args.rounds, args.seed, args.out_dir, args.timeout,
                   args.flower_allocator)
    loads["after_flower"] = load_average()
    per_silo_phase("B")
    ideal_phase("B", "system")
    ideal_phase("B", "kept")
    loads["end"] = load_average()

    def ideal_of(runs: list[dict]) -> dict:
        pooled = [x for run in runs for x in run["balanced"]]
        mean = statistics.mean(pooled)
        return {"round_ms_mean": round(mean * 1e3, 1), "round_ms_p50": round(statistics.median(pooled) * 1e3, 1),
                "step_ms_mean": round(mean * args.workers / SILOS * 1e3, 1), "workers": args.workers,
                "cpu_s_per_round": round(mean * args.workers, 3),
                "A_ms": round(statistics.mean(runs[0]["balanced"]) * 1e3, 1),
                "B_ms": round(statistics.mean(runs[1]["balanced"]) * 1e3, 1),
                "slowest_worker_ms": round(statistics.mean(x for run in runs for x in run["slowest"]) * 1e3, 1),
                "mean_s": mean}

    ideal = {name: ideal_of(runs) for name, runs in ideals.items()}
    per_silo = None
    if per_silo_ideal:
        rounds_s = [x for run in per_silo_ideal for x in run["slowest"]]
        per_silo = {"round_ms_mean": round(statistics.mean(rounds_s) * 1e3, 1),
                    "A_ms": round(statistics.mean(per_silo_ideal[0]["slowest"]) * 1e3, 1),
                    "B_ms": round(statistics.mean(per_silo_ideal[-1]["slowest"]) * 1e3, 1)}
    ideals_s = {name: i.pop("mean_s") for name, i in ideal.items()}
    fed = framework_summary(f, ideals_s["kept"], args.first, ideals_s)
    flo = framework_summary(w, ideals_s[args.flower_allocator], args.first, ideals_s)
    ratio = fed["round_ms_mean"] / flo["round_ms_mean"]
    memory = fed["peak_pss_gb"] / flo["peak_pss_gb"]
    var = {name: {**framework_summary(v, ideals_s["kept"], args.first, ideals_s), "extra": extra}
           for name, (extra, v) in variants.items()}
    for v in var.values():
        v["round_ratio_fedcdl_over_flower"] = round(v["round_ms_mean"] / flo["round_ms_mean"], 3)
        v["memory_ratio_fedcdl_over_flower"] = round(v["peak_pss_gb"] / flo["peak_pss_gb"], 3)
        v["round_vs_default"] = round(v["round_ms_mean"] / fed["round_ms_mean"], 3)
    if f_again is not None:
        def both_ms(*runs: dict) -> float:
            return statistics.mean(statistics.mean(per_round(run["round_ends_ns"], args.first)) for run in runs) * 1e3

        default_ms = both_ms(f, f_again)
        for name, v in var.items():
            mine_ms = both_ms(variants[name][1], again[name])
            v["round_ms_mean_both_runs"] = round(mine_ms, 1)
            v["round_vs_default_both_runs"] = round(mine_ms / default_ms, 3)
    stamp = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor())
    result = {
        "date": stamp, "machine": f"{platform.node()}, {cpu}, {os.cpu_count()} CPUs", "load_average": loads,
        "command": "python bench/bench_flower.py " + " ".join(sys.argv[1:]),
        "setup": f"FedAvg, {SILOS} clients, DroNet (ResNet-8) 200x200, plain step, Adam 1e-3, batch 32, u=1, "
                 f"{args.rounds} rounds (rounds {args.first}..{args.rounds - 1} measured), data {args.data}",
        "ideal": ideal, "ideal_one_process_a_silo": per_silo, "phases": phases, "flower_allocator": args.flower_allocator,
        "fedcdl": {**fed, "command": f["command"], "coordinator_eval_s": [round(x, 2) for x in f["coordinator_eval_s"]], "silo_parts_ms": {k: round(v * 1e3, 1)
                                                                    for k, v in f["silo_parts_s"].items()}},
        "flower": {**flo, "flwr": w["flwr"], "ray": w["ray"], "imported_s": round(w["imported_s"], 2),
                   "final_eval_s": w["final_eval_s"], "python": args.flower_python,
                   "client_means_ms": {k: None if v is None else round(v * 1e3, 1)
                                       for k, v in w["client_means_s"].items()}},
        "round_ratio_fedcdl_over_flower": round(ratio, 3),
        "memory_ratio_fedcdl_over_flower": round(memory, 3), "variants": var,
        "targets": {"round_ratio_max": 0.90, "round_ratio_met": ratio <= 0.90,
                    "memory_ratio_max": 1.00, "memory_ratio_met": memory <= 1.00,
                    # the measure: both against the same ideal (so: the shorter round)
                    "overhead_below_flower": fed["overhead_vs_ideal_kept"] < flo["overhead_vs_ideal_kept"],
                    # each against the ideal with its own allocator: the framework work around the step
                    "overhead_below_flower_own_allocator": fed["overhead_vs_ideal"] < flo["overhead_vs_ideal"]},
    }
    path = args.out_dir / "bench_flower.result.json"
    path.write_text(json.dumps(result, indent=2))
    print(f"Flower back to back, {stamp}, {result['machine']}; {result['setup']}")
    print(f"  load average (1/5/15 min): {loads}")
    for name, i in ideal.items():
        print(f"  ideal, memory {name:6} (plain PyTorch, {args.workers} workers, balanced)  {i['round_ms_mean']:8.1f} ms a "
              f"round (A {i['A_ms']}, B {i['B_ms']}; one step {i['step_ms_mean']} ms, {i['cpu_s_per_round']:.2f} CPU s a round)")
    if per_silo:
        print(f"  ideal, one process a silo ({SILOS} plain-PyTorch processes time-sliced, memory kept)  "
              f"{per_silo['round_ms_mean']:8.1f} ms a round (A {per_silo['A_ms']}, B {per_silo['B_ms']}; the last to "
              f"finish); the {args.workers}-worker ideal's slowest worker {ideal['kept']['slowest_worker_ms']} ms")
    print(f"  (fedcdl's silos keep freed memory; Flower's workers: {args.flower_allocator}; each overhead is against "
          "the ideal with its own allocator)")
    for name, s in (("fedcdl over Zenoh", fed), (f"Flower {w['flwr']} sim", flo)):
        print(f"  {name:26} round {s['round_ms_mean']:8.1f} ms (p50 {s['round_ms_p50']:.1f}, sd {s['round_ms_stdev']:.1f})"
              f"  overhead {s['overhead_vs_ideal']:.3f}x  start-up {s['startup_s']:6.1f} s  peak PSS "
              f"{s['peak_pss_gb']:.2f} GB ({s['peak_processes']} procs)  wall {s['wall_s']} s  final RMSE "
              f"{s['final_rmse']:.4f}  (the sampler: {s['sampler_cpu_s_per_s']:.3f} CPU-s a second)")
    print(f"  from round 1 (fedcdl's round 1 includes its coordinator's round-0 evaluation, "
          f"{f['coordinator_eval_s'][0]:.2f} s): fedcdl {fed['round_ms_mean_from_round_1']:.1f} ms "
          f"({fed['overhead_vs_ideal_from_round_1']:.3f}x), Flower {flo['round_ms_mean_from_round_1']:.1f} ms "
          f"({flo['overhead_vs_ideal_from_round_1']:.3f}x)")
    for name, summ in (("fedcdl", fed), ("Flower", flo)):
        print(f"  {name} CPU s a measured round {summ['cpu_s_per_round']:.2f} ({summ['cores_busy']} cores busy): "
              + ", ".join(f"{k} {v:.3f}" for k, v in summ["cpu_s_per_round_by_role"].items()))
    print(f"  fedcdl silo means per round: " + ", ".join(f"{k} {v} ms" for k, v in result["fedcdl"]["silo_parts_ms"].items()))
    print(f"  Flower client means (its rounds 2..R = fedcdl rounds 1..R-1): " + ", ".join(f"{k} {v} ms" for k, v in
                                                            result["flower"]["client_means_ms"].items()))
    for name, v in var.items():
        print(f"  variant {name} ({v['extra']}): round {v['round_ms_mean']:.1f} ms (p50 {v['round_ms_p50']:.1f}), "
              f"{v['round_vs_default']:.3f}x the default's, {v['round_ratio_fedcdl_over_flower']:.2f}x Flower's "
              f"(both runs of each, interleaved: {v['round_ms_mean_both_runs']:.1f} ms, "
              f"{v['round_vs_default_both_runs']:.3f}x the default's); peak PSS "
              f"{v['peak_pss_gb']:.2f} GB, {v['memory_ratio_fedcdl_over_flower']:.2f}x Flower's; final RMSE {v['final_rmse']:.4f}")
    print(f"  results: {path}")
    print(f"round fedcdl {fed['round_ms_mean']:.0f} ms flower {flo['round_ms_mean']:.0f} ms ratio {ratio:.2f}x "
          f"(target <= 0.90x); memory fedcdl/flower {memory:.2f}x (target <= 1.00x); "
          f"overhead vs the kept ideal fedcdl {fed['overhead_vs_ideal_kept']:.2f}x flower "
          f"{flo['overhead_vs_ideal_kept']:.2f}x, vs its own allocator's fedcdl {fed['overhead_vs_ideal']:.2f}x "
          f"flower {flo['overhead_vs_ideal']:.2f}x"
          + (f"; fedcdl vs one plain process a silo {fed['round_ms_mean'] / per_silo['round_ms_mean']:.2f}x"
             if per_silo else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
