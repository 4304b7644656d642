"""Launch a Zenoh run on a Ray cluster: `fedcdl run --launcher ray [--ray-address ADDRESS]`.

Ray places the run; the run itself is the same processes as a local one. A placement group
reserves one bundle (the process's CPU share) per process, coordinator first, spread over
the nodes (``SPREAD``); on each node that got bundles one :class:`NodeAgent` actor starts
that node's processes through ``launch.forkserver`` (one OS process per silo, each its own
Zenoh session, forked from one interpreter per node) in a node-local copy of the run
directory. Every process listens on its node's address on a port the agent found free, and
connects to its in-neighbours' endpoints, written into ``[bus] endpoints`` before anyone
starts: no multicast, the same signed frames and run secret as a local run.

The run directory stays whole on the driver's host without a shared file system: the
agents stream the records as they grow (the driver's progress and failure handling read
them), and at the end each agent sends its node's records, logs, backbones and checkpoints
back as one tar archive; the driver then writes every silo's backbone hash into
records/run.json and the summary. ``placement.json`` says which process ran on which node.

Faults keep their meaning: an agent that stops answering (its node died) takes its
processes with it, and they are failed ``node lost`` as killed silos are (the coordinator
is told through records/failures.json and the run goes on, ``degraded``); a signal to the
driver, or the Ray job ending, stops every process (the agents' children die with them).
This is the only module that imports ray (``pip install 'fedcdl[ray]'``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import shutil
import signal
import socket
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from fedcdl.runtime.records import read_jsonl
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.session import exit_reason
from fedcdl.runtime.settings import ConfigError, RunConfig
from fedcdl.runtime.slots import many_per_core
from fedcdl.runtime.storage import atomic_write_bytes, atomic_write_json

STRATEGY = "SPREAD"          # Ray's placement strategy for the run's bundles
CONNECT_TIMEOUT_S = 120.0   # joining the cluster (a dead address is retried by Ray for ever)
PLACE_TIMEOUT_S = 120.0      # the placement group must be placed within this
CALL_TIMEOUT_S = 60.0        # an agent that does not answer a call within this is lost (its node with it)
COLLECT_TIMEOUT_S = 300.0    # the end: one node's archive must be packed within this
COLLECT_CHUNK_BYTES = 16 << 20  # the archive comes back in pieces this size, one node at a time
STREAM_CHUNK_BYTES = 4 << 20  # the most of one records file a poll sends
NODE_LOST = "node lost"
WORKDIR_ENV = "FEDCDL_RAY_WORKDIR"  # where agents put their node-local run directories (default: the temp dir)
KEPT_ON_DRIVER = ("config.toml", "secret", "resume.json", "records/failures.json", "summary.json")


def tar_bytes(root: Path, names: list[str] | None = None, skip: tuple[str, ...] = ()) -> bytes:
    """The files under ``root`` (or only ``names``, relative paths) as an uncompressed tar."""
    buffer = io.BytesIO()
    _tar_into(buffer, root, names, skip)
    return buffer.getvalue()


def _tar_into(fileobj: Any, root: Path, names: list[str] | None = None, skip: tuple[str, ...] = ()) -> None:
    with tarfile.open(fileobj=fileobj, mode="w") as tar:
        paths = [root / n for n in names] if names is not None else sorted(p for p in root.rglob("*") if p.is_file())
        for path in paths:
            rel = path.relative_to(root).as_posix()
            if path.is_file() and not rel.startswith(skip) and rel not in skip:
                tar.add(path, arcname=rel, recursive=False)


def untar_bytes(data: bytes, root: Path) -> list[str]:
    """Unpack a tar made by :func:`tar_bytes` under ``root``: plain files only, no absolute
    paths and no ``..`` (the 'data' filter); each file written whole, then renamed into place."""
    return untar_file(io.BytesIO(data), root)


def untar_file(fileobj: Any, root: Path) -> list[str]:
    """:func:`untar_bytes` from an open file."""
    written = []
    with tarfile.open(fileobj=fileobj, mode="r") as tar:
        for member in tar.getmembers():
            member = tarfile.data_filter(member, str(root))
            if not member.isfile():
                continue
            source = tar.extractfile(member)
            assert source is not None
            mode = 0o600 if member.name == "secret" else 0o644
            atomic_write_bytes(root / member.name, source.read(), mode=mode)
            written.append(member.name)
    return written


def dataset_manifest(path: Path) -> list[list[Any]]:
    """What a dataset cache holds, cheaply: each file's relative path and size."""
    return sorted([p.relative_to(path).as_posix(), p.stat().st_size] for p in path.rglob("*") if p.is_file())


