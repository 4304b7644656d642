"""The paper's tables as experiment files: rows of real runs, a scale, seeds, and the written table.

An experiment file (``experiments/*.toml``)::

    [table]      name, title, topology (default for rows), note
    [scale.<s>]  rounds, image_size, data_preset, per_silo, test_size, batch_size, lr,
                 local_steps, eval_every, deadline_s, bus (optional: forces every row's bus)
    [[row]]      name, method, scheme, mode, algo, model, topology, overlay, codec, bus,
                 data (noniid | iid), heterogeneity (H in [0, 1] of the synthetic set: iid is 0,
                 noniid the default of silo/data/synth.py unless given), mu, beta, baseline (random | constant: no run, read from
                 the summaries), paper_params, reported = {rmse = [...], mae = [...], cycle_ms = ...}
                 (the paper's numbers, in the order Udacity+, Gazebo, Carla)
    [row.<s>]    per-scale overrides of the scale's keys for that row (e.g. fewer VGG-16 rounds)

Each (row, seed) is one run directory ``<out>/<table>/<scale>/<row>-s<seed>/``; one with a
summary.json is finished and is kept and skipped when the table is run again. The table
itself (``<out>/<table>-<scale>.md`` / ``.csv`` / ``-convergence.png`` / ``-per_silo.png``)
is rebuilt from those summaries alone.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import math
import os
import re
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from silo.config import BusConfig, ConfigError, RunConfig, TrainConfig

log = logging.getLogger(__name__)

SCALES = ("smoke", "small", "paper")
DATA_VARIANTS = ("noniid", "iid")
BASELINES = ("random", "constant")
SCALE_KEYS = {"rounds": int, "image_size": int, "data_preset": str, "per_silo": int, "test_size": int,
              "batch_size": int, "lr": float, "local_steps": int, "eval_every": int, "deadline_s": float,
              "bus": str}
ROW_KEYS = {"name", "method", "scheme", "mode", "algo", "model", "topology", "overlay", "codec", "bus", "data",
            "heterogeneity", "mu", "beta", "baseline", "paper_params", "reported", "matcha_budget", "stc_sparsity", *SCALES}
DATA_SEED = 0  # the synthetic set is the same for every seed; seeds vary initialisation and sampling


class TableError(ValueError):
    """An experiment file is malformed; the message names the file, the row and the key."""


@dataclass(frozen=True)
class Row:
    name: str
    method: str
    scheme: str = "-"
    mode: str = "dfl"
    algo: str = "plain"
    model: str = "dronet"
    topology: str = "gaia"
    overlay: str = "ring"
    codec: str = "raw"
    bus: str = "memory"
    data: str = "noniid"
    heterogeneity: float | None = None  # None: 0 for iid, the generator's default for noniid
    mu: float = 0.01
    beta: float = 0.5
    matcha_budget: float = 0.5
    stc_sparsity: float = 0.0025
    baseline: str = ""
    paper_params: int | None = None
    reported: dict[str, Any] = field(default_factory=dict)  # the paper's numbers: rmse/mae per dataset, cycle_ms
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def is_baseline(self) -> bool:
        return bool(self.baseline)


@dataclass(frozen=True)
class Table:
    name: str
    title: str
    path: Path
    rows: tuple[Row, ...]
    scales: dict[str, dict[str, Any]]
    note: str = ""

    def scale(self, row: Row, scale: str) -> dict[str, Any]:
        """The scale's settings with the row's overrides for that scale applied."""
        if scale not in self.scales:
            raise TableError(f"{self.path}: no [scale.{scale}] section (has {sorted(self.scales)})")
        settings = dict(self.scales[scale])
        settings.update(row.overrides.get(scale, {}))
        return settings


def _check_scale(values: Any, where: str) -> dict[str, Any]:
    if not isinstance(values, dict):
        raise TableError(f"{where}: expected a table")
    out = {}
    for key, value in values.items():
        if key not in SCALE_KEYS:
            raise TableError(f"{where} {key}: unknown key; known keys: {sorted(SCALE_KEYS)}")
        kind = SCALE_KEYS[key]
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise TableError(f"{where} {key}: expected {kind.__name__}, got {value!r}")
        out[key] = value
    return out


def load_table(path: str | Path) -> Table:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise TableError(f"{path}: no such experiment file") from None
    except tomllib.TOMLDecodeError as err:
        raise TableError(f"{path}: not valid TOML: {err}") from None
    head = data.get("table", {})
    name = head.get("name", path.stem)
    default_topology = head.get("topology", "gaia")
    scales = {s: _check_scale(v, f"{path} [scale.{s}]") for s, v in data.get("scale", {}).items()}
    for s in scales:
        if s not in SCALES:
            raise TableError(f"{path} [scale.{s}]: unknown scale; use {list(SCALES)}")
    rows = []
    for index, raw in enumerate(data.get("row", [])):
        where = f"{path} row {index} ({raw.get('name', '?')})"
        unknown = set(raw) - ROW_KEYS
        if unknown:
            raise TableError(f"{where}: unknown key(s) {sorted(unknown)}; known keys: {sorted(ROW_KEYS)}")
        if "name" not in raw or "method" not in raw:
            raise TableError(f"{where}: every row needs a name and a method")
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", raw["name"]):
            raise TableError(f"{where} name: use letters, digits, '_', '.', '-'")
        overrides = {s: _check_scale(raw[s], f"{where} [{s}]") for s in SCALES if s in raw}
        fields_ = {k: v for k, v in raw.items() if k not in SCALES}
        fields_.setdefault("topology", default_topology)
        try:
            row = Row(**fields_, overrides=overrides)
        except TypeError as err:
            raise TableError(f"{where}: {err}") from None
        if row.data not in DATA_VARIANTS:
            raise TableError(f"{where} data: {row.data!r} is not one of {list(DATA_VARIANTS)}")
        if row.heterogeneity is not None:
            h = row.heterogeneity
            if isinstance(h, bool) or not isinstance(h, (int, float)) or not 0 <= h <= 1:
                raise TableError(f"{where} heterogeneity: expected a number in [0, 1], got {h!r}")
            if row.data == "iid" and h != 0:
                raise TableError(f"{where} heterogeneity: data = \"iid\" is heterogeneity 0, got {h!r}")
            row = dataclasses.replace(row, heterogeneity=float(h))
        if row.baseline and row.baseline not in BASELINES:
            raise TableError(f"{where} baseline: {row.baseline!r} is not one of {list(BASELINES)}")
        rows.append(row)
    names = [r.name for r in rows]
    if len(set(names)) != len(names):
        raise TableError(f"{path}: row names must be unique")
    return Table(name=name, title=head.get("title", name), path=path, rows=tuple(rows), scales=scales,
                 note=head.get("note", ""))


# --------------------------------------------------------------------------- row -> RunConfig

def topology_silos(topology: str) -> int:
    from topologies import load_underlay

    return load_underlay(topology).num_silos


def row_heterogeneity(row: Row) -> float:
    """H of the row's synthetic set: 0 for iid rows, else the row's or the generator's default."""
    from silo.data.synth import HETEROGENEITY_DEFAULT

    if row.data == "iid":
        return 0.0
    return HETEROGENEITY_DEFAULT if row.heterogeneity is None else row.heterogeneity


