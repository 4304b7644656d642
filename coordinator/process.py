"""The coordinator OS process: `fedcdl coordinator --run-dir D`.

SFL: the server (publishes global models, aggregates the updates). DFL: the observer
(cycle times, evaluation of the average backbone). Either way the round driver runs its
rounds; then it waits for the silos to leave and writes the run's facts and summary.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

from fedcdl.coordinator.base import own_test_splits_of, val_splits_of, write_run_facts
from fedcdl.proto import keys
from fedcdl.proto.bus import Bus
from fedcdl.proto.control import closed_key, send_closed
from fedcdl.proto.liveness import alive_silos
from fedcdl.runtime.driver import drive
from fedcdl.runtime.records import JsonlWriter, refuse_to_forget, truncate_records
from fedcdl.runtime.report import finalize
from fedcdl.runtime.rundir import RunDir
from fedcdl.proto.factory import open_bus, prepare_process
from fedcdl.runtime.session import (EXIT_BAD_RESULT, EXIT_NO_RESULT, EXIT_TOO_FEW, build_run_overlay, exit_on_sigterm,
                                    result_status)
from fedcdl.runtime.storage import atomic_write_json, os_error_line
from fedcdl.runtime.settings import RunConfig
from fedcdl.learn.aggregate import state_hash

log = logging.getLogger("fedcdl.coordinator")

LEAVE_MARGIN_S = 10.0  # past deadline + lease, the silos have left or are gone


def exited_silos(layout: RunDir) -> set[str]:
    """Silos the local launcher saw exit (records/failures.json): not coming, whatever the deadline."""
    return {name for name in layout.failed_processes() if name.startswith("silo-")}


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
    from fedcdl.coordinator.roles import coordinator_role
    from fedcdl.runtime.allocator import keep_freed_memory
    from fedcdl.learn.data import open_dataset
    from fedcdl.learn.learner import configure_torch, exchanged_float_count, init_model

    exit_on_sigterm(Path(run_dir) / "pids.json")
    configure_torch()
    keep_freed_memory()
    started = time.perf_counter()
    layout = RunDir(Path(run_dir))
    config = RunConfig.load(layout.config)
    prepare_process(config.bus.kind)
    if resume and layout.finished():
        if not layout.summary.exists():  # stopped after writing the run's model, before its summary
            log.warning("%s: the run's model is there but not its summary: written now from the records",
                        layout.root)
            return _result_status(finalize(layout))
        log.info("%s: the run is finished (its model is %s): nothing to resume, nothing changed", layout.root,
                 layout.global_backbone)
        return 0
    secret = layout.read_secret()
    dataset = open_dataset(config.data)
    writer = None
    floats = exchanged_float_count(init_model(config.model, dataset.image_size, 0), config.algo)
    bus = open_bus(config.bus, "coordinator", message_bytes=4 * floats)
    try:
        overlay = None
        if config.mode == "sfl":  # the star, for --emulate-wan
            overlay = build_run_overlay(config, floats)
        coordinator = coordinator_role(config.mode)(config, bus, dataset.image_size, secret, dataset.test(),
                                                     overlay=overlay, val_splits=val_splits_of(dataset, config.silos),
                                                     own_test_splits=own_test_splits_of(dataset, config.silos),
                                                     checkpoints=layout.checkpoints("coordinator"))
        coordinator.evaluator.release_after_scoring = True
        start_round = 0
        if resume and config.mode == "sfl":
            start_round = coordinator.restore(layout.checkpoints("coordinator"), layout.resume_round_limit(config.run_id))
            refuse_to_forget(layout.coordinator_records, start_round, "the SFL server")
        coordinator.on_membership = lambda facts: atomic_write_json(layout.membership, facts)
        coordinator.join()
        if resume and config.mode == "dfl" and silos_done_on_disk(layout, config):
            log.info("every silo has finished (its records and final backbone are on disk): the last round is "
                     "scored from them")
            send_closed(coordinator.channel, config.rounds - 1)  # a silo still waiting for us may leave
            await_silos_leaving(bus, config.bus_run, config.bus.lease_ms / 1e3 + LEAVE_MARGIN_S,
                                resend=lambda: coordinator.channel.republish([closed_key(config.bus_run)]), secret=secret)
            return _close(layout, config, coordinator, dataset, started)
        coordinator.advance_to(start_round)
        roster = coordinator.settle_roster(config.bus.join_deadline(config.silos), lambda: exited_silos(layout))
        if roster.abort:
            log.error("run called off: %s", roster.reason)
            write_run_facts(layout, config, coordinator.model, dataset, time.perf_counter() - started,
                            backbone_hashes(layout, config.silos), None)
            finalize(layout)
            return EXIT_TOO_FEW
        log.info("%d silos are up in run %s%s", config.silos - len(roster.absent), config.run_id,
                 f"; absent: {sorted(roster.absent)}" if roster.absent else "")
        if resume and config.mode == "dfl":
            planned = layout.resume_round_limit(config.run_id)  # the whole run restarts after this round
            start_round = planned + 1 if planned is not None else \
                observer_resume_round(coordinator, config.bus.deadline_s, recorded_rounds(layout))
            coordinator.advance_to(start_round)
        if resume:
            truncate_records(layout.coordinator_records, start_round)
            log.info("resuming at round %d", start_round)
        writer = JsonlWriter(layout.coordinator_records, truncate=not resume)
        coordinator.on_record = lambda record: writer.write(record.as_row())
        coordinator.start_clock()
        drive([], coordinator, config.rounds, start_round,
              progress=lambda k, record: log.info("round %d: rmse %s cycle %.1f ms", k,
                                                  record.rmse if record.rmse is not None else record.curve_rmse,
                                                  record.cycle_time_ms))
        send_closed(coordinator.channel, config.rounds - 1)  # the silos may close their sessions now
        await_silos_leaving(bus, config.bus_run, config.bus.deadline_s + config.bus.lease_ms / 1e3 + LEAVE_MARGIN_S,
                            resend=lambda: coordinator.channel.republish([closed_key(config.bus_run)]), secret=secret)
        return _close(layout, config, coordinator, dataset, started)
    finally:
        if writer is not None:
            writer.close()
        bus.close()


def _close(layout: RunDir, config: RunConfig, coordinator, dataset, started: float) -> int:
    """The run's facts and summary; the exit status says whether it has a finite result."""
    extra = {}
    if config.mode == "dfl" and coordinator.final_state is None:  # the last round was not observed
        final = coordinator.final_from_backbones(layout, coordinator.all_silos() - set(coordinator.out))
        if final is not None:
            log.warning("the last round was not observed: scored from the silos' final backbones (%s)",
                        final["silos"])
            extra["final"] = final
    write_run_facts(layout, config, coordinator.model, dataset, time.perf_counter() - started,
                    backbone_hashes(layout, config.silos), coordinator.final_state, extra)
    return _result_status(finalize(layout))


