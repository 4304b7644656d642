"""Write a cache back out in the AIOZ Gazebo/Carla `file_names` layout (the inverse of the importer).

    <out>/<dataset>/<network>/train/{0..N-1}.npz   one per silo: file_names, ground_truths
    <out>/<dataset>/<network>/train/train.npz      the union of the silos' files (the reference reads it)
    <out>/<dataset>/<network>/test/test.npz
    <out>/<dataset>/images/{train/<silo>,test}/<index>.png

`file_names` are relative to `<out>`, as the released splits' are to their data folder, so the
reference code (aioz-ai/CDL) reads an export through one symlink and `fedcdl data import
--format aioz --root <out>` reads it back. Each frame is stored as a 320x240 grayscale PNG
with the 200x200 frame in the importer's crop window (rows 40-239, cols 60-259): a 320x240
image is not resized on import (OpenCV copies it), so the read-back is byte-identical.

A silo's npz lists its train frames, then its held-out (val) frames: the layout has no
validation split, the importer draws its own (`--val-fraction`). Labels are float32.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from fedcdl.learn.data.cache import NETWORK_SILOS, DataError, Dataset, open_dataset
from fedcdl.learn.data.loaders import CROP_COLS, CROP_ROWS, FRAME_SIZE, RESIZE_WH
from fedcdl.runtime.storage import atomic_directory

EXPORT_FORMATS = ("aioz",)


def _canvas(frame: np.ndarray, canvas: np.ndarray) -> np.ndarray:
    """The 320x240 image whose bottom-centred 200x200 crop is `frame` (border: edge pixels)."""
    canvas[:] = 0
    canvas[CROP_ROWS, CROP_COLS] = frame
    canvas[:CROP_ROWS.start, CROP_COLS] = frame[:1]           # rows above the window repeat its top row
    canvas[:, :CROP_COLS.start] = canvas[:, CROP_COLS.start:CROP_COLS.start + 1]
    canvas[:, CROP_COLS.stop:] = canvas[:, CROP_COLS.stop - 1:CROP_COLS.stop]
    return canvas


def _network_of(dataset: Dataset, network: str | None) -> str:
    if network is not None:
        if NETWORK_SILOS.get(network) != dataset.num_silos:
            raise DataError(f"--network {network}: {NETWORK_SILOS.get(network, 'unknown')} silos, "
                            f"the cache {dataset.root} has {dataset.num_silos}")
        return network
    recorded = dataset.manifest.get("parameters", {}).get("network")
    if recorded in NETWORK_SILOS and NETWORK_SILOS[recorded] == dataset.num_silos:
        return str(recorded)
    for name, silos in NETWORK_SILOS.items():
        if silos == dataset.num_silos:
            return name
    raise DataError(f"{dataset.root}: no known network has {dataset.num_silos} silos; pass --network "
                    f"({', '.join(f'{n} {s}' for n, s in NETWORK_SILOS.items())})")


def _check_out(out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DataError(f"{out}: already exists and is not an empty folder; choose a new --out")
    probe = out.parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise DataError(f"{out}: cannot write there ({probe} is a file, not a folder)")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise DataError(f"{out}: cannot write there ({probe} is not writable)")


def export_aioz(cache: str | os.PathLike, out: str | os.PathLike, *, dataset_name: str = "synthetic",
                network: str | None = None) -> Path:
    """Export the cache at `cache` to a new folder `out`; returns the network folder written.

    Raises DataError (one line, naming the path) for a missing or bad cache, a frame size other
    than 200, an existing non-empty `out`, or a folder that cannot be written.
    """
    cache, out = Path(cache), Path(out)
    dataset = open_dataset(cache)
    if dataset.image_size != FRAME_SIZE:
        raise DataError(f"{cache}: frames are {dataset.image_size}x{dataset.image_size}; the AIOZ layout holds "
                        f"{FRAME_SIZE}x{FRAME_SIZE} crops (synthesize with --image-size {FRAME_SIZE})")
    if not dataset_name or "/" in dataset_name or dataset_name.startswith("."):
        raise DataError(f"--dataset {dataset_name!r}: must be one folder name")
    network = _network_of(dataset, network)
    _check_out(out)
    if out.exists():
        out.rmdir()  # an empty folder: replaced by the atomic rename below
    width, height = RESIZE_WH
    canvas = np.zeros((height, width), np.uint8)
    try:
        with atomic_directory(out) as tmp:
            network_dir = tmp / dataset_name / network

            def write(split_name: str, images: np.ndarray, labels: np.ndarray, npz: Path) -> tuple[list[str], np.ndarray]:
                folder = Path(dataset_name) / "images" / split_name
                (tmp / folder).mkdir(parents=True, exist_ok=True)
                names = []
                for index in range(len(labels)):
                    name = (folder / f"{index:06d}.png").as_posix()
                    ok, encoded = cv2.imencode(".png", _canvas(images[index, 0], canvas))
                    if not ok:
                        raise DataError(f"{tmp / name}: PNG encoding failed")
                    (tmp / name).write_bytes(encoded.tobytes())
                    names.append(name)
                truths = np.asarray(labels, np.float32)
                npz.parent.mkdir(parents=True, exist_ok=True)
                np.savez(npz, file_names=np.asarray(names), ground_truths=truths)
                return names, truths

            all_names, all_labels = [], []
            for silo in range(dataset.num_silos):
                train, val = dataset.train(silo), dataset.val(silo)
                images = np.concatenate([train.images, val.images]) if len(val) else train.images
                labels = np.concatenate([train.labels, val.labels]) if len(val) else train.labels
                names, truths = write(f"train/{silo:03d}", images, labels, network_dir / "train" / f"{silo}.npz")
                all_names += names
                all_labels.append(truths)
            np.savez(network_dir / "train" / "train.npz", file_names=np.asarray(all_names),
                     ground_truths=np.concatenate(all_labels) if all_labels else np.zeros(0, np.float32))
            test = dataset.test()
            write("test", test.images, test.labels, network_dir / "test" / "test.npz")
    except OSError as error:  # permissions, a full or read-only disk
        raise DataError(f"{out}: cannot write there ({error.strerror or error})") from None
    return out / dataset_name / network
