"""From settings to a finished run: what a run derives, and the one place that picks how it runs.

`fedcdl run`, `fedcdl demo`, `fedcdl table` and `fedcdl prepare` all end here: the
settings (a config file or the defaults, with only what was given changed) are completed
with what a run derives from them (silo count, run id, default dataset), checked against
the method registries, and executed over the bus they name.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import ConfigError, RunConfig

Progress = Callable[[int, Any], None]
Say = Callable[[str], None]

DEFAULT_IMAGE_SIZE = 200  # the default synthetic set's frames: the paper's 200x200
DEFAULT_PRESET = "small"


def new_run_id(config: RunConfig) -> str:
    """mode-algo-model-topology-seed-time-suffix: the random suffix keeps two runs started in the
    same second (a sweep) apart; at most 64 characters, the key expressions' limit."""
    import secrets

    from fedcdl.launch.data import topology_slug

    head = f"{config.mode}-{config.algo}-{config.model}-{topology_slug(config.topology)}-s{config.seed}"
    tail = f"{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"
    return f"{head[:64 - len(tail) - 1]}-{tail}"


def resolve(config: RunConfig, *, run_id: str | None = None, image_size: int | None = None,
            keep_silos: bool = False, announce: Say | None = None) -> RunConfig:
    """The settings completed with what a run derives from them, then checked.

    Silos come from the topology (CLL from a file keeps its own: ``keep_silos``); the run id
    is new unless given; without ``[run] data`` the built-in synthetic set for the topology
    (``image_size`` px) is generated into the cache once and used. Everything is checked
    (:func:`check_inputs`) before that set is generated or anything else is written: a run
    refused leaves nothing behind."""
    from fedcdl.launch.data import synthetic_dataset, topology_silos

    silos = config.silos if keep_silos and config.mode == "cll" else topology_silos(config.topology)
    config = config.replace(silos=silos, data=str(Path(config.data).resolve()) if config.data else "")
    config = config.replace(run_id=run_id or new_run_id(config)).validate()
    check_inputs(config, image_size)
    if not config.data:
        data = synthetic_dataset(DEFAULT_PRESET, silos, image_size or DEFAULT_IMAGE_SIZE, announce=announce)
        config = config.replace(data=str(data.resolve())).validate()
    return config


def check_inputs(config: RunConfig, image_size: int | None = None) -> None:
    """Every input of a run, checked before anything is generated or created; ConfigError (or
    the data cache's DataError, a ValueError) names what and where, in one line.

    The methods (algo, model, codec) against their registries, the overlay, the emulated WAN's
    bus, the peer-mode ports, and a given data cache: its manifest and files, its silo count
    against the topology's, its frame size against ``image_size`` when one was asked for."""
    from fedcdl.learn.catalog import check_methods

    if config.bus.emulate_wan and config.processes != "per_silo" and config.mode != "cll":
        raise ConfigError("[bus] emulate_wan holds messages in real silo processes: it needs processes = 'per_silo'")
    check_methods(config)
    if config.mode == "dfl":
        from fedcdl.topologies.overlays import resolve_overlay_name

        try:
            resolve_overlay_name(config.overlay)
        except ValueError as err:
            raise ConfigError(f"[run] overlay: {err}") from None
    check_ports(config)
    if config.data:
        check_data(config, image_size)


def check_data(config: RunConfig, image_size: int | None = None) -> None:
    """The run's data cache opens (manifest, files, labels), holds one split per silo of the
    topology, and has frames of ``image_size`` px where a size was asked for (a cache is never
    resized: a run that asked for 32 px and trained at 64 px would report the wrong thing)."""
    from fedcdl.learn.data import open_dataset

    dataset = open_dataset(config.data)
    if config.mode != "cll" and dataset.num_silos != config.silos:
        raise ConfigError(f"{config.data}: the cache holds {dataset.num_silos} silos' data, topology "
                          f"{config.topology!r} has {config.silos} silos")
    if image_size is not None and image_size != dataset.image_size:
        raise ConfigError(f"--image-size {image_size}: the cache {config.data} holds {dataset.image_size} px frames; "
                          f"drop --image-size, or use a cache of {image_size} px frames (fedcdl data synth "
                          f"--image-size {image_size})")