class NodeAgent:
    """One node's part of a run (a Ray actor, started by the driver): a node-local run
    directory, the node's processes under a fork server, and its files on request.

    Plain Python without Ray, so its file handling is testable on its own; the driver wraps
    it with ``ray.remote``. Every method runs on the actor's main thread (one call at a time),
    the thread the fork server's death signal is tied to."""

    def __init__(self, run_id: str) -> None:
        base = os.environ.get(WORKDIR_ENV) or tempfile.gettempdir()
        Path(base).mkdir(parents=True, exist_ok=True)
        self.root = Path(tempfile.mkdtemp(prefix=f"fedcdl-{run_id}-", dir=base))
        self.layout = RunDir(self.root)
        self.children: Any = None
        self.held = False  # a warm fork server waits for release()
        self.sent: dict[str, tuple[int, int]] = {}  # records file -> (inode, bytes the driver has)

    def facts(self) -> dict[str, Any]:
        import ray

        node_id = ray.get_runtime_context().get_node_id()
        cpus = next((n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n["NodeID"] == node_id), 0.0)
        return {"node_id": node_id, "ip": ray.util.get_node_ip_address(), "cpus": cpus,
                "hostname": socket.gethostname(), "agent_pid": os.getpid(), "workdir": str(self.root)}

    def free_ports(self, ip: str, count: int) -> list[int]:
        """``count`` distinct TCP ports free on ``ip`` right now (all held open while picked)."""
        held = []
        try:
            for _ in range(count):
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                sock.bind((ip, 0))
                held.append(sock)
            return [sock.getsockname()[1] for sock in held]
        finally:
            for sock in held:
                sock.close()

    def has_dataset(self, path: str, manifest: list[list[Any]]) -> bool:
        """Whether this node holds the run's dataset at ``path`` already (same files, same sizes)."""
        where = Path(path)
        return where.is_dir() and dataset_manifest(where) == manifest

    def receive(self, files: bytes, dataset: bytes | None = None) -> None:
        """The run's files (config, secret, a resume's checkpoints and records); with
        ``dataset``, the dataset too, unpacked here and named in this node's config.toml."""
        for name in untar_bytes(files, self.root):
            if name.startswith("records/"):  # the driver has these bytes already
                info = (self.root / name).stat()
                self.sent[name] = (info.st_ino, info.st_size)
        if dataset is not None:
            target = self.root / "dataset"
            untar_bytes(dataset, target)
            config = RunConfig.load(self.layout.config).replace(data=str(target))
            config.save(self.layout.config)

    def start(self, silo_ids: list[int], coordinator: bool, resume: bool, suffix: str, tag: str,
              cpus: int, nice: int | None = None) -> dict[str, int]:
        """Start this node's processes (the coordinator first, if it is here); their pids.
        ``tag`` names this node's fork server log (every node has one); ``cpus``: the node's
        CPUs as Ray counts them; ``nice``: the niceness they run at (the driver's: Ray starts
        its workers, this agent among them, at 15, which the silos would inherit). Many silos
        a CPU (Exodus on a few nodes): as on one machine, at most ``cpus`` of them compute at
        once (unless the run sets its own cap), without Zenoh shared memory, with glibc
        handing freed memory back."""
        from fedcdl.launch.launcher import Children, child_command, child_environment, forking_wanted

        config = RunConfig.load(self.layout.config)
        crowded = many_per_core(len(silo_ids), max(1, cpus))
        if crowded:
            config = config.replace(max_concurrent_compute=config.max_concurrent_compute or max(1, cpus),
                                    bus=dataclasses.replace(config.bus, shared_memory=False)).validate()
            config.save(self.layout.config)
        self.layout.create()
        if not self.layout.failures.exists():
            atomic_write_json(self.layout.failures, {})
        env = child_environment(config)
        if crowded:
            env.setdefault("MALLOC_MMAP_THRESHOLD_", str(2**20))
            env.setdefault("MALLOC_ARENA_MAX", "2")
        self.children = Children(nice=nice)
        count = len(silo_ids) + (1 if coordinator else 0)
        if forking_wanted(count):
            self.children.start_forked(silo_ids, self.root, self.layout.logs / f"forkserver-{tag}{suffix}.log", env,
                                       resume=resume, suffix=suffix, coordinator=coordinator, hold=True)
            self.held = True
        else:
            if coordinator:
                self.children.start("coordinator", child_command("coordinator", self.root, resume=resume),
                                    self.layout.logs / f"coordinator{suffix}.log", env)
            for i in silo_ids:
                self.children.start(f"silo-{i}", child_command("silo", self.root, i, resume=resume),
                                    self.layout.logs / f"silo-{i}{suffix}.log", env)
        return self.release() if not self.held else {}

    def release(self) -> dict[str, int]:
        """Fork the warm, held processes (every node at once, when the driver says so); their pids."""
        if self.held:
            self.children.release_forked()
            self.held = False
        return {name: pid for name, pid in self.children.pids().items() if name != "forkserver"}

    def niceness(self) -> dict[str, int | None]:
        """The niceness each of this node's processes runs at (None: it is gone)."""
        out: dict[str, int | None] = {}
        for name, pid in self.children.pids().items():
            try:
                out[name] = os.getpriority(os.PRIO_PROCESS, pid)
            except OSError:
                out[name] = None
        return out

    def poll(self, failures: dict[str, Any] | None = None) -> dict[str, Any]:
        """How this node's processes are (exited ones with their status, the running ones) and
        what its records files gained since the last poll; ``failures``: records/failures.json
        to write here (the coordinator reads who is gone from it)."""
        if failures is not None:
            atomic_write_json(self.layout.failures, failures)
        procs = {} if self.children is None else self.children.procs
        exited = {name: proc.returncode for name, proc in procs.items()
                  if name != "forkserver" and proc.poll() is not None}
        running = [name for name, proc in procs.items() if name != "forkserver" and proc.poll() is None]
        return {"exited": exited, "running": running, "appends": self._appends()}

    def _appends(self) -> dict[str, tuple[int, bytes]]:
        """records file -> (offset, bytes from there): what the driver's copy lacks. A file
        rewritten since (a resumed role truncates its records: a new inode, or shorter) is
        sent again from 0, and the driver's copy is cut there."""
        out = {}
        for path in sorted(self.layout.records.glob("*.jsonl")):
            rel = path.relative_to(self.root).as_posix()
            with contextlib.suppress(OSError), open(path, "rb") as handle:
                info = os.fstat(handle.fileno())
                inode, offset = self.sent.get(rel, (info.st_ino, 0))
                rewritten = inode != info.st_ino or info.st_size < offset
                if rewritten:
                    offset = 0
                handle.seek(offset)
                chunk = handle.read(STREAM_CHUNK_BYTES)
                if chunk or rewritten:
                    out[rel] = (offset, chunk)
                self.sent[rel] = (info.st_ino, offset + len(chunk))
        return out

    def stop(self) -> None:
        """SIGTERM every process here, SIGKILL after the grace period (bounded)."""
        if self.children is not None:
            self.children.stop_all()

    @property
    def _archive(self) -> Path:
        return self.root.with_name(self.root.name + ".collect.tar")

    def pack(self) -> int:
        """Everything this node's processes wrote (records, logs, backbones, checkpoints, plots),
        less what the driver keeps itself, as one tar in a file beside the node's run directory
        (a node's files can be far larger than one object should be: 200 CDL silos' checkpoints
        are 3 GB); returns its size, for :meth:`chunk` to send in pieces."""
        with open(self._archive, "wb") as handle:
            _tar_into(handle, self.root, skip=KEPT_ON_DRIVER + ("dataset/",))
        return self._archive.stat().st_size

    def chunk(self, offset: int, size: int) -> bytes:
        """``size`` bytes of the packed archive from ``offset``."""
        with open(self._archive, "rb") as handle:
            handle.seek(offset)
            return handle.read(size)

    def cleanup(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)
        self._archive.unlink(missing_ok=True)


