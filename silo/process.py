"""The silo OS process: `fedcdl silo --run-dir D --id I`.

Reads the run's config.toml and secret, opens one Zenoh session (closed in ``finally``),
joins, waits until the peers it publishes to are up, runs every round of its mode and
saves its final backbone. Exit status 0 only if every round completed.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import time
from pathlib import Path

from proto import keys
from runtime.settings import RunConfig
from runtime.records import JsonlWriter
from runtime.rundir import RunDir

log = logging.getLogger("fedcdl.silo")

STARTUP_TIMEOUT_S = 600.0
EXIT_STARTUP_FAILED = 3  # died before joining: its peers would wait for it, so the launcher stops the run


def zenoh_config_for(config: RunConfig, role: str, silo_id: int | None = None, sources: list[int] | None = None):
    """The Zenoh session settings of one process of a run.

    Peer mode: the coordinator listens on ``base_port``, silo i on ``base_port + 1 + i``;
    silo i connects to the coordinator and to each in-neighbour (peers do not relay, so the
    in-neighbour's messages must reach us on a direct link). Client mode: connect to the routers.
    """
    from proto.zenoh_bus import ZenohConfig

    bus = config.bus
    common = {"shared_memory": bus.shared_memory, "lease_ms": bus.lease_ms,
              "connect_timeout_ms": int(STARTUP_TIMEOUT_S * 1000)}
    if bus.zenoh_mode == "client":
        return ZenohConfig(mode="client", connect=tuple(bus.routers), **common)
    if role == "coordinator":
        return ZenohConfig(mode="peer", listen=(bus.coordinator_endpoint(),), **common)
    assert silo_id is not None
    connect = [bus.coordinator_endpoint()] + [bus.silo_endpoint(j) for j in sorted(sources or [])]
    return ZenohConfig(mode="peer", listen=(bus.silo_endpoint(silo_id),), connect=tuple(connect), **common)


def build_run_overlay(config: RunConfig, exchanged_floats: int | None = None):
    """The overlay of a run: its consensus matrices (DFL) or the star (SFL), under the delay
    model with the run's real message size; None for CLL."""
    if config.mode == "cll":
        return None
    from topologies import DelayModel, build_overlay

    name = "star" if config.mode == "sfl" else config.overlay
    kwargs = {"seed": config.seed, "matcha_budget": config.matcha_budget}
    if exchanged_floats:
        kwargs["delay"] = DelayModel(model_bits=32.0 * exchanged_floats)
    return build_overlay(config.topology, name, **kwargs)


# run dir -> overlay built once by a fork server (silo.forkserver) before it forks the silos
_PREBUILT: dict[str, object] = {}


def _install_signal_handlers() -> None:
    def stop(signum, _frame):  # turn SIGTERM into an exception so `finally` closes the session
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)


def truncate_records(path: Path, after_round: int) -> None:
    """Keep only the rows of rounds < ``after_round`` (a resumed role rewrites the rest)."""
    import json

    from runtime.records import read_jsonl
    from runtime.storage import atomic_write_text

    if not path.exists():
        return
    rows = [row for row in read_jsonl(path) if int(row.get("round", -1)) < after_round]
    atomic_write_text(path, "".join(json.dumps(row, sort_keys=True) + "\n" for row in rows))


def resume_round_limit(layout: RunDir) -> int | None:
    """The round a whole-run resume restarts from, if the launcher fixed one (resume.json)."""
    import json

    path = layout.root / "resume.json"
    if not path.exists():
        return None
    return int(json.loads(path.read_text())["last_completed_round"])


class StartupFailed(RuntimeError):
    """The silo could not join its run (config, data, session or peers); nothing was trained."""


def run_silo(run_dir: Path, silo_id: int, resume: bool = False) -> int:
    try:
        node, bus, layout, start_round = _start(run_dir, silo_id, resume)
    except (SystemExit, KeyboardInterrupt):
        raise
    except Exception as error:
        raise StartupFailed(f"silo {silo_id} could not join: {error}") from error
    return _run_rounds(node, bus, layout, start_round, resume)