def dataset_name(preset: str, silos: int, image_size: int, heterogeneity: float, settings: dict[str, Any]) -> str:
    """The synthetic set's folder name: every setting it depends on, the generator version included
    (so a cache from an older generator is never reused)."""
    from silo.data.synth import GENERATOR_VERSION

    extra = "".join(f"-{k}{settings[k]}" for k in ("per_silo", "test_size") if k in settings)
    return (f"synthetic-{preset}-{silos}silos-{image_size}px-h{heterogeneity:g}{extra}"
            f"-g{GENERATOR_VERSION}-seed{DATA_SEED}")


def run_id_for(table: Table, row: Row, scale: str, seed: int) -> str:
    return f"{table.name}-{scale}-{row.name}-s{seed}"


def row_config(table: Table, row: Row, scale: str, seed: int, data: str | Path) -> RunConfig:
    """The RunConfig of one row at one scale and seed, validated (ConfigError names the row)."""
    if row.is_baseline:
        raise TableError(f"row {row.name}: a {row.baseline} baseline has no run")
    settings = table.scale(row, scale)
    silos = topology_silos(row.topology)
    bus_kind = settings.get("bus", row.bus)
    train = dataclasses.replace(
        TrainConfig(), batch_size=settings.get("batch_size", 32), lr=settings.get("lr", 1e-3),
        local_steps=settings.get("local_steps", 1), beta=row.beta, fedprox_mu=row.mu, codec=row.codec,
        stc_sparsity=row.stc_sparsity)
    bus = dataclasses.replace(BusConfig(), kind=bus_kind, deadline_s=settings.get("deadline_s", 120.0))
    config = RunConfig(run_id=run_id_for(table, row, scale, seed), mode=row.mode, algo=row.algo, model=row.model,
                       topology=row.topology, overlay=row.overlay, silos=silos, rounds=settings.get("rounds", 10),
                       seed=seed, data=str(data), eval_every=settings.get("eval_every", 1),
                       matcha_budget=row.matcha_budget, train=train, bus=bus)
    try:
        return config.validate()
    except ConfigError as err:
        raise TableError(f"{table.path} row {row.name} (scale {scale}): {err}") from None