@dataclasses.dataclass
class Node:
    """One node of the run as the driver sees it."""

    node_id: str
    agent: Any
    facts: dict[str, Any]
    names: list[str]          # its processes: "coordinator", "silo-<i>"
    lost: bool = False

    @property
    def silo_ids(self) -> list[int]:
        return [int(n.split("-")[1]) for n in self.names if n.startswith("silo-")]


Say = Callable[[str], None]


def connect(address: str | None) -> bool:
    """Join the Ray cluster at ``address`` (None: RAY_ADDRESS, else a new local one); whether
    this call started Ray (then the driver shuts it down at the end)."""
    import ray

    import threading

    if ray.is_initialized():
        return False
    failure: list[BaseException] = []

    def join() -> None:
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
        except BaseException as err:  # noqa: BLE001 - reported below, in the caller's thread
            failure.append(err)

    joiner = threading.Thread(target=join, name="ray-connect", daemon=True)
    joiner.start()
    joiner.join(CONNECT_TIMEOUT_S)  # ray.init retries a dead address for ever
    if joiner.is_alive():
        raise RuntimeError(f"--ray-address {address or '(RAY_ADDRESS or a new local Ray)'}: no Ray cluster "
                           f"answered within {CONNECT_TIMEOUT_S:.0f} s")
    if failure:
        raise RuntimeError(f"--ray-address {address}: {failure[0]}") from failure[0]
    return True


