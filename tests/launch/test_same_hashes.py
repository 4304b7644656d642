"""Same seed, same weights as before the round driver: recorded with the code of commit 2044c4d
(one loop per process kind, SiloNode), before the architecture step.

Eight small in-memory runs cover every mode and method family (DFL ring / MATCHA / MST with
FADNet, SFL FedAvg / FedProx u=2 / CDL / STAR, CLL CDL). Float kernels differ between CPUs
(AVX-512 vs AVX2 paths of oneDNN and ATen round differently), so two checks:

- everywhere: each silo's backbone matches the recorded *fingerprint* (its norm and 16 fixed
  random projections, numpy's PCG64 seed 2044) to 1e-4 of its norm (3e-3 for the two cases of
  CHAOTIC_TOL), and the RMSE as closely. Kernel paths moved the other cases' weights by at
  most 2e-5 of their norm (measured here: ATEN_CPU_CAPABILITY=default and ONEDNN_MAX_CPU_ISA=
  SSE41 against the AVX2 default); a changed algorithm moves them by more (lr x 1.01 on the
  canary; the sub-network's round-0 seeding, 9e-4 of the norm after 3 rounds).
- on a CPU whose kernels the recording knows (``machines``: the canary case ``cll-cdl``
  reproduces that machine's hashes bit for bit), every case's hashes bit for bit too.

Recorded by ``python tests/launch/record_same_hashes.py`` (adds this machine's hashes; the
fingerprints are written where missing and checked, not rewritten, where present).
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import ToyDataset
from fedcdl.launch.engine import run_cll, run_memory
from fedcdl.learn.method import settings_of
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import RunConfig

DATA = Path(__file__).parent / "data"
BEFORE = "hashes_before_round_driver.json"
AFTER_ROUND0 = "hashes_cdl_after_round0.json"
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
    "conv_init": "kaiming",          # PyTorch's own init (the reference's) became the default
    "head_init": "zero",
}
# The paper's round-0 copy (cdl_sub_init = "after_round0", the default since issue 15) changes
# CDL's weights from round 1 on: AFTER_ROUND0 is recorded with it, BEFORE without.
AFTER_ROUND0_CASES = ("dfl-cdl-ring", "sfl-cdl")
CANARY = "cll-cdl"
PROJECTIONS = 16
WEIGHT_TOL = 1e-4
RMSE_TOL = 1e-4
# Cases that amplify a kernel's rounding: STC's top-k picks another coordinate when two are within
# a rounding of each other; FADNet on the MST moved some silos by 4.6e-4 and STC by 9.5e-4 of the
# norm under ATEN_CPU_CAPABILITY=default (scalar kernels), 1e-7..1e-5 under oneDNN SSE4.1.
CHAOTIC_TOL = {"sfl-plain-stc": 3e-3, "dfl-plain-mst-fadnet": 3e-3}
# ... and their RMSE: a weight gap of 3e-3 of the norm moved STC's RMSE by 3.5e-3 (relative) on an
# AMD EPYC with AVX2, so the score's bound is wider than the weights'.
CHAOTIC_RMSE_TOL = 1e-2


def case_config(name: str, recording: str) -> RunConfig:
    # AFTER_ROUND0 was recorded with the round-0 copy, under every other recording setting.
    settings = RECORDING_SETTINGS if recording == BEFORE else \
        {k: v for k, v in RECORDING_SETTINGS.items() if k != "cdl_sub_init"}
    config = RunConfig().with_overrides(run_id=name, topology="gaia", silos=11, rounds=3, seed=7, batch_size=8,
                                        **settings, **CASES[name])
    if recording == AFTER_ROUND0:
        assert settings_of(config).sub_init == "after_round0"
    return config


def run_case(name: str, recording: str, dataset, folder: Path) -> dict[str, Any]:
    """The case's summary plus ``weights``: every silo's backbone as one float64 vector."""
    config = case_config(name, recording)
    layout = RunDir(folder).create()
    config.save(layout.config)
    summary = (run_cll if config.mode == "cll" else run_memory)(config, layout, dataset=dataset)
    weights = {}
    for silo in summary["backbone_hashes"]:
        name = "global" if config.mode == "cll" else f"silo-{silo}"  # CLL's one model is the global one
        weights[silo] = flat_weights(folder / "backbones" / f"{name}.safetensors")
    return {**summary, "weights": weights}


@functools.lru_cache(maxsize=4)
def _directions(size: int) -> np.ndarray:
    """PROJECTIONS fixed N(0, 1) directions in R^size (drawn once per model size, not per silo)."""
    return np.random.default_rng(2044).standard_normal((PROJECTIONS, size))


def flat_weights(path: Path) -> np.ndarray:
    """A saved backbone as one float64 vector, tensors in name order."""
    from safetensors.numpy import load_file

    state = load_file(path)
    return np.concatenate([state[k].ravel().astype(np.float64) for k in sorted(state)])


def fingerprint(weights: np.ndarray) -> dict[str, Any]:
    """A weight vector's norm and its projections on PROJECTIONS fixed N(0, 1) directions."""
    directions = _directions(weights.size)
    return {"norm": float(np.linalg.norm(weights)), "projections": [float(p) for p in directions @ weights]}


