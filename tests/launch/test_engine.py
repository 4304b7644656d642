"""The in-memory engine: DFL, SFL and CLL runs end to end on TEST DATA (random frames)."""

import json

import numpy as np
import pytest

from fedcdl.launch.engine import run_cll, run_memory
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.cycle import SUMMARY_KEYS as CYCLE_BREAKDOWN_KEYS
from fedcdl.runtime.settings import RunConfig, TrainConfig


def _config(mode, algo="cdl", overlay="ring", rounds=3, silos=11, seed=0):
    return RunConfig(run_id=f"t-{mode}-{algo}", mode=mode, algo=algo, topology="gaia", overlay=overlay,
                     silos=silos, rounds=rounds, seed=seed, train=TrainConfig(batch_size=8)).validate()


def _run(tmp_path, name, config, dataset):
    run_dir = RunDir(tmp_path / name).create()
    config.save(run_dir.config)
    fn = run_cll if config.mode == "cll" else run_memory
    return run_dir, fn(config, run_dir, dataset=dataset)


SILO_RECORD_FIELDS = {"t_train", "t_encode", "t_publish", "t_wait", "t_mix", "bytes_tx", "bytes_rx", "heard",
                      "missed", "rejected", "loss", "regression", "divergence", "backbone_hash", "round", "silo"}
COORDINATOR_RECORD_FIELDS = {"round", "cycle_time_ms", "rmse", "mae", "per_silo_rmse", "heard", "missed", "rejected"}
SUMMARY_FIELDS = {"mode", "algo", "model", "topology", "overlay", "silos", "rounds", "params", "rmse", "mae", "seed",
                  "wall_s", "cycle_time_ms_measured", "cycle_time_breakdown_ms", "cycle_time_ms_simulated",
                  "baselines", "backbone_hashes", "missed_rounds_by_silo", "rejected_messages", "failed", "absent",
                  "processes", "status"}


@pytest.mark.parametrize("mode,algo", [("dfl", "cdl"), ("sfl", "fedprox"), ("dfl", "plain"), ("cll", "cdl")])
def test_runs_write_a_complete_run_directory(tmp_path, toy_dataset, mode, algo, monkeypatch):
    monkeypatch.setenv("FEDCDL_PLOTS", "1")  # the plots are part of a complete run directory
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
        _check_readme_layout(run_dir, summary, 11, 3, rebuild=(mode, algo) == ("dfl", "cdl"))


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
    from fedcdl.silo import dfl as silo_dfl
    from safetensors.numpy import load_file

    calls = {}
    real_mix = silo_dfl.robust_mix

    def spy(self_id, row, own, received, robustness):
        calls[self_id] = (np.array(row), {k: np.array(v) for k, v in own.items()},
                          {j: {k: np.array(v) for k, v in w.items()} for j, w in received.items()})
        return real_mix(self_id, row, own, received, robustness)

    monkeypatch.setattr(silo_dfl, "robust_mix", spy)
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
    for _ in range(11):  # following the ring from fedcdl.silo 0 visits every silo once: one cycle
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


