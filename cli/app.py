"""The `fedcdl` console script: one typer app, one module per command; heavy imports inside commands."""

from __future__ import annotations

from typing import Optional

import typer

from fedcdl.cli import chaos, compose, data, demo, export, report, roles, router, run, table, topology
from fedcdl.cli.common import RegistryCommand, plain_help

app = typer.Typer(help="fedcdl: federated autonomous driving with Contrastive Divergence Loss over Zenoh.",
                  no_args_is_help=True, pretty_exceptions_show_locals=False)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"fedcdl {version('fedcdl')}")
        except PackageNotFoundError:  # run from a checkout that was never installed
            typer.echo("fedcdl (not installed)")
        raise typer.Exit()


@app.callback()
def main_options(version: Optional[bool] = typer.Option(None, "--version", callback=_version, is_eager=True,
                                                        help="print the version and exit")) -> None:
    """fedcdl: federated autonomous driving with Contrastive Divergence Loss over Zenoh."""


app.command("run", cls=RegistryCommand)(run.run)
app.command("demo")(demo.demo)
app.command("table")(table.table)
app.command("report")(report.report)
app.command("chaos", cls=chaos.ChaosCommand)(chaos.chaos)
app.add_typer(data.app, name="data")
app.add_typer(topology.app, name="topology")
app.command("compose")(compose.compose)
app.command("prepare")(compose.prepare)
app.command("export")(export.export)
app.command("predict")(export.predict)
app.command("router", help="Run a Zenoh router-mode session (for client-mode runs).")(router.router)
app.command("silo")(roles.silo)
app.command("coordinator")(roles.coordinator)


plain_help(app)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
