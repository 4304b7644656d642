"""The paper's tables as experiment files: rows of real runs, a scale, seeds, and the written table.

An experiment file (``experiments/*.toml``)::

    [table]      name, title, note, and run settings every row shares (topology, algo, ...)
    [scale.<s>]  the data set (data_preset, image_size, per_silo, test_size) and run settings
                 (rounds, batch_size, lr, local_steps, eval_every, deadline_s, bus, ...)
    [[row]]      name, method, scheme, data (noniid | iid), heterogeneity (H in [0, 1] of the
                 synthetic set: iid is 0, noniid the generator's default unless given),
                 baseline (random | constant: no
                 run, read from the summaries), paper_params, reported = {rmse = [...],
                 mae = [...], cycle_ms = ...} (the paper's numbers: Udacity+, Gazebo, Carla),
                 and the row's run settings (mode, algo, model, overlay, codec, mu, beta, ...)
    [row.<s>]    per-scale settings of that row (e.g. fewer VGG-16 rounds)

Run settings are any key of the run configuration (runtime/settings.py; ``mu`` and ``bus``
are accepted for ``fedprox_mu`` and ``bus.kind``); a row's configuration is the defaults
with, in order, the table's, the scale's, the row's and the row's per-scale settings
applied (``RunConfig.with_overrides``): nothing here has defaults of its own.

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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fedcdl.launch.data import DATA_SEED, synthetic_dataset
from fedcdl.runtime.plots import save_figure
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import ConfigError, RunConfig, read_toml
from fedcdl.runtime.stats import finite, mean_sd, paired

log = logging.getLogger(__name__)

SCALES = ("smoke", "small", "paper")
DATA_VARIANTS = ("noniid", "iid")
BASELINES = ("random", "constant")
DATA_KEYS = {"data_preset": str, "image_size": int, "per_silo": int, "test_size": int}
ROW_KEYS = {"name", "method", "scheme", "data", "heterogeneity", "baseline", "paper_params", "reported", "compare",
            "tunes", "criterion"}
TABLE_KEYS = {"name", "title", "note", "margin", "compare", "published", "tunes"}
MARGIN_DEFAULT = 0.005  # RMSE: the equivalence margin of a file that states none
SETTING_ALIASES = {"mu": "fedprox_mu", "bus": "bus.kind"}
# A table's runs are on the memory bus, all roles in one process, unless a row names a bus:
# the tables choose it explicitly, whatever `fedcdl run`'s default (one process per silo).
TABLE_BASE = {"bus.kind": "memory"}


class TableError(ValueError):
    """An experiment file is malformed; the message names the file, the row and the key."""


def _run_settings(values: dict[str, Any], where: str) -> dict[str, Any]:
    """The run-setting keys of a TOML table, checked against the run configuration."""
    settings = {SETTING_ALIASES.get(key, key): value for key, value in values.items()}
    try:
        RunConfig().with_overrides(where=where, **settings)
    except ConfigError as err:
        raise TableError(str(err)) from None
    return settings


def _data_settings(values: dict[str, Any], where: str) -> dict[str, Any]:
    out = {}
    for key, value in values.items():
        kind = DATA_KEYS[key]
        if not isinstance(value, kind) or isinstance(value, bool):
            raise TableError(f"{where} {key}: expected {kind.__name__}, got {value!r}")
        out[key] = value
    return out


def _split(values: Any, where: str, own: set[str]) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """(own keys, data-set keys, run settings) of one TOML table."""
    if not isinstance(values, dict):
        raise TableError(f"{where}: expected a table")
    own_values = {k: v for k, v in values.items() if k in own}
    data = _data_settings({k: v for k, v in values.items() if k in DATA_KEYS}, where)
    settings = _run_settings({k: v for k, v in values.items() if k not in own and k not in DATA_KEYS}, where)
    return own_values, data, settings


@dataclass(frozen=True)
class Row:
    name: str
    method: str
    scheme: str = "-"
    data: str = "noniid"
    heterogeneity: float | None = None  # None: 0 for iid, the generator's default for noniid
    baseline: str = ""
    paper_params: int | None = None
    reported: dict[str, Any] = field(default_factory=dict)  # the paper's numbers: rmse/mae per dataset, cycle_ms
    settings: dict[str, Any] = field(default_factory=dict)  # the row's run settings
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)  # per scale: data keys and settings
    compare: str | None = None  # the row this one is compared with (None: the table's; "": none)
    tunes: str = ""             # a tuning file's row: the row of the tuned file it is a grid point of
    criterion: str = "fleet"    # a grid point's validation score: "fleet" (the fleet model) or "own" (each silo's own)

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
    settings: dict[str, Any] = field(default_factory=dict)  # run settings every row shares
    margin: float = MARGIN_DEFAULT  # equivalence margin of the verdicts (RMSE and MAE units)
    compare: str = ""               # the rows' default baseline row ("": none)
    published: dict[str, Any] = field(default_factory=dict)  # the scale and seeds docs/RESULTS.md shows
    tunes: str = ""  # a tuning file: the experiment file whose rows' settings it chooses

    def baseline_of(self, row: Row) -> Row | None:
        """The row ``row`` is compared with: its own ``compare``, else the table's; never itself."""
        name = self.compare if row.compare is None else row.compare
        if not name or name == row.name or row.is_baseline:
            return None
        return next(r for r in self.rows if r.name == name)

    def scale(self, row: Row, scale: str) -> dict[str, Any]:
        """The scale's keys (data set and run settings) with the row's for that scale applied."""
        if scale not in self.scales:
            raise TableError(f"{self.path}: no [scale.{scale}] section (has {sorted(self.scales)})")
        settings = dict(self.scales[scale])
        settings.update(row.overrides.get(scale, {}))
        return settings

    def base(self, row: Row) -> RunConfig:
        """The row's configuration before any scale: defaults, the table's settings, the row's."""
        return RunConfig().with_overrides(where=f"{self.path} row {row.name}",
                                          **{**TABLE_BASE, **self.settings, **row.settings})


