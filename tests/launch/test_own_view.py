"""The per-silo evaluation views: each silo's own final model on its own test frames, beside
the fleet model on the pooled test set and on each silo's own frames.

TEST DATA ONLY (not driving data): three silos whose labels are each its own constant (-0.6,
0, 0.6) on random frames, so a silo trained alone learns its constant and the fleet average
cannot fit any silo's frames but the middle one."""

from __future__ import annotations

import numpy as np
import pytest

from runs_support import triangle_gml
from fedcdl.launch.engine import run_memory
from fedcdl.runtime.report import VIEW_NAMES
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import RunConfig, TrainConfig
from fedcdl.learn.learner import ArraySplit

OFFSETS = (-0.6, 0.0, 0.6)


def _split(n: int, offset: float, seed: int, size: int = 32) -> ArraySplit:
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, size=(n, 1, size, size), dtype=np.uint8)
    return ArraySplit(images, np.full(n, offset, np.float32))


class OffsetSilos:
    """Silo i: random frames labelled OFFSETS[i]; own test frames from the same rule; the pooled
    test set mixes every silo's."""

    def __init__(self) -> None:
        self.num_silos = len(OFFSETS)
        self.image_size = 32
        self._train = [_split(32, o, 10 + i) for i, o in enumerate(OFFSETS)]
        self._own = [_split(16, o, 20 + i) for i, o in enumerate(OFFSETS)]

    def train(self, i: int) -> ArraySplit:
        return self._train[i]

    def val(self, i: int) -> ArraySplit:
        return self._train[i]

    def own_test(self, i: int) -> ArraySplit:
        return self._own[i]

    def test(self) -> ArraySplit:
        return ArraySplit(np.concatenate([s.images for s in self._own]), np.concatenate([s.labels for s in self._own]))

    def union_train(self) -> ArraySplit:
        return ArraySplit(np.concatenate([s.images for s in self._train]),
                          np.concatenate([s.labels for s in self._train]))


def _run(tmp_path, name: str, **settings) -> tuple[RunDir, dict]:
    topology = tmp_path / "triangle.gml"
    topology.write_text(triangle_gml(100.0, 200.0, 300.0))
    config = RunConfig(run_id=name, topology=str(topology), silos=3, rounds=4, eval_every=2,
                       train=TrainConfig(batch_size=8, lr=0.02, local_steps=8)).with_overrides(**{"bus.kind": "memory"}, **settings)
    run_dir = RunDir(tmp_path / name).create()
    config.save(run_dir.config)
    return run_dir, run_memory(config, run_dir, dataset=OffsetSilos())


def test_a_silo_trained_alone_beats_the_fleet_model_on_its_own_frames(tmp_path):
    run_dir, summary = _run(tmp_path, "alone", mode="dfl", algo="plain", overlay="isolated", rounds=12)
    views = summary["views"]
    own, fleet = views["own_own"], views["fleet_own"]
    assert own["name"] == VIEW_NAMES["own_own"] == "own model on own test"
    assert fleet["name"] == "fleet model on own test"
    assert views["fleet_pooled"]["name"] == "fleet model on pooled test"
    assert views["fleet_pooled"]["rmse"] == summary["rmse"]
    # the outer silos' own constants are 0.6 from the fleet average's; each alone learned its own
    for silo in (0, 2):
        assert own["per_silo_rmse"][silo] < 0.5 * fleet["per_silo_rmse"][silo], (own, fleet)
    assert own["rmse"] < fleet["rmse"] and own["worst_rmse"] < fleet["worst_rmse"]
    # each silo scored itself: the files the summary was built from are the run's records
    for silo in range(3):
        assert run_dir.own_test_scores(silo).exists()
    assert own["frames"] == {"0": 16, "1": 16, "2": 16}
    spread = np.std(own["per_silo_rmse"], ddof=1)
    assert own["spread_rmse"] == pytest.approx(spread)


