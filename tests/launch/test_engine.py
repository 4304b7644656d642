"""The in-memory engine: DFL, SFL and CLL runs end to end on TEST DATA (random frames)."""

import json

import numpy as np
import pytest

from launch.engine import run_cll, run_memory
from runtime.rundir import RunDir
from runtime.settings import RunConfig, TrainConfig


def _config(mode, algo="cdl", overlay="ring", rounds=3, silos=11, seed=0):
    return RunConfig(run_id=f"t-{mode}-{algo}", mode=mode, algo=algo, topology="gaia", overlay=overlay,
                     silos=silos, rounds=rounds, seed=seed, train=TrainConfig(batch_size=8)).validate()


def _run(tmp_path, name, config, dataset):
    run_dir = RunDir(tmp_path / name).create()
    config.save(run_dir.config)
    fn = run_cll if config.mode == "cll" else run_memory
    return run_dir, fn(config, run_dir, dataset=dataset)


@pytest.mark.parametrize("mode,algo", [("dfl", "cdl"), ("sfl", "fedprox"), ("dfl", "plain"), ("cll", "cdl")])
def test_runs_write_a_complete_run_directory(tmp_path, toy_dataset, mode, algo):
    ds = toy_dataset(silos=11, per_silo=16, size=32)
    run_dir, summary = _run(tmp_path, "r", _config(mode, algo), ds)
    for key in ("mode", "algo", "model", "topology", "overlay", "silos", "rounds", "params", "rmse", "mae",
                "seed", "wall_s"):
        assert key in summary, key
    assert summary["rmse"] is not None and np.isfinite(summary["rmse"])
    assert summary["params"] == (2 if algo == "cdl" else 1) * (314_657 - 6272 + 128)  # DroNet at 32x32: 1x1 grid
    assert json.loads(run_dir.summary.read_text())["rmse"] == summary["rmse"]
    assert (run_dir.plots / "convergence.png").stat().st_size > 1000
    if mode != "cll":
        rows = run_dir.silo_rows(11)
        assert len(rows) == 11 and all(len(r) == 3 for r in rows.values())
        assert summary["cycle_time_ms_simulated"] > 0


def test_same_seed_gives_identical_metrics_and_hashes(tmp_path, toy_dataset):
    ds = toy_dataset(silos=11, per_silo=16, size=32)
    _, a = _run(tmp_path, "a", _config("dfl"), ds)
    _, b = _run(tmp_path, "b", _config("dfl"), ds)
    assert a["rmse"] == b["rmse"] and a["mae"] == b["mae"]
    assert a["backbone_hashes"] == b["backbone_hashes"]
    _, c = _run(tmp_path, "c", _config("dfl", seed=1), ds)
    assert c["backbone_hashes"] != a["backbone_hashes"]


def test_dfl_round_mixes_each_silo_with_its_ring_neighbours_by_a(tmp_path, toy_dataset, monkeypatch):
    """After one DFL round on Gaia's (directed) ring, silo i's backbone is sum_j A_ij W_j,
    computed here by hand from every silo's pre-mix weights W_j (what each one published),
    over exactly its ring in-neighbour and itself; an SFL round leaves every silo with the one global model."""
    import silo.dfl
    from safetensors.numpy import load_file

    calls = {}
    real_mix = silo.dfl.robust_mix

    def spy(self_id, row, own, received, robustness):
        calls[self_id] = (np.array(row), {k: np.array(v) for k, v in own.items()},
                          {j: {k: np.array(v) for k, v in w.items()} for j, w in received.items()})
        return real_mix(self_id, row, own, received, robustness)

    monkeypatch.setattr(silo.dfl, "robust_mix", spy)
    ds = toy_dataset(silos=11, per_silo=16, size=32)
    run_dir, ring = _run(tmp_path, "ring", _config("dfl", "plain", rounds=1), ds)
    assert sorted(calls) == list(range(11))
    pre_mix = {i: own for i, (_, own, _) in calls.items()}
    for i, (row, own, received) in calls.items():
        neighbours = {j for j in range(11) if j != i and row[j] > 0}
        assert len(neighbours) == 1 and abs(row.sum() - 1) < 1e-9  # a directed ring, row-stochastic
        assert set(received) == neighbours
        for j in neighbours:  # what arrived is the neighbour's own pre-mix backbone
            for name, array in received[j].items():
                np.testing.assert_array_equal(array, pre_mix[j][name])
        final = load_file(str(run_dir.root / "backbones" / f"silo-{i}.safetensors"))
        assert set(final) == set(own)
        for name in own:
            if not np.issubdtype(own[name].dtype, np.floating):
                continue
            by_hand = sum(row[j] * pre_mix[j][name].astype(np.float64) for j in neighbours | {i})
            np.testing.assert_allclose(final[name], by_hand, rtol=1e-5, atol=1e-6, err_msg=f"silo {i} {name}")
        assert any(not np.allclose(final[n], own[n]) for n in own)  # it did move
    successor = {j: i for i, (row, _, _) in calls.items() for j in range(11) if j != i and row[j] > 0}
    at, seen = 0, []
    for _ in range(11):  # following the ring from silo 0 visits every silo once: one cycle
        seen.append(at)
        at = successor[at]
    assert sorted(seen) == list(range(11)) and at == 0
    assert len(set(ring["backbone_hashes"].values())) == 11
    _, sfl = _run(tmp_path, "sfl", _config("sfl", "plain", rounds=1), ds)
    assert len(set(sfl["backbone_hashes"].values())) == 1


def test_a_cll_round_takes_as_many_steps_as_the_federation(tmp_path, toy_dataset):
    """CLL compares with FL at the same sample budget: silos x u steps per round."""
    import dataclasses

    ds = toy_dataset(silos=4, per_silo=16, size=32)
    config = _config("cll", "plain", rounds=2, silos=4)
    config = dataclasses.replace(config, train=dataclasses.replace(config.train, local_steps=3)).validate()
    run_dir, _ = _run(tmp_path, "cll", config, ds)
    rows = [json.loads(line) for line in run_dir.silo_records(0).read_text().splitlines()]
    assert [r["steps"] for r in rows] == [12, 12]