def load_table(path: str | Path) -> Table:
    path = Path(path)
    try:
        data = read_toml(path, "experiment file")
    except ConfigError as err:
        raise TableError(str(err)) from None
    head, head_data, table_settings = _split(data.get("table", {}), f"{path} [table]", TABLE_KEYS)
    if head_data:
        raise TableError(f"{path} [table]: data set keys {sorted(head_data)} belong in [scale.<s>]")
    name = head.get("name", path.stem)
    scales = {}
    for s, values in data.get("scale", {}).items():
        if s not in SCALES:
            raise TableError(f"{path} [scale.{s}]: unknown scale; use {list(SCALES)}")
        _, scale_data, scale_settings = _split(values, f"{path} [scale.{s}]", set())
        scales[s] = {**scale_data, **scale_settings}
    rows = []
    for index, raw in enumerate(data.get("row", [])):
        where = f"{path} row {index} ({raw.get('name', '?')})"
        if "name" not in raw or "method" not in raw:
            raise TableError(f"{where}: every row needs a name and a method")
        if not isinstance(raw["name"], str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", raw["name"]):
            raise TableError(f"{where} name: use letters, digits, '_', '.', '-'")
        overrides = {}
        for s in SCALES:
            if s in raw:
                _, o_data, o_settings = _split(raw[s], f"{where} [{s}]", set())
                overrides[s] = {**o_data, **o_settings}
        own, row_data, row_settings = _split({k: v for k, v in raw.items() if k not in SCALES}, where, ROW_KEYS)
        if row_data:
            raise TableError(f"{where}: data set keys {sorted(row_data)} go in the row's per-scale tables")
        row = Row(**own, settings=row_settings, overrides=overrides)
        if row.data not in DATA_VARIANTS:
            raise TableError(f"{where} data: {row.data!r} is not one of {list(DATA_VARIANTS)}")
        if row.heterogeneity is not None:
            h = row.heterogeneity
            if isinstance(h, bool) or not isinstance(h, (int, float)) or not 0 <= h <= 1:
                raise TableError(f"{where} heterogeneity: expected a number in [0, 1], got {h!r}")
            if row.data == "iid" and h != 0:
                raise TableError(f"{where} heterogeneity: data = \"iid\" is heterogeneity 0, got {h!r}")
            row = dataclasses.replace(row, heterogeneity=float(h))
        if row.criterion not in TUNING_CRITERIA:
            raise TableError(f"{where} criterion: {row.criterion!r} is not one of {list(TUNING_CRITERIA)}")
        if row.baseline and row.baseline not in BASELINES:
            raise TableError(f"{where} baseline: {row.baseline!r} is not one of {list(BASELINES)}")
        rows.append(row)
    names = [r.name for r in rows]
    if len(set(names)) != len(names):
        raise TableError(f"{path}: row names must be unique")
    runs = {r.name for r in rows if not r.is_baseline}
    margin = head.get("margin", MARGIN_DEFAULT)
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0 <= margin < 1:
        raise TableError(f"{path} [table] margin: expected a number in [0, 1), got {margin!r}")
    for where, target in [("[table] compare", head.get("compare", ""))] + \
            [(f"row {r.name} compare", r.compare) for r in rows if r.compare]:
        if target and target not in runs:
            raise TableError(f"{path} {where}: {target!r} is not a row with runs (rows: {sorted(runs)})")
    published = head.get("published", {})
    if published:
        if not isinstance(published, dict) or set(published) != {"scale", "seeds"} or \
                published["scale"] not in scales or not isinstance(published["seeds"], list) or \
                not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in published["seeds"]):
            raise TableError(f"{path} [table] published: expected {{ scale = one of {sorted(scales)}, "
                             f"seeds = [0, 1, ...] }}, got {published!r}")
    return Table(name=name, title=head.get("title", name), path=path, rows=tuple(rows), scales=scales,
                 note=head.get("note", ""), settings=table_settings, margin=float(margin),
                 compare=head.get("compare", ""), published=dict(published), tunes=head.get("tunes", ""))


# --------------------------------------------------------------------------- row -> RunConfig

def run_id_for(table: Table, row: Row, scale: str, seed: int) -> str:
    return f"{table.name}-{scale}-{row.name}-s{seed}"


def row_config(table: Table, row: Row, scale: str, seed: int, data: str | Path) -> RunConfig:
    """The RunConfig of one row at one scale and seed, validated (the error names the row)."""
    from fedcdl.launch.data import topology_silos
    from fedcdl.learn.catalog import check_methods

    if row.is_baseline:
        raise TableError(f"row {row.name}: a {row.baseline} baseline has no run")
    where = f"{table.path} row {row.name} (scale {scale})"
    settings = {k: v for k, v in table.scale(row, scale).items() if k not in DATA_KEYS}
    try:
        config = RunConfig().with_overrides(where=where, **{**TABLE_BASE, **table.settings, **row.settings, **settings})
        config = config.with_overrides(where=where, run_id=run_id_for(table, row, scale, seed), seed=seed,
                                       data=str(data), silos=topology_silos(config.topology))
    except ConfigError as err:
        raise TableError(str(err)) from None
    try:
        check_methods(config)
    except ConfigError as err:
        raise TableError(f"{where}: {err}") from None
    return config


def ensure_dataset(table: Table, row: Row, scale: str, cache_dir: Path, data: Path | None = None,
                   data_iid: Path | None = None, build: bool = True) -> Path:
    """The row's dataset: the one given (--data / --data-iid), else the synthetic set, built
    once (``build=False``: only its path)."""
    from fedcdl.launch.data import topology_silos

    given = data_iid if row.data == "iid" else data
    if given is not None:
        return Path(given).resolve()
    settings = table.scale(row, scale)
    extra = {key: settings[key] for key in ("per_silo", "test_size") if key in settings}
    return synthetic_dataset(settings.get("data_preset", "tiny"), topology_silos(table.base(row).topology),
                             settings.get("image_size"), heterogeneity=row_heterogeneity(row), seed=DATA_SEED,
                             cache_dir=cache_dir, build=build, **extra)


def row_heterogeneity(row: Row) -> float | None:
    """H of the row's synthetic set: 0 for iid rows, else the row's (None: the generator's default)."""
    return 0.0 if row.data == "iid" else row.heterogeneity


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
    # seed by seed: a campaign cut short leaves every row with the same seeds (paired comparisons)
    return [RowRun(row, seed, root / f"{row.name}-s{seed}") for seed in seeds for row in table.rows
            if not row.is_baseline]


def execute_run(config: RunConfig, run_dir: Path, progress: Callable[[int, Any], None] | None = None) -> dict:
    """One run, over the bus its config names; a run that fails raises RuntimeError."""
    import shutil

    from fedcdl.launch.runner import execute

    if run_dir.exists():  # an unfinished earlier attempt: start it over
        shutil.rmtree(run_dir)
    layout = RunDir(run_dir)
    code, summary = execute(config, layout, progress, say=log.info)
    if code != 0:
        raise RuntimeError(f"{config.run_id}: run failed (exit {code}); logs in {layout.logs}")
    return record_code_commit(layout)


