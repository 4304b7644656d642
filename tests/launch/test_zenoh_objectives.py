"""CDL's non-default readings and MOON over real Zenoh processes: the same seed gives the same
backbone hashes and RMSE as the in-memory engine (3 silos, 64 px, 3 rounds; each test is one
Zenoh run of 4 processes, then the same config on the engine in this process), and the run's
config.toml and summary.json record the objective's settings."""

from __future__ import annotations

import dataclasses

import pytest

from runs_support import fedcdl, run_args, summary_of
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import RunConfig

pytestmark = pytest.mark.process

CDL_READING = ("--cdl-on", "features", "--cdl-divergence", "gaussian", "--cdl-sub", "snapshot",
               "--cdl-weight", "one", "--cdl-lambda", "2.0", "--cdl-target-mode", "eval")
# The values the reading above leaves out (with the defaults, run by the CDL rows elsewhere, that
# is every option of the objective over real Zenoh): the projection, the softmax H with its
# temperature, the local-expert sub-network, an untrained sub-network start.
CDL_OTHER_READING = ("--cdl-on", "projection", "--cdl-projection-dim", "16", "--cdl-divergence", "softmax",
                     "--cdl-temperature", "2.0", "--cdl-sub", "expert", "--cdl-sub-init", "init")


def _args(triangle, out, mode, bus, algo, *extra):
    gml, data = triangle
    args = run_args(data, out, mode, bus, *extra)
    args[args.index("--topology") + 1] = str(gml)
    args[args.index("--algo") + 1] = algo
    return args


def _both_buses(triangle, tmp_path, mode, algo, *extra):
    """The run over Zenoh (CLI, 4 processes), then its config.toml on the in-memory engine."""
    from fedcdl.launch.engine import run_memory

    zenoh_run = fedcdl(*_args(triangle, tmp_path / "zenoh", mode, "zenoh", algo, *extra))
    assert zenoh_run.returncode == 0, zenoh_run.stdout + zenoh_run.stderr
    config = RunConfig.load(tmp_path / "zenoh" / "config.toml")
    memory = dataclasses.replace(config, processes="one", bus=dataclasses.replace(config.bus, kind="memory"))
    run_dir = RunDir(tmp_path / "memory").create()
    memory.save(run_dir.config)
    m = run_memory(memory, run_dir)
    z = summary_of(tmp_path / "zenoh")
    assert z["bus"] == "zenoh" and m["bus"] == "memory" and z["algo"] == algo
    assert len(z["backbone_hashes"]) == 3
    assert z["backbone_hashes"] == m["backbone_hashes"]
    assert z["rmse"] == m["rmse"]
    assert z["missed_rounds_by_silo"] == {}
    return z


def test_a_non_default_cdl_reading_over_zenoh_matches_the_in_memory_run(triangle, tmp_path):
    summary = _both_buses(triangle, tmp_path, "dfl", "cdl", *CDL_READING)
    want = {"on": "features", "divergence": "gaussian", "sub": "snapshot", "weight": "one",
            "lam": 2.0, "target_mode": "eval", "sub_init": "after_round0", "beta": 0.5}
    assert want.items() <= summary["objective_settings"].items()
    config = RunConfig.load(tmp_path / "zenoh" / "config.toml")
    assert {k: config.method["cdl"][k] for k in ("on", "sub", "lam")} == {"on": "features", "sub": "snapshot", "lam": 2.0}


def test_the_other_cdl_readings_over_zenoh_match_the_in_memory_run(triangle, tmp_path):
    summary = _both_buses(triangle, tmp_path, "dfl", "cdl", *CDL_OTHER_READING)
    want = {"on": "projection", "projection_dim": 16, "divergence": "softmax",
            "temperature": 2.0, "sub": "expert", "sub_init": "init"}
    assert want.items() <= summary["objective_settings"].items()
    config = RunConfig.load(tmp_path / "zenoh" / "config.toml")
    assert want.items() <= config.method["cdl"].items()


@pytest.mark.parametrize("mode", ["dfl", "sfl"])
def test_moon_over_zenoh_matches_the_in_memory_run(triangle, tmp_path, mode):
    summary = _both_buses(triangle, tmp_path, mode, "moon", "--moon-mu", "5", "--moon-tau", "0.5")
    assert summary["objective_settings"] == {"mu": 5.0, "tau": 0.5}
    if mode == "sfl":
        assert len(set(summary["backbone_hashes"].values())) == 1


# methods with a server step after aggregation (learn/server_step.py)
SERVER_OPTIMIZERS = ["fedavgm", "fedadam"]


@pytest.mark.parametrize("algo", SERVER_OPTIMIZERS)
def test_a_server_optimizer_over_zenoh_matches_the_in_memory_run(triangle, tmp_path, algo):
    summary = _both_buses(triangle, tmp_path, "sfl", algo)
    assert len(set(summary["backbone_hashes"].values())) == 1  # every silo ends on the final global model
    assert summary["objective_settings"]  # its settings, spelled out


@pytest.mark.parametrize("mode", ["sfl", "dfl"])
def test_ditto_over_zenoh_matches_the_in_memory_run(triangle, tmp_path, mode):
    summary = _both_buses(triangle, tmp_path, mode, "ditto", "--ditto-lambda", "0.5")
    assert summary["objective_settings"] == {"lam": 0.5}


@pytest.mark.parametrize("mode", ["sfl", "dfl"])
def test_fedbn_over_zenoh_matches_the_in_memory_run(triangle, tmp_path, mode):
    summary = _both_buses(triangle, tmp_path, mode, "fedbn")
    assert summary["algo"] == "fedbn" and summary["objective_settings"] == {}
