"""`fedcdl report RUN_DIR`: rebuild summary.json and the plots of a run from its records."""

from __future__ import annotations

from pathlib import Path

import typer

from fedcdl.cli.common import one_line_errors, print_summary


def report(run_dir: Path = typer.Argument(..., help="a run directory")) -> None:
    """Rebuild summary.json and the plots of a run from its records."""
    from fedcdl.runtime.report import finalize

    with one_line_errors():
        summary = finalize(run_dir)
    print_summary(summary, run_dir)