def code_commit() -> str | None:
    """The commit of the code that runs (``+dirty`` with uncommitted changes to the code: the
    tables and experiment files a campaign rewrites as it goes, and the README block and
    docs/RESULTS.md its reports regenerate, are its output and input, not code); None outside
    a git checkout (an installed wheel)."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--", ".",
                                ":(exclude)results", ":(exclude)experiments", ":(exclude)README.md",
                                ":(exclude)docs/RESULTS.md"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


def record_code_commit(layout: RunDir) -> dict:
    """Put the code's commit into the run's facts (records/run.json) and its summary, so a
    results table can say what code made each number."""
    from fedcdl.runtime.report import finalize, read_run_meta, write_run_meta

    meta = read_run_meta(layout) or {}
    meta.setdefault("extra", {})["code_commit"] = code_commit()
    write_run_meta(layout, meta)
    return finalize(layout, plots=False)


def run_table(table: Table, scale: str, seeds: list[int], out: Path, cache_dir: Path,
              data: Path | None = None, data_iid: Path | None = None,
              on_start: Callable[[RowRun, int, int], None] | None = None,
              on_round: Callable[[int, Any], None] | None = None,
              on_done: Callable[[RowRun, dict | None, float], None] | None = None,
              on_busy: Callable[[RowRun, str], None] | None = None,
              keep_weights: bool = False) -> list[RowRun]:
    """Run every unfinished (row, seed); finished ones (summary.json present) are kept.
    A run's silo backbones and checkpoints are removed once it has finished (its summary holds
    their hashes and both evaluation views; the fleet model stays) unless ``keep_weights``.

    Each (row, seed) is run under a lock file beside its run directory: a (row, seed) that
    another process is running is left to it (``on_busy``), never started over under it, so
    several ``fedcdl table`` processes on one file share out its rows."""
    from fedcdl.runtime.slots import release_lock, try_lock

    runs = plan(table, scale, seeds, out)
    for run in runs:  # every row's settings checked before the first run: a bad row fails now, not hours in
        run.config = row_config(table, run.row, scale, run.seed,
                                ensure_dataset(table, run.row, scale, cache_dir, data, data_iid, build=False))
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
                stale = stale_reason(run.run_dir, run.config)
                if stale is None:
                    if on_done is not None:
                        on_done(run, None, 0.0)
                    continue
                aside = run.run_dir.with_name(f"{run.run_dir.name}.stale-{time.strftime('%Y%m%d-%H%M%S')}")
                run.run_dir.rename(aside)  # kept, not deleted: it was a real run, just not this one
                log.warning("%s: finished under other settings (%s), moved to %s and run again",
                            run.row.name, stale, aside)
            ensure_dataset(table, run.row, scale, cache_dir, data, data_iid)  # built here, at the path run.config names
            if on_start is not None:
                on_start(run, index, len(runs))
            started = time.perf_counter()
            summary = execute_run(run.config, run.run_dir, on_round)
            layout = RunDir(run.run_dir)
            if not keep_weights and layout.finished():  # without a fleet model a run keeps everything
                layout.drop_silo_weights()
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
    from fedcdl.learn.method import completed

    own = [completed(c) for c in (saved, wanted)]  # the run's method, defaults spelled out; others' tables moot
    a, b = (dataclasses.asdict(c.replace(method={c.algo: c.method.get(c.algo, {})})) for c in own)
    for side in (a, b):
        side.pop("bus", None)
        side.pop("run_id", None)
        side.pop("max_concurrent_compute", None)  # machine knobs the launcher sets, not the experiment
        side.pop("shared_activations", None)
        side["data"] = Path(str(side.get("data", ""))).name
    changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return None if not changed else "changed: " + ", ".join(changed)


# --------------------------------------------------------------------------- the written table

_mean_std = mean_sd  # the one spread convention (runtime/stats.py)


def _pm(mean: float | None, std: float | None, n: int, digits: int = 4) -> str:
    """mean ± std over seeds; a single seed (or a baseline) shows no spread."""
    if mean is None:
        return "-"
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if std is not None and n > 1 else f"{mean:.{digits}f}"


def _num(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:,.{digits}f}"


def paper_params_of(table: Table, row: Row) -> int | None:
    if row.paper_params is not None:
        return row.paper_params
    if row.is_baseline:
        return None
    from fedcdl.learn.models import PAPER_PARAMS

    from fedcdl.learn.method import objective_class

    config = table.base(row)
    base = PAPER_PARAMS.get(config.model)
    return None if base is None else base * (2 if objective_class(config.algo).siamese else 1)


def summaries_of(table: Table, scale: str, seeds: list[int], out: Path) -> dict[str, list[dict]]:
    """row name -> the summaries of its finished runs that the experiment file still describes
    (a run finished under other settings is not counted: stale_runs names it)."""
    found: dict[str, list[dict]] = {}
    for run in plan(table, scale, seeds, out):
        if run.done and report_stale_reason(table, run, scale) is None:
            found.setdefault(run.row.name, []).append(json.loads((run.run_dir / "summary.json").read_text()))
    return found


def report_stale_reason(table: Table, run: RowRun, scale: str) -> str | None:
    """Why a finished run is not the row the file describes now (None: it is). The dataset is
    not compared: a table may be run on a given set (--data) the report does not know of."""
    try:
        wanted = row_config(table, run.row, scale, run.seed, Path("-"))
    except TableError as err:
        return str(err)
    reason = stale_reason(run.run_dir, wanted.with_overrides(data=RunConfig.load(run.run_dir / "config.toml").data)
                          if (run.run_dir / "config.toml").exists() else wanted)
    return reason


def stale_runs(table: Table, scale: str, seeds: list[int], out: Path) -> dict[str, list[int]]:
    """row name -> seeds whose finished run was made under other settings than the file's now."""
    stale: dict[str, list[int]] = {}
    for run in plan(table, scale, seeds, out):
        if run.done and report_stale_reason(table, run, scale) is not None:
            stale.setdefault(run.row.name, []).append(run.seed)
    return stale


VIEWS = (("fleet_pooled", "Fleet model on pooled test"), ("own_own", "Own model on own test"),
         ("fleet_own", "Fleet model on own test"), ("sub_own", "Own sub-network on own test"))
"""The evaluation views a table reports, by summary key (runtime/report.py's VIEW_NAMES)."""

