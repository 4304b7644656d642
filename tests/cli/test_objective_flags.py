"""`fedcdl run`'s method flags come from the methods' own settings and reach their
[method.<name>] keys; the old [train] names still reach the same keys; a summary names the
run's method settings."""

from __future__ import annotations

import inspect

from fedcdl.cli.run import run
from fedcdl.learn.method import completed, method_flags, methods
from fedcdl.runtime.report import objective_settings
from fedcdl.runtime.settings import RunConfig

FLAGS = {"cdl_on": "projection", "cdl_divergence": "softmax", "cdl_temperature": 2.0, "cdl_projection_dim": 16,
         "cdl_weight": "one", "cdl_lambda": 3.0, "cdl_sub": "expert", "cdl_sub_init": "init",
         "cdl_target_mode": "eval", "moon_mu": 5.0, "moon_tau": 0.2, "mu": 0.3, "beta": 0.25}
KEYS = {"cdl_on": "method.cdl.on", "cdl_divergence": "method.cdl.divergence",
        "cdl_temperature": "method.cdl.temperature", "cdl_projection_dim": "method.cdl.projection_dim",
        "cdl_weight": "method.cdl.weight", "cdl_lambda": "method.cdl.lam", "cdl_sub": "method.cdl.sub",
        "cdl_sub_init": "method.cdl.sub_init", "cdl_target_mode": "method.cdl.target_mode",
        "moon_mu": "method.moon.mu", "moon_tau": "method.moon.tau", "mu": "method.fedprox.mu",
        "beta": "method.cdl.beta"}


def test_every_method_flag_is_a_run_option_and_sets_its_key():
    options = inspect.signature(run).parameters
    flags = {f.flag.replace("-", "_"): f.key for f in method_flags()}
    assert set(FLAGS) <= set(options) and set(flags) <= set(options)
    assert {name: flags[name] for name in FLAGS} == KEYS
    config = RunConfig().with_overrides(**{KEYS[name]: value for name, value in FLAGS.items()})
    assert {name: config.get(KEYS[name]) for name in FLAGS} == FLAGS
    legacy = {"mu": "fedprox_mu"}  # the [train] names older files and tables use
    assert RunConfig().with_overrides(**{legacy.get(n, n): v for n, v in FLAGS.items()}).method == config.method


def test_the_help_lists_every_registered_method():
    from typer.testing import CliRunner

    from fedcdl.cli.app import app

    text = CliRunner().invoke(app, ["run", "--help"], env={"COLUMNS": "400"}).output
    for name in methods():
        assert name in text, name


def test_the_summary_names_the_methods_settings_only():
    config = completed(RunConfig(algo="cdl").with_overrides(**{KEYS[n]: v for n, v in FLAGS.items()}))
    cdl = objective_settings(config)
    assert cdl["on"] == "projection" and cdl["lam"] == 3.0 and cdl["beta"] == 0.25
    assert cdl["beta_rate"] == 0.97  # completed: the defaults are spelled out too
    assert objective_settings(config.replace(algo="moon")) == {"mu": 5.0, "tau": 0.2}
    assert objective_settings(config.replace(algo="plain")) == {}