def ensure_dataset(table: Table, row: Row, scale: str, cache_dir: Path, data: Path | None = None,
                   data_iid: Path | None = None, build: bool = True) -> Path:
    """The row's dataset: the one given (--data / --data-iid), else the synthetic set, built
    once (``build=False``: only its path)."""
    given = data_iid if row.data == "iid" else data
    if given is not None:
        return Path(given).resolve()
    from silo.data import SYNTH_PRESETS, synthesize

    settings = table.scale(row, scale)
    preset = settings.get("data_preset", "tiny")
    kwargs = dict(SYNTH_PRESETS[preset])
    silos = topology_silos(row.topology)
    heterogeneity = row_heterogeneity(row)
    kwargs.update({"silos": silos, "image_size": settings.get("image_size", kwargs["image_size"]),
                   "seed": DATA_SEED, "heterogeneity": heterogeneity})
    for key in ("per_silo", "test_size"):
        if key in settings:
            kwargs[key] = settings[key]
    path = cache_dir / dataset_name(preset, silos, kwargs["image_size"], heterogeneity, settings)
    if build and not (path / "manifest.json").exists():
        synthesize(path, preset=preset, **kwargs)
    return path


# --------------------------------------------------------------------------- running

@dataclass
class RowRun:
    row: Row
    seed: int
    run_dir: Path
    config: RunConfig | None = None

    @property
    def done(self) -> bool:
        return (self.run_dir / "summary.json").exists()

    @property
    def lock_path(self) -> Path:
        """Held by the process running this (row, seed); beside the run directory, which a
        re-run deletes."""
        return self.run_dir.with_name(f".{self.run_dir.name}.lock")


def plan(table: Table, scale: str, seeds: list[int], out: Path) -> list[RowRun]:
    root = out / table.name / scale
    return [RowRun(row, seed, root / f"{row.name}-s{seed}") for row in table.rows if not row.is_baseline
            for seed in seeds]


def execute_run(config: RunConfig, run_dir: Path, progress: Callable[[int, Any], None] | None = None) -> dict:
    """One run, over the bus its config names; a Zenoh run that fails raises RuntimeError."""
    import shutil

    from coordinator.rundir import RunDir

    if run_dir.exists():  # an unfinished earlier attempt: start it over
        shutil.rmtree(run_dir)
    layout = RunDir(run_dir).create()
    config.save(layout.config)
    if config.mode == "cll":
        from coordinator.engine import run_cll

        return run_cll(config, layout, progress)
    if config.bus.kind == "memory":
        from coordinator.engine import run_memory

        return run_memory(config, layout, progress)
    from coordinator.launcher import launch

    code, summary = launch(layout, config, show_progress=False)
    if code != 0:
        raise RuntimeError(f"{config.run_id}: Zenoh run failed (exit {code}); logs in {layout.logs}")
    return summary


