"""`fedcdl table FILE.toml --scale S`: run every row of an experiment file and write the table."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer

from fedcdl.cli.common import console, fail


def table(
    file: Path = typer.Argument(..., help="experiment file, e.g. experiments/table2.toml"),
    scale: Optional[str] = typer.Option(None, help="smoke (minutes on a laptop) | small | paper (the paper's settings) "
                                        "[default: the file's published scale, else smoke]"),
    data: Optional[Path] = typer.Option(None, help="dataset cache for the non-IID rows [default: the built-in synthetic set]"),
    data_iid: Optional[Path] = typer.Option(None, help="dataset cache for the IID rows [default: the built-in synthetic set]"),
    seeds: Optional[str] = typer.Option(None, help="comma-separated seeds, e.g. 0,1,2 [default: the file's published "
                                        "seeds at its published scale, else 0]"),
    out: Path = typer.Option(Path("results"), help="results folder: run dirs under <out>/<table>/<scale>/"),
    only: str = typer.Option("", help="comma-separated row names to run [default: every row]"),
    report_only: bool = typer.Option(False, "--report-only", help="rebuild the table from finished rows, run nothing; "
                                     "in a repository also docs/RESULTS.md and README's results block [default: off]"),
    tune: bool = typer.Option(False, "--tune", help="a tuning file: choose each tuned row's grid point on validation "
                              "frames and write it into the file it tunes [default: off]"),
    plot_format: str = typer.Option("png", help="png | svg | pdf"),
    jobs: int = typer.Option(1, min=1, help="table processes sharing out the rows (one row a process at a time): "
                             "the file's rows run this many at once, e.g. one per core"),
    keep_weights: bool = typer.Option(False, "--keep-weights", help="keep every silo's final backbone and the "
                                      "checkpoints of each finished run [default: off: only the fleet's model, "
                                      "the records and the summary stay]"),
) -> None:
    """Run every row of an experiment file (finished rows are kept) and write <out>/<table>-<scale>.md/.csv/.png."""
    import dataclasses

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from fedcdl.launch.data import default_cache_dir
    from fedcdl.launch.tables import SCALES, TableError, load_table, parse_seeds, run_table, write_table
    from fedcdl.runtime.plots import PLOT_FORMATS

    try:
        if plot_format not in PLOT_FORMATS:
            raise TableError(f"--plot-format {plot_format!r}: use one of {list(PLOT_FORMATS)}")
        spec = full = load_table(file)
        published = spec.published
        scale = scale or published.get("scale", "smoke")
        if scale not in SCALES:
            raise TableError(f"--scale {scale!r}: use one of {list(SCALES)}")
        if seeds is None:
            seeds = ",".join(map(str, published["seeds"])) if published.get("scale") == scale else "0"
        seed_list = parse_seeds(seeds)
        if tune and not spec.tunes:
            raise TableError(f"--tune: {file} is not a tuning file ([table] tunes names the file it tunes)")
        if only:
            wanted = {name.strip() for name in only.split(",") if name.strip()}
            unknown = wanted - {row.name for row in spec.rows}
            if unknown:
                raise TableError(f"--only: no row(s) {sorted(unknown)} in {file}")
            spec = dataclasses.replace(spec, rows=tuple(r for r in spec.rows if r.name in wanted or r.is_baseline))
        spec.scale(spec.rows[0], scale)  # fails early when the file has no such scale
    except (TableError, ValueError) as err:
        raise fail(str(err)) from None

    if not report_only:
        progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[status]}"), TimeElapsedColumn(), console=console)
        total = sum(1 for r in spec.rows if not r.is_baseline) * len(seed_list)
        overall = progress.add_task(f"{spec.name} ({scale})", total=total, status="")
        current: dict[str, Any] = {"task": None}

        def on_start(run, index, count):
            label = f"  {run.row.name} s{run.seed} [{run.config.mode}/{run.config.bus.kind if run.config.mode != 'cll' else 'local'}]"
            current["task"] = progress.add_task(label, total=run.config.rounds, status="")

        def on_round(round_k, record):
            if current["task"] is None:
                return
            rmse = getattr(record, "rmse", None)
            progress.update(current["task"], completed=round_k + 1,
                            status="" if rmse is None else f"RMSE {rmse:.4f}")

        def on_done(run, summary, wall_s):
            if summary is None:
                progress.console.print(f"  [dim]{run.row.name} s{run.seed}: finished earlier, kept[/]")
            else:
                if current["task"] is not None:
                    progress.update(current["task"], completed=run.config.rounds,
                                    status=f"RMSE {summary.get('rmse') or float('nan'):.4f}  {wall_s:.0f} s")
                    progress.stop_task(current["task"])
                current["task"] = None
                progress.console.print(f"  {run.row.name} s{run.seed}: run here, RMSE "
                                       f"{summary.get('rmse') or float('nan'):.4f} in {wall_s:.0f} s")
            progress.advance(overall)

        def on_busy(run, holder):
            progress.console.print(f"  [yellow]{run.row.name} s{run.seed}: being run by {holder}, left to it[/]")
            progress.advance(overall)

        workers: list = []
        try:
            if jobs > 1:
                workers = _start_workers(spec, file, scale, seeds, out, data, data_iid, only, jobs - 1, keep_weights)
            with progress:
                run_table(spec, scale, seed_list, out, default_cache_dir(), data, data_iid,
                          on_start=on_start, on_round=on_round, on_done=on_done, on_busy=on_busy,
                          keep_weights=keep_weights)
            failed = _wait_workers(workers)
        except (TableError, ValueError, RuntimeError, FileNotFoundError) as err:
            _stop_workers(workers)
            write_table(full, scale, seed_list, out, plot_format)
            raise fail(str(err), 1) from None
        except BaseException:
            _stop_workers(workers)
            raise
        if failed:
            write_table(full, scale, seed_list, out, plot_format)
            raise fail("table worker(s) failed: " + "; ".join(failed), 1)
    try:
        written = _write_all(full, file, scale, seed_list, out, plot_format, report_only, tune)
    except TableError as err:
        raise fail(str(err)) from None
    console.print("wrote " + ", ".join(str(p) for p in written))


def _start_workers(spec, file: Path, scale: str, seeds: str, out: Path, data: Optional[Path],
                   data_iid: Optional[Path], only: str, count: int, keep_weights: bool = False) -> list:
    """``count`` more ``fedcdl table`` processes on the same rows (they share them out through
    the rows' lock files), after every row's dataset is built here once (two processes must not
    build one cache at the same time). Each one's output goes to a log beside the rows."""
    import subprocess
    import sys

    from fedcdl.launch.data import default_cache_dir
    from fedcdl.launch.tables import ensure_dataset

    for row in spec.rows:
        if not row.is_baseline:
            ensure_dataset(spec, row, scale, default_cache_dir(), data, data_iid)
    folder = out / spec.name / scale
    folder.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "fedcdl", "table", str(file), "--scale", scale, "--seeds", seeds, "--out", str(out)]
    command += (["--only", only] if only else []) + (["--data", str(data)] if data else []) + \
        (["--data-iid", str(data_iid)] if data_iid else []) + (["--keep-weights"] if keep_weights else [])
    workers = []
    for k in range(count):
        log_path = folder / f".worker-{k + 1}.log"
        with open(log_path, "wb") as log_file:
            proc = subprocess.Popen(command, stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        workers.append((proc, log_path))
        console.print(f"  [dim]worker {k + 1}: pid {proc.pid}, output in {log_path}[/]")
    return workers


def _wait_workers(workers: list) -> list[str]:
    """Wait for the workers (each ends once no row is left to take: its own rows are bounded
    runs); returns what each failed one said."""
    failed = []
    for proc, log_path in workers:
        if proc.poll() is None:
            console.print(f"  [dim]waiting for worker pid {proc.pid} to finish its row ({log_path})[/]")
        if proc.wait() != 0:
            failed.append(f"pid {proc.pid} exited {proc.returncode} (see {log_path})")
    return failed


def _stop_workers(workers: list) -> None:
    """Stop the workers this process started (by PID), bounded."""
    import subprocess

    for proc, _ in workers:
        if proc.poll() is None:
            proc.terminate()
    for proc, _ in workers:
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _write_all(table, file: Path, scale: str, seeds: list[int], out: Path, plot_format: str, report_only: bool,
               tune: bool) -> list[Path]:
    """The results file(s) of ``table``; a tuning file's choice table (and with ``tune`` the
    choice written back); with ``report_only`` in a repository, docs/RESULTS.md and README's block."""
    from fedcdl.launch.results_doc import repository_root, write_results_doc
    from fedcdl.launch.tables import choose, resolve_beside, write_back, write_table, write_tuning_table

    paths = write_table(table, scale, seeds, out, plot_format)
    written = list(paths.values())
    if table.tunes:
        # the tuning file's own results file is its choice table (it replaces the generic one)
        written = [p for p in written if p != paths["md"]] + [write_tuning_table(table, scale, seeds, out)]
        if tune:
            _, chosen = choose(table, scale, seeds, out)
            target = resolve_beside(table.path, table.tunes)
            for change in write_back(target, chosen) or ["nothing changed"]:
                console.print(f"{target}: {change}")
            written.append(target)
    console.print(Path(written[-1] if table.tunes else paths["md"]).read_text())
    root = repository_root(file)
    if report_only and root is not None and out.resolve() == (root / "results").resolve():
        published = table.published.get("scale") == scale and list(table.published.get("seeds", [])) == seeds
        written += write_results_doc(root, out, frozenset({table.name}) if published else frozenset())
    return written
