"""In-process runs: every silo and the coordinator on one in-memory bus, in lockstep.

The roles are the very objects a Zenoh run puts in separate processes (silo.roles,
coordinator.roles) and the loop is the same round driver (runtime.driver); only the bus
and the scheduling differ, so a seeded run gives the same weights here and over Zenoh.
CLL trains one model on the union of the silos' data (coordinator.central).
"""

from __future__ import annotations

import dataclasses

import secrets
import time
from collections.abc import Callable
from typing import Any

from fedcdl.coordinator.base import CoordinatorRecord, own_test_splits_of, val_splits_of, write_run_facts
from fedcdl.coordinator.central import CentralLearner
from fedcdl.coordinator.roles import coordinator_role
from fedcdl.proto.factory import new_hub, open_bus
from fedcdl.runtime.allocator import keep_freed_memory
from fedcdl.runtime.driver import drive
from fedcdl.runtime.records import JsonlWriter
from fedcdl.runtime.report import finalize
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.session import build_run_overlay
from fedcdl.runtime.settings import RunConfig
from fedcdl.learn.learner import configure_torch, exchanged_float_count, init_model
from fedcdl.silo.roles import silo_role

Progress = Callable[[int, CoordinatorRecord | None], None]


def open_run_data(config: RunConfig) -> Any:
    """The run's dataset, checked against the topology's silo count."""
    from fedcdl.learn.data import open_dataset

    if not config.data:
        raise ValueError("[run] data: no dataset given (use --data DIR or let `fedcdl run` build the default)")
    dataset = open_dataset(config.data)
    if config.mode != "cll" and dataset.num_silos != config.silos:
        raise ValueError(f"{config.data}: dataset has {dataset.num_silos} silos, "
                         f"topology {config.topology} has {config.silos}")
    return dataset


def build_roles(config: RunConfig, dataset: Any, silo_record: Callable[[int, Any], None] | None = None,
                coordinator_record: Callable[[Any], None] | None = None) -> tuple[list[Any], Any]:
    """Every silo and the coordinator of a run on one in-memory hub, joined, clock started."""
    image_size = dataset.image_size
    secret = secrets.token_bytes(32)
    hub = new_hub()
    bus = dataclasses.replace(config.bus, kind="memory")  # every role in this one process: the memory bus joins them
    model = init_model(config.model, image_size, config.seed)
    overlay = build_run_overlay(config, exchanged_float_count(model, config.algo))
    silos = []
    own_tests = own_test_splits_of(dataset, config.silos)
    vals = val_splits_of(dataset, config.silos)
    for i in range(config.silos):
        on_record = None if silo_record is None else (lambda rec, i=i: silo_record(i, rec))
        silo = silo_role(config.mode)(config, i, dataset.train(i), image_size, secret, overlay, on_record=on_record)
        silo.own_test = own_tests[i] if i < len(own_tests) else None
        silo.own_val = vals[i] if i < len(vals) else None
        silo.connect(open_bus(bus, "silo", silo.silo_id, hub=hub))
        silos.append(silo)
    coordinator = coordinator_role(config.mode)(
        config, open_bus(bus, "coordinator", hub=hub), image_size, secret, dataset.test(), on_record=coordinator_record,
        overlay=overlay if config.mode == "sfl" else None, val_splits=val_splits_of(dataset, config.silos),
        own_test_splits=own_tests)
    coordinator.join()
    for silo in silos:
        silo.join()
    coordinator.start_clock()
    return silos, coordinator


def run_memory(config: RunConfig, run_dir: RunDir, progress: Progress | None = None,
               dataset: Any = None) -> dict[str, Any]:
    """A whole SFL or DFL run on the in-memory bus; writes the run directory, returns the summary.

    ``dataset`` (anything with ``train(i)``, ``test()``, ``union_train()``, ``image_size``)
    overrides ``config.data``; tests pass small in-memory sets this way.
    """
    configure_torch()
    keep_freed_memory()
    started = time.perf_counter()
    dataset = dataset if dataset is not None else open_run_data(config)
    writers = {i: JsonlWriter(run_dir.silo_records(i), truncate=True) for i in range(config.silos)}
    coord_writer = JsonlWriter(run_dir.coordinator_records, truncate=True)
    try:
        silos, coordinator = build_roles(config, dataset, lambda i, rec: writers[i].write(rec.as_row()),
                                         lambda rec: coord_writer.write(rec.as_row()))
        drive(silos, coordinator, config.rounds, progress=progress)
        hashes = {}
        for silo in silos:
            silo.save_backbone(run_dir.backbone(silo.silo_id))
            hashes[str(silo.silo_id)] = silo.final_hash()
            silo.save_own_test_scores(run_dir.own_test_scores(silo.silo_id))
        write_run_facts(run_dir, config, coordinator.model, dataset, time.perf_counter() - started, hashes,
                        coordinator.final_state)
    finally:
        for writer in writers.values():
            writer.close()
        coord_writer.close()
    return finalize(run_dir)


def run_cll(config: RunConfig, run_dir: RunDir, progress: Progress | None = None,
            dataset: Any = None) -> dict[str, Any]:
    """Centralized local learning (coordinator.central), driven like every other run."""
    from fedcdl.learn.aggregate import state_hash

    configure_torch()
    keep_freed_memory()
    started = time.perf_counter()
    dataset = dataset if dataset is not None else open_run_data(config)
    val_splits = val_splits_of(dataset, getattr(dataset, "num_silos", config.silos))
    own_tests = own_test_splits_of(dataset, getattr(dataset, "num_silos", config.silos))
    with JsonlWriter(run_dir.coordinator_records, truncate=True) as coord_writer, \
            JsonlWriter(run_dir.silo_records(0), truncate=True) as silo_writer:
        central = CentralLearner(config, dataset, val_splits, on_record=lambda rec: coord_writer.write(rec.as_row()),
                                 on_step_row=silo_writer.write, own_test_splits=own_tests)
        drive([], central, config.rounds, progress=progress)
    central.save_own_test_scores(run_dir, own_tests, val_splits)
    state = central.global_state
    write_run_facts(run_dir, config, central.learner.backbone, dataset, time.perf_counter() - started,
                    {"0": state_hash(state)}, state)
    return finalize(run_dir)