VIEW_NOTES = {
    "fleet_pooled": "The fleet's model (SFL: the server's global model; DFL: the average of the silos' models; "
                    "CLL: the one model) on the pooled test set, whole.",
    "own_own": "Each silo's own final model (DFL: its mixed model; SFL: the global model it ends on; CLL: the one "
               "model; the local-only floor: the model it trained alone) on its own test frames: the mean over "
               "silos, the worst silo, and the spread over silos (sample std), each averaged over seeds.",
    "fleet_own": "The fleet's model on each silo's own test frames: the mean over silos, the worst silo, the "
                 "spread over silos.",
    "sub_own": "CDL only: each silo's sub-network on its own test frames.",
}


def view_value(summary: dict[str, Any], view: str, key: str = "rmse") -> float | None:
    """One number of one evaluation view of a run: ``rmse``, ``mae``, ``worst_rmse``, ``spread_rmse``."""
    if view == "fleet_pooled" and key in ("rmse", "mae"):
        return summary.get(key)
    return ((summary.get("views") or {}).get(view) or {}).get(key)


def _by_seed(summaries: list[dict], view: str, key: str) -> dict[int, float | None]:
    return {int(s.get("seed", k)): view_value(s, view, key) for k, s in enumerate(summaries)}


def table_rows(table: Table, scale: str, seeds: list[int], out: Path) -> list[dict[str, Any]]:
    """One dict per row: the numbers the .md and .csv show (mean ± sample std over the seeds
    found; per view, the paired difference against the row's baseline and its verdict)."""
    found = summaries_of(table, scale, seeds, out)
    stale = stale_runs(table, scale, seeds, out)
    any_summary = {variant: next((s for row in table.rows for s in found.get(row.name, [])
                                  if row.data == variant), None) for variant in DATA_VARIANTS}
    rows = []
    for row in table.rows:
        base_row = table.baseline_of(row)
        entry: dict[str, Any] = {"name": row.name, "method": row.method, "scheme": row.scheme,
                                 "params_ours": None, "params_paper": paper_params_of(table, row), "seeds": 0,
                                 "rmse_mean": None, "rmse_std": None, "mae_mean": None, "mae_std": None,
                                 "per_silo_rmse_std": None, "per_silo_rmse_range": None,
                                 "cycle_ms_measured": None, "cycle_ms_simulated": None, "bus": "-",
                                 "bytes_per_round": None, "wall_s": None,
                                 "baseline_row": base_row.name if base_row is not None else "",
                                 "baseline_method": f"{base_row.method} ({base_row.scheme})" if base_row else "",
                                 "paper_rmse": (row.reported.get("rmse") or [None])[0],
                                 "paper_mae": (row.reported.get("mae") or [None])[0],
                                 "paper_cycle_ms": row.reported.get("cycle_ms"), "commits": [],
                                 "stale_seeds": stale.get(row.name, [])}
        for view, _ in VIEWS:
            for key in ("rmse_mean", "rmse_std", "mae_mean", "worst_mean", "spread_mean", "diff_mean", "diff_sd",
                        "diff_n", "diff_low", "diff_high"):
                entry[f"{view}_{key}"] = None
            entry[f"{view}_verdict"] = ""
            entry[f"{view}_seeds"] = 0
        if row.is_baseline:
            source = any_summary.get(row.data) or any_summary["noniid"]
            scores = (source or {}).get("baselines", {}).get(row.baseline)
            if scores:
                entry.update(rmse_mean=scores["rmse"], rmse_std=0.0, mae_mean=scores["mae"], mae_std=0.0,
                             seeds=len(seeds), bus="-", fleet_pooled_rmse_mean=scores["rmse"],
                             fleet_pooled_rmse_std=0.0, fleet_pooled_mae_mean=scores["mae"])
            rows.append(entry)
            continue
        summaries = found.get(row.name, [])
        entry["seeds"] = len(summaries)
        if summaries:
            entry["commits"] = sorted({s.get("code_commit") or "unrecorded" for s in summaries})
            entry["params_ours"] = summaries[0].get("params")
            entry["rmse_mean"], entry["rmse_std"] = mean_sd([s.get("rmse") for s in summaries])
            entry["mae_mean"], entry["mae_std"] = mean_sd([s.get("mae") for s in summaries])
            entry["per_silo_rmse_std"], _ = mean_sd([s.get("per_silo_rmse_std") for s in summaries])
            entry["per_silo_rmse_range"], _ = mean_sd([s.get("per_silo_rmse_range") for s in summaries])
            entry["cycle_ms_measured"], _ = mean_sd([(s.get("cycle_time_ms_measured") or {}).get("mean")
                                                     for s in summaries])
            entry["cycle_ms_simulated"], _ = mean_sd([s.get("cycle_time_ms_simulated") for s in summaries])
            entry["bytes_per_round"], _ = mean_sd([(s.get("bytes_per_round") or {}).get("silo_tx")
                                                   for s in summaries])
            entry["wall_s"], _ = mean_sd([s.get("wall_s") for s in summaries])
            cll = table.base(row).mode == "cll"
            entry["bus"] = summaries[0].get("bus", "-") if not cll else "-"
            if cll:  # no communication: a CLL "cycle" is one training step (the paper shows none)
                entry["cycle_ms_measured"] = None
            baseline_summaries = found.get(base_row.name, []) if base_row is not None else []
            for view, _ in VIEWS:
                values = [view_value(s, view) for s in summaries]
                entry[f"{view}_seeds"] = len(finite(values))
                entry[f"{view}_rmse_mean"], entry[f"{view}_rmse_std"] = mean_sd(values)
                entry[f"{view}_mae_mean"], _ = mean_sd([view_value(s, view, "mae") for s in summaries])
                if view != "fleet_pooled":
                    entry[f"{view}_worst_mean"], _ = mean_sd([view_value(s, view, "worst_rmse") for s in summaries])
                    entry[f"{view}_spread_mean"], _ = mean_sd([view_value(s, view, "spread_rmse")
                                                               for s in summaries])
                if base_row is not None and entry[f"{view}_seeds"]:
                    diff = paired(_by_seed(summaries, view, "rmse"), _by_seed(baseline_summaries, view, "rmse"),
                                  table.margin)
                    entry.update({f"{view}_{k}": v for k, v in diff.as_dict().items()})
        rows.append(entry)
    return rows


CSV_COLUMNS = ["method", "scheme", "params_ours", "params_paper", "seeds", "rmse_mean", "rmse_std", "mae_mean",
               "mae_std", "per_silo_rmse_std", "per_silo_rmse_range", "cycle_ms_measured", "bus",
               "cycle_ms_simulated", "bytes_per_round", "wall_s", "paper_rmse", "paper_mae", "paper_cycle_ms",
               "baseline_row"] + \
    [f"{view}_{key}" for view, _ in VIEWS for key in ("seeds", "rmse_mean", "rmse_std", "mae_mean", "worst_mean",
                                                      "spread_mean", "diff_mean", "diff_sd", "diff_n", "diff_low",
                                                      "diff_high", "verdict")]