def fingerprint_gap(weights: np.ndarray, recorded: dict[str, Any]) -> float:
    """How far ``weights`` are from a recorded fingerprint, as a fraction of the recorded norm."""
    mine = fingerprint(weights)
    gaps = [abs(mine["norm"] - recorded["norm"])]
    gaps += [abs(a - b) for a, b in zip(mine["projections"], recorded["projections"], strict=True)]
    return max(gaps) / recorded["norm"]


def load(recording: str) -> dict[str, Any]:
    return json.loads((DATA / recording).read_text())


@pytest.fixture(scope="module")
def toy11():
    return ToyDataset(silos=11, per_silo=16, size=32)


@pytest.fixture(scope="module")
def runs(toy11, tmp_path_factory):
    """Each (case, recording) run once per module: the canary's run serves its own case too."""
    done: dict[tuple[str, str], dict[str, Any]] = {}

    def get(name: str, recording: str) -> dict[str, Any]:
        if (name, recording) not in done:
            done[(name, recording)] = run_case(name, recording, toy11, tmp_path_factory.mktemp(name))
        return done[(name, recording)]
    return get


@pytest.fixture(scope="module")
def machine(runs) -> str | None:
    """The recorded machine whose kernels this CPU reproduces (by the canary case), or None."""
    canary = runs(CANARY, BEFORE)
    for label, cases in load(BEFORE)["machines"].items():
        if cases[CANARY]["backbone_hashes"] == canary["backbone_hashes"]:
            return label
    return None


def check(name: str, recording: str, runs, machine: str | None) -> None:
    record = load(recording)
    result = runs(name, recording)
    portable = record["fingerprints"][name]
    assert sorted(result["weights"]) == sorted(portable["silos"])
    gaps = {silo: fingerprint_gap(w, portable["silos"][silo]) for silo, w in result["weights"].items()}
    tol = CHAOTIC_TOL.get(name, WEIGHT_TOL)
    assert max(gaps.values()) <= tol, f"{name}: backbones off their recorded fingerprints by {gaps}"
    assert result["rmse"] == pytest.approx(portable["rmse"], rel=CHAOTIC_RMSE_TOL if name in CHAOTIC_TOL else tol)
    if machine is not None:  # a CPU the recording knows: bit for bit
        exact = record["machines"][machine][name]
        assert result["backbone_hashes"] == exact["backbone_hashes"], f"{name} on {machine}"
        assert result["global_hash"] == exact["global_hash"]
        assert result["rmse"] == exact["rmse"]


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_seeded_run_ends_on_the_weights_recorded_before_the_round_driver(name, runs, machine):
    check(name, BEFORE, runs, machine)


@pytest.mark.parametrize("name", AFTER_ROUND0_CASES)
def test_the_default_cdl_seeds_the_sub_network_after_round0_and_ends_on_its_recorded_weights(name, runs,
                                                                                             machine):
    check(name, AFTER_ROUND0, runs, machine)
    before = load(BEFORE)["fingerprints"][name]["silos"]
    after = runs(name, AFTER_ROUND0)["weights"]
    assert min(fingerprint_gap(w, before[silo]) for silo, w in after.items()) > 3 * WEIGHT_TOL  # not a no-op


def test_the_fingerprint_tells_a_changed_algorithm_from_a_changed_cpu(runs, toy11, tmp_path):
    """The tolerance sits between the two: the canary with lr x 1.01 is far outside it."""
    config = case_config(CANARY, BEFORE).with_overrides(lr=case_config(CANARY, BEFORE).train.lr * 1.01)
    layout = RunDir(tmp_path).create()
    config.save(layout.config)
    run_cll(config, layout, dataset=toy11)
    nudged = flat_weights(tmp_path / "backbones" / "global.safetensors")
    assert fingerprint_gap(nudged, load(BEFORE)["fingerprints"][CANARY]["silos"]["0"]) > 10 * WEIGHT_TOL