def _check_readme_layout(run_dir, summary, n: int, rounds: int, rebuild: bool) -> None:
    """docs/RUNTIME.md "Reading a run directory" (every run, memory included): config, records with
    their fields, run.json, final backbones (global included, its hash the summary's), the
    summary's fields, plots; with ``rebuild``, `fedcdl report RUN_DIR` rebuilds summary.json
    and the plots from the records alone."""
    from safetensors.numpy import load_file
    from typer.testing import CliRunner

    from fedcdl.cli.app import app
    from fedcdl.learn.aggregate import state_hash

    root = run_dir.root
    assert RunConfig.load(root / "config.toml").rounds == rounds
    for i in range(n):
        rows = [json.loads(line) for line in (root / "records" / f"silo-{i}.jsonl").read_text().splitlines()]
        assert [r["round"] for r in rows] == list(range(rounds)) and all(SILO_RECORD_FIELDS <= r.keys() for r in rows)
        final = state_hash(load_file(str(root / "backbones" / f"silo-{i}.safetensors")))
        assert final == summary["backbone_hashes"][str(i)]
        if summary["mode"] == "dfl":  # a DFL silo ends on its last mixed backbone (SFL: on the global one)
            assert rows[-1]["backbone_hash"] == final
    rows = [json.loads(line) for line in (root / "records" / "coordinator.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == list(range(rounds))
    assert all(COORDINATOR_RECORD_FIELDS <= r.keys() and r["cycle_time_ms"] > 0 and len(r["per_silo_rmse"]) == n
               for r in rows)
    run = json.loads((root / "records" / "run.json").read_text())
    assert run["params"] == summary["params"] and run["backbone_hashes"] == summary["backbone_hashes"]
    assert {"constant", "random"} <= run["baselines"].keys() and run["wall_s"] > 0
    assert state_hash(load_file(str(root / "backbones" / "global.safetensors"))) == summary["global_hash"]
    assert SUMMARY_FIELDS <= summary.keys()
    assert {"mean", "p50", "p95"} <= summary["cycle_time_ms_measured"].keys()
    assert CYCLE_BREAKDOWN_KEYS <= set(summary["cycle_time_breakdown_ms"])
    assert summary["status"] == "complete" and set(summary["processes"].values()) == {"finished"}
    plots = {"convergence.png", "cycle_time.png", "per_silo.png"}
    assert {p.name for p in (root / "plots").iterdir()} == plots | {"inputs.sha256"}  # + what they were drawn from
    if not rebuild:
        return
    written = json.loads((root / "summary.json").read_text())
    (root / "summary.json").unlink()
    for name in plots:
        (root / "plots" / name).unlink()
    result = CliRunner().invoke(app, ["report", str(root)])
    assert result.exit_code == 0, result.output
    assert json.loads((root / "summary.json").read_text()) == written
    assert all((root / "plots" / name).stat().st_size > 1000 for name in plots)


def test_a_silo_started_at_a_later_round_keeps_that_rounds_inputs(toy_dataset):
    """A resumed silo starts at round k: a neighbour's round-k weights that arrive before its
    first local steps must be kept (a fresh inbox buffered rounds 0..window only: they were
    dropped and the neighbour later seen as 'ahead', and the resumed run left its recorded weights)."""
    from fedcdl.launch.engine import build_roles
    from fedcdl.proto import keys

    config = RunConfig().with_overrides(run_id="late", mode="dfl", algo="plain", topology="gaia", overlay="ring",
                                        silos=11, rounds=40, batch_size=8)
    silos, _ = build_roles(config, toy_dataset(silos=11, per_silo=16, size=32))
    late = silos[0]
    assert late.first_round == 0 and late.weights_inbox.messages(30) == {}
    source = late.sources()[0]
    tensors = silos[source].learner.backbone_arrays()
    fresh = type(late)(config, 0, toy_dataset(silos=11, per_silo=16, size=32).train(0), 32, late.secret, late.overlay)
    fresh.first_round = 30  # past a fresh inbox's window (11 rounds here)
    from fedcdl.proto.memory_bus import MemoryHub

    hub = MemoryHub()
    fresh.connect(hub.endpoint())
    fresh.join()
    sender = type(late)(config, source, toy_dataset(silos=11, per_silo=16, size=32).train(source), 32, late.secret,
                        late.overlay)
    sender.connect(hub.endpoint())
    sender.channel.send(keys.weights(config.run_id, keys.silo_name(source)), "weights", 30, tensors, samples=16)
    assert set(fresh.weights_inbox.messages(30)) == {keys.silo_name(source)}


def test_a_dfl_tracking_round_mixes_the_trackers_by_the_same_row_and_hands_the_mix_back(tmp_path, toy_dataset,
                                                                                         monkeypatch):
    """Gradient tracking's second mix in the DFL role: silo i's tracker after round k is
    sum_j A_ij s_j over the trackers s_j its in-neighbours sent (their own pre-mix outgoing),
    by the very row that mixed the backbones, and that mix is what the objective gets back."""
    from fedcdl.silo import dfl as silo_dfl
    from fedcdl.learn import drift
    from fedcdl.learn.methods.tracking import GradientTracking

    mixes: dict[tuple[int, int], dict] = {}
    counts: dict[int, int] = {}
    real_mix = silo_dfl.robust_mix

    def spy(self_id, row, own, received, robustness):
        out = real_mix(self_id, row, own, received, robustness)
        kind = "tracker" if all(name.startswith(drift.TRACKER + "/") for name in own) else "model"
        k = counts.get(self_id, 0)
        if kind == "tracker":
            counts[self_id] = k + 1
        mixes[(self_id, k, kind)] = {"row": np.array(row), "own": {n: np.array(v) for n, v in own.items()},
                                     "received": {j: {n: np.array(v) for n, v in w.items()} for j, w in received.items()},
                                     "out": out}
        return out

    handed_back: list[int] = []
    real_incoming = GradientTracking.incoming

    def incoming(self, tensors):
        handed_back.append(next(key for key, m in mixes.items() if m["out"] is tensors))
        return real_incoming(self, tensors)

    monkeypatch.setattr(silo_dfl, "robust_mix", spy)
    monkeypatch.setattr(GradientTracking, "incoming", incoming)
    ds = toy_dataset(silos=11, per_silo=16, size=32)
    _run(tmp_path, "tracking", _config("dfl", "tracking", rounds=2), ds)
    assert counts == {i: 2 for i in range(11)}
    assert sorted(handed_back) == sorted((i, k, "tracker") for i in range(11) for k in range(2))
    for i in range(11):
        for k in range(2):
            model, tracker = mixes[(i, k, "model")], mixes[(i, k, "tracker")]
            np.testing.assert_array_equal(tracker["row"], model["row"])
            assert set(tracker["received"]) == set(model["received"]) and len(tracker["received"]) == 1
            for j, sent in tracker["received"].items():  # what arrived is j's own outgoing tracker
                assert sent.keys() == mixes[(j, k, "tracker")]["own"].keys()
                for name, array in sent.items():
                    np.testing.assert_array_equal(array, mixes[(j, k, "tracker")]["own"][name])
            row = tracker["row"]
            for name, array in tracker["out"].items():
                by_hand = row[i] * tracker["own"][name].astype(np.float64) + sum(
                    row[j] * w[name].astype(np.float64) for j, w in tracker["received"].items())
                np.testing.assert_allclose(array, by_hand, rtol=1e-5, atol=1e-7, err_msg=f"silo {i} round {k} {name}")
            assert any(np.abs(v).max() > 0 for v in tracker["own"].values())  # real gradients, not zeros