def _diff(e: dict[str, Any], view: str) -> str:
    """The paired difference against the baseline: mean [95 % interval] (n seeds)."""
    if e[f"{view}_diff_mean"] is None:
        return "-"
    if e[f"{view}_diff_low"] is None:
        return f"{e[f'{view}_diff_mean']:+.4f} (1 seed)"
    return f"{e[f'{view}_diff_mean']:+.4f} [{e[f'{view}_diff_low']:+.4f}, {e[f'{view}_diff_high']:+.4f}]"


def statistics_note(table: Table, seeds: list[int]) -> str:
    """What every number of a table means: one paragraph, the same in the .md and docs/RESULTS.md."""
    return (f"Seeds {', '.join(map(str, seeds))}. Every number is a mean over seeds ± the sample std (n - 1); "
            "the spread over silos is their sample std (n - 1) too. Δ: the row minus its baseline row, paired "
            "seed by seed (same seed: same data and initial model), with its 95 % t-interval; the verdict is "
            f"against the equivalence margin ±{table.margin:g} RMSE: equivalent (the interval inside the margin), "
            "else better / worse (the interval below / above 0), else inconclusive (also with one paired seed).")


def markdown_sections(table: Table, scale: str, seeds: list[int], rows: list[dict[str, Any]],
                      level: str = "##") -> list[str]:
    """The table's sections, one per evaluation view that has numbers (markdown lines)."""
    n_of = lambda e: 1 if e["params_ours"] is None else e["seeds"]  # noqa: E731  (a baseline: no spread)

    def label(e: dict[str, Any]) -> str:
        n = e["seeds"]
        note = "" if n in (0, len(seeds)) or e["params_ours"] is None else f" [{n} seed{'' if n == 1 else 's'}]"
        return e["method"] + note

    def base(e: dict[str, Any]) -> str:
        return e["baseline_row"] or "-"

    lines = [f"{level} {VIEWS[0][1]}", "", VIEW_NOTES["fleet_pooled"], "",
             "| method | scheme | seeds | RMSE | MAE | baseline row | Δ RMSE [95 % CI] | verdict | params (ours) | "
             "params (paper) | cycle ms measured (bus) | cycle ms simulated | bytes/round (silo tx) | paper RMSE | "
             "paper MAE | paper cycle ms |",
             "|---|---|---:|---:|---:|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for e in rows:
        measured = "-" if e["cycle_ms_measured"] is None else f"{e['cycle_ms_measured']:,.1f} ({e['bus']})"
        lines.append("| " + " | ".join([
            label(e), e["scheme"], str(e["seeds"]) if e["params_ours"] is not None else "-",
            _pm(e["rmse_mean"], e["rmse_std"], n_of(e)), _pm(e["mae_mean"], e["mae_std"], n_of(e)), base(e),
            _diff(e, "fleet_pooled"), e["fleet_pooled_verdict"] or "-",
            "-" if e["params_ours"] is None else f"{e['params_ours']:,}",
            "-" if e["params_paper"] is None else f"{e['params_paper']:,}",
            measured, _num(e["cycle_ms_simulated"]), _num(e["bytes_per_round"], 0),
            _num(e["paper_rmse"], 3), _num(e["paper_mae"], 3), _num(e["paper_cycle_ms"]),
        ]) + " |")
    for view, title in VIEWS[1:]:
        shown = [e for e in rows if e[f"{view}_rmse_mean"] is not None]
        if not shown:
            continue
        lines += ["", f"{level} {title}", "", VIEW_NOTES[view], "",
                  "| method | scheme | seeds | RMSE, mean over silos | worst silo | spread over silos | MAE | "
                  "baseline row | Δ RMSE [95 % CI] | verdict |",
                  "|---|---|---:|---:|---:|---:|---:|---|---:|---|"]
        for e in shown:
            lines.append("| " + " | ".join([
                label(e), e["scheme"], str(e[f"{view}_seeds"]),
                _pm(e[f"{view}_rmse_mean"], e[f"{view}_rmse_std"], e[f"{view}_seeds"]),
                _num(e[f"{view}_worst_mean"], 4), _num(e[f"{view}_spread_mean"], 4), _num(e[f"{view}_mae_mean"], 4),
                base(e), _diff(e, view), e[f"{view}_verdict"] or "-"]) + " |")
    missing = [e["method"] + (f" ({e['scheme']})" if e["scheme"] != "-" else "") for e in rows
               if e["rmse_mean"] is None]
    if missing:
        lines += ["", f"Not run yet: {', '.join(missing)}."]
    short = [e["method"] + (f" ({e['scheme']})" if e["scheme"] != "-" else "") + f": {e['seeds']} of {len(seeds)}"
             for e in rows if e["rmse_mean"] is not None and e["params_ours"] is not None and 0 < e["seeds"] < len(seeds)]
    if short:
        lines += ["", f"Short of seeds {', '.join(map(str, seeds))} (still to run): {'; '.join(short)}."]
    stale = [f"{e['name']} (seeds {', '.join(map(str, e['stale_seeds']))})" for e in rows if e.get("stale_seeds")]
    if stale:
        lines += ["", f"Finished under other settings than the file's now, so not counted: {'; '.join(stale)}."]
    return lines


def write_table(table: Table, scale: str, seeds: list[int], out: Path, plot_format: str = "png") -> dict[str, Path]:
    """Write ``<out>/<table>-<scale>.md``, ``.csv`` and the convergence / per-silo / dial plots;
    every byte from the summaries alone (``--report-only`` rebuilds them identically)."""
    from fedcdl.runtime.storage import atomic_write_text

    rows = table_rows(table, scale, seeds, out)
    stem = out / f"{table.name}-{scale}"
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=["name", *CSV_COLUMNS], extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for entry in rows:
        writer.writerow({k: ("" if v is None else v) for k, v in entry.items()})
    paths = {"csv": atomic_write_text(stem.with_suffix(".csv"), buffer.getvalue())}
    lines = [f"# {table.title} — scale `{scale}`", "", statistics_note(table, seeds), "",
             "Measured cycle time: memory-bus runs step every silo in one process, one after the other (so it is "
             "the sum of the silos' work), Zenoh runs are one process per silo. Simulated: the delay model of "
             "docs/DESIGN.md on the run's topology with the measured compute time. Paper columns: CDL paper "
             "Table II, Udacity+ (Gaia).", ""]
    if table.note:
        lines += [table.note, ""]
    lines += markdown_sections(table, scale, seeds, rows)
    paths["md"] = atomic_write_text(stem.with_suffix(".md"), "\n".join(lines) + "\n")
    paths.update(write_table_plots(table, scale, seeds, out, plot_format))
    return paths


def write_table_plots(table: Table, scale: str, seeds: list[int], out: Path,
                      plot_format: str = "png") -> dict[str, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fedcdl.runtime.plots import integer_axis, legend_outside

    found = summaries_of(table, scale, seeds, out)
    paths: dict[str, Path] = {}
    constant = next((e for e in table_rows(table, scale, seeds, out) if e["name"] == "constant"
                     or (e["method"] == "Constant" and e["rmse_mean"] is not None)), None)
    constant_rmse = None if constant is None else constant["rmse_mean"]
    series = convergence_series(table, found)
    if series:
        every_value = [v for line in series for v in line["mean"]] + \
            [line["final"] for line in series if line["final"] is not None]
        # an untrained model's first evaluation can be far off: keep the y range on the curves' bulk
        low, high = float(np.min(every_value)), float(np.percentile(every_value, 90))
        if len(series) <= ONE_AXIS_SERIES:
            panels = {"": series}
        else:  # one panel per scheme (H left out), a colour per method, H = 0 solid, H > 0 dashed
            panels = {}
            for line in series:
                panels.setdefault(without_h(line["row"].scheme), []).append(line)
        fig, axes = panel_grid(plt, len(panels), (6.5, 4.5), alone=(8, 4.5))
        for ax, (scheme, lines) in zip(axes.flat, panels.items()):
            colours: dict[str, Any] = {}
            for k, line in enumerate(lines):
                row = line["row"]
                if scheme:  # a method keeps its colour across H; the legend names it once
                    label = "_nolegend_" if row.method in colours else row.method
                    colour = colours.setdefault(row.method, PALETTE[len(colours) % len(PALETTE)])
                    style = "-" if not row.heterogeneity else "--"
                else:
                    colour, style, label = f"C{k % 10}", "-" if k < 10 else "--", f"{row.method} ({row.scheme})"
                ax.plot(line["steps"], line["mean"], marker=".", linestyle=style, color=colour, label=label)
                if len(line["values"]) > 1:
                    ax.fill_between(line["steps"], line["values"].min(axis=0), line["values"].max(axis=0),
                                    color=colour, alpha=0.15)
                if line["final"] is not None:
                    ax.plot([line["steps"][-1]], [line["final"]], marker="*", markersize=10, linestyle="none",
                            color=colour)
            if constant_rmse is not None:
                ax.axhline(constant_rmse, color="grey", linestyle=":", label="Constant baseline")
            ax.set_ylim(max(0.0, low * 0.9), max(high * 1.25, low * 1.1, (constant_rmse or 0) * 1.05))
            ax.set_xlabel("SGD steps, all silos together (rounds x u x silos)", fontsize=8)
            integer_axis(ax.xaxis)
            if scheme:
                ax.set_title(f"{scheme} (solid: H = 0, dashed: H > 0)", fontsize=9)
            ax.grid(alpha=0.3)
            legend_outside(ax, fontsize=6)
        paths["convergence"] = finish_grid(plt, fig, axes, "fleet model RMSE, fixed pooled test subset "
                                           "(* whole set, final)",
                                           f"{table.title}, {scale} scale: convergence of the fleet model on the "
                                           "pooled test set (mean over seeds, band: min to max)",
                                           out / f"{table.name}-{scale}-convergence", plot_format)
    labels, boxes = [], {"own_own": [], "fleet_own": []}
    for row in table.rows:
        per_view = {view: [v for s in found.get(row.name, []) for v in
                           (((s.get("views") or {}).get(view) or {}).get("per_silo_rmse") or [])
                           if v is not None and math.isfinite(v)] for view in boxes}
        if not any(per_view.values()):  # summaries from before the own test frames: the validation view
            per_view["fleet_own"] = [v for s in found.get(row.name, []) for v in (s.get("per_silo_rmse") or [])
                                     if v is not None and math.isfinite(v)]
        if any(per_view.values()):
            labels.append(f"{row.method}\n{row.scheme}")
            for view in boxes:
                boxes[view].append(per_view[view] or [np.nan])
    if labels:
        from fedcdl.runtime.report import VIEW_NAMES

        fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(labels)), 4.2))
        positions = np.arange(1, len(labels) + 1)
        handles = []
        for offset, (view, colour) in zip((-0.2, 0.2), (("own_own", "#1f77b4"), ("fleet_own", "#ff7f0e"))):
            parts = ax.boxplot(boxes[view], positions=positions + offset, widths=0.35, patch_artist=True,
                               manage_ticks=False)
            for patch in parts["boxes"]:
                patch.set_facecolor(colour)
                patch.set_alpha(0.6)
            handles.append(parts["boxes"][0])
        if constant_rmse is not None:
            handles.append(ax.axhline(constant_rmse, color="grey", linestyle=":"))
        ax.set_xticks(positions, labels, fontsize=7, rotation=45, ha="right")
        ax.set_ylabel("RMSE on each silo's own test frames")
        ax.set_title(f"{table.title}, {scale} scale: each silo's own test frames, every silo of every seed",
                     fontsize=9)
        ax.grid(alpha=0.3, axis="y")
        names = [VIEW_NAMES["own_own"], VIEW_NAMES["fleet_own"]] + (["Constant baseline, pooled test"]
                                                                     if constant_rmse is not None else [])
        legend_outside(ax, handles=handles, labels=names, fontsize=7)
        paths["per_silo"] = save_figure(fig, out / f"{table.name}-{scale}-per_silo", plot_format)
        plt.close(fig)
    panels = dial_panels(table, found)
    if panels:
        fig, axes = panel_grid(plt, len(panels), (6.5, 4.2))
        for ax, (scheme, series) in zip(axes.flat, panels.items()):
            for k, (method, points) in enumerate(series.items()):
                counts = [n for *_, n in points]
                label = method if set(counts) == {len(seeds)} else \
                    f"{method} (seeds at each H: {'/'.join(map(str, counts))})"
                ax.errorbar([h for h, *_ in points], [m for _, m, _, _ in points],
                            yerr=[sd for _, _, sd, _ in points], marker="o", capsize=3, label=label,
                            color=PALETTE[k % len(PALETTE)])
            if constant_rmse is not None:
                ax.axhline(constant_rmse, color="grey", linestyle=":", label="Constant baseline")
            ax.set_title(scheme, fontsize=9)
            ax.set_xlabel("heterogeneity H (0: frames dealt IID; 1: the strongest preset)", fontsize=8)
            ax.grid(alpha=0.3)
            legend_outside(ax, fontsize=6)
        paths["dial"] = finish_grid(plt, fig, axes, "fleet model RMSE, pooled test (mean ± sample std over seeds)",
                                    f"{table.title}, {scale} scale: the fleet model's RMSE against the "
                                    f"heterogeneity dial, one panel per scheme (seeds {', '.join(map(str, seeds))})",
                                    out / f"{table.name}-{scale}-dial", plot_format)
    return paths


