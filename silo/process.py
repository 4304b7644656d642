"""The silo OS process: `fedcdl silo --run-dir D --id I`.

Reads the run's config.toml and secret, builds its role (DFL or SFL silo), opens one
Zenoh session (closed in ``finally``), joins, waits until the peers it publishes to are
up, lets the round driver run every round, saves its final backbone, scores its own final
model(s) on its own test frames (records/own-test-<i>.json) and leaves. Exit
status 0 only if every round completed; EXIT_STARTUP_FAILED if it never joined.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path

from fedcdl.runtime.driver import drive
from fedcdl.runtime.records import JsonlWriter, refuse_to_forget, truncate_records
from fedcdl.runtime.rundir import RunDir
from fedcdl.proto.factory import open_bus, prepare_process
from fedcdl.runtime.session import (EXIT_ABSENT, EXIT_DIVERGED, EXIT_STARTUP_FAILED, ROSTER_MARGIN_S, build_run_overlay,
                             exit_on_sigterm)
from fedcdl.runtime.settings import RunConfig
from fedcdl.runtime.storage import os_error_line

log = logging.getLogger("fedcdl.silo")



COORDINATOR_CLOSE_MARGIN_S = 30.0  # past the last round's waits: the coordinator's final evaluation


USER_ERRORS = (ValueError, OSError, TimeoutError)  # bad config, data or secret; peers never up; a port taken


class StartupFailed(RuntimeError):
    """The silo could not join its run (config, data, session or peers); nothing was trained."""


def run_silo(run_dir: Path, silo_id: int, resume: bool = False, overlay: object = None) -> int:
    from fedcdl.silo.base import LeftOut, WrongSecret

    try:
        role, bus, layout, start_round = _start(run_dir, silo_id, resume, overlay)
    except (SystemExit, KeyboardInterrupt, LeftOut, WrongSecret):
        raise
    except Exception as error:
        raise StartupFailed(f"silo {silo_id} could not join: {error}") from error
    return _run(role, bus, layout, start_round, resume)


def _start(run_dir: Path, silo_id: int, resume: bool, overlay: object = None):
    """Everything up to a joined role: load, restore, open the session, wait for the peers.
    ``overlay``: the run's, when the process that forked this one built it already."""
    from fedcdl.runtime.allocator import keep_freed_memory
    from fedcdl.learn.data import open_dataset
    from fedcdl.learn.learner import configure_torch, exchanged_float_count, init_model
    from fedcdl.silo.roles import silo_role

    phases, mark = {}, time.monotonic()

    def phase(name: str) -> None:  # start-up costs, logged on join: a slow start says where
        nonlocal mark
        now = time.monotonic()
        phases[name] = now - mark
        mark = now

    exit_on_sigterm(Path(run_dir) / "pids.json")
    configure_torch()
    allocator = keep_freed_memory()
    phase("torch")
    layout = RunDir(Path(run_dir))
    config = RunConfig.load(layout.config)
    prepare_process(config.bus.kind)
    if not 0 <= silo_id < config.silos:
        raise ValueError(f"--id {silo_id}: this run has silos 0..{config.silos - 1}")
    secret = layout.read_secret()
    dataset = open_dataset(config.data)
    phase("data")
    overlay = overlay or \
        build_run_overlay(config, exchanged_float_count(init_model(config.model, dataset.image_size, 0), config.algo))
    phase("overlay")
    role = silo_role(config.mode)(config, silo_id, dataset.train(silo_id), dataset.image_size, secret, overlay,
                                  checkpoints=layout.checkpoints(f"silo-{silo_id}"))
    role.own_test = dataset.own_test(silo_id)  # scored once after the last round (the per-silo view)
    role.own_val = dataset.val(silo_id)
    if config.max_concurrent_compute:
        from fedcdl.runtime.slots import ComputeSlots

        arenas = False
        if config.shared_activations:
            from fedcdl.runtime import arena

            arenas = arena.install(config.max_concurrent_compute)
            if arenas:
                log.info("compute slots: %d, each with a shared activation arena", config.max_concurrent_compute)
            elif silo_id == 0:  # one line for the run, not one a silo
                log.warning("%s; each step's memory is given back after it instead", arena.unavailable())
        role.compute_slots = ComputeSlots(layout.root / "slots", config.max_concurrent_compute, preferred=silo_id,
                                          max_wait_s=config.bus.deadline_s, arenas=arenas)
    start_round = 0
    if resume:
        start_round = role.restore(layout.checkpoints(f"silo-{silo_id}"), layout.resume_round_limit(config.run_id))
        refuse_to_forget(layout.silo_records(silo_id), start_round, f"silo {silo_id}")
        truncate_records(layout.silo_records(silo_id), start_round)
    phase("learner")
    role.first_round = start_round
    message_bytes = 4 * exchanged_float_count(role.learner.backbone, config.algo)
    bus = open_bus(config.bus, "silo", silo_id, role.sources(), message_bytes=message_bytes)
    try:
        role.connect(bus)
        phase("session")
        role.join()
        phase("join")
        startup_s = config.bus.join_deadline(config.silos) + ROSTER_MARGIN_S
        role.wait_until_ready(startup_s)
        phase("peers")
    except BaseException:
        bus.close()
        raise
    role.allow_slow_start(startup_s)
    log.info("silo %d joined run %s (start-up s: %s; freed memory: %s)", silo_id, config.run_id,
             ", ".join(f"{name} {seconds:.2f}" for name, seconds in phases.items()), allocator)
    return role, bus, layout, start_round


