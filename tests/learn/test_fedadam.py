"""FedAdam's server step (Reddi et al. 2021, Algorithm 2) on hand-made arrays, and in a run."""

from __future__ import annotations

import math

import numpy as np

from fedcdl.learn.catalog import check_methods
from fedcdl.learn.methods.fedadam import FedAdam, FedAdamSettings
from fedcdl.learn.server_step import server_step_for
from fedcdl.runtime.settings import RunConfig


def test_two_steps_follow_the_papers_moments_by_hand():
    s = FedAdamSettings(server_lr=0.1, beta1=0.9, beta2=0.99, tau=0.01)
    step = FedAdam(s, {"w"})
    x0 = {"w": np.array([1.0, -2.0], dtype=np.float32), "bn": np.array([3.0], dtype=np.float32)}
    agg = {"w": np.array([0.0, -1.0], dtype=np.float32), "bn": np.array([4.0], dtype=np.float32)}
    x1 = step.step(x0, agg)
    want, m, v = [], [0.0, 0.0], [0.0, 0.0]
    for i, d in enumerate([-1.0, 1.0]):
        m[i] = 0.1 * d
        v[i] = 0.01 * d * d
        want.append([1.0, -2.0][i] + 0.1 * m[i] / (math.sqrt(v[i]) + 0.01))
    np.testing.assert_allclose(x1["w"], want, rtol=1e-6)
    assert np.array_equal(x1["bn"], agg["bn"])  # a buffer takes the aggregate
    x2 = step.step(x1, x1)  # no change proposed: the moments decay, the step goes on with m
    for i in range(2):
        m[i], v[i] = 0.9 * m[i], 0.99 * v[i]
        want[i] += 0.1 * m[i] / (math.sqrt(v[i]) + 0.01)
    np.testing.assert_allclose(x2["w"], want, rtol=1e-5)
    assert sorted(step.state()) == ["server_step/m/w", "server_step/v/w"]


def test_a_run_names_it_and_its_settings_reach_it():
    config = RunConfig(mode="sfl", algo="fedadam").with_overrides(**{"method.fedadam.tau": 0.5})
    check_methods(config)
    step = server_step_for(config, {"w"})
    assert isinstance(step, FedAdam) and step.settings.tau == 0.5 and step.settings.server_lr == 0.01
