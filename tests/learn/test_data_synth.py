"""Synthetic caches: layout, reproducibility, IID deal, non-IID-ness and learnability.

The heterogeneity dial's axes have their own tests in test_data_heterogeneity.py."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from fedcdl.learn.data import SYNTH_PRESETS, DataError, open_dataset, synthesize
from fedcdl.learn.data.cache import sha256_file
from fedcdl.learn.data.scenes import AXES
from fedcdl.learn.data.synth import HETEROGENEITY_DEFAULT


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("c") / "tiny", **SYNTH_PRESETS["tiny"], seed=3)


def test_layout_shapes_and_memmap_sharing(tiny):
    ds = open_dataset(tiny, verify=True)
    preset = SYNTH_PRESETS["tiny"]
    assert ds.num_silos == preset["silos"] and ds.image_size == preset["image_size"]
    assert ds.manifest["source"] == "synthetic" and ds.manifest["seed"] == 3 and ds.manifest["iid"] is False
    assert ds.manifest["heterogeneity"] == HETEROGENEITY_DEFAULT
    counts = ds.manifest["counts"]["train"]
    assert sum(counts) == preset["silos"] * preset["per_silo"] and len(set(counts)) > 1  # quantity skew
    for name in ("train_images.u8", "train_labels.npy", "val_images.u8", "test_labels.npy"):
        assert ds.manifest["sha256"][name] == sha256_file(tiny / name)
    union = ds.union_train()
    for silo in range(ds.num_silos):
        split = ds.train(silo)
        assert len(split) == counts[silo]
        assert split.images.dtype == np.uint8 and split.images.shape[1:] == (1, 64, 64)
        assert split.labels.dtype == np.float32 and split.labels.shape == (len(split),)
        assert np.shares_memory(split.images, union.images)  # a slice of the one memmap
        assert not split.images.flags.writeable and not split.labels.flags.writeable
        assert len(ds.val(silo)) == round(preset["val_fraction"] * preset["per_silo"])
        assert np.all(np.abs(split.labels) <= 1)
    assert len(union) == preset["silos"] * preset["per_silo"]
    assert len(ds.test()) == preset["test_size"]
    batches = list(ds.train(0).batches(32, shuffle=True, seed=1))
    assert sum(len(b[1]) for b in batches) == len(ds.train(0))
    with pytest.raises(IndexError):
        ds.train(ds.num_silos)


def test_same_seed_gives_byte_identical_arrays(tiny, tmp_path):
    again = synthesize(tmp_path / "again", **SYNTH_PRESETS["tiny"], seed=3)
    other = synthesize(tmp_path / "other", **SYNTH_PRESETS["tiny"], seed=4)
    first, second = (json.loads((p / "manifest.json").read_text())["sha256"] for p in (tiny, again))
    assert first == second
    for name in first:
        assert (tiny / name).read_bytes() == (again / name).read_bytes()
    assert json.loads((other / "manifest.json").read_text())["sha256"]["train_images.u8"] != first["train_images.u8"]


def test_iid_variant_deals_the_same_frames(tiny, tmp_path):
    iid = open_dataset(synthesize(tmp_path / "iid", **SYNTH_PRESETS["tiny"], seed=3, iid=True))
    non = open_dataset(tiny)
    assert iid.iid
    assert np.array_equal(np.sort(iid.union_train().labels), np.sort(non.union_train().labels))
    assert np.array_equal(iid.test().images, non.test().images)  # one test set for both variants

    def frame_hashes(split):
        return sorted(hash(frame.tobytes()) for frame in np.asarray(split.images))

    assert frame_hashes(iid.union_train()) == frame_hashes(non.union_train())
    assert not np.array_equal(iid.train(0).labels, non.train(0).labels)


def test_open_dataset_rejects_damaged_caches(tiny, tmp_path):
    import shutil

    with pytest.raises(DataError, match="manifest.json"):
        open_dataset(tmp_path)
    broken = tmp_path / "broken"
    shutil.copytree(tiny, broken)
    with open(broken / "train_images.u8", "r+b") as handle:
        handle.write(b"\xff\xff\xff")
    open_dataset(broken)  # sizes still match: only verify=True hashes the images
    with pytest.raises(DataError, match="train_images.u8.*sha256"):
        open_dataset(broken, verify=True)
    with open(broken / "val_images.u8", "ab") as handle:
        handle.write(b"\x00")
    with pytest.raises(DataError, match="val_images.u8"):
        open_dataset(broken)


def _features(images: np.ndarray) -> np.ndarray:
    """Ridge features: 16x16 downsampled pixels and horizontal gradients."""
    frames = np.asarray(images[:, 0], np.float32) / 255
    small = [cv2.resize(f, (16, 16), interpolation=cv2.INTER_AREA).ravel() for f in frames]
    grad = [cv2.resize(cv2.Sobel(f, cv2.CV_32F, 1, 0), (16, 16), interpolation=cv2.INTER_AREA).ravel() for f in frames]
    return np.concatenate([np.asarray(small), np.asarray(grad), np.ones((len(frames), 1), np.float32)], axis=1)


def _cross_silo_mse(ds) -> np.ndarray:
    """mse[i, j]: ridge model fitted on silo i's train frames, scored on silo j's val frames."""
    n = ds.num_silos
    mse = np.zeros((n, n))
    for i in range(n):
        x, y = _features(ds.train(i).images), ds.train(i).labels
        weights = np.linalg.solve(x.T @ x + np.eye(x.shape[1]), x.T @ y)
        for j in range(n):
            val = ds.val(j)
            mse[i, j] = np.mean((_features(val.images) @ weights - val.labels) ** 2)
    return mse


@pytest.fixture(scope="module")
def non_iid_pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("pair")
    kwargs = dict(silos=4, per_silo=400, image_size=64, test_size=32, val_fraction=0.25, seed=0)
    # content shifts only: with quantity skew a big silo's model would win everywhere by its size
    return (open_dataset(synthesize(root / "non", heterogeneity=1.0, axes=[a for a in AXES if a != "quantity"],
                                    **kwargs)),
            open_dataset(synthesize(root / "iid", iid=True, **kwargs)))


def test_a_silo_model_is_worse_on_other_silos_than_on_its_own(non_iid_pair):
    non, iid = non_iid_pair
    mse = _cross_silo_mse(non)
    own = np.diag(mse)
    others = (mse.sum(axis=1) - own) / (non.num_silos - 1)
    ratio = others / own
    # every silo's model does worse away from home, and markedly so on average
    assert np.all(ratio > 1.2), ratio
    assert np.median(ratio) > 2.0, ratio
    # the model learnt something at home: it beats predicting the home mean
    home_constant = np.array([np.var(non.val(i).labels) for i in range(non.num_silos)])
    assert np.mean(own) < 0.8 * np.mean(home_constant)
    # control: dealt IID, the very same frames show no such home advantage
    mse_iid = _cross_silo_mse(iid)
    own_iid = np.diag(mse_iid)
    ratio_iid = (mse_iid.sum(axis=1) - own_iid) / (iid.num_silos - 1) / own_iid
    assert np.median(ratio_iid) < 1.5 < np.median(ratio), (ratio_iid, ratio)


def test_a_convnet_beats_the_constant_predictor(non_iid_pair):
    nn = torch.nn
    non, _ = non_iid_pair
    torch.manual_seed(0)
    train, held = non.union_train(), non.union_val()
    x = torch.from_numpy(np.asarray(train.images, np.float32) / 255)
    y = torch.from_numpy(np.array(train.labels))
    xv = torch.from_numpy(np.asarray(held.images, np.float32) / 255)
    yv = torch.from_numpy(np.array(held.labels))
    # the 64 px frames pooled to 32 px first: the same learnability, a quarter of the work
    # (7 epochs: 0.58 of the constant's MSE in 1.6 s of CPU; unpooled 0.50 in 6.0 s)
    net = nn.Sequential(nn.AvgPool2d(2), nn.Conv2d(1, 16, 3, 2, 1), nn.ReLU(), nn.Conv2d(16, 32, 3, 2, 1),
                        nn.ReLU(), nn.Flatten(), nn.Linear(32 * 8 * 8, 1))
    optimiser = torch.optim.Adam(net.parameters(), 1e-3)
    generator = torch.Generator().manual_seed(0)
    for _epoch in range(7):
        order = torch.randperm(len(x), generator=generator)
        for start in range(0, len(x), 32):
            index = order[start:start + 32]
            optimiser.zero_grad()
            loss = ((net(x[index]).squeeze(1) - y[index]) ** 2).mean()
            loss.backward()
            optimiser.step()
    with torch.no_grad():
        mse = ((net(xv).squeeze(1) - yv) ** 2).mean().item()
    constant = ((yv - y.mean()) ** 2).mean().item()
    assert mse < 0.8 * constant, (mse, constant)


def test_bad_synth_arguments(tmp_path):
    with pytest.raises(DataError):
        synthesize(tmp_path / "x", silos=0, per_silo=10)
    with pytest.raises(DataError):
        synthesize(tmp_path / "x", silos=2, per_silo=10, val_fraction=1.5)
    assert not (tmp_path / "x").exists()


def test_every_silo_has_own_test_frames_of_its_own_distribution(tmp_path):
    """Own test frames: test_size // silos per silo, from the silo's own vehicle at H = 1 (the
    same mixture as its train frames below), true-steering labels; asking for them changes
    no train, val or shared test frame."""
    from fedcdl.learn.data.scenes import FACTORS

    kwargs = dict(silos=4, per_silo=12, image_size=32, test_size=16, val_fraction=0.25, seed=5)
    alone = open_dataset(synthesize(tmp_path / "h1", heterogeneity=1.0, **kwargs), verify=True)
    none = open_dataset(synthesize(tmp_path / "none", heterogeneity=1.0, own_test_per_silo=0, **kwargs))
    assert "vehicle" in FACTORS and "steering_true" in FACTORS
    for silo in range(4):
        own = alone.own_test(silo)
        assert len(own) == 4 and own.images.shape[1:] == (1, 32, 32)
        facts = alone.factors("own_test", silo)
        assert np.all(facts["vehicle"] == silo)
        assert np.array_equal(own.labels, facts["steering_true"])
        assert np.array_equal(alone.train(silo).images, none.train(silo).images)
        assert np.array_equal(alone.val(silo).images, none.val(silo).images)
    assert np.array_equal(alone.test().images, none.test().images)
    assert none.own_test(0) is not None and len(none.own_test(0)) == 0
    mixed = open_dataset(synthesize(tmp_path / "h0", heterogeneity=0.0, **kwargs))
    assert len(set(mixed.factors("own_test", 0)["vehicle"].tolist())) > 1  # H = 0: a fair sample of the fleet
