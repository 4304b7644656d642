"""Experiment files and `fedcdl table`: every row is a real configuration; a mini table runs end to
end, writes md/csv/png and skips finished rows when run again; MATCHA's A(k) in a real run."""

from __future__ import annotations

import csv
import dataclasses
import glob
import json
from pathlib import Path

import numpy as np
import pytest

from fedcdl.learn.method import settings_of
from fedcdl.launch.engine import run_memory
from fedcdl.runtime.rundir import RunDir
from fedcdl.launch.tables import (SCALES, TableError, load_table, parse_seeds, plan, row_config, run_table,
                                table_rows, write_table)
from fedcdl.runtime.settings import RunConfig, TrainConfig
from fedcdl.learn.models import MODELS
from fedcdl.topologies import load_underlay

EXPERIMENTS = sorted(glob.glob(str(Path(__file__).resolve().parents[2] / "experiments" / "*.toml")))
OVERLAYS = ("ring", "mst", "mbst", "matcha", "matcha_plus", "complete", "star", "isolated")


def test_the_four_experiment_files_exist():
    assert {Path(p).stem for p in EXPERIMENTS} >= {"table2", "topologies", "backbones", "iid"}


@pytest.mark.parametrize("path", EXPERIMENTS, ids=lambda p: Path(p).stem)
def test_every_row_maps_to_a_valid_run_config_at_every_scale(path, tmp_path):
    table = load_table(path)
    assert set(table.scales) == set(SCALES)
    for row in table.rows:
        if row.is_baseline:
            continue
        base = table.base(row)  # the defaults, then the table's and the row's settings
        assert base.model in MODELS and base.overlay in OVERLAYS
        for key, value in row.settings.items():
            assert base.get(key) == value, (row.name, key)
        for scale in SCALES:
            config = row_config(table, row, scale, seed=1, data=tmp_path)
            assert (config.mode, config.algo, config.model) == (base.mode, base.algo, base.model)
            assert config.silos == load_underlay(base.topology).num_silos
            assert config.train.codec == base.train.codec and config.bus.kind in ("memory", "zenoh")
            settings = table.scale(row, scale)
            assert config.rounds == settings["rounds"] and config.train.batch_size == settings["batch_size"]
            for key, value in settings.items():  # the scale's and the row's per-scale settings win
                if key not in ("data_preset", "image_size", "per_silo", "test_size"):
                    assert config.get({"bus": "bus.kind"}.get(key, key)) == value, (row.name, scale, key)
            if config.algo == "fedprox":
                assert settings_of(config).mu > 0
            if config.train.codec == "stc":
                assert config.mode == "sfl"
            # a config survives its own TOML round trip (what a Zenoh run's processes read)
            config.save(tmp_path / "c.toml")
            assert RunConfig.load(tmp_path / "c.toml") == config
        if base.model == "inception_v3":
            assert table.scale(row, "smoke")["image_size"] >= 64


def test_table2_has_the_papers_rows_and_buses():
    table = load_table(next(p for p in EXPERIMENTS if p.endswith("table2.toml")))
    rows = {row.name: row for row in table.rows}
    assert {r.baseline for r in rows.values() if r.is_baseline} == {"random", "constant"}
    runs = {name: table.base(row) for name, row in rows.items() if not row.is_baseline}
    assert {c.model for c in runs.values() if c.mode == "cll"} == {"inception_v3", "mobilenet_v2", "vgg16", "dronet"}
    sfl = {(c.algo, c.train.codec) for c in runs.values() if c.mode == "sfl"}
    assert sfl == {("plain", "raw"), ("fedprox", "raw"), ("plain", "stc"), ("cdl", "raw"), ("fedbn", "raw"),
                   ("ditto", "raw")}
    dfl = {(c.algo, c.model, c.overlay) for c in runs.values() if c.mode == "dfl"}
    assert dfl == {("plain", "dronet", "matcha"), ("plain", "dronet", "mbst"), ("plain", "fadnet", "ring"),
                   ("cdl", "dronet", "ring"), ("plain", "dronet", "ring")}
    assert all(table.baseline_of(row).name == "dfl-dronet" for name, row in rows.items()
               if not row.is_baseline and name != "dfl-dronet")
    assert runs["sfl-fedavg"].bus.kind == "zenoh" and runs["dfl-cdl"].bus.kind == "zenoh"
    assert settings_of(runs["sfl-fedprox"]).mu == pytest.approx(0.01)
    smoke = {name: table.scale(row, "smoke") for name, row in rows.items()}
    assert all(s["data_preset"] == "tiny" and s["image_size"] <= 96 for s in smoke.values())