def cpu_share(processes: int) -> float:
    """Each process's CPU request: the cluster's CPUs now free, split evenly, at most one,
    in hundredths (Ray's fractional resources)."""
    import ray

    free = float(ray.available_resources().get("CPU", 0.0))
    share = min(1.0, int(free / processes * 100) / 100)
    if share < 0.01:
        raise ConfigError(f"the Ray cluster has {free:g} CPUs free: too few for {processes} processes "
                          "(each needs at least 0.01)")
    return share


def place(config: RunConfig, say: Say) -> tuple[Any, float, dict[str, list[str]]]:
    """Reserve one bundle per process, spread over the nodes; (group, share, node id -> names)."""
    import ray
    from ray.util.placement_group import placement_group, placement_group_table

    names = ["coordinator"] + [f"silo-{i}" for i in range(config.silos)]
    share = cpu_share(len(names))
    group = placement_group([{"CPU": share}] * len(names), strategy=STRATEGY, name=f"fedcdl-{config.run_id}")
    ready, _ = ray.wait([group.ready()], timeout=PLACE_TIMEOUT_S)
    if not ready:
        ray.util.remove_placement_group(group)
        raise RuntimeError(f"Ray could not place {len(names)} processes of {share} CPU each within "
                           f"{PLACE_TIMEOUT_S:.0f} s ({STRATEGY}); free: {ray.available_resources()}")
    by_bundle = placement_group_table(group)["bundles_to_node_id"]
    nodes: dict[str, list[str]] = {}
    for index, name in enumerate(names):
        nodes.setdefault(by_bundle[index], []).append(name)
    say(f"Ray placed {len(names)} processes ({share} CPU each, {STRATEGY}) on {len(nodes)} nodes")
    return group, share, nodes


