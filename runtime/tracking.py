"""Experiment tracking: a run's records as TensorBoard scalars (``--log tensorboard``).

Written from the run directory's records, never live: ``fedcdl run --log tensorboard`` writes
them when the run has ended, and ``fedcdl report RUN_DIR --log tensorboard`` writes them for
any run directory (compose, several hosts, a run started by hand). So the scalars are the
records, whatever process wrote them, and writing them again gives the same scalars.

``RUN_DIR/tensorboard/`` holds one event file; every scalar's step is the round:

- ``eval/rmse``, ``eval/mae``: the whole test set, on the rounds that scored it;
- ``curve/rmse``, ``curve/mae``: the fixed evaluation subset (the convergence plot's points);
- ``eval/per_silo_rmse_std``: the spread of the global model over the silos' held-out frames;
- ``cycle/measured_ms``: the measured cycle time of the round;
- ``breakdown/<part>_ms``: the parts of a silo's round as docs/CYCLE_TIME.md names them
  (``compute``, ``encode_publish``, ``transfer_receive``, ``waiting``, ``mixing``, ``other``) and
  ``breakdown/silo_cycle_ms`` they add up to, the mean over silos (runtime/cycle.py);
- ``cycle/<column>_ms``: each timing column of the silos' records (``t_train``, ``t_encode``,
  ``t_publish``, ``t_wait``, ``t_mix``, ...), the mean over the silos that recorded the round,
  in ms; ``silo-<i>/<column>_ms`` the same for each silo;
- ``train/<loss>``: the mean over silos of ``loss``, ``regression`` and ``divergence``.

The tensorboard package is an optional extra (``pip install 'fedcdl[tensorboard]'``): nothing
imports it unless tracking is asked for, and then :func:`require` fails with one line.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from pathlib import Path
from typing import Any

from fedcdl.runtime.records import read_jsonl
from fedcdl.runtime.rundir import RunDir

TRACKERS = ("none", "tensorboard")
TENSORBOARD_DIR = "tensorboard"
LOSS_COLUMNS = ("loss", "regression", "divergence")


class TrackingUnavailable(RuntimeError):
    """The tracker asked for is not installed."""


def require(tracker: str) -> None:
    """Check that ``tracker`` can be written, before any run starts; one line if not."""
    if tracker not in TRACKERS:
        raise ValueError(f"--log: {tracker!r} is not one of {', '.join(TRACKERS)}")
    if tracker == "tensorboard":
        _tensorboard()


def _tensorboard() -> tuple[Any, Any, Any]:
    try:
        from tensorboard.compat.proto import event_pb2, summary_pb2
        from tensorboard.summary.writer.event_file_writer import EventFileWriter
    except ImportError:
        raise TrackingUnavailable("--log tensorboard needs the tensorboard package: "
                                  "pip install 'fedcdl[tensorboard]'") from None
    return EventFileWriter, event_pb2, summary_pb2


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def scalars(run_dir: RunDir | str | Path) -> dict[str, dict[int, float]]:
    """Every scalar the run's records give, tag -> {round: value} (what :func:`write_tensorboard` writes)."""
    from fedcdl.runtime.cycle import per_round
    from fedcdl.runtime.report import curve_rows, curve_value
    from fedcdl.runtime.settings import RunConfig

    run_dir = run_dir if isinstance(run_dir, RunDir) else RunDir(Path(run_dir))
    config = RunConfig.load(run_dir.config)
    out: dict[str, dict[int, float]] = {}

    def put(tag: str, round_k: Any, value: Any) -> None:
        number = _number(value)
        if number is not None and isinstance(round_k, int):
            out.setdefault(tag, {})[round_k] = number

    coord_rows = run_dir.coordinator_rows()
    for row in coord_rows:
        k = row.get("round")
        put("eval/rmse", k, row.get("rmse"))
        put("eval/mae", k, row.get("mae"))
        put("eval/per_silo_rmse_std", k, row.get("per_silo_rmse_std"))
        put("cycle/measured_ms", k, row.get("cycle_time_ms"))
    for row in curve_rows(coord_rows):
        put("curve/rmse", row.get("round"), curve_value(row, "rmse"))
        put("curve/mae", row.get("round"), curve_value(row, "mae"))

    silo_rows = run_dir.silo_rows(config.silos)
    for k, parts in per_round(silo_rows).items():
        for part, value in parts.items():
            put(f"breakdown/{part}_ms", k, value)
    sums: dict[str, dict[int, list[float]]] = {}
    for silo, rows in silo_rows.items():
        for row in rows:
            k = row.get("round")
            for column, value in row.items():
                number = _number(value)
                if number is None or not isinstance(k, int):
                    continue
                if column.startswith("t_"):
                    tag, number = f"{column}_ms", number * 1e3
                    put(f"silo-{silo}/{tag}", k, number)
                    sums.setdefault(f"cycle/{tag}", {}).setdefault(k, []).append(number)
                elif column in LOSS_COLUMNS:
                    sums.setdefault(f"train/{column}", {}).setdefault(k, []).append(number)
    for tag, by_round in sums.items():
        for k, values in by_round.items():
            put(tag, k, sum(values) / len(values))
    return out


def write_tensorboard(run_dir: RunDir | str | Path) -> Path:
    """Write the run's scalars as TensorBoard events into ``RUN_DIR/tensorboard/``.

    The folder is written beside its place and renamed into it, replacing an older one, so a
    reader sees the old scalars or the new ones, never half of them."""
    writer_class, event_pb2, summary_pb2 = _tensorboard()
    run_dir = run_dir if isinstance(run_dir, RunDir) else RunDir(Path(run_dir))
    values = scalars(run_dir)
    final = run_dir.root / TENSORBOARD_DIR
    staging = run_dir.root / f".{TENSORBOARD_DIR}.tmp-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    try:
        writer = writer_class(str(staging))
        wall_time = time.time()
        try:
            for tag in sorted(values):
                for k in sorted(values[tag]):
                    summary = summary_pb2.Summary(value=[summary_pb2.Summary.Value(tag=tag,
                                                                                   simple_value=values[tag][k])])
                    writer.add_event(event_pb2.Event(wall_time=wall_time, step=k, summary=summary))
        finally:
            writer.close()
        old = run_dir.root / f".{TENSORBOARD_DIR}.old-{os.getpid()}"
        if final.exists():
            os.replace(final, old)
        os.replace(staging, final)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return final


def track(tracker: str, run_dir: RunDir | str | Path) -> Path | None:
    """Write what ``tracker`` asks for from a finished run directory; None for ``none``."""
    require(tracker)
    if tracker == "tensorboard":
        return write_tensorboard(run_dir)
    return None
