"""`fedcdl silo` and `fedcdl coordinator`: one process of a Zenoh run (the launcher, compose
services and operators on other hosts start these)."""

from __future__ import annotations

from pathlib import Path

import typer


def check_run_dir(run_dir: Path, silo_id: int | None = None) -> None:
    """What a process reads before it starts: the run's config.toml, its secret (present, a key,
    mode 0600), and the silo index against the run's silos. A missing or bad one is a usage error:
    one line, exit 2, before any session is opened."""
    from fedcdl.cli.common import one_line_errors
    from fedcdl.runtime.rundir import RunDir
    from fedcdl.runtime.settings import ConfigError, RunConfig

    layout = RunDir(run_dir)
    with one_line_errors():
        config = RunConfig.load(layout.config)
        layout.read_secret()
        if silo_id is not None and silo_id >= config.silos:
            raise ConfigError(f"--id {silo_id}: run {config.run_id} has {config.silos} silos "
                              f"(ids 0 to {config.silos - 1})")


def silo(run_dir: Path = typer.Option(..., help="run directory written by the launcher or `fedcdl prepare`"),
         id: int = typer.Option(..., "--id", min=0, help="silo index"),
         resume: bool = typer.Option(False, help="load the newest checkpoint and rejoin the run")) -> None:
    """Run one silo process of a Zenoh run."""
    from fedcdl.silo.process import main

    check_run_dir(run_dir, id)
    raise typer.Exit(main(run_dir, id, resume))


def coordinator(run_dir: Path = typer.Option(..., help="run directory written by the launcher or `fedcdl prepare`"),
                resume: bool = typer.Option(False, help="continue from the newest checkpoint")) -> None:
    """Run the coordinator process of a Zenoh run: SFL server or DFL observer."""
    from fedcdl.coordinator.process import main

    check_run_dir(run_dir)
    raise typer.Exit(main(run_dir, resume))
