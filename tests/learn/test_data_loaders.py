"""Importers: AIOZ npz (imgs and file_names variants), raw Udacity CSV, DroNet folders; bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fedcdl.learn.data import DataError, open_dataset
from fedcdl.learn.data.loaders import crop_frame, import_dataset, partition

GAIA = 11


def _write_png(path, seed, shape=(480, 640)):
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.random.default_rng(seed).integers(0, 256, shape + (3,), dtype=np.uint8)
    cv2.imwrite(str(path), image)
    return image


def _udacity_plus(root, frames=3, silos=GAIA):
    base = root / "driving_udacity" / "gaia"
    (base / "train").mkdir(parents=True)
    (base / "test").mkdir()
    rng = np.random.default_rng(0)
    for silo in range(silos):
        np.savez(base / "train" / f"{silo}.npz", imgs=rng.integers(0, 256, (frames, 1, 200, 200), dtype=np.uint8),
                 ground_truths=np.full(frames, silo / 20, np.float32))
    np.savez(base / "test" / "test.npz", imgs=rng.integers(0, 256, (4, 1, 200, 200), dtype=np.uint8),
             ground_truths=np.linspace(-0.5, 0.5, 4).astype(np.float32))
    return base


def _gazebo(root, frames=2):
    base = root / "driving_gazebo" / "gaia"
    (base / "train").mkdir(parents=True)
    (base / "test").mkdir()
    for silo in range(GAIA):
        names = [f"images/s{silo}_{k}.png" for k in range(frames)]
        for k, name in enumerate(names):
            _write_png(root / name, seed=100 * silo + k)
        np.savez(base / "train" / f"{silo}.npz", file_names=np.array(names), ground_truths=np.full(frames, 0.1))
    names = ["images/t0.png"]
    _write_png(root / names[0], seed=9)
    np.savez(base / "test" / "test.npz", file_names=np.array(names), ground_truths=np.array([0.2]))
    return base


def test_aioz_imgs_variant_reads_exactly_as_released(tmp_path):
    base = _udacity_plus(tmp_path / "src")
    out, report = import_dataset("aioz", tmp_path / "src", tmp_path / "cache", network="gaia", val_fraction=0)
    ds = open_dataset(out)
    assert ds.num_silos == GAIA and not report.skipped
    for silo in range(GAIA):
        with np.load(base / "train" / f"{silo}.npz") as released:
            assert np.array_equal(ds.train(silo).images, released["imgs"])
            assert np.allclose(ds.train(silo).labels, released["ground_truths"])
    with np.load(base / "test" / "test.npz") as released:
        assert np.array_equal(ds.test().images, released["imgs"])


def test_aioz_file_names_variant_applies_the_crop_rule(tmp_path):
    _gazebo(tmp_path / "src")
    ds = open_dataset(import_dataset("aioz", tmp_path / "src", tmp_path / "cache", val_fraction=0)[0])
    colour = cv2.imread(str(tmp_path / "src" / "images" / "s3_1.png"))
    gray = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
    expected = cv2.resize(cv2.imread(str(tmp_path / "src" / "images" / "s3_1.png"), cv2.IMREAD_GRAYSCALE),
                          (320, 240), interpolation=cv2.INTER_AREA)[40:240, 60:260]
    assert gray.shape == (480, 640)
    assert np.array_equal(ds.train(3).images[1, 0], expected)
    assert np.array_equal(crop_frame(np.zeros((240, 320), np.uint8)).shape, (200, 200))
    assert len(ds.test()) == 1 and ds.test().labels[0] == pytest.approx(0.2)


@pytest.mark.parametrize("damage, message", [
    ("unknown_key", "keys"),
    ("lengths", "mismatched lengths"),
    ("nan", "index 1"),
    ("shape", "imgs must be"),
    ("objects", "Python objects"),
])
def test_aioz_bad_npz_names_the_file(tmp_path, damage, message):
    base = _udacity_plus(tmp_path / "src")
    bad = base / "train" / "5.npz"
    images = np.zeros((3, 1, 200, 200), np.uint8)
    if damage == "unknown_key":
        np.savez(bad, imgs=images, ground_truths=np.zeros(3), extra=np.zeros(1))
    elif damage == "lengths":
        np.savez(bad, imgs=images, ground_truths=np.zeros(2))
    elif damage == "nan":
        np.savez(bad, imgs=images, ground_truths=np.array([0.0, np.nan, 0.0]))
    elif damage == "shape":
        np.savez(bad, imgs=np.zeros((3, 1, 100, 100), np.uint8), ground_truths=np.zeros(3))
    else:
        np.savez(bad, imgs=images, ground_truths=np.array([0.0, {"x": 1}, None], dtype=object))
    with pytest.raises(DataError, match=message) as error:
        import_dataset("aioz", tmp_path / "src", tmp_path / "cache")
    assert "5.npz" in str(error.value)
    assert not (tmp_path / "cache").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["src"]  # no temporary folder left either


def test_aioz_silo_count_must_match_the_network(tmp_path):
    _udacity_plus(tmp_path / "src", silos=10)
    with pytest.raises(DataError, match="11 silos"):
        import_dataset("aioz", tmp_path / "src", tmp_path / "cache", network="gaia")
    with pytest.raises(DataError, match="does not match"):
        import_dataset("aioz", tmp_path / "src", tmp_path / "cache", network="gaia", silos=12)
    with pytest.raises(DataError, match="unknown network"):
        import_dataset("aioz", tmp_path / "src", tmp_path / "cache", network="nowhere")


def test_missing_image_fails_or_is_skipped_and_counted(tmp_path):
    _gazebo(tmp_path / "src")
    (tmp_path / "src" / "images" / "s4_0.png").unlink()
    (tmp_path / "src" / "images" / "s6_1.png").write_bytes(b"not a png")
    with pytest.raises(DataError, match="s4_0.png") as error:
        import_dataset("aioz", tmp_path / "src", tmp_path / "cache")
    assert "index 0" in str(error.value)
    assert not (tmp_path / "cache").exists()
    out, report = import_dataset("aioz", tmp_path / "src", tmp_path / "cache", skip_bad=True, val_fraction=0)
    assert len(report.skipped) == 2
    ds = open_dataset(out)
    assert len(ds.train(4)) == 1 and len(ds.train(6)) == 1 and ds.manifest["skipped_count"] == 2


def _udacity_drives(root, drives=3, frames=8, with_header=True):
    for drive in range(drives):
        folder = root / f"drive{drive}"
        lines = ["index,timestamp,width,height,frame_id,filename,angle,torque,speed"] if with_header else []
        for k in range(frames):
            name = f"center/{drive}_{k}.jpg"
            _write_png(folder / name.replace(".jpg", ".png"), seed=drive * 50 + k)
            (folder / name).write_bytes((folder / name.replace(".jpg", ".png")).read_bytes())
            angle = (k - frames / 2) / frames + drive * 0.1
            if with_header:
                lines.append(f"{k},{k},640,480,center_camera,{name},{angle},0,10")
                lines.append(f"{k},{k},640,480,left_camera,left/{k}.jpg,{angle},0,10")
            else:
                lines.append(f"{name},{angle}")
        (folder / ("interpolated.csv" if with_header else "steering.csv")).write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("with_header", [True, False])
def test_raw_udacity_partitions(tmp_path, with_header):
    _udacity_drives(tmp_path / "src", drives=GAIA + 1, frames=6, with_header=with_header)
    total = (GAIA + 1) * 6
    for method in ("source", "quantile", "iid"):
        out, _ = import_dataset("udacity", tmp_path / "src", tmp_path / method, partition_method=method,
                                val_fraction=0.2, test_fraction=0.2)
        ds = open_dataset(out)
        counts = ds.manifest["counts"]
        assert counts["train_total"] + counts["val_total"] + counts["test_total"] + counts["own_test_total"] == total
        assert ds.manifest["parameters"]["partition"] == method
        assert ds.test().images.shape[1:] == (1, 200, 200)


def test_raw_udacity_bad_angle_names_the_row(tmp_path):
    _udacity_drives(tmp_path / "src", drives=GAIA, frames=3, with_header=False)
    csv_path = tmp_path / "src" / "drive2" / "steering.csv"
    lines = csv_path.read_text().splitlines()
    lines[1] = lines[1].split(",")[0] + ",inf"
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match="steering.csv row 2"):
        import_dataset("udacity", tmp_path / "src", tmp_path / "cache")
    out, report = import_dataset("udacity", tmp_path / "src", tmp_path / "cache", skip_bad=True, test_fraction=0)
    assert len(report.skipped) == 1


def test_dronet_folders(tmp_path):
    root = tmp_path / "src"
    for exp in range(GAIA):
        folder = root / f"HMB_{exp}"
        for k in range(4):
            _write_png(folder / "images" / f"frame_{k:05d}.png", seed=exp * 10 + k, shape=(240, 320))
        (folder / "sync_steering.txt").write_text("steering, speed\n" + "".join(f"{0.1 * k},{k}\n" for k in range(4)))
    ds = open_dataset(import_dataset("dronet", root, tmp_path / "cache", val_fraction=0.25, test_fraction=0.25)[0])
    assert ds.num_silos == GAIA and ds.manifest["counts"]["test_total"] == GAIA
    assert all(len(ds.train(i)) == 2 and len(ds.val(i)) == 1 for i in range(GAIA))
    # each silo's own test frames: a seeded share of its own frames, held out before val
    again = open_dataset(import_dataset("dronet", root, tmp_path / "own", val_fraction=0.5, test_fraction=0.25,
                                        own_test_fraction=0.34)[0])
    assert all(len(again.own_test(i)) == 1 and len(again.val(i)) == 1 and len(again.train(i)) == 1
               for i in range(GAIA))
    for i in range(GAIA):  # own test frames come from the silo's own frames, never from its train or val
        own = again.own_test(i).images[0]
        assert not any(np.array_equal(own, frame) for frame in np.concatenate([again.train(i).images,
                                                                              again.val(i).images]))
        assert any(np.array_equal(own, frame) for frame in np.concatenate([ds.train(i).images, ds.val(i).images]))
    none = open_dataset(import_dataset("dronet", root, tmp_path / "none", val_fraction=0.25, test_fraction=0.25,
                                       own_test_fraction=0)[0])
    assert none.own_test(0) is None and np.array_equal(none.train(3).images, ds.train(3).images)
    (root / "HMB_3" / "sync_steering.txt").write_text("steering\n0.1\n")
    with pytest.raises(DataError, match="HMB_3.*mismatched lengths"):
        import_dataset("dronet", root, tmp_path / "cache2")


def test_partitions_are_seeded_and_skewed():
    rng = np.random.default_rng(0)
    labels = rng.normal(0, 0.3, 2000)
    sources = rng.integers(0, 30, 2000)
    for method in ("source", "quantile", "iid"):
        parts = partition(labels, sources, 11, method, seed=5)
        again = partition(labels, sources, 11, method, seed=5)
        assert all(np.array_equal(a, b) for a, b in zip(parts, again))
        assert np.array_equal(np.sort(np.concatenate(parts)), np.arange(2000))
    quantile = partition(labels, sources, 11, "quantile", seed=5, alpha=0.3)
    iid = partition(labels, sources, 11, "iid", seed=5)
    spread = lambda parts: np.std([labels[p].mean() for p in parts])  # noqa: E731
    assert spread(quantile) > 3 * spread(iid)
    with pytest.raises(DataError, match="sources"):
        partition(labels, np.zeros(2000, int), 11, "source", seed=0)
