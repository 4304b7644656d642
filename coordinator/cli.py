"""The `fedcdl` console script: one typer app; heavy imports happen inside commands."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from coordinator import cli_compose, cli_data, cli_export, cli_options as opts, cli_router, cli_table, cli_topology

app = typer.Typer(help="fedcdl: federated autonomous driving with Contrastive Divergence Loss over Zenoh.",
                  no_args_is_help=True, pretty_exceptions_show_locals=False, add_completion=False)
app.add_typer(cli_data.app, name="data")
app.add_typer(cli_topology.app, name="topology")
app.command("router", help="Run a Zenoh router-mode session (for client-mode runs).")(cli_router.router)
app.command("compose")(cli_compose.compose)
app.command("prepare")(cli_compose.prepare)
app.command("table")(cli_table.table)
app.command("export")(cli_export.export)
app.command("predict")(cli_export.predict)


def _fail(message: str, code: int = 2) -> None:
    from rich.console import Console

    Console(stderr=True).print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code)


def default_cache_dir() -> Path:
    return Path(os.environ.get("FEDCDL_CACHE", Path.home() / ".cache" / "fedcdl"))


@app.command()
def run(
    mode: str = typer.Option("dfl", help="cll | sfl | dfl"),
    algo: str = opts.ALGO,
    model: str = opts.MODEL,
    topology: str = opts.TOPOLOGY,
    overlay: str = opts.OVERLAY,
    rounds: int = opts.ROUNDS,
    local_steps: int = opts.LOCAL_STEPS,
    seed: int = opts.SEED,
    bus: str = typer.Option("zenoh", help="zenoh (one OS process per silo) | memory (one process)"),
    out: Optional[Path] = typer.Option(None, help="run directory (default runs/<run id>)"),
    data: Optional[Path] = typer.Option(None, help="dataset cache (fedcdl data ...); default: built-in synthetic"),
    batch_size: int = opts.BATCH_SIZE,
    lr: float = typer.Option(1e-3),
    beta: float = typer.Option(0.5, help="CDL weight beta in [0, 1]"),
    beta_schedule: str = typer.Option("constant", help="constant | linear | exp"),
    mu: float = typer.Option(0.01, help="FedProx proximal mu"),
    eval_every: int = typer.Option(1, min=1, help="evaluate the global model every N rounds"),
    deadline: float = opts.DEADLINE,
    codec: str = typer.Option("raw", help="raw | stc (sparse ternary compression)"),
    zenoh_mode: str = typer.Option("peer", help="peer (silos connect to in-neighbours) | client (via --router)"),
    router: list[str] = typer.Option([], help="router endpoint(s) for client mode, e.g. tcp/127.0.0.1:7447"),
    emulate_wan: bool = typer.Option(False, help="hold messages until their delay-model arrival time"),
    matcha_budget: float = typer.Option(0.5, help="MATCHA communication budget"),
    config: Optional[Path] = typer.Option(None, help="start from this config.toml; flags given override it"),
    image_size: int = opts.IMAGE_SIZE,
    checkpoint_every: int = typer.Option(5, min=0, help="silos checkpoint every K rounds (0: never)"),
    resume: Optional[Path] = typer.Option(None, help="continue the stopped Zenoh run in this run directory"),
    input_norm: Optional[str] = typer.Option(None, help="unit: x/255 | reference: ReLU((x/255-0.5)/0.5) [config]"),
    conv_init: Optional[str] = typer.Option(None, help="kaiming | default: PyTorch's U(+-1/sqrt(fan_in)) [config]"),
    head_init: Optional[str] = typer.Option(None, help="zero | default: nn.Linear's own [config]"),
    conv_padding: Optional[str] = typer.Option(None, help="symmetric | same (TensorFlow 'same') [config]"),
    label_step: Optional[float] = typer.Option(None, help="round training labels to multiples of this; 0: off [config]"),
) -> None:
    """Train one configuration and write its run directory.

    Flags marked [config] default to the config file's value, else to silo/config.py's."""
    from coordinator.runner import RunRequest, execute

    request = RunRequest(mode=mode, algo=algo, model=model, topology=topology, overlay=overlay, rounds=rounds,
                         local_steps=local_steps, seed=seed, bus=bus, out=out, data=data, batch_size=batch_size,
                         lr=lr, beta=beta, beta_schedule=beta_schedule, mu=mu, eval_every=eval_every,
                         deadline=deadline, codec=codec, zenoh_mode=zenoh_mode, routers=tuple(router),
                         emulate_wan=emulate_wan, matcha_budget=matcha_budget, config=config,
                         image_size=image_size, checkpoint_every=checkpoint_every, resume=resume,
                         recipe={key: value for key, value in (("input_norm", input_norm), ("conv_init", conv_init),
                                                               ("head_init", head_init),
                                                               ("conv_padding", conv_padding),
                                                               ("label_step", label_step)) if value is not None})
    try:
        code = execute(request)
    except (ValueError, FileNotFoundError, PermissionError) as err:
        _fail(str(err))
    raise typer.Exit(code)


DEMO_ROUNDS = 40


@app.command()
def demo(
    rounds: int = typer.Option(DEMO_ROUNDS, min=1, help="communication rounds"),
    out: Optional[Path] = typer.Option(None, help="run directory (default runs/<run id>)"),
    bus: str = typer.Option("zenoh", help="zenoh (12 OS processes) | memory"),
    eval_every: int = typer.Option(5, min=1, help="evaluate the global model every N rounds"),
    emulate_wan: bool = typer.Option(False, help="hold messages until their delay-model arrival time"),
) -> None:
    """Gaia (11 silos) CDL-DFL on the ring over Zenoh, on the built-in synthetic non-IID set."""
    from coordinator.runner import RunRequest, execute

    request = RunRequest(mode="dfl", algo="cdl", model="dronet", topology="gaia", overlay="ring", rounds=rounds,
                         local_steps=1, seed=0, bus=bus, out=out, eval_every=eval_every, emulate_wan=emulate_wan)
    try:
        code = execute(request)
    except (ValueError, FileNotFoundError, PermissionError) as err:
        _fail(str(err))
    raise typer.Exit(code)


@app.command()
def report(run_dir: Path = typer.Argument(..., help="a run directory")) -> None:
    """Rebuild summary.json and the plots of a run from its records."""
    from coordinator.report import finalize
    from coordinator.runner import print_summary

    try:
        summary = finalize(run_dir)
    except (ValueError, FileNotFoundError) as err:
        _fail(str(err))
    print_summary(summary, run_dir)


@app.command()
def silo(run_dir: Path = typer.Option(..., help="run directory written by the launcher"),
         id: int = typer.Option(..., "--id", min=0, help="silo index"),
         resume: bool = typer.Option(False, help="load the newest checkpoint and rejoin the run")) -> None:
    """Run one silo process of a Zenoh run (the launcher and compose services call this)."""
    from silo.process import main as silo_main

    raise typer.Exit(silo_main(run_dir, id, resume))


@app.command()
def coordinator(run_dir: Path = typer.Option(..., help="run directory written by the launcher"),
                resume: bool = typer.Option(False, help="continue from the newest checkpoint")) -> None:
    """Run the coordinator process of a Zenoh run: SFL server or DFL observer."""
    from coordinator.process import main as coordinator_main

    raise typer.Exit(coordinator_main(run_dir, resume))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
