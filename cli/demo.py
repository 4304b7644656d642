"""`fedcdl demo`: Gaia (11 silos) CDL-DFL on the ring over Zenoh, sized to teach in minutes.

The demo's settings are the run defaults with the few below changed (so `fedcdl run` with
the same flags is the same run). ``--paper`` takes the paper's 200x200 frames and budget
instead: the same processes, far longer.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from fedcdl.cli.common import console, one_line_errors, run_settings, setting_choices
from fedcdl.cli.run import execute_and_report

# 64 px frames make a local step ~10x cheaper than 200 px on this CPU, so 11 silo processes on
# two cores take 100 rounds of u = 2 in about four minutes: enough to reach ~60 % of the
# Constant baseline's RMSE (measured: docs/PERFORMANCE.md, section 8).
DEMO = {"mode": "dfl", "algo": "cdl", "model": "dronet", "topology": "gaia", "overlay": "ring",
        "bus.kind": "zenoh", "rounds": 100, "local_steps": 2, "eval_every": 10, "seed": 0}
DEMO_IMAGE_SIZE = 64
PAPER = {**DEMO, "rounds": 40, "local_steps": 1, "eval_every": 5}
PAPER_IMAGE_SIZE = 200
Bus = setting_choices("bus")


def demo(
    rounds: Optional[int] = typer.Option(None, min=1, help=f"communication rounds [default: {DEMO['rounds']}]"),
    out: Optional[Path] = typer.Option(None, help="run directory [default: runs/<run id>]"),
    bus: Optional[Bus] = typer.Option(None, help="zenoh: 12 OS processes | memory: one, in lockstep "
                                                 f"[default: {DEMO['bus.kind']}]"),
    emulate_wan: bool = typer.Option(False, help="hold messages until their delay-model arrival time"),
    paper: bool = typer.Option(False, help=f"the paper's {PAPER_IMAGE_SIZE}x{PAPER_IMAGE_SIZE} frames, u = 1, "
                                           f"{PAPER['rounds']} rounds (much slower)"),
    force: bool = typer.Option(False, help="--out holds a run: move it aside (named) instead of refusing"),
) -> None:
    """Gaia (11 silos) CDL-DFL on the ring over Zenoh, on the built-in synthetic non-IID set."""
    given = dict(PAPER if paper else DEMO)
    if rounds is not None:
        given["rounds"] = rounds
    if bus is not None:
        given["bus.kind"] = bus
    if emulate_wan:
        given["emulate_wan"] = True
    with one_line_errors():
        settings = run_settings(None, given, image_size=PAPER_IMAGE_SIZE if paper else DEMO_IMAGE_SIZE)
        code = execute_and_report(settings, out, force)  # the results, then where the cycle time went
    raise typer.Exit(code)
