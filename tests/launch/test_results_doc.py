"""Results a reader can cite: paired verdicts in the tables, `--report-only` rebuilding every
results file and docs/RESULTS.md byte for byte from the summaries, the tuning protocol's
choice on validation frames and its write-back.

The summaries here are written by the test (real files, numbers chosen to make each verdict
certain); the runs that write real summaries are test_tables.py's mini table."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fedcdl.cli.app import app
from fedcdl.launch.tables import ensure_dataset, load_table, plan, row_config, table_rows, write_table

HEAD = """
[table]
name = "demo"
title = "A demo comparison"
topology = "gaia"
margin = 0.005
compare = "base"
published = { scale = "smoke", seeds = [0, 1, 2] }

[scale.smoke]
data_preset = "tiny"
image_size = 32
rounds = 2
batch_size = 4
[scale.small]
rounds = 3
[scale.paper]
rounds = 4

[[row]]
name = "constant"
method = "Constant"
baseline = "constant"

[[row]]
name = "base"
method = "DroNet"
scheme = "DFL"
mode = "dfl"
algo = "plain"

[[row]]
name = "better"
method = "CDL"
scheme = "DFL"
mode = "dfl"
algo = "cdl"
cdl_lambda = 1.0

[[row]]
name = "same"
method = "FedAvg"
scheme = "SFL"
mode = "sfl"
algo = "plain"
"""

TUNING = """
[table]
name = "tuning"
title = "Tuning the demo"
topology = "gaia"
tunes = "experiments/demo.toml"
published = { scale = "smoke", seeds = [0, 1] }

[scale.smoke]
data_preset = "tiny"
image_size = 32
rounds = 2
batch_size = 4
[scale.small]
rounds = 3
[scale.paper]
rounds = 4

[[row]]
name = "better-lambda0.5"
method = "CDL"
tunes = "better"
mode = "dfl"
algo = "cdl"
cdl_lambda = 0.5