def _result_status(summary: dict) -> int:
    """:func:`runtime.session.result_status`, with a line that says what is wrong."""
    status = result_status(summary)
    if status == EXIT_NO_RESULT:
        log.error("the run has no final evaluation: its last round was neither observed nor left on disk")
    elif status == EXIT_BAD_RESULT:
        log.error("the final evaluation is not finite (RMSE %s, MAE %s): the run failed", summary.get("rmse"),
                  summary.get("mae"))
    return status


def silos_done_on_disk(layout: RunDir, config: RunConfig) -> bool:
    """Whether every silo recorded the last round and saved its final backbone."""
    from fedcdl.runtime.records import read_jsonl

    for i in range(config.silos):
        path = layout.silo_records(i)
        if not layout.backbone(i).exists() or not path.exists() or \
                all(row.get("round") != config.rounds - 1 for row in read_jsonl(path)):
            return False
    return True


def recorded_rounds(layout: RunDir) -> set[int]:
    from fedcdl.runtime.records import read_jsonl

    path = layout.coordinator_records
    return {int(row["round"]) for row in read_jsonl(path)} if path.exists() else set()


def await_silos_leaving(bus: Bus, run_id: str, timeout_s: float, resend: Callable[[], None] = lambda: None,
                        secret: bytes | None = None) -> None:
    """Stay until every silo has closed its session (an SFL silo is then done with the final
    global model). Every second the token view is re-read, so one lost going-away event does
    not keep us here for the whole timeout, and ``resend`` runs (the closed word again)."""
    end = time.monotonic() + timeout_s
    next_refresh = time.monotonic() + 1.0
    while alive_silos(bus, run_id, secret) and time.monotonic() < end:
        time.sleep(0.05)
        if time.monotonic() >= next_refresh:
            resend()
            bus.refresh_alive(keys.alive_all(run_id), timeout_s=1.0)
            next_refresh = time.monotonic() + 1.0


def observer_resume_round(observer, wait_s: float, recorded: set[int] = frozenset()) -> int:
    """A restarted DFL observer starts at the newest round the silos have reported, or the one
    before (they send their last two rounds again while they wait for us), if it has no record
    of it; else at the round after. Rounds before it that it has no record of stay missing."""
    end = time.monotonic() + wait_s
    while observer.metrics_inbox.newest_round() < 0 and time.monotonic() < end:
        time.sleep(0.05)
    newest = observer.metrics_inbox.newest_round()
    if newest < 0:
        return 0
    for round_k in (newest - 1, newest):
        if round_k >= 0 and round_k not in recorded:
            return round_k
    return newest + 1


def main(run_dir: Path, resume: bool = False) -> int:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s coordinator %(levelname)s %(message)s")
    try:
        code = run_coordinator(run_dir, resume)
        log.info("coordinator exits (pid %d, %.1f s CPU)", os.getpid(), time.process_time())
        return code
    except SystemExit as exit_:
        log.warning("coordinator stopped by signal")
        return int(exit_.code or 1)
    except OSError as err:  # a full or read-only disk, a missing file: one line naming it
        log.error("coordinator failed: %s", os_error_line(err))
        return 1
    except Exception:
        log.exception("coordinator failed")
        return 1
