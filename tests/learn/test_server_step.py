"""The server's step after aggregation: FedAvgM's arithmetic on hand-made arrays, its state
through a checkpoint, the SFL server calling it on parameters only, and the catalog's rules."""

from __future__ import annotations

import numpy as np
import pytest

from fedcdl.learn.catalog import check_methods
from fedcdl.learn.method import method, settings_of
from fedcdl.learn.methods.fedavgm import FedAvgM, FedAvgMSettings
from fedcdl.learn.server_step import server_step_for
from fedcdl.runtime.settings import ConfigError, RunConfig


def _arrays(**values):
    return {name: np.asarray(v, dtype=np.float32) for name, v in values.items()}


def test_fedavgm_is_fedavg_without_momentum_and_accumulates_with_it():
    start, aggregate = _arrays(w=[1.0, 2.0], bn=[5.0]), _arrays(w=[0.0, 4.0], bn=[7.0])
    plain = FedAvgM(FedAvgMSettings(server_lr=1.0, momentum=0.0), {"w"})
    assert all(np.array_equal(plain.step(start, aggregate)[k], aggregate[k]) for k in aggregate)
    step = FedAvgM(FedAvgMSettings(server_lr=0.5, momentum=0.9), {"w"})
    first = step.step(start, aggregate)            # v = delta = (-1, 2); w = w + 0.5 v
    np.testing.assert_allclose(first["w"], [0.5, 3.0])
    assert np.array_equal(first["bn"], aggregate["bn"])  # a buffer takes the aggregate as it is
    second = step.step(first, _arrays(w=[0.5, 3.0], bn=[7.0]))  # delta 0: v = 0.9 v
    np.testing.assert_allclose(second["w"], [0.5 + 0.5 * 0.9 * -1.0, 3.0 + 0.5 * 0.9 * 2.0], rtol=1e-6)


def test_the_optimizer_state_survives_a_checkpoint_bit_for_bit():
    start, aggregate = _arrays(w=[1.0, 2.0]), _arrays(w=[0.3, 4.0])
    one, two = (FedAvgM(FedAvgMSettings(), {"w"}) for _ in range(2))
    after = one.step(start, aggregate)
    two.load_state(one.state())
    assert sorted(one.state()) == ["server_step/velocity/w"]
    a, b = one.step(after, aggregate), two.step(after, aggregate)
    assert np.array_equal(a["w"], b["w"])


def test_a_run_gets_its_methods_server_step_and_the_catalog_keeps_it_to_whole_updates():
    config = RunConfig(mode="sfl", algo="fedavgm").with_overrides(**{"method.fedavgm.momentum": 0.5})
    step = server_step_for(config, {"w"})
    assert isinstance(step, FedAvgM) and step.settings.momentum == 0.5
    assert server_step_for(RunConfig(mode="sfl", algo="plain"), {"w"}) is None
    assert method("fedavgm").modes == ("sfl",) and settings_of(config).server_lr == 1.0
    check_methods(config)
    with pytest.raises(ConfigError, match="server step needs whole updates"):
        check_methods(config.with_overrides(codec="stc"))
    with pytest.raises(ConfigError, match="runs in mode sfl, not dfl"):
        check_methods(config.with_overrides(mode="dfl"))


def _global_hash(tmp_path, algo, toy_dataset, **method):
    """SFL in memory, 11 toy silos, 2 rounds: (the final models' hashes, the final RMSE)."""
    from fedcdl.launch.engine import run_memory
    from fedcdl.runtime.rundir import RunDir
    from fedcdl.runtime.settings import TrainConfig

    name = f"{algo}-{'-'.join(f'{k}{v}' for k, v in method.items())}"
    config = RunConfig(run_id=name, mode="sfl", algo=algo, topology="gaia", silos=11, rounds=2,
                       train=TrainConfig(batch_size=8)).with_overrides(**{f"method.{algo}.{k}": v
                                                                          for k, v in method.items()})
    run_dir = RunDir(tmp_path / name).create()
    config.save(run_dir.config)
    summary = run_memory(config, run_dir, dataset=toy_dataset(silos=11, per_silo=16, size=32))
    return set(summary["backbone_hashes"].values()), summary["rmse"]


def test_the_sfl_server_steps_the_global_model_after_aggregating(tmp_path, toy_dataset):
    plain, plain_rmse = _global_hash(tmp_path, "plain", toy_dataset)
    assert len(plain) == 1  # every silo ends on the final global model
    # no momentum, server lr 1: w + (aggregate - w), FedAvg up to float32 rounding
    assert _global_hash(tmp_path, "fedavgm", toy_dataset, momentum=0.0)[1] == pytest.approx(plain_rmse, rel=1e-4)
    moved, _ = _global_hash(tmp_path, "fedavgm", toy_dataset, momentum=0.9)
    assert len(moved) == 1 and moved != plain