def _run(role, bus, layout: RunDir, start_round: int, resume: bool) -> int:
    """The rounds of a joined silo, then its final backbone and an orderly leave."""
    silo_id, config = role.silo_id, role.config
    writer = None
    try:
        writer = JsonlWriter(layout.silo_records(silo_id), truncate=not resume)
        role.on_record = lambda record: writer.write(record.as_row())
        drive([role], None, config.rounds, start_round)
        role.save_backbone(layout.backbone(silo_id))
        role.save_own_test_scores(layout.own_test_scores(silo_id))
        log.info("silo %d finished %d rounds, backbone %s", silo_id, config.rounds, role.final_hash()[:12])
        unfinished = role.leave(config.rounds - 1)
        if unfinished:
            log.warning("silo %d leaves before %s finished the last round", silo_id, sorted(unfinished))
        # the coordinator's final evaluation needs our last messages: they may still be in flight
        if not role.await_coordinator(config.rounds - 1, 2 * config.bus.deadline_s + config.bus.lease_ms / 1e3
                                      + COORDINATOR_CLOSE_MARGIN_S):
            log.info("silo %d leaves without the coordinator's word that the run is closed", silo_id)
        return 0
    finally:
        if writer is not None:
            writer.close()
        bus.close()


def main(run_dir: Path, silo_id: int, resume: bool = False, overlay: object = None) -> int:
    from fedcdl.silo.base import Diverged, LeftOut, RunAborted, WrongSecret

    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s silo-{silo_id} %(levelname)s %(message)s")
    start = time.perf_counter()
    try:
        code = run_silo(run_dir, silo_id, resume, overlay)
    except SystemExit as exit_:
        log.warning("silo %d stopped by signal", silo_id)
        return int(exit_.code or 1)
    except WrongSecret as err:
        log.error("%s", err)
        return EXIT_STARTUP_FAILED
    except StartupFailed as err:
        if isinstance(err.__cause__, USER_ERRORS + (RunAborted,)):  # the user's to fix: one line, no traceback
            log.error("silo %d failed to start: %s", silo_id, err.__cause__)
        else:
            log.exception("silo %d failed to start", silo_id)
        return EXIT_STARTUP_FAILED
    except LeftOut as err:
        log.error("%s", err)
        return EXIT_ABSENT
    except Diverged as err:
        log.error("%s", err)
        return EXIT_DIVERGED
    except OSError as err:  # a full or read-only disk, a missing file: one line naming it
        log.error("silo %d failed: %s", silo_id, os_error_line(err))
        return 1
    except Exception:
        log.exception("silo %d failed", silo_id)
        return 1
    log.info("silo %d exits after %.1f s (pid %d, %.1f s CPU)", silo_id, time.perf_counter() - start, os.getpid(),
             time.process_time())
    return code