def start_agents(group: Any, config: RunConfig, placed: dict[str, list[str]]) -> list[Node]:
    """One agent per node that got bundles, in its first bundle (it asks for no CPU itself:
    the bundles are its processes' reservation); each agent's node facts."""
    import ray
    from ray.util.placement_group import placement_group_table
    from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

    remote = ray.remote(NodeAgent)
    by_bundle = placement_group_table(group)["bundles_to_node_id"]
    nodes = []
    for node_id, names in placed.items():
        first = min(i for i, n in by_bundle.items() if n == node_id)
        agent = remote.options(num_cpus=0, max_restarts=0, scheduling_strategy=PlacementGroupSchedulingStrategy(
            group, placement_group_bundle_index=first)).remote(config.run_id)
        nodes.append(Node(node_id, agent, {}, names))
    facts = ray.get([n.agent.facts.remote() for n in nodes], timeout=CALL_TIMEOUT_S)
    for node, fact in zip(nodes, facts):
        node.facts = fact
    return nodes


def assign_endpoints(config: RunConfig, nodes: list[Node]) -> RunConfig:
    """Every process's listen endpoint on its node's address, on ports free there."""
    import ray

    ports = ray.get([n.agent.free_ports.remote(n.facts["ip"], len(n.names)) for n in nodes], timeout=CALL_TIMEOUT_S)
    where = {}
    for node, node_ports in zip(nodes, ports):
        for name, port in zip(node.names, node_ports):
            where[name] = f"tcp/{node.facts['ip']}:{port}"
    endpoints = tuple(where[n] for n in ["coordinator"] + [f"silo-{i}" for i in range(config.silos)])
    bus = dataclasses.replace(config.bus, kind="zenoh", zenoh_mode="peer", endpoints=endpoints)
    return config.replace(bus=bus).validate()


def write_placement(run_dir: RunDir, config: RunConfig, nodes: list[Node], share: float,
                    pids: dict[str, dict[str, int]], startup_s: dict[str, float],
                    nice: dict[str, int | None] | None = None) -> Path:
    """placement.json: which process ran on which node, with its endpoint, pid and niceness,
    and how long each start-up step took (s)."""
    processes = {}
    for node in nodes:
        for name in node.names:
            index = 0 if name == "coordinator" else 1 + int(name.split("-")[1])
            processes[name] = {"node_id": node.node_id, "ip": node.facts["ip"], "hostname": node.facts["hostname"],
                               "endpoint": config.bus.endpoints[index], "pid": pids.get(node.node_id, {}).get(name),
                               "nice": (nice or {}).get(name)}
    return atomic_write_json(run_dir.root / "placement.json", {
        "launcher": "ray", "strategy": STRATEGY, "cpu_per_process": share, "startup_s": startup_s,
        "nodes": {n.node_id: {"ip": n.facts["ip"], "hostname": n.facts["hostname"], "agent_pid": n.facts["agent_pid"],
                              "cpus": n.facts["cpus"],
                              "processes": n.names} for n in nodes},
        "processes": processes})


def node_files(run_dir: RunDir, node: Node, resume: bool) -> bytes:
    """What a node's processes need on disk: config, secret, and for a resume the plan plus
    each of its processes' checkpoints and records (wherever they ran before)."""
    names = ["config.toml", "secret"]
    if resume:
        names.append("resume.json")
        for role in node.names:
            folder = run_dir.checkpoints(role)
            names += [p.relative_to(run_dir.root).as_posix() for p in sorted(folder.rglob("*")) if p.is_file()]
            records = run_dir.records / f"{role}.jsonl"
            if records.exists():
                names.append(records.relative_to(run_dir.root).as_posix())
    return tar_bytes(run_dir.root, names)