def run_table(table: Table, scale: str, seeds: list[int], out: Path, cache_dir: Path,
              data: Path | None = None, data_iid: Path | None = None,
              on_start: Callable[[RowRun, int, int], None] | None = None,
              on_round: Callable[[int, Any], None] | None = None,
              on_done: Callable[[RowRun, dict | None, float], None] | None = None,
              on_busy: Callable[[RowRun, str], None] | None = None) -> list[RowRun]:
    """Run every unfinished (row, seed); finished ones (summary.json present) are kept.

    Each (row, seed) is run under a lock file beside its run directory: a (row, seed) that
    another process is running is left to it (``on_busy``), never started over under it, so
    several ``fedcdl table`` processes on one file share out its rows."""
    from silo.slots import release_lock, try_lock

    runs = plan(table, scale, seeds, out)
    for index, run in enumerate(runs):
        run.lock_path.parent.mkdir(parents=True, exist_ok=True)
        lock = try_lock(run.lock_path, note=f"pid {os.getpid()}")
        if lock is None:
            holder = run.lock_path.read_text(errors="replace").strip() or "another process"
            log.warning("%s s%d: being run by %s, left to it", run.row.name, run.seed, holder)
            if on_busy is not None:
                on_busy(run, holder)
            continue
        try:
            if run.done:
                wanted = row_config(table, run.row, scale, run.seed,
                                    ensure_dataset(table, run.row, scale, cache_dir, data, data_iid, build=False))
                stale = stale_reason(run.run_dir, wanted)
                if stale is None:
                    if on_done is not None:
                        on_done(run, None, 0.0)
                    continue
                aside = run.run_dir.with_name(f"{run.run_dir.name}.stale-{time.strftime('%Y%m%d-%H%M%S')}")
                run.run_dir.rename(aside)  # kept, not deleted: it was a real run, just not this one
                log.warning("%s: finished under other settings (%s), moved to %s and run again",
                            run.row.name, stale, aside)
            path = ensure_dataset(table, run.row, scale, cache_dir, data, data_iid)
            run.config = row_config(table, run.row, scale, run.seed, path)
            if on_start is not None:
                on_start(run, index, len(runs))
            started = time.perf_counter()
            summary = execute_run(run.config, run.run_dir, on_round)
            if on_done is not None:
                on_done(run, summary, time.perf_counter() - started)
        finally:
            release_lock(lock)
    return runs


def stale_reason(run_dir: Path, wanted: RunConfig) -> str | None:
    """Why a finished run directory is not the run ``wanted`` describes (None: it is).

    The experiment file may have changed since (rounds, batch, model, ...); the bus section
    and the run id are the launcher's and the dataset is compared by name (it encodes its
    settings), so a moved cache or a re-picked port does not count."""
    try:
        saved = RunConfig.load(run_dir / "config.toml")
    except (OSError, ConfigError, ValueError) as err:
        return f"config.toml unreadable: {err}"
    a, b = dataclasses.asdict(saved), dataclasses.asdict(wanted)
    for side in (a, b):
        side.pop("bus", None)
        side.pop("run_id", None)
        side.pop("max_concurrent_compute", None)  # a machine knob the launcher sets, not the experiment
        side["data"] = Path(str(side.get("data", ""))).name
    changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return None if not changed else "changed: " + ", ".join(changed)


# --------------------------------------------------------------------------- the written table

def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    clean = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not clean:
        return None, None
    return float(np.mean(clean)), float(np.std(clean))


def _pm(mean: float | None, std: float | None, n: int, digits: int = 4) -> str:
    """mean ± std over seeds; a single seed (or a baseline) shows no spread."""
    if mean is None:
        return "-"
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if std is not None and n > 1 else f"{mean:.{digits}f}"


def _num(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:,.{digits}f}"


def paper_params_of(row: Row) -> int | None:
    if row.paper_params is not None:
        return row.paper_params
    if row.is_baseline:
        return None
    from silo.models import PAPER_PARAMS

    base = PAPER_PARAMS.get(row.model)
    return None if base is None else base * (2 if row.algo == "cdl" else 1)


def summaries_of(table: Table, scale: str, seeds: list[int], out: Path) -> dict[str, list[dict]]:
    found: dict[str, list[dict]] = {}
    for run in plan(table, scale, seeds, out):
        if run.done:
            found.setdefault(run.row.name, []).append(json.loads((run.run_dir / "summary.json").read_text()))
    return found


