"""STAR (STC in SFL) in real runs: bytes on the wire shrink, server and silos hold the same weights,
error feedback carries a residual; a seeded STAR run is deterministic (and, with -m slow, equal
over Zenoh and the in-memory bus). TEST DATA ONLY: random frames (ToyDataset)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from fedcdl.launch.engine import run_memory
from fedcdl.runtime.rundir import RunDir
from fedcdl.coordinator.server import SflServer
from fedcdl.runtime.driver import drive
from fedcdl.proto.memory_bus import MemoryHub
from fedcdl.learn.aggregate import state_hash
from fedcdl.learn.compression import StarServer, StarSilo
from fedcdl.runtime.settings import RunConfig, TrainConfig
from fedcdl.learn.learner import init_model, state_arrays
from fedcdl.proto.codecs import stc_k
from fedcdl.silo.sfl import SflSilo

ROUNDS = 3


def _config(codec: str, rounds: int = ROUNDS, seed: int = 0) -> RunConfig:
    return RunConfig(run_id=f"star-{codec}", mode="sfl", algo="plain", topology="gaia", silos=11, rounds=rounds,
                     seed=seed, train=TrainConfig(batch_size=8, codec=codec)).validate()


def _run(tmp_path, name, config, dataset) -> tuple[RunDir, dict]:
    run_dir = RunDir(tmp_path / name).create()
    config.save(run_dir.config)
    return run_dir, run_memory(config, run_dir, dataset=dataset)


def test_star_shrinks_the_bytes_on_the_wire_and_keeps_server_and_silos_equal(tmp_path, toy_dataset):
    ds = toy_dataset(silos=11, per_silo=16, size=32)
    raw_dir, raw = _run(tmp_path, "raw", _config("raw"), ds)
    stc_dir, stc = _run(tmp_path, "stc", _config("stc"), ds)
    assert stc["codec"] == "stc" and raw["codec"] == "raw"
    # upstream: every silo's update is < 2 % of a raw one; downstream: the broadcast too
    assert stc["bytes_per_round"]["silo_tx"] < 0.02 * raw["bytes_per_round"]["silo_tx"]
    assert stc["bytes_per_round"]["coordinator_tx"] < 0.02 * raw["bytes_per_round"]["coordinator_tx"]
    for i in range(11):
        rows = stc_dir.silo_rows(11)[i]
        assert all(0 < r["bytes_tx"] < 20_000 and 0 < r["bytes_rx"] < 20_000 for r in rows)
    # every silo ends on exactly the server's global model
    assert set(stc["backbone_hashes"].values()) == {stc["global_hash"]}
    assert stc["global_hash"] != raw["global_hash"]
    assert np.isfinite(stc["rmse"])


def test_star_error_feedback_keeps_a_residual_in_silos_and_server(toy_dataset):
    """Drive the very node/server objects of a run by hand to look inside the codec state."""
    ds = toy_dataset(silos=11, per_silo=16, size=32)
    config = _config("stc", rounds=2)
    hub = MemoryHub()
    secret = b"s" * 32
    nodes = [SflSilo(config, i, ds.train(i), ds.image_size, secret) for i in range(11)]
    for node in nodes:
        node.connect(hub.endpoint())
    server = SflServer(config, hub.endpoint(), ds.image_size, secret, ds.test())
    server.join()
    for node in nodes:
        node.join()
    server.start_clock()
    drive(nodes, server, config.rounds)
    assert isinstance(server.codec, StarServer)
    assert server.codec.residual_norm() > 0
    for node in nodes:
        assert isinstance(node.codec, StarSilo)
        assert node.codec.residual_norm() > 0  # what STC did not send is carried, not lost
        assert state_hash(node.codec.global_state) == state_hash(server.global_state)
        assert node.final_hash() == state_hash(server.global_state)
    # the global model moved by sparse steps: per tensor at most k = ceil(p n) entries per round
    initial = state_arrays(init_model(config.model, ds.image_size, config.seed))
    total_changed = 0
    for name in server.codec.pending:
        changed = int(np.count_nonzero(server.global_state[name] != initial[name]))
        assert changed <= config.rounds * stc_k(initial[name].size, config.train.stc_sparsity)
        total_changed += changed
    assert total_changed > 0


def test_a_seeded_star_run_is_deterministic(tmp_path, toy_dataset):
    ds = toy_dataset(silos=11, per_silo=16, size=32)
    _, a = _run(tmp_path, "a", _config("stc", rounds=2), ds)
    _, b = _run(tmp_path, "b", _config("stc", rounds=2), ds)
    assert a["global_hash"] == b["global_hash"] and a["rmse"] == b["rmse"]
    assert a["per_silo_rmse"] == b["per_silo_rmse"]


def test_the_per_silo_view_is_recorded(tmp_path, toy_dataset, monkeypatch):
    monkeypatch.setenv("FEDCDL_PLOTS", "1")  # the per-silo plot is part of the view
    ds = toy_dataset(silos=11, per_silo=16, size=32)
    run_dir, summary = _run(tmp_path, "v", _config("raw", rounds=2), ds)
    assert len(summary["per_silo_rmse"]) == 11 and all(np.isfinite(summary["per_silo_rmse"]))
    values = np.asarray(summary["per_silo_rmse"])
    assert summary["per_silo_rmse_std"] == pytest.approx(values.std(ddof=1))
    assert summary["per_silo_rmse_range"] == pytest.approx(values.max() - values.min())
    rows = run_dir.coordinator_rows()
    assert all(r["per_silo_rmse"] is not None for r in rows if r["rmse"] is not None)
    assert (run_dir.plots / "per_silo.png").stat().st_size > 1000


@pytest.mark.slow
def test_star_over_zenoh_matches_the_in_memory_run(tmp_path):
    from fedcdl.learn.data import synthesize

    data = tmp_path / "tiny11"
    synthesize(data, silos=11, per_silo=24, seed=0, image_size=64, test_size=64, val_fraction=0.25)
    summaries = {}
    for bus in ("zenoh", "memory"):
        out = tmp_path / bus
        proc = subprocess.run([sys.executable, "-m", "fedcdl", "run", "--mode", "sfl", "--algo", "plain",
                               "--codec", "stc", "--topology", "gaia", "--rounds", str(ROUNDS), "--seed", "3",
                               "--batch-size", "8", "--data", str(data), "--bus", bus, "--deadline", "60",
                               "--out", str(out)], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        summaries[bus] = json.loads((out / "summary.json").read_text())
    z, m = summaries["zenoh"], summaries["memory"]
    assert z["bus"] == "zenoh" and z["codec"] == "stc"
    assert z["global_hash"] == m["global_hash"]
    assert z["backbone_hashes"] == m["backbone_hashes"]
    assert set(z["backbone_hashes"].values()) == {z["global_hash"]}
    assert z["bytes_per_round"]["silo_tx"] < 20_000