def _start(run_dir: Path, silo_id: int, resume: bool):
    """Everything up to a joined node: load, restore, open the session, wait for the peers."""
    from proto.zenoh_bus import ZenohBus
    from silo.data import open_dataset
    from silo.learner import configure_torch
    from silo.node import SiloNode

    phases, mark = {}, time.monotonic()

    def phase(name: str) -> None:  # start-up costs, logged on join: a slow start says where
        nonlocal mark
        now = time.monotonic()
        phases[name] = now - mark
        mark = now

    _install_signal_handlers()
    configure_torch()
    phase("torch")
    layout = RunDir(Path(run_dir))
    config = RunConfig.load(layout.config)
    if not 0 <= silo_id < config.silos:
        raise ValueError(f"--id {silo_id}: this run has silos 0..{config.silos - 1}")
    secret = layout.read_secret()
    if config.bus.mac != "hmac-sha256":
        from proto.wire import set_default_mac

        set_default_mac(config.bus.mac)  # receivers verify either MAC; see proto/wire.py
    dataset = open_dataset(config.data)
    phase("data")
    from silo.learner import exchanged_float_count, init_model

    overlay = _PREBUILT.get(str(layout.root)) or \
        build_run_overlay(config, exchanged_float_count(init_model(config.model, dataset.image_size, 0)))
    sources = []
    if config.mode == "dfl":
        import numpy as np

        support = np.asarray(overlay.expected_matrix())[silo_id]
        sources = [j for j in range(config.silos) if j != silo_id and support[j] > 0]
    phase("overlay")
    node = SiloNode(config, silo_id, None, dataset.train(silo_id), dataset.image_size, secret, overlay)
    if config.max_concurrent_compute:
        from runtime.slots import ComputeSlots

        node.compute_slots = ComputeSlots(layout.root / "slots", config.max_concurrent_compute, preferred=silo_id)
    start_round = 0
    if resume:
        start_round = node.restore(layout.checkpoints(f"silo-{silo_id}"), resume_round_limit(layout))
        truncate_records(layout.silo_records(silo_id), start_round)
    phase("learner")
    bus = ZenohBus(zenoh_config_for(config, "silo", silo_id, sources))
    node.bus = bus
    try:
        phase("session")
        node.join()
        phase("join")
        peers = {keys.alive(config.run_id, "coordinator", "0")}
        peers |= {keys.alive(config.run_id, "silo", str(keys.silo_id_of(s))) for s in node.expected_peers()}
        missing = bus.wait_for_alive(peers, STARTUP_TIMEOUT_S)
        if missing:
            raise TimeoutError(f"silo {silo_id}: peers not up after {STARTUP_TIMEOUT_S:.0f} s: {sorted(missing)}")
        node.liveness()  # the peers just confirmed count as seen: if they vanish now, they are dead
        phase("peers")
    except BaseException:
        bus.close()
        raise
    log.info("silo %d joined run %s (start-up s: %s)", silo_id, config.run_id,
             ", ".join(f"{name} {seconds:.2f}" for name, seconds in phases.items()))
    return node, bus, layout, start_round


def _run_rounds(node, bus, layout: RunDir, start_round: int, resume: bool) -> int:
    """The round loop of a joined silo, then its final backbone and an orderly leave."""
    silo_id, config = node.silo_id, node.config
    checkpoints = layout.checkpoints(f"silo-{silo_id}")
    writer = None
    try:
        writer = JsonlWriter(layout.silo_records(silo_id), truncate=not resume)
        node.on_record = lambda record: writer.write(record.as_row())
        k = start_round
        first = True
        while k < config.rounds:
            k = node.catch_up(k)
            if k >= config.rounds:
                break
            if config.mode == "dfl":
                node.local_phase(k)
                node.mix_phase(k)
            else:
                node.sfl_round(k, deadline_s=STARTUP_TIMEOUT_S if first else None)
            every = config.checkpoint_every
            if every and ((k + 1) % every == 0 or k == config.rounds - 1):
                node.save_checkpoint(checkpoints, k)
            first = False
            k += 1
        if config.mode == "sfl" and not node.load_final_global(config.rounds):
            raise TimeoutError(f"silo {silo_id}: no final global model from the coordinator")
        node.save_backbone(layout.backbone(silo_id))
        log.info("silo %d finished %d rounds, backbone %s", silo_id, config.rounds, node.final_hash()[:12])
        unfinished = node.leave(config.rounds - 1)
        if unfinished:
            log.warning("silo %d leaves before %s finished the last round", silo_id, sorted(unfinished))
        return 0
    finally:
        if writer is not None:
            writer.close()
        bus.close()


def main(run_dir: Path, silo_id: int, resume: bool = False) -> int:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s silo-{silo_id} %(levelname)s %(message)s")
    start = time.perf_counter()
    try:
        code = run_silo(run_dir, silo_id, resume)
    except SystemExit as exit_:
        log.warning("silo %d stopped by signal", silo_id)
        return int(exit_.code or 1)
    except StartupFailed:
        log.exception("silo %d failed to start", silo_id)
        return EXIT_STARTUP_FAILED
    except Exception:
        log.exception("silo %d failed", silo_id)
        return 1
    log.info("silo %d exits after %.1f s (pid %d)", silo_id, time.perf_counter() - start, os.getpid())
    return code
