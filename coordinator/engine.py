"""In-process runs: every silo and the coordinator on one in-memory bus, driven phase by phase.

The silos and the coordinator are the very objects a Zenoh run puts in separate processes
(:class:`silo.node.SiloNode`, :class:`coordinator.server.SflServer` /
:class:`~coordinator.server.DflObserver`); only the bus and the scheduling differ, so a
seeded run gives the same weights here and over Zenoh. CLL trains one model on the union
of the silos' data.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from runtime.report import finalize, write_run_meta
from runtime.rundir import RunDir
from coordinator.server import CoordinatorRecord, DflObserver, SflServer, score_per_silo
from proto.bus import MemoryHub
from silo.aggregate import state_hash
from runtime.settings import RunConfig
from silo.evaluate import constant_baseline, evaluate, random_baseline
from silo.learner import LocalLearner, configure_torch, exchanged_float_count, init_model, run_parameter_count
from silo.node import SiloNode
from silo.process import build_run_overlay
from runtime.records import JsonlWriter
from runtime.storage import atomic_write_bytes

Progress = Callable[[int, CoordinatorRecord | None], None]


def open_run_data(config: RunConfig):
    from silo.data import open_dataset

    if not config.data:
        raise ValueError("[run] data: no dataset given (use --data DIR or let `fedcdl run` build the default)")
    dataset = open_dataset(config.data)
    if config.mode != "cll" and dataset.num_silos != config.silos:
        raise ValueError(f"{config.data}: dataset has {dataset.num_silos} silos, "
                         f"topology {config.topology} has {config.silos}")
    return dataset


def baselines(dataset) -> dict[str, dict[str, float]]:
    train = dataset.union_train().labels
    test = dataset.test().labels
    return {"random": random_baseline(train, test).as_dict(), "constant": constant_baseline(train, test).as_dict()}


def val_splits_of(dataset, silos: int) -> list[Any]:
    """Each silo's own held-out frames (the per-silo view); [] for a dataset without them."""
    if not hasattr(dataset, "val"):
        return []
    return [dataset.val(i) for i in range(min(silos, getattr(dataset, "num_silos", silos)))]


def save_state(path: Path, arrays: dict, metadata: dict[str, str]) -> None:
    import numpy as np
    from safetensors.numpy import save

    atomic_write_bytes(path, save({k: np.ascontiguousarray(v) for k, v in arrays.items()}, metadata=metadata))


def run_memory(config: RunConfig, run_dir: RunDir, progress: Progress | None = None,
               dataset: Any = None) -> dict[str, Any]:
    """A whole SFL or DFL run on the in-memory bus; writes the run directory, returns the summary.

    ``dataset`` (anything with ``train(i)``, ``test()``, ``union_train()``, ``image_size``)
    overrides ``config.data``; tests pass small in-memory sets this way.
    """
    configure_torch()
    started = time.perf_counter()
    dataset = dataset if dataset is not None else open_run_data(config)
    image_size = dataset.image_size
    secret = secrets.token_bytes(32)
    hub = MemoryHub()
    writers = {i: JsonlWriter(run_dir.silo_records(i), truncate=True) for i in range(config.silos)}
    coord_writer = JsonlWriter(run_dir.coordinator_records, truncate=True)
    try:
        scratch = init_model(config.model, image_size, config.seed)
        exchanged = exchanged_float_count(scratch)
        params = run_parameter_count(scratch, config.algo)
        overlay = build_run_overlay(config, exchanged)
        nodes = [SiloNode(config, i, hub.endpoint(), dataset.train(i), image_size, secret, overlay,
                          on_record=lambda rec, w=writers[i]: w.write(rec.as_row()))
                 for i in range(config.silos)]
        role = SflServer if config.mode == "sfl" else DflObserver
        coordinator = role(config, hub.endpoint(), image_size, secret, dataset.test(),
                           on_record=lambda rec: coord_writer.write(rec.as_row()),
                           star=overlay if config.mode == "sfl" else None)
        coordinator.val_splits = val_splits_of(dataset, config.silos)
        coordinator.join()
        for node in nodes:
            node.join()
        coordinator.start_clock()
        for k in range(config.rounds):
            if config.mode == "sfl":
                sent = coordinator.broadcast(k)
                for node in nodes:
                    node.sfl_round(k)
                record = coordinator.aggregate(k, bytes_tx=sent)
            else:
                for node in nodes:
                    node.local_phase(k)
                for node in nodes:
                    node.mix_phase(k)
                record = coordinator.observe(k)
            if progress is not None:
                progress(k, record)
        if config.mode == "sfl":
            coordinator.broadcast(config.rounds)
            for node in nodes:
                node.load_final_global(config.rounds)
        hashes = {}
        for node in nodes:
            node.save_backbone(run_dir.backbone(node.silo_id))
            hashes[str(node.silo_id)] = node.final_hash()
        save_state(run_dir.global_backbone, coordinator.global_state,
                   {"model": config.model, "image_size": str(image_size), "run": config.run_id})
        write_run_meta(run_dir, {
            "params": params, "exchanged_floats": exchanged, "wall_s": time.perf_counter() - started,
            "image_size": image_size, "test_frames": len(dataset.test().labels), "baselines": baselines(dataset),
            "backbone_hashes": hashes, "global_hash": state_hash(coordinator.global_state),
        })
    finally:
        for writer in writers.values():
            writer.close()
        coord_writer.close()
    return finalize(run_dir)


