"""Same seed, same weights as before the round driver: hashes recorded with the code of
commit 2044c4d (one loop per process kind, SiloNode), before the architecture step.

Eight small in-memory runs cover every mode and method family (DFL ring / MATCHA / MST with
FADNet, SFL FedAvg / FedProx u=2 / CDL / STAR, CLL CDL); each must end with the recorded
backbone hash of every silo, the recorded global hash and the recorded RMSE, bit for bit.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import ToyDataset
from launch.engine import run_cll, run_memory
from runtime.rundir import RunDir
from runtime.settings import RunConfig

RECORDED = json.loads((Path(__file__).parent / "data" / "hashes_before_round_driver.json").read_text())
CASES = {
    "dfl-cdl-ring": dict(mode="dfl", algo="cdl", overlay="ring"),
    "dfl-plain-matcha": dict(mode="dfl", algo="plain", overlay="matcha"),
    "dfl-plain-mst-fadnet": dict(mode="dfl", algo="plain", overlay="mst", model="fadnet"),
    "sfl-plain": dict(mode="sfl", algo="plain"),
    "sfl-fedprox-u2": dict(mode="sfl", algo="fedprox", local_steps=2),
    "sfl-cdl": dict(mode="sfl", algo="cdl"),
    "sfl-plain-stc": dict(mode="sfl", algo="plain", codec="stc"),
    "cll-cdl": dict(mode="cll", algo="cdl"),
}
# Settings whose defaults changed since the recording, pinned to the values the recording used.
RECORDING_SETTINGS: dict[str, object] = {
    "memory_format": "contiguous",   # channels_last became the default
    "cdl_sub_init": "init",          # after_round0 (the paper's round-0 copy) became the default
}


@pytest.fixture(scope="module")
def toy11():
    return ToyDataset(silos=11, per_silo=16, size=32)


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_seeded_run_ends_on_the_weights_recorded_before_the_round_driver(name, toy11, tmp_path):
    config = RunConfig().with_overrides(run_id=name, topology="gaia", silos=11, rounds=3, seed=7, batch_size=8,
                                        **RECORDING_SETTINGS, **CASES[name])
    layout = RunDir(tmp_path).create()
    config.save(layout.config)
    summary = (run_cll if config.mode == "cll" else run_memory)(config, layout, dataset=toy11)
    assert summary["backbone_hashes"] == RECORDED[name]["backbone_hashes"]
    assert summary["global_hash"] == RECORDED[name]["global_hash"]
    assert summary["rmse"] == RECORDED[name]["rmse"]


# The paper's round-0 copy (cdl_sub_init = "after_round0", the default since issue 15) changes
# CDL's weights from round 1 on: these hashes are recorded with it, the recording above without.
RECORDED_AFTER_ROUND0 = json.loads((Path(__file__).parent / "data" / "hashes_cdl_after_round0.json").read_text())


@pytest.mark.parametrize("name", sorted(RECORDED_AFTER_ROUND0))
def test_the_default_cdl_seeds_the_sub_network_after_round0_and_ends_on_its_recorded_weights(name, toy11,
                                                                                             tmp_path):
    config = RunConfig().with_overrides(run_id=name, topology="gaia", silos=11, rounds=3, seed=7, batch_size=8,
                                        memory_format="contiguous", **CASES[name])
    assert config.train.cdl_sub_init == "after_round0"
    layout = RunDir(tmp_path).create()
    config.save(layout.config)
    summary = run_memory(config, layout, dataset=toy11)
    assert summary["backbone_hashes"] == RECORDED_AFTER_ROUND0[name]["backbone_hashes"]
    assert summary["global_hash"] == RECORDED_AFTER_ROUND0[name]["global_hash"]
    assert summary["rmse"] == RECORDED_AFTER_ROUND0[name]["rmse"]
    assert summary["global_hash"] != RECORDED[name]["global_hash"]  # the fix is not a no-op