def test_bad_experiment_files_name_the_problem(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[scale.smoke]\nrounds = 2\n[[row]]\nname = "x"\nmethod = "X"\nalgo = "nope"\n')
    table = load_table(bad)
    with pytest.raises(TableError, match="row x.*algo"):
        row_config(table, table.rows[0], "smoke", 0, tmp_path)
    bad.write_text('[[row]]\nname = "x"\nmethod = "X"\ncolour = "red"\n')
    with pytest.raises(TableError, match="row 0 \\(x\\): unknown setting 'colour'"):
        load_table(bad)
    bad.write_text('[table]\nname = "t"\n[scale.smoke]\nrounds = 1\n[[row]]\nname = "x"\nmethod = "X"\n[[row]]\nname = "' + "y" * 60
                   + '"\nmethod = "Y"\n')
    with pytest.raises(TableError, match=r"row y+ .*run_id: 't-smoke-y+-s0' is 71 characters"):
        run_table(load_table(bad), "smoke", [0], tmp_path / "out", tmp_path / "cache")
    assert not (tmp_path / "out").exists()  # checked before the first row ran
    bad.write_text('[table]\nrounds = "many"\n')
    with pytest.raises(TableError, match=r"\[table\] \[run\] rounds: expected int"):
        load_table(bad)
    with pytest.raises(TableError):
        parse_seeds("0,a")
    assert parse_seeds("0,1,2") == [0, 1, 2]


def test_rows_pick_the_heterogeneity_of_their_synthetic_set(tmp_path):
    from fedcdl.launch.tables import ensure_dataset
    from runs_support import triangle_gml
    from fedcdl.learn.data import open_dataset
    from fedcdl.learn.data.synth import HETEROGENEITY_DEFAULT

    spec = tmp_path / "h.toml"
    head = ('[table]\nname = "h"\ntopology = "{}"\n[scale.smoke]\ndata_preset = "tiny"\nimage_size = 16\n'
            'per_silo = 6\ntest_size = 6\n')
    spec.write_text(head.format(tmp_path / "tri.gml") + '[[row]]\nname = "a"\nmethod = "A"\nheterogeneity = 1\n'
                    '[[row]]\nname = "b"\nmethod = "B"\n[[row]]\nname = "c"\nmethod = "C"\ndata = "iid"\n')
    (tmp_path / "tri.gml").write_text(triangle_gml(100.0, 200.0, 250.0))
    table = load_table(spec)
    paths = [ensure_dataset(table, row, "smoke", tmp_path / "cache") for row in table.rows]
    assert [open_dataset(p).manifest["heterogeneity"] for p in paths] == [1.0, HETEROGENEITY_DEFAULT, 0.0]
    assert len(set(paths)) == 3 and all(p.name.endswith("-g3-seed0") for p in paths)
    for bad, message in (('heterogeneity = 1.5', "heterogeneity"), ('heterogeneity = "high"', "heterogeneity"),
                         ('data = "iid"\nheterogeneity = 0.5', "iid")):
        spec.write_text(head.format("gaia") + f'[[row]]\nname = "x"\nmethod = "X"\n{bad}\n')
        with pytest.raises(TableError, match=f"row 0 .*{message}"):
            load_table(spec)


def test_matcha_matrices_vary_by_round_in_a_real_run(tmp_path, toy_dataset):
    from fedcdl.runtime.session import build_run_overlay

    ds = toy_dataset(silos=11, per_silo=16, size=32)
    config = RunConfig(run_id="matcha", mode="dfl", algo="plain", topology="gaia", overlay="matcha", silos=11,
                       rounds=6, seed=0, train=TrainConfig(batch_size=8)).validate()
    run_dir = RunDir(tmp_path / "m").create()
    config.save(run_dir.config)
    run_memory(config, run_dir, dataset=ds)
    overlay = build_run_overlay(config)
    heard_by_round = []
    for i, rows in run_dir.silo_rows(11).items():
        for row in rows:
            matrix = np.asarray(overlay.consensus_matrix(row["round"]))
            expected = sorted(j for j in range(11) if j != i and matrix[i, j] > 0)
            assert row["heard"] == expected, (i, row["round"])
    for k in range(config.rounds):
        heard_by_round.append(tuple(tuple(rows[k]["heard"]) for rows in run_dir.silo_rows(11).values()))
    assert len(set(heard_by_round)) > 1  # the activated matchings change from round to round


MINI = """
[table]
name = "mini"
title = "mini table"
topology = "gaia"

[scale.smoke]
data_preset = "tiny"
image_size = 32
per_silo = 12
test_size = 22
rounds = 2
batch_size = 4
eval_every = 1

[scale.small]
rounds = 3
[scale.paper]
rounds = 4

[[row]]
name = "constant"
method = "Constant"
baseline = "constant"
reported = { rmse = [0.311, 0.092, 0.348] }

[[row]]
name = "cll-dronet"
method = "DroNet"
scheme = "CLL"
mode = "cll"

[[row]]
name = "sfl-star"
method = "STAR"
scheme = "SFL"
mode = "sfl"
codec = "stc"

[[row]]
name = "dfl-cdl"
method = "CDL"
scheme = "DFL"
mode = "dfl"
algo = "cdl"
reported = { rmse = [0.141, 0.062, 0.183], cycle_ms = 72.7 }
"""


def test_a_mini_table_runs_end_to_end_and_resumes(tmp_path):
    path = tmp_path / "mini.toml"
    path.write_text(MINI)
    table = load_table(path)
    out, cache = tmp_path / "results", tmp_path / "cache"
    done: list[tuple[str, bool]] = []
    run_table(table, "smoke", [0], out, cache, on_done=lambda run, summary, _: done.append((run.row.name,
                                                                                           summary is None)))
    assert done == [("cll-dronet", False), ("sfl-star", False), ("dfl-cdl", False)]
    # a finished run keeps the fleet's model, its records and summary; its silos' weights go
    for run in plan(table, "smoke", [0], out):
        assert (run.run_dir / "backbones" / "global.safetensors").exists() and (run.run_dir / "summary.json").exists()
        assert list((run.run_dir / "backbones").glob("silo-*")) == [] and (run.run_dir / "records").is_dir()
    paths = write_table(table, "smoke", [0], out)
    for kind in ("md", "csv", "convergence", "per_silo"):
        assert paths[kind].exists() and paths[kind].stat().st_size > 100, kind
    md = paths["md"].read_text()
    for method in ("Constant", "DroNet", "STAR", "CDL"):
        assert f"| {method}" in md
    with open(paths["csv"]) as handle:
        rows = {r["name"]: r for r in csv.DictReader(handle)}
    assert set(rows) == {"constant", "cll-dronet", "sfl-star", "dfl-cdl"}
    assert float(rows["constant"]["rmse_mean"]) > 0 and rows["constant"]["params_ours"] == ""
    assert float(rows["dfl-cdl"]["per_silo_rmse_std"]) >= 0 and float(rows["dfl-cdl"]["cycle_ms_simulated"]) > 0
    assert rows["dfl-cdl"]["params_paper"] == "629314" and rows["dfl-cdl"]["paper_rmse"] == "0.141"
    assert float(rows["sfl-star"]["bytes_per_round"]) < 20_000  # STC on the wire
    # a second run keeps every finished row and runs nothing
    first = {run.row.name: (run.run_dir / "summary.json").stat().st_mtime_ns for run in plan(table, "smoke", [0], out)}
    done.clear()
    run_table(table, "smoke", [0], out, cache, on_done=lambda run, summary, _: done.append((run.row.name,
                                                                                           summary is None)))
    assert all(skipped for _, skipped in done) and len(done) == 3
    again = {run.row.name: (run.run_dir / "summary.json").stat().st_mtime_ns for run in plan(table, "smoke", [0], out)}
    assert again == first
    # an unfinished row (no summary.json) is run again; the rest stay
    (out / "mini" / "smoke" / "sfl-star-s0" / "summary.json").unlink()
    done.clear()
    run_table(table, "smoke", [0], out, cache, on_done=lambda run, summary, _: done.append((run.row.name,
                                                                                           summary is None)))
    assert done == [("cll-dronet", True), ("sfl-star", False), ("dfl-cdl", True)]
    entries = {e["name"]: e for e in table_rows(table, "smoke", [0], out)}
    summary = json.loads((out / "mini" / "smoke" / "dfl-cdl-s0" / "summary.json").read_text())
    assert entries["dfl-cdl"]["rmse_mean"] == summary["rmse"] and entries["dfl-cdl"]["rmse_std"] == 0.0
    # a row whose settings changed in the experiment file since it finished is run again;
    # the old run directory is moved aside, not deleted
    changed = load_table(_write(tmp_path / "mini2.toml", MINI.replace(
        'name = "cll-dronet"\nmethod = "DroNet"\nscheme = "CLL"\nmode = "cll"',
        'name = "cll-dronet"\nmethod = "DroNet"\nscheme = "CLL"\nmode = "cll"\nsmoke = { rounds = 3 }')))
    changed = dataclasses.replace(changed, name="mini")
    done.clear()
    run_table(changed, "smoke", [0], out, cache, on_done=lambda run, summary, _: done.append((run.row.name,
                                                                                             summary is None)))
    assert done == [("cll-dronet", False), ("sfl-star", True), ("dfl-cdl", True)]
    assert json.loads((out / "mini" / "smoke" / "cll-dronet-s0" / "summary.json").read_text())["rounds"] == 3
    assert len(list((out / "mini" / "smoke").glob("cll-dronet-s0.stale-*"))) == 1


def _write(path, text):
    path.write_text(text)
    return path


def test_a_row_another_process_is_running_is_left_to_it(tmp_path):
    """Two `fedcdl table` processes on one file share its rows: a (row, seed) whose lock is
    held elsewhere is neither run nor started over (its unfinished directory survives)."""
    from fedcdl.runtime.slots import release_lock, try_lock

    path = tmp_path / "mini.toml"
    path.write_text(MINI)
    table = load_table(path)
    out, cache = tmp_path / "results", tmp_path / "cache"
    runs = plan(table, "smoke", [0], out)
    held = []
    for run in runs:
        run.run_dir.mkdir(parents=True)
        (run.run_dir / "partial.txt").write_text("mid-run")
        fd = try_lock(run.lock_path, note="pid 4242")
        assert fd is not None
        held.append(fd)
    assert try_lock(runs[0].lock_path) is None  # held: a second open fails
    busy, done = [], []
    try:
        run_table(table, "smoke", [0], out, cache, on_done=lambda run, summary, _: done.append(run.row.name),
                  on_busy=lambda run, holder: busy.append((run.row.name, holder)))
    finally:
        for fd in held:
            release_lock(fd)
    assert done == [] and busy == [(run.row.name, "pid 4242") for run in runs]
    assert all((run.run_dir / "partial.txt").read_text() == "mid-run" for run in runs)
    assert not any((run.run_dir / "summary.json").exists() for run in runs)


def test_rows_that_differ_only_in_heterogeneity_form_one_dial_series(tmp_path):
    """The damage table's plot: one line per (method, settings) across H, mean ± sample std over seeds."""
    from fedcdl.launch.tables import dial_panels

    table = load_table("experiments/noniid.toml")
    rmse = {"dfl": {0.0: [0.14, 0.15, 0.13], 0.5: [0.15, 0.15], 1.0: [0.22, 0.23, 0.24]},
            "fedavg": {0.0: [0.15], 1.0: [0.2, 0.21]}}
    found = {}
    for row in table.rows:
        if row.is_baseline or row.settings.get("local_steps") != 5 or row.name.split("-")[0] not in rmse:
            continue
        values = rmse[row.name.split("-")[0]].get(row.heterogeneity, [])
        found[row.name] = [{"rmse": v, "rmse_curve": [[0, v]], "per_silo_rmse": [v]} for v in values]
    series = {f"{method}, {scheme}": points for scheme, methods in dial_panels(table, found).items()
              for method, points in methods.items()}
    assert set(series) == {"DroNet, DFL ring, u = 5", "FedAvg, SFL, u = 5"}
    dfl = series["DroNet, DFL ring, u = 5"]
    assert [h for h, *_ in dfl] == [0.0, 0.5, 1.0] and [n for *_, n in dfl] == [3, 2, 3]
    assert dfl[0][1] == pytest.approx(0.14) and dfl[0][2] == pytest.approx(0.01)  # sample std (n - 1)
    assert [h for h, *_ in series["FedAvg, SFL, u = 5"]] == [0.0, 1.0]
    panels = dial_panels(table, found)  # the plot: one panel per scheme, one line per method in it
    assert {scheme: list(methods) for scheme, methods in panels.items()} == \
        {"DFL ring, u = 5": ["DroNet"], "SFL, u = 5": ["FedAvg"]}
    assert panels["DFL ring, u = 5"]["DroNet"] == dfl
    assert dial_panels(table, {name: v for name, v in found.items() if "h1" not in name and "h0.5" not in name}) == {}


def test_learning_curves_sit_on_one_step_axis_and_panel_by_scheme(tmp_path):
    """x is SGD steps over all silos (u = 5 rows end 5x further than u = 1); a scheme's panel
    name leaves H out, so a method's H = 0 and H = 1 curves share one panel."""
    from fedcdl.launch.tables import convergence_series, without_h

    assert without_h("DFL ring, H = 1, u = 5") == "DFL ring, u = 5" and without_h("SFL, H = 0.5") == "SFL"
    table = load_table("experiments/noniid_methods.toml")
    found = {}
    for name, u in (("dronet-h0-u1", 1), ("dronet-h1-u5", 5)):
        found[name] = [{"rmse": 0.2 + k / 100, "rmse_curve": [[0, 0.3], [9, 0.2 + k / 100]], "local_steps": u,
                        "silos": 11, "curve_frames": 256, "test_frames": 1100} for k in range(3)]
    series = {line["row"].name: line for line in convergence_series(table, found)}
    assert set(series) == {"dronet-h0-u1", "dronet-h1-u5"}
    assert series["dronet-h0-u1"]["steps"] == [11, 110] and series["dronet-h1-u5"]["steps"] == [55, 550]
    assert series["dronet-h1-u5"]["values"].shape == (3, 2)
    assert series["dronet-h1-u5"]["final"] == pytest.approx(0.21)  # whole-test-set RMSE, curve on a subset


def test_jobs_share_out_the_rows_and_give_the_one_process_result(tmp_path):
    """`fedcdl table --jobs 2`: a second table process takes rows the first is not running;
    every row runs once, in one of the two, and the results are the one-process run's."""
    import os
    import subprocess
    import sys

    path = _write(tmp_path / "mini.toml", MINI)
    env = {**os.environ, "FEDCDL_CACHE": str(tmp_path / "cache"), "COLUMNS": "200"}
    outputs = {}
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        done = subprocess.run([sys.executable, "-m", "fedcdl", "table", str(path), "--scale", "smoke", "--seeds", "0",
                               "--out", str(out), "--jobs", str(jobs)], capture_output=True, text=True, env=env,
                              timeout=600)
        assert done.returncode == 0, done.stdout + done.stderr
        outputs[jobs] = done.stdout
    rows = ("cll-dronet", "sfl-star", "dfl-cdl")
    worker_log = (tmp_path / "jobs2" / "mini" / "smoke" / ".worker-1.log").read_text()
    ran_here = {r for r in rows if f"{r} s0: run here" in outputs[2]}
    ran_there = {r for r in rows if f"{r} s0: run here" in worker_log}
    assert ran_here | ran_there == set(rows) and not ran_here & ran_there, (outputs[2], worker_log)
    assert ran_there, "the worker ran no row"
    for row in rows:
        one = json.loads((tmp_path / "jobs1" / "mini" / "smoke" / f"{row}-s0" / "summary.json").read_text())
        two = json.loads((tmp_path / "jobs2" / "mini" / "smoke" / f"{row}-s0" / "summary.json").read_text())
        assert one["backbone_hashes"] == two["backbone_hashes"] and one["rmse"] == two["rmse"], row


def test_a_tuned_method_setting_is_written_back_once(tmp_path):
    """A method's own setting is a quoted dotted key ("method.fedadam.server_lr"): a second
    --tune finds the line it wrote and changes nothing (it once appended a duplicate key)."""
    from fedcdl.launch.tables import write_back

    path = _write(tmp_path / "t.toml", '[table]\nname = "t"\n\n[scale.smoke]\nrounds = 1\n\n'
                                       '[[row]]\nname = "fedadam"\nmethod = "FedAdam"\nmode = "sfl"\nalgo = "fedadam"\n')
    chosen = {"fedadam": {"method.fedadam.server_lr": 0.01}}
    assert write_back(path, chosen) == ['fedadam: "method.fedadam.server_lr" = 0.01']
    assert write_back(path, chosen) == []
    assert write_back(path, {"fedadam": {"method.fedadam.server_lr": 0.1}}) == ['fedadam: "method.fedadam.server_lr" = 0.1']
    assert path.read_text().count("server_lr") == 1
    assert load_table(path).rows[0].settings["method.fedadam.server_lr"] == 0.1
