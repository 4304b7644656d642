"""`fedcdl report RUN_DIR`: rebuild summary.json and the plots of a run from its records."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer

from fedcdl.cli.common import console, one_line_errors, print_cycle_breakdown, print_summary


def report(run_dir: Path = typer.Argument(..., help="a run directory"),
           log: Literal["none", "tensorboard"] = typer.Option("none", "--log", help="also write the records for a tracker: "
                                                         "tensorboard (RUN_DIR/tensorboard/, needs the tensorboard extra)"),
           plot_format: Literal["png", "svg", "pdf"] = typer.Option("png", help="the plots' file format")) -> None:
    """Rebuild summary.json and the plots of a run from its records."""
    from fedcdl.runtime.report import finalize
    from fedcdl.runtime.tracking import require, track

    with one_line_errors():
        require(log)
        summary = finalize(run_dir, plot_format=plot_format)
        written = track(log, run_dir)
    print_summary(summary, run_dir)
    print_cycle_breakdown(summary)
    if written is not None:
        console.print(f"{log}: {written}")