def ship(run_dir: RunDir, config: RunConfig, nodes: list[Node], resume: bool, say: Say) -> None:
    """Send every node its files; the dataset only to nodes that lack it (one upload, shared)."""
    import ray

    data = Path(config.data)
    manifest = dataset_manifest(data)
    has = ray.get([n.agent.has_dataset.remote(str(data), manifest) for n in nodes], timeout=CALL_TIMEOUT_S)
    dataset_ref = None
    if not all(has):
        say(f"sending the dataset ({sum(size for _, size in manifest) / 1e6:.1f} MB) to "
            f"{has.count(False)} node(s) that lack it")
        dataset_ref = ray.put(tar_bytes(data))
    ray.get([n.agent.receive.remote(node_files(run_dir, n, resume), None if ok else dataset_ref)
             for n, ok in zip(nodes, has)], timeout=COLLECT_TIMEOUT_S)


def record_hashes(run_dir: RunDir, config: RunConfig) -> None:
    """records/run.json names every silo's backbone hash: the coordinator saw only its own
    node's backbones; the driver now has them all."""
    from fedcdl.coordinator.process import backbone_hashes
    from fedcdl.runtime.report import read_run_meta, run_meta_path

    meta = read_run_meta(run_dir)
    if meta is None:
        return
    meta["backbone_hashes"] = backbone_hashes(run_dir, config.silos)
    atomic_write_json(run_meta_path(run_dir), meta)


def _failure_facts(failed: dict[str, int], lost: dict[str, str]) -> dict[str, dict[str, Any]]:
    facts = {name: {"exit": rc, "why": exit_reason(rc)} for name, rc in failed.items()}
    for name, node_id in lost.items():
        facts[name] = {"exit": -signal.SIGKILL, "why": NODE_LOST, "node_id": node_id}
    return dict(sorted(facts.items()))


