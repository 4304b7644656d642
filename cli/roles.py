"""`fedcdl silo` and `fedcdl coordinator`: one process of a Zenoh run (the launcher, compose
services and operators on other hosts start these)."""

from __future__ import annotations

from pathlib import Path

import typer


def silo(run_dir: Path = typer.Option(..., help="run directory written by the launcher or `fedcdl prepare`"),
         id: int = typer.Option(..., "--id", min=0, help="silo index"),
         resume: bool = typer.Option(False, help="load the newest checkpoint and rejoin the run")) -> None:
    """Run one silo process of a Zenoh run."""
    from fedcdl.silo.process import main

    raise typer.Exit(main(run_dir, id, resume))


def coordinator(run_dir: Path = typer.Option(..., help="run directory written by the launcher or `fedcdl prepare`"),
                resume: bool = typer.Option(False, help="continue from the newest checkpoint")) -> None:
    """Run the coordinator process of a Zenoh run: SFL server or DFL observer."""
    from fedcdl.coordinator.process import main

    raise typer.Exit(main(run_dir, resume))