def run_cll(config: RunConfig, run_dir: RunDir, progress: Progress | None = None,
            dataset: Any = None) -> dict[str, Any]:
    """Centralized local learning: one learner on the union of every silo's training frames.

    A round is as many steps as the federation takes in one (silos x u), so CLL sees as many
    frames per round as FL does and the schemes compare at the same sample budget."""
    configure_torch()
    started = time.perf_counter()
    dataset = dataset if dataset is not None else open_run_data(config)
    image_size = dataset.image_size
    learner = LocalLearner(config, dataset.union_train(), image_size, silo_id=0)
    test = dataset.test()
    val_splits = val_splits_of(dataset, getattr(dataset, "num_silos", config.silos))
    exchanged = exchanged_float_count(learner.backbone)
    steps = config.train.local_steps * max(1, int(getattr(dataset, "num_silos", config.silos)))
    with JsonlWriter(run_dir.coordinator_records, truncate=True) as coord_writer, \
            JsonlWriter(run_dir.silo_records(0), truncate=True) as silo_writer:
        last = time.perf_counter()
        for k in range(config.rounds):
            t0 = time.perf_counter()
            losses = learner.train_round(k, steps=steps)
            t_train = time.perf_counter() - t0
            silo_writer.write({"silo": 0, "round": k, "steps": steps, "t_train": t_train, **losses})
            record = CoordinatorRecord(k)
            now = time.perf_counter()
            record.cycle_time_ms = (now - last) * 1e3
            last = now
            if k % config.eval_every == 0 or k == config.rounds - 1:
                t0 = time.perf_counter()
                result = evaluate(learner.backbone, test)
                score_per_silo(learner.backbone, val_splits, record)
                record.rmse, record.mae, record.t_eval = result.rmse, result.mae, time.perf_counter() - t0
            coord_writer.write(record.as_row())
            if progress is not None:
                progress(k, record)
    arrays = learner.backbone_arrays()
    save_state(run_dir.global_backbone, arrays, {"model": config.model, "image_size": str(image_size),
                                                 "run": config.run_id})
    write_run_meta(run_dir, {
        "params": learner.parameter_count(), "exchanged_floats": exchanged,
        "wall_s": time.perf_counter() - started, "image_size": image_size,
        "test_frames": len(test.labels), "baselines": baselines(dataset),
        "backbone_hashes": {"0": state_hash(arrays)}, "global_hash": state_hash(arrays),
    })
    return finalize(run_dir)