def table_rows(table: Table, scale: str, seeds: list[int], out: Path) -> list[dict[str, Any]]:
    """One dict per row: the numbers the .md and .csv show (mean ± std over the seeds found)."""
    found = summaries_of(table, scale, seeds, out)
    any_summary = {variant: next((s for row in table.rows for s in found.get(row.name, [])
                                  if row.data == variant), None) for variant in DATA_VARIANTS}
    rows = []
    for row in table.rows:
        entry: dict[str, Any] = {"name": row.name, "method": row.method, "scheme": row.scheme,
                                 "params_ours": None, "params_paper": paper_params_of(row), "seeds": 0,
                                 "rmse_mean": None, "rmse_std": None, "mae_mean": None, "mae_std": None,
                                 "per_silo_rmse_std": None, "per_silo_rmse_range": None,
                                 "cycle_ms_measured": None, "cycle_ms_simulated": None, "bus": "-",
                                 "bytes_per_round": None, "wall_s": None,
                                 "paper_rmse": (row.reported.get("rmse") or [None])[0],
                                 "paper_mae": (row.reported.get("mae") or [None])[0],
                                 "paper_cycle_ms": row.reported.get("cycle_ms")}
        if row.is_baseline:
            source = any_summary.get(row.data) or any_summary["noniid"]
            scores = (source or {}).get("baselines", {}).get(row.baseline)
            if scores:
                entry.update(rmse_mean=scores["rmse"], rmse_std=0.0, mae_mean=scores["mae"], mae_std=0.0,
                             seeds=len(seeds), bus="-")
            rows.append(entry)
            continue
        summaries = found.get(row.name, [])
        entry["seeds"] = len(summaries)
        if summaries:
            entry["params_ours"] = summaries[0].get("params")
            entry["rmse_mean"], entry["rmse_std"] = _mean_std([s.get("rmse") for s in summaries])
            entry["mae_mean"], entry["mae_std"] = _mean_std([s.get("mae") for s in summaries])
            entry["per_silo_rmse_std"], _ = _mean_std([s.get("per_silo_rmse_std") for s in summaries])
            entry["per_silo_rmse_range"], _ = _mean_std([s.get("per_silo_rmse_range") for s in summaries])
            entry["cycle_ms_measured"], _ = _mean_std([(s.get("cycle_time_ms_measured") or {}).get("mean")
                                                       for s in summaries])
            entry["cycle_ms_simulated"], _ = _mean_std([s.get("cycle_time_ms_simulated") for s in summaries])
            entry["bytes_per_round"], _ = _mean_std([(s.get("bytes_per_round") or {}).get("silo_tx")
                                                     for s in summaries])
            entry["wall_s"], _ = _mean_std([s.get("wall_s") for s in summaries])
            entry["bus"] = summaries[0].get("bus", "-") if row.mode != "cll" else "-"
            if row.mode == "cll":  # no communication: a CLL "cycle" is one training step (the paper shows none)
                entry["cycle_ms_measured"] = None
        rows.append(entry)
    return rows


CSV_COLUMNS = ["method", "scheme", "params_ours", "params_paper", "seeds", "rmse_mean", "rmse_std", "mae_mean",
               "mae_std", "per_silo_rmse_std", "per_silo_rmse_range", "cycle_ms_measured", "bus",
               "cycle_ms_simulated", "bytes_per_round", "wall_s", "paper_rmse", "paper_mae", "paper_cycle_ms"]