def launch_ray(run_dir: RunDir, config: RunConfig, progress: Callable[[int, Any], None] | None = None,
               say: Say = print, poll_s: float = 0.5, resume: bool = False,
               address: str | None = None) -> tuple[int, dict[str, Any]]:
    """Run every process of a Zenoh run on the Ray cluster at ``address`` to completion, the
    run directory whole here at the end; (exit status, summary), as ``launch.launcher.launch``."""
    import ray

    from fedcdl.launch.launcher import plan_resume

    if config.bus.zenoh_mode != "peer":
        raise ConfigError("--launcher ray: peer mode only (each process listens on its node); "
                          "[bus] zenoh_mode is " + repr(config.bus.zenoh_mode))
    if resume and run_dir.finished():
        say(f"{run_dir.root}: the run is finished (its model is {run_dir.global_backbone}): nothing to resume, "
            "nothing changed; a new run needs another --out, or --force to move this one aside")
        return 0, run_dir.read_summary()
    if resume:
        last = plan_resume(run_dir, config)
        say(f"resuming {run_dir.root} after round {last}")
    clock = time.monotonic()
    startup_s: dict[str, float] = {}

    def step(name: str) -> None:
        nonlocal clock
        now = time.monotonic()
        startup_s[name] = round(now - clock, 3)
        clock = now

    started_ray = connect(address)
    step("connect")
    interrupted: list[int] = []

    def on_signal(signum, _frame):
        interrupted.append(signum)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    group, nodes = None, []
    code = 0
    failed: dict[str, int] = {}
    lost: dict[str, str] = {}
    suffix = f".resume-{int(time.time())}" if resume else ""
    try:
        group, share, placed = place(config, say)
        step("place")
        nodes = start_agents(group, config, placed)
        step("agents")
        config = assign_endpoints(config, nodes)
        if not resume:
            run_dir.create()
            run_dir.write_secret()
        config.save(run_dir.config)
        atomic_write_json(run_dir.failures, {})
        ship(run_dir, config, nodes, resume, say)
        step("ship")
        ray.get([n.agent.start.remote(n.silo_ids, "coordinator" in n.names, resume, suffix, n.node_id[:8],
                                      int(n.facts["cpus"]), os.nice(0)) for n in nodes], timeout=COLLECT_TIMEOUT_S)
        step("warm")  # every node's fork server has imported torch and built the overlay
        pids = dict(zip((n.node_id for n in nodes),
                        ray.get([n.agent.release.remote() for n in nodes], timeout=COLLECT_TIMEOUT_S)))
        step("start")  # every process forked, all nodes within about one call of each other
        nice = {name: value for node_nice in ray.get([n.agent.niceness.remote() for n in nodes], timeout=CALL_TIMEOUT_S)
                for name, value in node_nice.items()}
        higher = sorted(name for name, value in nice.items() if value is not None and value > os.nice(0))
        if higher:
            say(f"[yellow]{len(higher)} processes run at niceness {max(nice[n] for n in higher)} (Ray's workers'), "
                f"not this launcher's {os.nice(0)}: lowering it needs the privilege to[/]")
        write_placement(run_dir, config, nodes, share, pids, startup_s, nice)
        atomic_write_json(run_dir.pids, {"launcher": os.getpid(),
                                         **{name: pid for node_pids in pids.values() for name, pid in node_pids.items()},
                                         **{f"agent-{n.facts['hostname']}-{n.node_id[:8]}": n.facts["agent_pid"]
                                            for n in nodes}})
        say("placement: " + "; ".join(f"{n.facts['ip']} ({n.node_id[:8]}): {len(n.names)} processes" for n in nodes))
        coordinator_node = next(n for n in nodes if "coordinator" in n.names)
        told: dict[str, Any] = {}
        reported: set[str] = set()
        seen = 0
        while True:
            if interrupted:
                say(f"[yellow]signal {interrupted[0]}: stopping every process of the run[/]")
                code = 128 + interrupted[0]
                break
            facts = _failure_facts(failed, lost)
            tell = facts if facts != told else None
            live = [n for n in nodes if not n.lost]
            refs = {n.agent.poll.remote(tell if n is coordinator_node else None): n for n in live}
            ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=CALL_TIMEOUT_S)
            running = 0
            for ref, node in refs.items():
                try:
                    if ref not in ready:
                        raise TimeoutError(f"no answer in {CALL_TIMEOUT_S:.0f} s")
                    state = ray.get(ref)
                except (ray.exceptions.RayError, TimeoutError) as err:
                    node.lost = True
                    with contextlib.suppress(Exception):
                        ray.kill(node.agent)
                    for name in node.names:
                        if name not in failed:
                            lost[name] = node.node_id
                    say(f"[bold red]node {node.facts['ip']} ({node.node_id[:8]}) lost[/] "
                        f"({type(err).__name__}): {', '.join(node.names)} gone with it")
                    continue
                if node is coordinator_node and tell is not None:
                    told = tell
                for rel, (offset, chunk) in state["appends"].items():
                    _write_at(run_dir.root / rel, offset, chunk)
                failed.update({n: rc for n, rc in state["exited"].items() if rc != 0})
                running += len(state["running"])
            for name in sorted(set(failed) | set(lost)):
                if name in reported:
                    continue
                reported.add(name)
                why = NODE_LOST if name in lost else exit_reason(failed[name])
                say(f"[bold red]{name}: {why}[/]" + (": stopping the run" if name == "coordinator"
                                                      else ": the run goes on without it"))
            if "coordinator" in failed or "coordinator" in lost:
                code = 1
                break
            if progress is not None and run_dir.coordinator_records.exists():
                rows = _complete_rows(run_dir.coordinator_records)
                for row in rows[seen:]:
                    progress(row["round"], SimpleNamespace(**row))
                seen = len(rows)
            if running == 0:
                break
            time.sleep(poll_s)
    finally:
        _wind_up(run_dir, nodes, group)
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        run_dir.resume_plan.unlink(missing_ok=True)
        if started_ray:
            ray.shutdown()
    atomic_write_json(run_dir.failures, _failure_facts(failed, lost))
    record_hashes(run_dir, config)
    from fedcdl.runtime.report import finalize

    summary = finalize(run_dir)
    facts = _failure_facts(failed, lost)
    if facts:
        say("[bold red]failed processes:[/] " + ", ".join(f"{n} ({f['why']})" for n, f in facts.items()))
    if code == 0 and (facts or summary.get("status") != "complete"):
        code = 1
    return code, summary