def panel_grid(plt: Any, panels: int, size: tuple[float, float], alone: tuple[float, float] | None = None):
    """Axes for ``panels`` panels, one a row (each legend sits right of its panel), sharing y;
    ``size`` is one panel's, ``alone`` the figure's when there is a single panel."""
    ncols = 1
    nrows = -(-panels // ncols)
    figsize = alone if panels == 1 and alone else (size[0] * ncols, size[1] * nrows)
    fig, axes = plt.subplots(nrows, ncols, figsize=figsize, sharey=True, squeeze=False)
    for ax in list(axes.flat)[panels:]:
        ax.set_visible(False)
    return fig, axes


def finish_grid(plt: Any, fig: Any, axes: Any, ylabel: str, title: str, path: Path, plot_format: str = "png") -> Path:
    """The grid's y label, title and layout, saved to ``path`` in ``plot_format`` (returned) and closed."""
    for ax in axes[:, 0]:
        ax.set_ylabel(ylabel, fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    saved = save_figure(fig, path, plot_format)
    plt.close(fig)
    return saved


ONE_AXIS_SERIES = 12  # a convergence plot with more lines than this gets one panel per scheme
PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22",
           "#17becf", "#000000", "#a6761d"]  # tab10, then black and brown: 12 methods in a panel


def without_h(scheme: str) -> str:
    """A row's scheme with its heterogeneity left out: "DFL ring, H = 1, u = 5" -> "DFL ring, u = 5"."""
    return re.sub(r",?\s*H\s*=\s*[0-9.]+", "", scheme).strip(" ,")


def convergence_series(table: Table, found: dict[str, list[dict]]) -> list[dict[str, Any]]:
    """One learning curve per row with runs: its row, x (SGD steps over all silos), the mean
    over seeds, every seed's values, and the final whole-test-set RMSE where the curve points
    were scored on a subset (None otherwise)."""
    series = []
    for row in table.rows:
        curves = [c for c in (s.get("rmse_curve") or [] for s in found.get(row.name, [])) if c]
        if not curves:
            continue
        rounds = [r for r, _ in curves[0]]
        values = np.asarray([[v for _, v in c] for c in curves if len(c) == len(rounds)], dtype=np.float64)
        # x: SGD steps over all silos (a CLL round is silos x u steps too), so rows with other
        # round budgets (FedProx's u = 5, the big CLL models) sit on one axis
        first = found[row.name][0]
        per_round = int(first.get("local_steps") or 1) * int(first.get("silos") or 1)
        finals = [s.get("rmse") for s in found[row.name] if s.get("rmse") is not None]
        subset = first.get("curve_frames") not in (None, first.get("test_frames"))
        series.append({"row": row, "steps": [(r + 1) * per_round for r in rounds], "mean": values.mean(axis=0),
                       "values": values, "final": float(np.mean(finals)) if finals and subset else None})
    return series


def dial_panels(table: Table, found: dict[str, list[dict]]) -> dict[str, dict[str, list[tuple[float, float, float, int]]]]:
    """Rows that differ only in heterogeneity, as one series each, grouped by their scheme with H
    left out: scheme -> method -> [(H, mean RMSE, std over seeds, seeds)] sorted by H. Only
    series with two or more H values."""
    groups: dict[tuple, dict[str, Any]] = {}
    for row in table.rows:
        summaries = found.get(row.name, [])
        if row.is_baseline or row.heterogeneity is None or not summaries:
            continue
        key = (row.method, row.data, tuple(sorted((k, repr(v)) for k, v in row.settings.items())))
        scheme = without_h(row.scheme)
        mean, std = _mean_std([s.get("rmse") for s in summaries])
        if mean is not None:
            groups.setdefault(key, {"scheme": scheme, "method": row.method, "points": []})["points"].append(
                (row.heterogeneity, mean, std, len(summaries)))
    panels: dict[str, dict[str, list]] = {}
    for g in groups.values():
        if len(g["points"]) >= 2:
            panels.setdefault(g["scheme"], {})[g["method"]] = sorted(g["points"])
    return panels


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise TableError(f"--seeds {text!r}: expected comma-separated integers like 0,1,2") from None
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise TableError(f"--seeds {text!r}: expected distinct non-negative integers")
    return seeds


# --------------------------------------------------------------------------- tuning

TUNING_CRITERIA = {  # a grid point's criterion -> what it reads (validation frames only, never test)
    "fleet": "the fleet model on each silo's validation frames, RMSE, mean over silos",
    "own": "each silo's own final model on its own validation frames, RMSE, mean over silos",
}
TUNING_METRIC = TUNING_CRITERIA["fleet"]


def validation_rmse(summary: dict[str, Any], criterion: str = "fleet") -> float | None:
    """The tuning score of one run (TUNING_CRITERIA): ``fleet``, the mean over silos of the fleet
    model's RMSE on each silo's validation frames from its last evaluation; ``own``, the mean of
    each silo's own final model on its own validation frames (a personalised method's model,
    which the fleet model's score never sees)."""
    if criterion == "own":
        value = ((summary.get("views") or {}).get("own_val") or {}).get("rmse")
        return float(value) if isinstance(value, (int, float)) and np.isfinite(value) else None
    values = finite(summary.get("per_silo_rmse") or [])
    return float(np.mean(values)) if values else None


def tuned_settings(row: Row, target: Row, grid: list[Row] | None = None) -> dict[str, Any]:
    """A grid point's grid values: the settings that vary among the points tuning the same row
    (``grid``), so the description does not change once the choice is written into the target;
    a lone point, the settings its target row does not have."""
    varying = sorted({k for r in grid or () for k in r.settings
                      if len({repr(p.settings.get(k)) for p in grid}) > 1})
    if varying:
        return {k: row.settings[k] for k in varying if k in row.settings}
    return {k: v for k, v in row.settings.items() if target.settings.get(k) != v}


def choose(table: Table, scale: str, seeds: list[int], out: Path) -> tuple[list[dict[str, Any]], dict[str, dict]]:
    """A tuning file's grid points scored on validation frames (mean over the seeds found) and,
    per tuned row, the chosen point: the lowest validation RMSE among the points with every
    seed (ties: the first in the file). Returns (one entry per grid point, tuned row -> its
    chosen settings)."""
    if not table.tunes:
        raise TableError(f"{table.path}: not a tuning file ([table] tunes names the experiment file it tunes)")
    target = load_table(resolve_beside(table.path, table.tunes))
    targets = {r.name: r for r in target.rows}
    found = summaries_of(table, scale, seeds, out)
    entries = []
    for row in table.rows:
        if row.is_baseline:
            continue
        if row.tunes not in targets:
            raise TableError(f"{table.path} row {row.name} tunes: {row.tunes!r} is not a row of {target.path}")
        values = [validation_rmse(s, row.criterion) for s in found.get(row.name, [])]
        mean, sd = mean_sd(values)
        grid = [r for r in table.rows if not r.is_baseline and r.tunes == row.tunes]
        entries.append({"name": row.name, "tunes": row.tunes, "settings": tuned_settings(row, targets[row.tunes], grid),
                        "seeds": len(finite(values)), "val_rmse_mean": mean, "val_rmse_std": sd,
                        "criterion": row.criterion,
                        "test_rmse_mean": mean_sd([s.get("rmse") for s in found.get(row.name, [])])[0],
                        "chosen": False})
    chosen: dict[str, dict] = {}
    for name in dict.fromkeys(e["tunes"] for e in entries):
        points = [e for e in entries if e["tunes"] == name and e["seeds"] == len(seeds) and
                  e["val_rmse_mean"] is not None]
        if points:
            best = min(points, key=lambda e: e["val_rmse_mean"])
            best["chosen"] = True
            chosen[name] = best["settings"]
    return entries, chosen


def resolve_beside(path: Path, name: str) -> Path:
    """A file another experiment file names: as given if it exists, else beside that file."""
    given = Path(name)
    return given if given.exists() else Path(path).parent / given.name


def write_tuning_table(table: Table, scale: str, seeds: list[int], out: Path) -> Path:
    """``<out>/<tuning>-<scale>.md``: every grid point's validation score and the choice."""
    from fedcdl.runtime.storage import atomic_write_text

    return atomic_write_text(out / f"{table.name}-{scale}.md", tuning_markdown(table, scale, seeds, out))


def _shown_path(path: Path) -> str:
    """An experiment file as a command in a results file names it: relative to the repository
    (``experiments/NAME.toml``) when it lives in one, so no machine's folder is written down."""
    path = Path(path)
    return f"experiments/{path.name}" if path.parent.name == "experiments" else str(path)


def tuning_markdown(table: Table, scale: str, seeds: list[int], out: Path) -> str:
    """The text of a tuning file's choice table, from the summaries under ``out``."""
    entries, chosen = choose(table, scale, seeds, out)
    lines = [f"# {table.title} — scale `{scale}`", "",
             f"Seeds {', '.join(map(str, seeds))}. Chosen by {TUNING_METRIC}"
             + ("".join(f", or where a row says so, {TUNING_CRITERIA[c]} ({c})" for c in
                        sorted({r.criterion for r in table.rows} - {"fleet"})))
             + f" (validation frames only; the test "
             f"columns are never read by the choice): the lowest mean over seeds among the grid points with every "
             f"seed. Tunes {table.tunes}; the chosen values are written into its rows by "
             f"`fedcdl table {_shown_path(table.path)} --tune`.", ""]
    if table.note:
        lines += [table.note, ""]
    lines += ["| tuned row | grid point | seeds | validation RMSE (mean ± sd) | chosen | test RMSE, for the record |",
              "|---|---|---:|---:|---|---:|"]
    for e in entries:
        point = ", ".join(f"{k} = {v!r}" for k, v in sorted(e["settings"].items())) or "(the row's own settings)"
        point += " (own model)" if e["criterion"] == "own" else ""
        lines.append(f"| {e['tunes']} | {point} | {e['seeds']} | {_pm(e['val_rmse_mean'], e['val_rmse_std'], e['seeds'])}"
                     f" | {'**chosen**' if e['chosen'] else ''} | {_num(e['test_rmse_mean'], 4)} |")
    missing = sorted({e["tunes"] for e in entries} - set(chosen))
    if missing:
        lines += ["", f"Not chosen yet (a grid point lacks a seed): {', '.join(missing)}."]
    return "\n".join(lines) + "\n"


def write_back(target_path: Path, chosen: dict[str, dict[str, Any]]) -> list[str]:
    """Set each tuned row's chosen settings in the experiment file (its own lines, in place;
    comments and the rest of the file are kept). Returns what changed, as ``row: key = value``."""
    import tomli_w

    from fedcdl.runtime.storage import atomic_write_text

    lines = Path(target_path).read_text().splitlines()
    changed = []

    def row_block(name: str) -> tuple[int, int]:
        starts = [i for i, line in enumerate(lines) if line.strip() in ("[[row]]",)] + [len(lines)]
        for start, stop in zip(starts, starts[1:]):
            if any(line.strip() == f'name = "{name}"' for line in lines[start:stop]):
                # the row's own keys end at its first sub-table ([row.<scale>]) or blank line run
                end = next((k for k in range(start + 1, stop) if lines[k].startswith("[")), stop)
                while end > start + 1 and not lines[end - 1].strip():
                    end -= 1
                return start, end
        raise TableError(f"{target_path}: no row {name!r} to write its tuned settings into")

    for name, settings in chosen.items():
        for key, value in sorted(settings.items()):
            text = tomli_w.dumps({key: value}).strip()
            start, end = row_block(name)
            spelled = text.split("=", 1)[0].strip()  # the key as TOML writes it ("a.b.c" quoted)
            at = next((k for k in range(start + 1, end)
                       if re.match(rf"\s*(?:{re.escape(key)}|{re.escape(spelled)})\s*=", lines[k])), None)
            if at is None:
                lines.insert(end, text)
            elif lines[at].strip() != text:
                lines[at] = text
            else:
                continue
            changed.append(f"{name}: {text}")
    if changed:
        atomic_write_text(target_path, "\n".join(lines) + "\n")
        load_table(target_path)  # still a valid experiment file
    return changed
