"""The heterogeneity dial of the synthetic generator: one test per axis, through caches on disk.

Axis tests compare a cache with the axis on against one with it off (`axes=`): switching
an axis off leaves every other draw unchanged, so the two caches hold the same frames up
to that axis.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fedcdl.learn.data import DataError, open_dataset, synthesize
from fedcdl.learn.data.inspect import heterogeneity_scores
from fedcdl.learn.data.scenes import AXES, LIGHTS, WEATHERS, brightness
from fedcdl.learn.data.synth import GENERATOR_VERSION

FLEET = dict(silos=8, per_silo=48, image_size=32, test_size=64, val_fraction=0.25, seed=5)


def build(root, name, **kwargs):
    return open_dataset(synthesize(root / name, **{**FLEET, **kwargs}), verify=True)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """H = 1 with every axis, and the same fleet with one or two axes off."""
    root = tmp_path_factory.mktemp("fleet")
    caches = {"all": build(root, "all", heterogeneity=1.0)}
    for name, off in (("no_calibration", {"calibration"}), ("no_mount", {"mount"}),
                      ("no_mount_traffic", {"mount", "traffic"})):
        caches[name] = build(root, name, heterogeneity=1.0, axes=[a for a in AXES if a not in off])
    return caches


def profiles(ds):
    return ds.manifest["profiles"]


def test_manifest_records_h_axes_and_every_silos_parameters(fleet, tmp_path):
    ds = fleet["all"]
    assert ds.manifest["heterogeneity"] == 1.0 and ds.manifest["parameters"]["axes"] == list(AXES)
    assert not ds.iid and ds.manifest["parameters"]["generator_version"] == GENERATOR_VERSION == 3
    for silo, profile in enumerate(profiles(ds)):
        assert profile["silo"] == silo
        for key in ("calibration_offset", "calibration_gain", "camera_x_m", "camera_yaw_rad",
                    "left_hand_traffic", "condition", "road_class", "frame_share"):
            assert key in profile
    # at H = 1 every silo holds its own vehicle's frames only
    sources = np.array(ds.manifest["silo_sources"]["train"])
    assert np.array_equal(sources, np.diag(ds.manifest["counts"]["train"]))
    assert np.array_equal(ds.factors("train", 3)["vehicle"], np.full(len(ds.train(3)), 3.0))
    # at H = 0.5 a silo keeps floor(H n_i) frames of its own vehicle and draws the rest from the fleet
    half = build(tmp_path, "half", heterogeneity=0.5)
    own = np.array(half.manifest["vehicle_frames"])
    sources = np.array(half.manifest["silo_sources"]["train"])
    assert np.all(np.diag(sources) >= own // 2)
    assert np.all(sources.sum(axis=1) == half.manifest["counts"]["train"])
    assert np.array_equal(sources.sum(axis=0), own)  # every vehicle's frames, each dealt once
    assert np.all((sources > 0).sum(axis=1) > 1)


def test_calibration_offset_and_gain_shift_a_silos_labels(fleet):
    ds, plain = fleet["all"], fleet["no_calibration"]
    offsets = [p["calibration_offset"] for p in profiles(ds)]
    assert max(offsets) - min(offsets) > 0.08  # the fleet spreads over about +-0.05
    for silo, profile in enumerate(profiles(ds)):
        true = ds.factors("train", silo)["steering_true"]
        expected = np.clip(profile["calibration_gain"] * true + profile["calibration_offset"], -1, 1)
        np.testing.assert_allclose(ds.train(silo).labels, expected, atol=1e-6)
        # the same frames without the calibration error: images equal, labels the true steering
        assert np.array_equal(ds.train(silo).images, plain.train(silo).images)
        np.testing.assert_array_equal(plain.train(silo).labels, true)
        # the silo's mean label moves by about its offset (small gain effect: true steering is centred)
        shift = float(np.mean(ds.train(silo).labels - plain.train(silo).labels))
        assert abs(shift - profile["calibration_offset"]) < 0.05 + abs(profile["calibration_gain"] - 1) * 0.3
    # the test labels are the true steering, whichever vehicle recorded them
    np.testing.assert_array_equal(ds.test().labels, ds.factors("test")["steering_true"])
    np.testing.assert_array_equal(ds.test().labels, plain.test().labels)
    # frame-weighted, the fleet has no bias: offsets average 0 and gains 1
    share = np.array([p["frame_share"] for p in profiles(ds)])
    assert abs(share @ offsets) < 1e-9
    assert abs(share @ [p["calibration_gain"] for p in profiles(ds)] - 1) < 1e-9


def test_camera_mount_moves_the_picture_not_the_label(fleet):
    ds, plain = fleet["all"], fleet["no_mount"]
    moved = 0
    for silo, profile in enumerate(profiles(ds)):
        np.testing.assert_array_equal(ds.train(silo).labels, plain.train(silo).labels)
        faked = ds.factors("train", silo)["mount_steering"]
        assert np.all(plain.factors("train", silo)["mount_steering"] == 0)
        if profile["camera_x_m"] == 0 and profile["camera_yaw_rad"] == 0:
            assert np.array_equal(ds.train(silo).images, plain.train(silo).images)
            continue
        moved += 1
        assert not np.array_equal(ds.train(silo).images, plain.train(silo).images)
        # a camera to the right, or turned right, sees the road to its left: a driver trusting
        # it would steer left (in the vehicle's own frame, whichever side its traffic keeps)
        lean = profile["camera_x_m"] / 0.4 + profile["camera_yaw_rad"] / 0.05
        if abs(lean) > 0.3:
            assert np.sign(np.mean(faked)) == -np.sign(lean)
    assert moved >= len(profiles(ds)) - 1


def test_left_hand_traffic_mirrors_image_and_label_together(fleet):
    ds, plain = fleet["no_mount"], fleet["no_mount_traffic"]
    sides = [p["left_hand_traffic"] for p in profiles(ds)]
    assert sum(sides) == len(sides) // 2
    for silo, left in enumerate(sides):
        profile = profiles(ds)[silo]
        mine, theirs = ds.train(silo), plain.train(silo)
        true, plain_true = ds.factors("train", silo)["steering_true"], plain.factors("train", silo)["steering_true"]
        assert np.all(ds.factors("train", silo)["mirrored"] == float(left))
        if left:
            assert np.array_equal(mine.images, theirs.images[..., ::-1])
            np.testing.assert_array_equal(true, -plain_true)
            expected = np.clip(profile["calibration_gain"] * -plain_true + profile["calibration_offset"], -1, 1)
            np.testing.assert_allclose(mine.labels, expected, atol=1e-6)
        else:
            assert np.array_equal(mine.images, theirs.images)
            np.testing.assert_array_equal(mine.labels, theirs.labels)
    # the test set mixes both sides
    assert 0.3 < ds.factors("test")["mirrored"].mean() < 0.7


def test_condition_specialised_vehicles(fleet):
    ds = fleet["all"]
    light = {silo: brightness(np.asarray(ds.train(silo).images)).mean() for silo in range(ds.num_silos)}
    by_condition: dict[str, list[int]] = {}
    for silo, profile in enumerate(profiles(ds)):
        by_condition.setdefault(profile["condition"], []).append(silo)
        factors = ds.factors("train", silo)
        if profile["condition"] == "night":
            assert np.all(factors["light"] == LIGHTS.index("night"))
        if profile["condition"] in ("rain", "fog"):
            assert np.all(factors["weather"] == WEATHERS.index(profile["condition"]))
            assert not np.any(factors["light"] == LIGHTS.index("night"))
        if profile["condition"] == "day":
            assert np.all(factors["weather"] == WEATHERS.index("clear"))
    assert set(by_condition) == {"day", "night", "rain", "fog"}
    # night-only vehicles are darker than every other vehicle
    assert max(light[s] for s in by_condition["night"]) < min(light[s] for s in light if s not in by_condition["night"])


def test_label_skew_mountain_vehicles_steer_harder(fleet):
    ds = fleet["all"]
    spread = {"highway": [], "mountain": []}
    for silo, profile in enumerate(profiles(ds)):
        true = ds.factors("train", silo)["steering_true"]
        spread[profile["road_class"]].append(float(np.std(true)))
        kinds = ds.factors("train", silo)["road_type"]
        if profile["road_class"] == "highway":
            assert not np.any(kinds == 2)  # no S-bends on highways
    assert len(spread["highway"]) == len(spread["mountain"]) == 4
    assert max(spread["highway"]) < min(spread["mountain"])


def test_quantity_skew_is_heavy_tailed_and_keeps_the_budget(tmp_path):
    kwargs = dict(silos=11, per_silo=60, image_size=16, test_size=11, val_fraction=0.1, seed=2)
    skewed = open_dataset(synthesize(tmp_path / "h1", heterogeneity=1.0, **kwargs))
    counts = np.array(skewed.manifest["counts"]["train"])
    assert counts.sum() == 11 * 60
    # Zipf over the fleet: the r-th largest holds about 1/r of the largest
    ordered = np.sort(counts)[::-1]
    np.testing.assert_allclose(ordered, ordered[0] / np.arange(1, 12), atol=2)
    assert ordered[0] > 0.3 * counts.sum() and ordered[0] >= 10 * ordered[-1]
    assert heterogeneity_scores(skewed)["quantity"]["score"] > 0.4
    half = open_dataset(synthesize(tmp_path / "h05", heterogeneity=0.5, **kwargs)).manifest["counts"]["train"]
    even = open_dataset(synthesize(tmp_path / "h0", heterogeneity=0.0, **kwargs)).manifest["counts"]["train"]
    assert even == [60] * 11 and sum(half) == 11 * 60
    assert np.all(np.abs(np.array(half) - (counts + 60) / 2) <= 1)
    # the validation split is not skewed: every silo is scored on as many frames
    assert skewed.manifest["counts"]["val"] == [6] * 11


def test_every_h_deals_the_same_frames_and_h0_is_the_iid_deal(tmp_path):
    kwargs = dict(silos=6, per_silo=40, image_size=24, test_size=30, val_fraction=0.25, seed=1)
    caches = {h: open_dataset(synthesize(tmp_path / f"h{h}", heterogeneity=h, **kwargs)) for h in (0.0, 0.5, 1.0)}
    iid = synthesize(tmp_path / "iid", iid=True, **kwargs)
    # iid=True is H = 0, byte for byte
    same = json.loads((iid / "manifest.json").read_text())
    assert same["sha256"] == caches[0.0].manifest["sha256"] and same["iid"] is True
    for name in same["sha256"]:
        assert (iid / name).read_bytes() == (caches[0.0].root / name).read_bytes()

    def frames(ds):
        union = ds.union_train()
        return sorted(zip((hash(f.tobytes()) for f in np.asarray(union.images)), union.labels.tolist()))

    assert frames(caches[0.0]) == frames(caches[0.5]) == frames(caches[1.0])
    for h in (0.5, 1.0):
        assert np.array_equal(caches[h].test().images, caches[0.0].test().images)
        assert np.array_equal(caches[h].test().labels, caches[0.0].test().labels)
    assert not np.array_equal(caches[0.0].train(0).labels, caches[1.0].train(0).labels[:40])
    with pytest.raises(DataError, match="heterogeneity"):
        synthesize(tmp_path / "bad", iid=True, heterogeneity=0.5, **kwargs)
    with pytest.raises(DataError, match="heterogeneity must be in"):
        synthesize(tmp_path / "bad", heterogeneity=1.5, **kwargs)
    with pytest.raises(DataError, match="unknown heterogeneity axes"):
        synthesize(tmp_path / "bad", axes=["weather"], **kwargs)
    assert not (tmp_path / "bad").exists()


def test_inspect_scores_grow_with_h_and_are_at_the_floor_at_h0(tmp_path):
    kwargs = dict(silos=6, per_silo=150, image_size=16, test_size=12, val_fraction=0.1, seed=4)
    scores = {h: heterogeneity_scores(open_dataset(synthesize(tmp_path / f"h{h}", heterogeneity=h, **kwargs)))
              for h in (0.0, 0.5, 1.0)}
    for axis in (*AXES, "brightness", "overall"):
        assert scores[0.0][axis]["score"] < scores[0.5][axis]["score"] < scores[1.0][axis]["score"], axis
    # at H = 0 the silos cannot be told apart: every axis sits at its IID floor
    for axis in (*AXES, "brightness", "overall"):
        if axis == "quantity":
            assert scores[0.0][axis]["score"] == 0.0
        else:
            assert scores[0.0][axis]["ratio"] < 1.6, (axis, scores[0.0][axis])
            assert scores[1.0][axis]["ratio"] > 3.0, (axis, scores[1.0][axis])
