"""The coordinator OS process: `fedcdl coordinator --run-dir D`.

SFL: the server (publishes global models, FedAvg of the updates). DFL: the observer
(cycle times, evaluation of the average backbone). Either way it writes the coordinator
records, waits for the silos to leave, and writes the run's facts and summary.
"""

from __future__ import annotations

import logging
import signal
import sys
import time
from pathlib import Path

from coordinator.engine import baselines, save_state
from runtime.report import finalize, write_run_meta
from proto import keys
from silo.aggregate import state_hash
from runtime.settings import RunConfig
from silo.learner import init_model
from silo.node import alive_silos
from silo.process import STARTUP_TIMEOUT_S, build_run_overlay, resume_round_limit, truncate_records, zenoh_config_for
from runtime.records import JsonlWriter
from runtime.rundir import RunDir

log = logging.getLogger("fedcdl.coordinator")

LEAVE_TIMEOUT_S = 120.0


def backbone_hashes(layout: RunDir, silos: int) -> dict[str, str]:
    """Hashes of the final backbones the silos saved (missing files are left out)."""
    from safetensors.numpy import load_file

    hashes = {}
    for i in range(silos):
        path = layout.backbone(i)
        if path.exists():
            hashes[str(i)] = state_hash(load_file(str(path)))
    return hashes


def run_coordinator(run_dir: Path, resume: bool = False) -> int:
    from coordinator.server import DflObserver, SflServer
    from proto.zenoh_bus import ZenohBus
    from silo.data import open_dataset
    from silo.learner import configure_torch, exchanged_float_count, run_parameter_count

    def stop(signum, _frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    configure_torch()
    started = time.perf_counter()
    layout = RunDir(Path(run_dir))
    config = RunConfig.load(layout.config)
    secret = layout.read_secret()
    if config.bus.mac != "hmac-sha256":
        from proto.wire import set_default_mac

        set_default_mac(config.bus.mac)
    dataset = open_dataset(config.data)
    writer = None
    bus = ZenohBus(zenoh_config_for(config, "coordinator"))
    try:
        role = SflServer if config.mode == "sfl" else DflObserver
        star = None
        if config.mode == "sfl":
            from silo.learner import exchanged_float_count

            star = build_run_overlay(config, exchanged_float_count(init_model(config.model, dataset.image_size, 0)))
        coordinator = role(config, bus, dataset.image_size, secret, dataset.test(), star=star)
        checkpoints = layout.checkpoints("coordinator")
        start_round = 0
        if resume and config.mode == "sfl":
            start_round = coordinator.restore(checkpoints, resume_round_limit(layout))
            coordinator.advance_to(start_round)
        coordinator.join()
        alive = coordinator.wait_for_silos(STARTUP_TIMEOUT_S)
        if config.mode == "sfl" and len(alive) < config.silos and not resume:
            raise TimeoutError(f"only {len(alive)} of {config.silos} silos joined within {STARTUP_TIMEOUT_S:.0f} s")
        log.info("%d silos are up in run %s", len(alive), config.run_id)
        if resume and config.mode == "dfl":
            planned = resume_round_limit(layout)  # the whole run restarts after this round
            start_round = planned + 1 if planned is not None else \
                observer_resume_round(coordinator, config.bus.deadline_s)
            coordinator.advance_to(start_round)
        if resume:
            truncate_records(layout.coordinator_records, start_round)
            log.info("resuming at round %d", start_round)
        writer = JsonlWriter(layout.coordinator_records, truncate=not resume)
        coordinator.on_record = lambda record: writer.write(record.as_row())
        coordinator.start_clock()
        for k in range(start_round, config.rounds):
            if config.mode == "sfl":
                sent = coordinator.broadcast(k)
                record = coordinator.aggregate(k, bytes_tx=sent)
                coordinator.save_checkpoint(checkpoints, k)
            else:
                record = coordinator.observe(k)
            log.info("round %d: rmse %s cycle %.1f ms", k, record.rmse, record.cycle_time_ms)
        if config.mode == "sfl":
            coordinator.broadcast(config.rounds)
        await_silos_leaving(bus, config.run_id, LEAVE_TIMEOUT_S)
        save_state(layout.global_backbone, coordinator.global_state,
                   {"model": config.model, "image_size": str(dataset.image_size), "run": config.run_id})
        write_run_meta(layout, {
            "params": run_parameter_count(coordinator.model, config.algo),
            "exchanged_floats": exchanged_float_count(coordinator.model),
            "wall_s": time.perf_counter() - started, "image_size": dataset.image_size,
            "test_frames": len(dataset.test().labels), "baselines": baselines(dataset),
            "backbone_hashes": backbone_hashes(layout, config.silos),
            "global_hash": state_hash(coordinator.global_state),
        })
        finalize(layout)
        return 0
    finally:
        if writer is not None:
            writer.close()
        bus.close()


def await_silos_leaving(bus, run_id: str, timeout_s: float) -> None:
    """Stay until every silo has closed its session (an SFL silo is then done with the final
    global model). The token view is re-read every second, so one lost going-away event does
    not keep us here for the whole timeout."""
    end = time.monotonic() + timeout_s
    next_refresh = time.monotonic() + 1.0
    while alive_silos(bus, run_id) and time.monotonic() < end:
        time.sleep(0.05)
        if time.monotonic() >= next_refresh:
            bus.refresh_alive(keys.alive_all(run_id), timeout_s=1.0)
            next_refresh = time.monotonic() + 1.0


def observer_resume_round(observer, wait_s: float) -> int:
    """A restarted DFL observer starts at the round after the newest the silos have reported."""
    end = time.monotonic() + wait_s
    while observer.metrics_inbox.newest_round() < 0 and time.monotonic() < end:
        time.sleep(0.05)
    newest = observer.metrics_inbox.newest_round()
    return newest + 1 if newest >= 0 else 0


def main(run_dir: Path, resume: bool = False) -> int:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s coordinator %(levelname)s %(message)s")
    try:
        return run_coordinator(run_dir, resume)
    except SystemExit as exit_:
        log.warning("coordinator stopped by signal")
        return int(exit_.code or 1)
    except Exception:
        log.exception("coordinator failed")
        return 1
