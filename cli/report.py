"""`fedcdl report RUN_DIR`: rebuild summary.json and the plots of a run from its records."""

from __future__ import annotations

from pathlib import Path

import typer

from fedcdl.cli.common import console, one_line_errors, print_summary


def report(run_dir: Path = typer.Argument(..., help="a run directory"),
           log: str = typer.Option("none", "--log", help="also write the records as: none | tensorboard "
                                                         "(RUN_DIR/tensorboard/, needs the tensorboard extra)"),
           plot_format: str = typer.Option("png", help="plots/ as png | svg | pdf")) -> None:
    """Rebuild summary.json and the plots of a run from its records."""
    from fedcdl.runtime.report import finalize
    from fedcdl.runtime.tracking import require, track

    from fedcdl.runtime.plots import PLOT_FORMATS

    if plot_format not in PLOT_FORMATS:
        raise typer.BadParameter(f"{plot_format!r}: use one of {list(PLOT_FORMATS)}", param_hint="--plot-format")
    with one_line_errors():
        require(log)
        summary = finalize(run_dir, plot_format=plot_format)
        written = track(log, run_dir)
    print_summary(summary, run_dir)
    if written is not None:
        console.print(f"{log}: {written}")