def _write_at(path: Path, offset: int, chunk: bytes) -> None:
    """The driver's copy of a streamed records file: cut at ``offset``, then ``chunk``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "r+b" if path.exists() else "wb") as handle:
        handle.truncate(offset)
        handle.seek(offset)
        handle.write(chunk)


def _complete_rows(path: Path) -> list[dict[str, Any]]:
    """The complete lines of a records file still being streamed in."""
    text = path.read_bytes()
    end = text.rfind(b"\n")
    return [json.loads(line) for line in text[:end + 1].splitlines() if line.strip()]


def _fetch_archive(node: Node, size: int, root: Path) -> list[str]:
    """A node's packed archive brought over piece by piece (each piece bounded by the call
    timeout) into a temporary file on the driver, then unpacked under ``root``."""
    import ray

    with tempfile.TemporaryFile() as local:
        for offset in range(0, size, COLLECT_CHUNK_BYTES):
            ref = node.agent.chunk.remote(offset, COLLECT_CHUNK_BYTES)
            ready, _ = ray.wait([ref], timeout=CALL_TIMEOUT_S)
            if not ready:
                raise TimeoutError(f"no answer in {CALL_TIMEOUT_S:.0f} s at byte {offset:,} of {size:,}")
            local.write(ray.get(ref))
        if local.tell() != size:
            raise OSError(f"archive of {size:,} bytes arrived as {local.tell():,}")
        local.seek(0)
        return untar_file(local, root)


def _wind_up(run_dir: RunDir, nodes: list[Node], group: Any) -> None:
    """Stop every process on every node still there, bring each node's files back, remove the
    node-local copies, the agents and the reservation. Bounded; a node that fails here is
    reported and its files are what was streamed."""
    import ray

    live = [n for n in nodes if not n.lost]
    with contextlib.suppress(Exception):
        ray.wait([n.agent.stop.remote() for n in live], num_returns=len(live), timeout=CALL_TIMEOUT_S)
    sizes = {n.agent.pack.remote(): n for n in live}  # every node packs at once, on its own disk
    ready, _ = ray.wait(list(sizes), num_returns=len(sizes), timeout=COLLECT_TIMEOUT_S) if sizes else ([], [])
    for ref, node in sizes.items():  # then one node at a time, in pieces: no object larger than a piece
        try:
            if ref not in ready:
                raise TimeoutError(f"its archive not packed in {COLLECT_TIMEOUT_S:.0f} s")
            _fetch_archive(node, ray.get(ref), run_dir.root)
        except Exception as err:  # noqa: BLE001 - one node's files must not cost the others'
            print(f"node {node.node_id[:8]}: its files did not come back ({type(err).__name__}: {err}); "
                  "the streamed records are kept", file=sys.stderr)
    with contextlib.suppress(Exception):
        ray.wait([n.agent.cleanup.remote() for n in live], num_returns=len(live), timeout=CALL_TIMEOUT_S)
    for node in nodes:
        with contextlib.suppress(Exception):
            ray.kill(node.agent)
    if group is not None:
        with contextlib.suppress(Exception):
            ray.util.remove_placement_group(group)