[[row]]
name = "better-lambda8"
method = "CDL"
tunes = "better"
mode = "dfl"
algo = "cdl"
cdl_lambda = 8.0
"""

README = "# demo\n\nintro\n\n<!-- results:begin -->\nold numbers\n<!-- results:end -->\n\nmore\n"
# rmse on the pooled test set, own model on own test, validation (per-silo list) by row and seed
POOLED = {"base": [0.20, 0.22, 0.21], "better": [0.18, 0.195, 0.19], "same": [0.2005, 0.2198, 0.2102]}
OWN = {"base": [0.25, 0.26, 0.24], "better": [0.27, 0.29, 0.28], "same": [0.25, 0.26, 0.24]}


def _finish(table, run, rmse: float, own: float, val: float, test_rmse: float | None = None) -> None:
    """A finished run directory of ``run`` as `fedcdl table` leaves it: config.toml and summary.json."""
    data = ensure_dataset(table, run.row, "smoke", Path("/nonexistent-cache"), build=False)
    config = row_config(table, run.row, "smoke", run.seed, data)
    run.run_dir.mkdir(parents=True)
    config.save(run.run_dir / "config.toml")
    summary = {"seed": run.seed, "rmse": test_rmse if test_rmse is not None else rmse, "mae": rmse * 0.7,
               "params": 1000, "bus": "memory", "silos": 11, "local_steps": 1, "code_commit": "abc123",
               "per_silo_rmse": [val] * 11, "baselines": {"constant": {"rmse": 0.3, "mae": 0.25}},
               "rmse_curve": [[0, rmse + 0.05], [1, rmse]], "curve_frames": 32, "test_frames": 44,
               "views": {"fleet_pooled": {"name": "fleet model on pooled test", "rmse": rmse},
                         "own_own": {"name": "own model on own test", "rmse": own, "mae": own * 0.7,
                                     "worst_rmse": own + 0.1, "spread_rmse": 0.03,
                                     "per_silo_rmse": [own - 0.01, own + 0.01] * 5 + [own]},
                         "fleet_own": {"name": "fleet model on own test", "rmse": rmse + 0.01,
                                       "worst_rmse": rmse + 0.2, "spread_rmse": 0.05, "per_silo_rmse": [rmse] * 11}}}
    (run.run_dir / "summary.json").write_text(json.dumps(summary))


@pytest.fixture
def repo(tmp_path):
    root = tmp_path / "repo"
    (root / "experiments").mkdir(parents=True)
    (root / "docs").mkdir()
    (root / "experiments" / "demo.toml").write_text(HEAD)
    (root / "README.md").write_text(README)
    table = load_table(root / "experiments" / "demo.toml")
    for run in plan(table, "smoke", [0, 1, 2], root / "results"):
        _finish(table, run, POOLED[run.row.name][run.seed], OWN[run.row.name][run.seed], 0.3)
    return root


def _digests(root: Path) -> dict[str, str]:
    files = [root / "README.md", root / "docs" / "RESULTS.md", *sorted((root / "results").glob("*.*"))]
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def _report_only(root: Path, *extra: str) -> None:
    result = CliRunner().invoke(app, ["table", str(root / "experiments" / "demo.toml"), "--report-only",
                                      "--out", str(root / "results"), *extra])
    assert result.exit_code == 0, result.output


def test_rows_carry_paired_verdicts_in_both_views(repo):
    table = load_table(repo / "experiments" / "demo.toml")
    rows = {e["name"]: e for e in table_rows(table, "smoke", [0, 1, 2], repo / "results")}
    assert rows["base"]["fleet_pooled_verdict"] == ""  # the baseline is not compared with itself
    assert rows["better"]["baseline_row"] == "base" and rows["better"]["fleet_pooled_diff_n"] == 3
    assert rows["better"]["fleet_pooled_verdict"] == "better"
    assert rows["better"]["own_own_verdict"] == "worse"  # own model on own test: a different reading
    assert rows["same"]["fleet_pooled_verdict"] == "equivalent"
    assert rows["same"]["own_own_verdict"] == "equivalent" and rows["same"]["own_own_diff_mean"] == 0.0
    assert rows["better"]["own_own_worst_mean"] == pytest.approx(0.38)


def test_report_only_rebuilds_results_and_docs_byte_for_byte(repo):
    _report_only(repo)
    first = _digests(repo)
    assert {"docs/RESULTS.md", "README.md", "results/demo-smoke.md", "results/demo-smoke.csv"} <= set(first)
    results = (repo / "docs" / "RESULTS.md").read_text()
    assert "## A demo comparison" in results and "fedcdl table experiments/demo.toml --scale smoke --seeds 0,1,2" in results
    assert "`abc123`" in results and "better: CDL (DFL)" in results and "equivalent: FedAvg (SFL)" in results
    readme = (repo / "README.md").read_text()
    assert "old numbers" not in readme and readme.startswith("# demo\n\nintro\n\n<!-- results:begin -->")
    assert readme.endswith("<!-- results:end -->\n\nmore\n") and "[docs/RESULTS.md](docs/RESULTS.md)" in readme
    assert "| CDL | DFL | 3 |" in readme
    for path in (repo / "docs" / "RESULTS.md", repo / "results" / "demo-smoke.md", repo / "results" / "demo-smoke.csv"):
        path.unlink()
    _report_only(repo)
    assert _digests(repo) == first


def test_a_run_the_file_no_longer_describes_is_not_counted(repo):
    path = repo / "experiments" / "demo.toml"
    path.write_text(HEAD.replace("cdl_lambda = 1.0", "cdl_lambda = 2.0"))
    _report_only(repo)
    md = (repo / "results" / "demo-smoke.md").read_text()
    assert "so not counted: better (seeds 0, 1, 2)" in md and "Not run yet: CDL (DFL)" in md


def test_a_row_short_of_the_published_seeds_says_so(repo):
    import shutil

    shutil.rmtree(repo / "results" / "demo" / "smoke" / "same-s2")
    _report_only(repo)
    md = (repo / "results" / "demo-smoke.md").read_text()
    assert "Short of seeds 0, 1, 2 (still to run): FedAvg (SFL): 2 of 3." in md
    assert "better" not in md.split("Short of seeds")[1].split("\n")[0]  # whole rows are not listed


def test_plots_in_every_format(repo):
    table = load_table(repo / "experiments" / "demo.toml")
    for fmt in ("svg", "pdf"):
        paths = write_table(table, "smoke", [0, 1, 2], repo / "results", plot_format=fmt)
        assert paths["convergence"].suffix == f".{fmt}" and paths["per_silo"].stat().st_size > 1000
        again = paths["convergence"].read_bytes()
        write_table(table, "smoke", [0, 1, 2], repo / "results", plot_format=fmt)
        assert paths["convergence"].read_bytes() == again  # no date in the file: the same bytes


def test_tuning_chooses_on_validation_frames_and_writes_the_choice_back(repo):
    tuning_path = repo / "experiments" / "tuning.toml"
    tuning_path.write_text(TUNING)
    tuning = load_table(tuning_path)
    # lambda 8 is better on validation frames and worse on test: validation decides
    for run in plan(tuning, "smoke", [0, 1], repo / "results"):
        val = 0.30 if run.row.name.endswith("0.5") else 0.25
        test = 0.10 if run.row.name.endswith("0.5") else 0.40
        _finish(tuning, run, test, 0.3, val, test_rmse=test)
    result = CliRunner().invoke(app, ["table", str(tuning_path), "--report-only", "--tune",
                                      "--out", str(repo / "results")])
    assert result.exit_code == 0, result.output
    assert "better: cdl_lambda = 8.0" in result.output
    demo = (repo / "experiments" / "demo.toml").read_text()
    assert 'name = "better"\nmethod = "CDL"\nscheme = "DFL"\nmode = "dfl"\nalgo = "cdl"\ncdl_lambda = 8.0\n' in demo
    assert load_table(repo / "experiments" / "demo.toml").rows[2].settings["cdl_lambda"] == 8.0
    md = (repo / "results" / "tuning-smoke.md").read_text()
    assert "| better | cdl_lambda = 8.0 | 2 | 0.2500 ± 0.0000 | **chosen** |" in md
    assert "validation frames only" in md
    assert "`fedcdl table experiments/tuning.toml --tune`" in md and str(repo) not in md  # no machine's folder
    # once written back, a second --tune changes nothing
    again = CliRunner().invoke(app, ["table", str(tuning_path), "--report-only", "--tune",
                                     "--out", str(repo / "results")])
    assert again.exit_code == 0 and "nothing changed" in again.output
    refused = CliRunner().invoke(app, ["table", str(repo / "experiments" / "demo.toml"), "--tune", "--report-only"])
    assert refused.exit_code == 2 and "not a tuning file" in refused.output