def test_the_own_view_of_fedavg_is_the_final_global_model(tmp_path):
    """An SFL silo ends on the server's weights: there its own model is the fleet model, so the
    two views agree to rounding (and a view scoring something else would not)."""
    _, summary = _run(tmp_path, "fedavg", mode="sfl", algo="plain")
    own, fleet = summary["views"]["own_own"], summary["views"]["fleet_own"]
    assert own["per_silo_rmse"] == pytest.approx(fleet["per_silo_rmse"], rel=1e-5)


def test_cdl_scores_its_sub_network_too(tmp_path):
    _, summary = _run(tmp_path, "cdl", mode="dfl", algo="cdl", overlay="ring", rounds=2)
    sub = summary["views"]["sub_own"]
    assert sub["name"] == "own sub-network on own test" and sub["silos"] == 3
    assert sub["per_silo_rmse"] != summary["views"]["own_own"]["per_silo_rmse"]


def test_a_dataset_without_own_test_frames_has_the_pooled_view_only(tmp_path, toy_dataset):
    topology = tmp_path / "triangle.gml"
    topology.write_text(triangle_gml(100.0, 200.0, 300.0))
    config = RunConfig(run_id="toy", topology=str(topology), silos=3, rounds=2, mode="dfl", algo="plain",
                       train=TrainConfig(batch_size=8)).validate()
    run_dir = RunDir(tmp_path / "toy").create()
    config.save(run_dir.config)
    summary = run_memory(config, run_dir, dataset=toy_dataset(silos=3, per_silo=16, size=32))
    assert set(summary["views"]) == {"fleet_pooled"}


def test_run_plots_name_the_run_in_words_in_every_format(tmp_path, monkeypatch):
    from fedcdl.runtime.plots import run_title
    from fedcdl.runtime.report import finalize

    run_dir, summary = _run(tmp_path, "plots", mode="dfl", algo="cdl", overlay="ring", rounds=2)
    assert run_title(summary) == ("CDL, DroNet, decentralized federated learning (DFL), ring overlay, "
                                  "Triangle topology, memory bus")
    monkeypatch.setenv("FEDCDL_PLOTS", "1")
    for fmt in ("pdf", "svg"):
        finalize(run_dir, plot_format=fmt)
        for name in ("convergence", "cycle_time", "per_silo"):
            assert (run_dir.plots / f"{name}.{fmt}").stat().st_size > 1000, (fmt, name)


@pytest.mark.parametrize("algo", ["ditto", "fedbn"])
def test_personalised_methods_are_scored_by_their_own_model(tmp_path, algo):
    """Ditto's own model is its personal model, FedBN's the federated layers with the silo's own
    BatchNorm layers: on SFL both differ from the global model each silo ends on."""
    _, summary = _run(tmp_path, algo, mode="sfl", algo=algo, rounds=2)
    own, fleet = summary["views"]["own_own"], summary["views"]["fleet_own"]
    assert own["silos"] == 3 and own["per_silo_rmse"] != pytest.approx(fleet["per_silo_rmse"], rel=1e-5)


def test_each_silo_scores_its_own_model_on_its_validation_frames_for_tuning(tmp_path):
    """The tuning criterion of a personalised method (criterion = "own"): each silo's own final
    model on its own validation frames, beside (never instead of) the fleet model's score."""
    from fedcdl.launch.tables import validation_rmse

    _, summary = _run(tmp_path, "val", mode="dfl", algo="plain", overlay="isolated", rounds=12)
    val, own = summary["views"]["own_val"], summary["views"]["own_own"]
    assert val["name"] == VIEW_NAMES["own_val"] == "own model on own validation" and val["silos"] == 3
    assert val["frames"] == {"0": 32, "1": 32, "2": 32}  # the validation frames, not the 16 test frames
    assert val["per_silo_rmse"] != own["per_silo_rmse"]
    assert validation_rmse(summary, "own") == pytest.approx(val["rmse"])
    assert validation_rmse(summary, "fleet") == pytest.approx(float(np.mean(summary["per_silo_rmse"])))
    assert validation_rmse(summary, "own") < validation_rmse(summary, "fleet")  # alone, each fits its constant
