"""From settings to a finished run: what a run derives, and the one place that picks how it runs.

`fedcdl run`, `fedcdl demo`, `fedcdl table` and `fedcdl prepare` all end here: the
settings (a config file or the defaults, with only what was given changed) are completed
with what a run derives from them (silo count, run id, default dataset), checked against
the method registries, and executed over the bus they name.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import ConfigError, RunConfig

Progress = Callable[[int, Any], None]
Say = Callable[[str], None]

DEFAULT_IMAGE_SIZE = 200  # the default synthetic set's frames: the paper's 200x200
DEFAULT_PRESET = "small"


def new_run_id(config: RunConfig) -> str:
    from fedcdl.launch.data import topology_slug

    return (f"{config.mode}-{config.algo}-{config.model}-{topology_slug(config.topology)}-s{config.seed}-"
            f"{time.strftime('%Y%m%d-%H%M%S')}")


def resolve(config: RunConfig, *, run_id: str | None = None, image_size: int | None = None,
            keep_silos: bool = False, announce: Say | None = None) -> RunConfig:
    """The settings completed with what a run derives from them, then checked.

    Silos come from the topology (CLL from a file keeps its own: ``keep_silos``); the run id
    is new unless given; without ``[run] data`` the built-in synthetic set for the topology
    (``image_size`` px) is generated into the cache once and used."""
    from fedcdl.launch.data import synthetic_dataset, topology_silos
    from fedcdl.learn.catalog import check_methods

    silos = config.silos if keep_silos and config.mode == "cll" else topology_silos(config.topology)
    data = config.data
    if not data:
        data = str(synthetic_dataset(DEFAULT_PRESET, silos, image_size or DEFAULT_IMAGE_SIZE, announce=announce))
    config = config.replace(silos=silos, data=str(Path(data).resolve()))
    config = config.replace(run_id=run_id or new_run_id(config)).validate()
    if config.bus.emulate_wan and config.bus.kind != "zenoh" and config.mode != "cll":
        raise ConfigError("[bus] emulate_wan holds messages in real silo processes: it needs bus kind zenoh")
    check_methods(config)
    return config


def execute(config: RunConfig, run_dir: RunDir, progress: Progress | None = None,
            say: Say = print) -> tuple[int, dict[str, Any]]:
    """Run ``config`` into ``run_dir`` (created) over the bus it names; (exit status, summary)."""
    run_dir.create()
    config.save(run_dir.config)
    if config.mode == "cll":
        from fedcdl.launch.engine import run_cll

        return 0, run_cll(config, run_dir, progress)
    if config.bus.kind == "memory":
        from fedcdl.launch.engine import run_memory

        return 0, run_memory(config, run_dir, progress)
    from fedcdl.launch.launcher import launch

    return launch(run_dir, config, progress=progress, say=say)


def resume(run_dir: RunDir, progress: Progress | None = None, say: Say = print) -> tuple[int, dict[str, Any]]:
    """Continue a stopped Zenoh run in ``run_dir`` from the newest round all its processes saved."""
    from fedcdl.launch.launcher import launch

    config = RunConfig.load(run_dir.config)
    if config.bus.kind != "zenoh":
        raise ConfigError(f"{run_dir.root}: only Zenoh runs (one process per silo) can be resumed")
    return launch(run_dir, config, progress=progress, say=say, resume=True)


def claim_run_dir(path: Path, force: bool = False, say: Say = print) -> RunDir:
    """A run directory for a new run: ``path`` must not hold a run already (config.toml,
    records or a summary). With ``force`` the old one is moved aside, named, never deleted."""
    layout = RunDir(Path(path))
    holds_run = layout.config.exists() or layout.summary.exists() or layout.records.exists()
    if holds_run:
        if not force:
            raise FileExistsError(f"{layout.root}: already holds a run; pick another --out, "
                                  "or --force to move it aside")
        aside = layout.root.with_name(f"{layout.root.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
        layout.root.rename(aside)
        say(f"moved the run that was in {layout.root} to {aside}")
    return layout.create()