def check_ports(config: RunConfig) -> None:
    """Peer mode with a fixed base port: every port of the run (coordinator, then one a silo)
    fits below 65536 and is free on the host now (0 picks free ones at launch)."""
    bus = config.bus
    if config.mode == "cll" or bus.kind != "zenoh" or bus.zenoh_mode != "peer" or bus.base_port == 0:
        return
    last = bus.base_port + config.silos
    if last > 65535:
        raise ConfigError(f"[bus] base_port: {bus.base_port} + {config.silos} silos needs ports up to {last}, "
                          "above 65535")
    import socket

    for port in range(bus.base_port, last + 1):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            try:
                sock.bind((bus.host, port))
            except OSError as err:
                who = "the coordinator" if port == bus.base_port else f"silo {port - bus.base_port - 1}"
                raise ConfigError(f"[bus] base_port: port {port} on {bus.host} ({who}'s) cannot be bound: "
                                  f"{err.strerror or err}") from None


LAUNCHERS = ("local", "ray")  # who starts a Zenoh run's processes: this machine, or a Ray cluster


def execute(config: RunConfig, run_dir: RunDir, progress: Progress | None = None,
            say: Say = print, launcher: str = "local", ray_address: str | None = None) -> tuple[int, dict[str, Any]]:
    """Run ``config`` into ``run_dir`` (created) over the bus it names; (exit status, summary).
    The saved config.toml spells out every setting of the run's method, defaults included.
    ``launcher`` ray: its processes on the Ray cluster at ``ray_address`` (always over Zenoh)."""
    from fedcdl.learn.method import completed

    config = launcher_settings(completed(config), launcher)
    run_dir.create()
    config.save(run_dir.config)
    if config.mode == "cll":
        from fedcdl.launch.engine import run_cll

        return 0, run_cll(config, run_dir, progress)
    if config.processes == "one":
        from fedcdl.launch.engine import run_memory

        return 0, run_memory(config, run_dir, progress)
    if launcher == "ray":
        from fedcdl.launch.ray_launcher import launch_ray

        return launch_ray(run_dir, config, progress=progress, say=say, address=ray_address)
    from fedcdl.launch.launcher import launch

    return launch(run_dir, config, progress=progress, say=say)


def launcher_settings(config: RunConfig, launcher: str) -> RunConfig:
    """The settings as ``launcher`` runs them: ray runs one Zenoh process per silo."""
    if launcher not in LAUNCHERS:
        raise ConfigError(f"launcher: {launcher!r} is not one of {', '.join(LAUNCHERS)}")
    if launcher == "ray":
        if config.mode == "cll":
            raise ConfigError("--launcher ray: a CLL run is one process; run it with the local launcher")
        config = config.with_overrides("--launcher ray", **{"bus.kind": "zenoh"})
    return config


def resume(run_dir: RunDir, progress: Progress | None = None, say: Say = print, launcher: str = "local",
           ray_address: str | None = None) -> tuple[int, dict[str, Any]]:
    """Continue a stopped Zenoh run in ``run_dir`` from the newest round all its processes saved
    (on this machine, or on the Ray cluster: either can continue a run the other started)."""
    config = RunConfig.load(run_dir.config)
    if config.processes != "per_silo":
        raise ConfigError(f"{run_dir.root}: only runs of one process per silo can be resumed")
    run_dir.read_secret()  # missing, unreadable by us or readable by others: one line before any process starts
    launcher_settings(config, launcher)
    if launcher == "ray":
        from fedcdl.launch.ray_launcher import launch_ray

        return launch_ray(run_dir, config, progress=progress, say=say, resume=True, address=ray_address)
    from fedcdl.launch.launcher import launch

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


@contextlib.contextmanager
def new_run_dir(path: Path, force: bool = False, say: Say = print) -> Iterator[RunDir]:
    """:func:`claim_run_dir` for the run inside the ``with``: if the run fails before any round
    is recorded (a process that cannot start, a bad file found late), what it made is removed
    again, so the corrected command is not refused ("already holds a run"). What was in the
    folder before, and a run that recorded a round, are never touched."""
    root = Path(path)
    old = RunDir(root)
    holds_run = old.config.exists() or old.summary.exists() or old.records.exists()  # refused, or moved aside
    existed = root.is_dir() and not holds_run
    before = set(root.iterdir()) if existed else set()
    layout = claim_run_dir(root, force, say)
    try:
        yield layout
    except BaseException:
        if not round_recorded(layout):
            discard_unstarted(layout, before, existed)
        raise


def round_recorded(layout: RunDir) -> bool:
    """Whether any process of the run recorded a round (a non-empty records/*.jsonl)."""
    with contextlib.suppress(OSError):
        return any(path.stat().st_size > 0 for path in layout.records.glob("*.jsonl"))
    return False


def discard_unstarted(layout: RunDir, before: set[Path], existed: bool) -> None:
    """Remove what a run that never started made in its directory (everything not in ``before``;
    the directory itself if it did not exist)."""
    import shutil

    if not existed:
        shutil.rmtree(layout.root, ignore_errors=True)
        return
    for entry in set(layout.root.iterdir()) - before:
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