def write_table(table: Table, scale: str, seeds: list[int], out: Path) -> dict[str, Path]:
    """Write ``<out>/<table>-<scale>.md``, ``.csv`` and the convergence / per-silo PNGs."""
    from silo.storage import atomic_write_bytes, atomic_write_text

    rows = table_rows(table, scale, seeds, out)
    stem = out / f"{table.name}-{scale}"
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=["name", *CSV_COLUMNS], extrasaction="ignore")
    writer.writeheader()
    for entry in rows:
        writer.writerow({k: ("" if v is None else v) for k, v in entry.items()})
    paths = {"csv": atomic_write_text(stem.with_suffix(".csv"), buffer.getvalue())}
    lines = [f"# {table.title} — scale `{scale}`", "",
             f"Seeds {', '.join(map(str, seeds))}; mean ± std over seeds. RMSE/MAE of the global model on the "
             "test set; per-silo spread = std (max-min) over silos of the global model's RMSE on each silo's "
             "held-out frames. Measured cycle time: memory-bus runs step every silo in one process, one after "
             "the other (so it is the sum of the silos' work), Zenoh runs are one process per silo. Simulated: the "
             "delay model of DESIGN.md on the run's topology with the measured compute time. Paper columns: "
             "CDL paper Table II, Udacity+ (Gaia).", ""]
    if table.note:
        lines += [table.note, ""]
    lines += ["| method | scheme | params (ours) | params (paper) | RMSE | MAE | per-silo RMSE std (max-min) | "
              "cycle ms measured (bus) | cycle ms simulated | bytes/round (silo tx) | paper RMSE | paper MAE | "
              "paper cycle ms |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for e in rows:
        spread = "-" if e["per_silo_rmse_std"] is None else \
            f"{e['per_silo_rmse_std']:.4f} ({e['per_silo_rmse_range']:.4f})"
        measured = "-" if e["cycle_ms_measured"] is None else f"{e['cycle_ms_measured']:,.1f} ({e['bus']})"
        n = 1 if e["params_ours"] is None else e["seeds"]
        seeds_note = "" if e["seeds"] in (0, len(seeds)) or e["params_ours"] is None else f" [{e['seeds']} seeds]"
        lines.append("| " + " | ".join([
            e["method"] + seeds_note, e["scheme"],
            "-" if e["params_ours"] is None else f"{e['params_ours']:,}",
            "-" if e["params_paper"] is None else f"{e['params_paper']:,}",
            _pm(e["rmse_mean"], e["rmse_std"], n), _pm(e["mae_mean"], e["mae_std"], n), spread, measured,
            _num(e["cycle_ms_simulated"]), _num(e["bytes_per_round"], 0),
            _num(e["paper_rmse"], 3), _num(e["paper_mae"], 3), _num(e["paper_cycle_ms"]),
        ]) + " |")
    missing = [e["method"] for e in rows if e["rmse_mean"] is None]
    if missing:
        lines += ["", f"Not run yet: {', '.join(missing)}."]
    paths["md"] = atomic_write_text(stem.with_suffix(".md"), "\n".join(lines) + "\n")
    paths.update(write_table_plots(table, scale, seeds, out, atomic_write_bytes))
    return paths


def write_table_plots(table: Table, scale: str, seeds: list[int], out: Path, write: Callable) -> dict[str, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    found = summaries_of(table, scale, seeds, out)
    paths: dict[str, Path] = {}
    fig, ax = plt.subplots(figsize=(8, 4.5))
    drawn, every_value = 0, []
    for row in table.rows:
        curves = [s.get("rmse_curve") or [] for s in found.get(row.name, [])]
        curves = [c for c in curves if c]
        if not curves:
            continue
        rounds = [r for r, _ in curves[0]]
        values = np.asarray([[v for _, v in c] for c in curves if len(c) == len(rounds)], dtype=np.float64)
        mean = values.mean(axis=0)
        every_value.extend(mean.tolist())
        # x: SGD steps over all silos (a CLL round is silos x u steps too), so rows with other
        # round budgets (FedProx's u = 5, the big CLL models) sit on one axis
        first = found[row.name][0]
        per_round = int(first.get("local_steps") or 1) * int(first.get("silos") or 1)
        steps = [(r + 1) * per_round for r in rounds]
        line, = ax.plot(steps, mean, marker=".", linestyle="-" if drawn < 10 else "--",
                        label=f"{row.method} ({row.scheme})")
        if len(values) > 1:
            ax.fill_between(steps, values.min(axis=0), values.max(axis=0), color=line.get_color(), alpha=0.15)
        drawn += 1
    if drawn:
        # an untrained model's first evaluation can be far off: keep the y range on the curves' bulk
        low, high = float(np.min(every_value)), float(np.percentile(every_value, 90))
        ax.set_ylim(max(0.0, low * 0.9), max(high * 1.25, low * 1.1))
        ax.set_xlabel("SGD steps, all silos together (rounds x u x silos)")
        ax.set_ylabel("RMSE (test set)")
        ax.set_title(f"{table.title} — {scale}: convergence (mean over seeds, band = min..max)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
        paths["convergence"] = _save(fig, out / f"{table.name}-{scale}-convergence.png", write)
    plt.close(fig)
    labels, data = [], []
    for row in table.rows:
        per_silo = [v for s in found.get(row.name, []) for v in (s.get("per_silo_rmse") or [])
                    if v is not None and math.isfinite(v)]
        if per_silo:
            labels.append(f"{row.method}\n{row.scheme}")
            data.append(per_silo)
    if data:
        fig, ax = plt.subplots(figsize=(max(6, 0.8 * len(data)), 4))
        ax.boxplot(data)
        ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=7, rotation=45, ha="right")
        ax.set_ylabel("global model RMSE on each silo's held-out frames")
        ax.set_title(f"{table.title} — {scale}: per-silo view (all seeds)", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
        paths["per_silo"] = _save(fig, out / f"{table.name}-{scale}-per_silo.png", write)
        plt.close(fig)
    return paths


def _save(fig: Any, path: Path, write: Callable) -> Path:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    return write(path, buffer.getvalue())


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise TableError(f"--seeds {text!r}: expected comma-separated integers like 0,1,2") from None
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise TableError(f"--seeds {text!r}: expected distinct non-negative integers")
    return seeds
