"""From command-line flags to a finished run: config, data, run directory, progress, summary."""

from __future__ import annotations

import dataclasses
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from coordinator.rundir import RunDir
from silo.config import BusConfig, ConfigError, RunConfig, TrainConfig

console = Console()


@dataclass(frozen=True)
class RunRequest:
    mode: str = "dfl"
    algo: str = "cdl"
    model: str = "dronet"
    topology: str = "gaia"
    overlay: str = "ring"
    rounds: int = 10
    local_steps: int = 1
    seed: int = 0
    bus: str = "zenoh"
    out: Path | None = None
    data: Path | None = None
    batch_size: int = 32
    lr: float = 1e-3
    beta: float = 0.5
    beta_schedule: str = "constant"
    mu: float = 0.01
    eval_every: int = 1
    deadline: float = 120.0
    codec: str = "raw"
    zenoh_mode: str = "peer"
    routers: tuple[str, ...] = ()
    emulate_wan: bool = False
    matcha_budget: float = 0.5
    config: Path | None = None
    image_size: int = 200
    checkpoint_every: int = 5
    resume: Path | None = None
    recipe: dict[str, Any] = dataclasses.field(default_factory=dict)  # [train] model-recipe keys given as flags


def topology_silos(topology: str) -> int:
    from topologies import load_underlay

    return load_underlay(topology).num_silos


def default_dataset(silos: int, image_size: int, seed: int = 0) -> Path:
    """The built-in synthetic non-IID set for ``silos`` silos, generated once into the cache."""
    from coordinator.cli import default_cache_dir
    from silo.data import SYNTH_PRESETS, synthesize

    preset = dict(SYNTH_PRESETS["small"])
    preset.update({"silos": silos, "image_size": image_size, "seed": seed})
    path = default_cache_dir() / f"synthetic-small-{silos}silos-{image_size}px-seed{seed}"
    if not (path / "manifest.json").exists():
        console.print(f"[cyan]generating the built-in synthetic driving set[/] -> {path}")
        synthesize(path, **preset)
    return path


def build_config(request: RunRequest) -> RunConfig:
    base = RunConfig.load(request.config) if request.config else RunConfig()
    silos = topology_silos(request.topology) if request.mode != "cll" or not request.config else base.silos
    network = re.sub(r"[^A-Za-z0-9_.-]", "_", Path(request.topology).stem)
    run_id = f"{request.mode}-{request.algo}-{request.model}-{network}-s{request.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    data = request.data
    if data is None:
        data = default_dataset(silos, request.image_size)
    train = dataclasses.replace(base.train, batch_size=request.batch_size, lr=request.lr,
                                local_steps=request.local_steps, beta=request.beta,
                                beta_schedule=request.beta_schedule, fedprox_mu=request.mu, codec=request.codec,
                                **request.recipe)
    bus = dataclasses.replace(base.bus, kind=request.bus, zenoh_mode=request.zenoh_mode,
                              routers=tuple(request.routers), deadline_s=request.deadline,
                              emulate_wan=request.emulate_wan)
    config = dataclasses.replace(base, run_id=run_id, mode=request.mode, algo=request.algo, model=request.model,
                                 topology=request.topology, overlay=request.overlay, silos=silos,
                                 rounds=request.rounds, seed=request.seed, data=str(Path(data).resolve()),
                                 eval_every=request.eval_every, matcha_budget=request.matcha_budget,
                                 checkpoint_every=request.checkpoint_every, train=train, bus=bus)
    if request.emulate_wan and request.bus != "zenoh":
        raise ValueError("--emulate-wan holds messages in real silo processes: it needs --bus zenoh")
    try:
        return config.validate()
    except ConfigError as err:
        raise ValueError(f"bad option: {err}") from None


class RoundProgress:
    """A rich progress bar showing round, RMSE and cycle time."""

    def __init__(self, total: int, label: str) -> None:
        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[status]}"), TimeElapsedColumn(), console=console,
                                 transient=False)
        self.task = self.progress.add_task(label, total=total, status="")
        self.rmse: float | None = None

    def __enter__(self) -> "RoundProgress":
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def __call__(self, round_k: int, record: Any) -> None:
        status = []
        if record is not None and getattr(record, "rmse", None) is not None:
            self.rmse = record.rmse
        if self.rmse is not None:
            status.append(f"RMSE {self.rmse:.4f}")
        cycle = getattr(record, "cycle_time_ms", None) if record is not None else None
        if cycle is not None and cycle == cycle:
            status.append(f"cycle {cycle:.0f} ms")
        self.progress.update(self.task, completed=round_k + 1, status="  ".join(status))


def execute(request: RunRequest) -> int:
    if request.resume is not None:
        from coordinator.launcher import launch

        run_dir = RunDir(Path(request.resume))
        config = RunConfig.load(run_dir.config)
        if config.bus.kind != "zenoh":
            raise ValueError(f"{run_dir.root}: only Zenoh runs (one process per silo) can be resumed")
        code, summary = launch(run_dir, config, resume=True)
        if summary:
            print_summary(summary, run_dir.root)
        return code
    config = build_config(request)
    out = request.out or Path("runs") / config.run_id
    run_dir = RunDir(Path(out)).create()
    config.save(run_dir.config)
    label = f"{config.mode.upper()} {config.algo} {config.topology}"
    if config.mode == "cll":
        from coordinator.engine import run_cll

        with RoundProgress(config.rounds, label) as progress:
            summary = run_cll(config, run_dir, progress)
    elif config.bus.kind == "memory":
        from coordinator.engine import run_memory

        with RoundProgress(config.rounds, label) as progress:
            summary = run_memory(config, run_dir, progress)
    else:
        from coordinator.launcher import launch

        code, summary = launch(run_dir, config)
        if code != 0:
            if summary:
                print_summary(summary, run_dir.root)
            return code
    print_summary(summary, run_dir.root)
    return 0


def _fmt(value: Any, digits: int = 4) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def print_summary(summary: dict[str, Any], run_dir: Path | RunDir) -> None:
    root = run_dir.root if isinstance(run_dir, RunDir) else run_dir
    table = Table(title=f"{summary['mode'].upper()} {summary['algo']} {summary['model']} on {summary['topology']}"
                        f" ({summary['silos']} silos, {summary['rounds']} rounds, bus {summary['bus']})")
    for column in ("method", "RMSE", "MAE", "params", "cycle ms (measured)", "cycle ms (simulated)"):
        table.add_column(column, justify="right" if column != "method" else "left")
    measured = (summary.get("cycle_time_ms_measured") or {}).get("mean")
    table.add_row(f"{summary['mode'].upper()}-{summary['algo']}", _fmt(summary.get("rmse")),
                  _fmt(summary.get("mae")), f"{summary.get('params') or 0:,}", _fmt(measured, 1),
                  _fmt(summary.get("cycle_time_ms_simulated"), 1))
    for name, scores in (summary.get("baselines") or {}).items():
        table.add_row(name.capitalize(), _fmt(scores.get("rmse")), _fmt(scores.get("mae")), "0", "-", "-")
    console.print(table)
    console.print(f"run directory: [bold]{root}[/]  (summary.json, records/, plots/)")
