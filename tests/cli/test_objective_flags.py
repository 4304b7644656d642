"""`fedcdl run`'s flags for CDL's readings and MOON reach their [train] keys, and a summary
names the objective's settings."""

from __future__ import annotations

import inspect

from fedcdl.cli.common import given_settings
from fedcdl.cli.run import run
from fedcdl.runtime.report import objective_settings
from fedcdl.runtime.settings import RunConfig

FLAGS = {"cdl_on": "projection", "cdl_divergence": "softmax", "cdl_temperature": 2.0, "cdl_projection_dim": 16,
         "cdl_weight": "one", "cdl_lambda": 3.0, "cdl_sub": "expert", "cdl_sub_init": "init",
         "cdl_target_mode": "eval", "moon_mu": 5.0, "moon_tau": 0.2}


def test_every_reading_flag_is_a_run_option_and_sets_its_key():
    options = inspect.signature(run).parameters
    assert set(FLAGS) <= set(options)
    config = RunConfig().with_overrides(**given_settings(FLAGS))
    assert {name: getattr(config.train, name) for name in FLAGS} == FLAGS


def test_the_summary_names_the_objectives_settings_only():
    config = RunConfig(algo="cdl").with_overrides(**given_settings(FLAGS))
    cdl = objective_settings(config)
    assert {k: v for k, v in cdl.items() if k.startswith("cdl_")} == {k: v for k, v in FLAGS.items()
                                                                       if k.startswith("cdl_")}
    assert cdl["beta"] == 0.5 and "moon_mu" not in cdl
    assert objective_settings(config.replace(algo="moon")) == {"moon_mu": 5.0, "moon_tau": 0.2}
    assert objective_settings(config.replace(algo="plain")) == {}
