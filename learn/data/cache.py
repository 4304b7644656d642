"""The on-disk data cache every silo reads: memory-mapped arrays plus a manifest.

Layout of a cache folder (written once, atomically, by `CacheBuilder`):

    manifest.json        source, parameters, seed, counts, per-silo offsets, sha256 per file
    train_images.u8      uint8 (n_train, 1, S, S), all silos' train frames, ordered by silo
    train_labels.npy     float32 (n_train,)
    val_images.u8        uint8 (n_val, 1, S, S), each silo's own held-out frames, by silo
    val_labels.npy
    test_images.u8       uint8 (n_test, 1, S, S), the shared test set (mixes all profiles)
    test_labels.npy
    own_test_images.u8   optional uint8 (n, 1, S, S), each silo's own test frames, by silo: drawn
    own_test_labels.npy  from the silo's own distribution, never trained or tuned on (the
                         per-silo view: a silo's own model on its own test frames)
    <split>_factors.npy  optional float32 (n, F): per-frame facts of a synthetic cache (which
                         vehicle, true steering, ...), columns named by manifest["factors"]

Images are raw C-order uint8 so `np.memmap(mode="r")` maps them with no header parsing;
silo i's train split is the slice [offset_i, offset_i + count_i) of one memmap, so N silo
processes on one machine share a single page-cache copy, and the union (centralized
learning) is the whole array with no copy.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from fedcdl.runtime.storage import atomic_write_bytes, atomic_write_json

CACHE_FORMAT = "fedcdl-data/1"
SPLITS = ("train", "val", "test", "own_test")
PER_SILO_SPLITS = ("train", "val", "own_test")
OPTIONAL_SPLITS = ("own_test",)  # caches written before it have none: Dataset.own_test() is then None

NETWORK_SILOS: dict[str, int] = {
    "gaia": 11,
    "amazon_us": 22,
    "nws": 22,
    "geantdistance": 40,
    "exodus": 79,
    "ebone": 87,
}
"""Silos (vehicles) of each underlay network: one per node."""


class DataError(ValueError):
    """Bad input data or a bad cache; the message names the file and, where known, the index."""


def silos_for_network(network: str) -> int:
    try:
        return NETWORK_SILOS[network]
    except KeyError:
        raise DataError(f"unknown network {network!r}; known: {', '.join(sorted(NETWORK_SILOS))}") from None


@dataclass(frozen=True)
class Split:
    """Frames and steering labels of one split: images uint8 (n, 1, H, W), labels float32 (n,).

    Both are read-only; images are a slice of a memory map (no copy until indexed).
    """

    images: np.ndarray
    labels: np.ndarray

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def batches(self, batch_size: int, *, shuffle: bool = False, seed: int | None = None,
                drop_last: bool = False) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield (images uint8 (b,1,H,W), labels float32 (b,)) batches; shuffled order is seeded.

        Shuffled batches gather rows with sorted indices (sequential reads of the memmap).
        """
        n = len(self)
        order = np.random.default_rng(seed).permutation(n) if shuffle else np.arange(n)
        stop = n - n % batch_size if drop_last else n
        for start in range(0, stop, batch_size):
            index = order[start:start + batch_size]
            if shuffle:
                index = np.sort(index)
                yield self.images[index], self.labels[index]
            else:
                yield self.images[start:start + batch_size], self.labels[start:start + batch_size]


def _readonly(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


class Dataset:
    """An opened cache: per-silo train/val splits, the shared test split, the union of trains."""

    def __init__(self, root: Path, manifest: dict[str, Any]):
        self.root = root
        self.manifest = manifest
        self.num_silos = int(manifest["num_silos"])
        self.image_size = int(manifest["image_size"])
        self.iid = bool(manifest["iid"])
        self.source = str(manifest["source"])
        self._images: dict[str, np.ndarray] = {}
        self._labels: dict[str, np.ndarray] = {}
        self._factors: dict[str, np.ndarray] = {}
        for split in present_splits(manifest):
            n = int(manifest["counts"][split + "_total"])
            shape = (n, 1, self.image_size, self.image_size)
            path = root / f"{split}_images.u8"
            if n == 0:
                self._images[split] = _readonly(np.empty(shape, np.uint8))
            else:
                self._images[split] = np.memmap(path, dtype=np.uint8, mode="r", shape=shape)
            self._labels[split] = _readonly(_load_labels(root / f"{split}_labels.npy", n))

    def _silo_split(self, split: str, silo: int) -> Split:
        if not 0 <= silo < self.num_silos:
            raise IndexError(f"silo {silo} out of range: {self.root} has {self.num_silos} silos")
        start = int(self.manifest["offsets"][split][silo])
        stop = start + int(self.manifest["counts"][split][silo])
        return Split(self._images[split][start:stop], self._labels[split][start:stop])

    def train(self, silo: int) -> Split:
        """Silo `silo`'s own training frames (a zero-copy slice of the shared memmap)."""
        return self._silo_split("train", silo)

    def val(self, silo: int) -> Split:
        """Silo `silo`'s own held-out frames (same profile/source as its train frames)."""
        return self._silo_split("val", silo)

    def own_test(self, silo: int) -> Split | None:
        """Silo `silo`'s own test frames (its own distribution, held out of train and val);
        None for a cache that has none."""
        if "own_test" not in self._labels:
            return None
        return self._silo_split("own_test", silo)

    def test(self) -> Split:
        """The shared test split; it mixes every silo's profile (or every source)."""
        return Split(self._images["test"], self._labels["test"])

    def union_train(self) -> Split:
        """All silos' training frames, for centralized learning (the whole memmap, no copy)."""
        return Split(self._images["train"], self._labels["train"])

    def union_val(self) -> Split:
        return Split(self._images["val"], self._labels["val"])

    def factors(self, split: str, silo: int | None = None) -> dict[str, np.ndarray] | None:
        """Per-frame facts of `split` (one silo's frames, or the whole split), column name ->
        float32 array; None when the cache has none (imported data)."""
        names = self.manifest.get("factors")
        if not names:
            return None
        if split not in self._factors:
            self._factors[split] = _readonly(_load_factors(self.root / f"{split}_factors.npy",
                                                           int(self.manifest["counts"][split + "_total"]),
                                                           len(names)))
        table = self._factors[split]
        if silo is not None:
            if split not in PER_SILO_SPLITS:
                raise ValueError(f"split {split!r} is not per silo")
            if not 0 <= silo < self.num_silos:
                raise IndexError(f"silo {silo} out of range: {self.root} has {self.num_silos} silos")
            start = int(self.manifest["offsets"][split][silo])
            table = table[start:start + int(self.manifest["counts"][split][silo])]
        return {name: table[:, column] for column, name in enumerate(names)}

    def __repr__(self) -> str:
        counts = self.manifest["counts"]
        return (f"Dataset({str(self.root)!r}, source={self.source!r}, silos={self.num_silos}, "
                f"train={counts['train_total']}, val={counts['val_total']}, test={counts['test_total']})")


def _load_labels(path: Path, n: int) -> np.ndarray:
    try:
        labels = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise DataError(f"{path}: cannot read labels ({error})") from None
    if labels.dtype != np.float32 or labels.shape != (n,):
        raise DataError(f"{path}: expected float32 labels of shape ({n},), found {labels.dtype} {labels.shape}")
    bad = np.nonzero(~np.isfinite(labels))[0]
    if len(bad):
        raise DataError(f"{path}: non-finite label at index {int(bad[0])}")
    return labels


def _load_factors(path: Path, n: int, columns: int) -> np.ndarray:
    try:
        table = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise DataError(f"{path}: cannot read factors ({error})") from None
    if table.dtype != np.float32 or table.shape != (n, columns):
        raise DataError(f"{path}: expected float32 factors of shape ({n}, {columns}), "
                        f"found {table.dtype} {table.shape}")
    return table


def present_splits(manifest: dict[str, Any]) -> tuple[str, ...]:
    """The splits a manifest holds: every required one, and the optional ones it lists."""
    counts = manifest.get("counts", {})
    return tuple(s for s in SPLITS if s not in OPTIONAL_SPLITS or f"{s}_total" in counts)


def sha256_file(path: Path, chunk_bytes: int = 8 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk_bytes):
            digest.update(block)
    return digest.hexdigest()


def open_dataset(path: str | os.PathLike, *, verify: bool = False) -> Dataset:
    """Open a cache folder, checking the manifest, every file's presence and size and the labels.

    Label files are always checked against their sha256 (they are small); with
    verify=True the image files are hashed too (about a second per GB), which
    `fedcdl data inspect --verify` does. Raises DataError naming the bad file.
    """
    root = Path(path)
    manifest_path = root / "manifest.json"
    if not manifest_path.is_file():
        raise DataError(f"{root}: not a data cache (no manifest.json); build one with `fedcdl data synth` "
                        f"or `fedcdl data import`")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as error:
        raise DataError(f"{manifest_path}: unreadable manifest ({error})") from None
    for key in ("format", "source", "parameters", "seed", "sha256", "counts", "offsets",
                "image_size", "num_silos", "iid"):
        if key not in manifest:
            raise DataError(f"{manifest_path}: missing key {key!r}")
    if manifest["format"] != CACHE_FORMAT:
        raise DataError(f"{manifest_path}: format {manifest['format']!r}, expected {CACHE_FORMAT!r}")
    size = int(manifest["image_size"])
    num_silos = int(manifest["num_silos"])
    counts, offsets = manifest["counts"], manifest["offsets"]
    splits = present_splits(manifest)
    for split in (s for s in PER_SILO_SPLITS if s in splits):
        if len(counts[split]) != num_silos or len(offsets[split]) != num_silos:
            raise DataError(f"{manifest_path}: {split} counts/offsets do not list {num_silos} silos")
        expected = np.concatenate([[0], np.cumsum(counts[split])[:-1]]).tolist() if num_silos else []
        if [int(o) for o in offsets[split]] != [int(e) for e in expected]:
            raise DataError(f"{manifest_path}: {split} offsets are not the running sum of counts")
        if sum(counts[split]) != counts[split + "_total"]:
            raise DataError(f"{manifest_path}: {split} counts do not add up to {split}_total")
    for split in splits:
        n = int(counts[split + "_total"])
        image_path = root / f"{split}_images.u8"
        if not image_path.is_file():
            raise DataError(f"{image_path}: missing")
        expected_bytes = n * size * size
        if image_path.stat().st_size != expected_bytes:
            raise DataError(f"{image_path}: {image_path.stat().st_size} bytes, expected {expected_bytes} "
                            f"({n} frames of {size}x{size})")
        label_path = root / f"{split}_labels.npy"
        if not label_path.is_file():
            raise DataError(f"{label_path}: missing")
        names = [label_path.name] + ([image_path.name] if verify else [])
        if manifest.get("factors"):
            names.append(f"{split}_factors.npy")
            if not (root / names[-1]).is_file():
                raise DataError(f"{root / names[-1]}: missing")
        for name in names:
            recorded = manifest["sha256"].get(name)
            if recorded is None:
                raise DataError(f"{manifest_path}: no sha256 recorded for {name}")
            if sha256_file(root / name) != recorded:
                raise DataError(f"{root / name}: sha256 mismatch (file changed since the cache was built)")
    return Dataset(root, manifest)


class CacheBuilder:
    """Fills a cache folder (normally the temporary folder of `atomic_directory`).

    Per-silo splits are added in silo order with `add`, or preallocated with `allocate`
    and filled by index (the IID deal and the interleaved test set do this).
    """

    def __init__(self, directory: Path, image_size: int, num_silos: int):
        self.directory = Path(directory)
        self.image_size = image_size
        self.num_silos = num_silos
        self._counts: dict[str, list[int]] = {split: [] for split in PER_SILO_SPLITS}
        self._handles: dict[str, Any] = {}
        self._labels: dict[str, list[np.ndarray]] = {split: [] for split in SPLITS}
        self._allocated: dict[str, np.memmap] = {}
        self._allocated_labels: dict[str, np.ndarray] = {}
        self._factors: dict[str, np.ndarray] = {}
        self._factor_names: tuple[str, ...] = ()

    def _check(self, images: np.ndarray, labels: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
        size = self.image_size
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[1:] != (1, size, size):
            raise DataError(f"{what}: images must be uint8 (n, 1, {size}, {size}), got {images.dtype} {images.shape}")
        labels = np.asarray(labels, dtype=np.float32).reshape(-1)
        if len(labels) != len(images):
            raise DataError(f"{what}: {len(images)} images but {len(labels)} labels")
        bad = np.nonzero(~np.isfinite(labels))[0]
        if len(bad):
            raise DataError(f"{what}: non-finite label at index {int(bad[0])}")
        return images, labels

    def add(self, split: str, silo: int | None, images: np.ndarray, labels: np.ndarray) -> None:
        """Append frames of `silo` (None for test). Silos must come in order 0, 1, ..."""
        images, labels = self._check(images, labels, f"{split} silo {silo}")
        if split in PER_SILO_SPLITS:
            counts = self._counts[split]
            if silo is None or silo < len(counts) - 1 or silo >= self.num_silos:
                raise ValueError(f"{split}: silo {silo} added out of order")
            while len(counts) <= silo:
                counts.append(0)
            counts[silo] += len(labels)
        if split not in self._handles:
            self._handles[split] = open(self.directory / f"{split}_images.u8", "wb")
        self._handles[split].write(np.ascontiguousarray(images).tobytes())
        self._labels[split].append(labels)

    def allocate(self, split: str, counts: list[int] | int) -> tuple[np.memmap, np.ndarray]:
        """Preallocate a split; returns (images memmap, labels array) to fill by index."""
        total = int(counts) if split == "test" else int(sum(counts))
        if split in PER_SILO_SPLITS:
            if len(counts) != self.num_silos:
                raise ValueError(f"{split}: {len(counts)} counts for {self.num_silos} silos")
            self._counts[split] = [int(c) for c in counts]
        shape = (total, 1, self.image_size, self.image_size)
        path = self.directory / f"{split}_images.u8"
        if total == 0:
            path.write_bytes(b"")
            images = np.empty(shape, np.uint8)
        else:
            images = np.memmap(path, dtype=np.uint8, mode="w+", shape=shape)
        labels = np.full(total, np.nan, np.float32)
        self._allocated[split] = images
        self._allocated_labels[split] = labels
        return images, labels

    def allocate_factors(self, names: tuple[str, ...] | list[str]) -> dict[str, np.ndarray]:
        """Per-frame factor tables (n, len(names)) float32 of every allocated split, to fill by
        index like the images; `finish` writes them as <split>_factors.npy."""
        self._factor_names = tuple(names)
        for split, labels in self._allocated_labels.items():
            self._factors[split] = np.full((len(labels), len(names)), np.nan, np.float32)
        return dict(self._factors)

    def finish(self, manifest: dict[str, Any]) -> dict[str, Any]:
        """Flush and fsync every array file, hash it, and write manifest.json; returns the manifest."""
        sha: dict[str, str] = {}
        counts: dict[str, Any] = {}
        offsets: dict[str, Any] = {}
        for split in SPLITS:
            image_path = self.directory / f"{split}_images.u8"
            if split in OPTIONAL_SPLITS and split not in self._allocated and split not in self._handles:
                continue  # never given: the cache has no such split
            if split in self._allocated:
                images = self._allocated[split]
                if isinstance(images, np.memmap):
                    images.flush()
                labels = self._allocated_labels[split]
                bad = np.nonzero(~np.isfinite(labels))[0]
                if len(bad):
                    raise DataError(f"{split}: label {int(bad[0])} was never filled or is not finite")
                del self._allocated[split]
            else:
                handle = self._handles.pop(split, None)
                if handle is None:
                    image_path.write_bytes(b"")
                else:
                    handle.close()
                labels = (np.concatenate(self._labels[split]) if self._labels[split]
                          else np.zeros(0, np.float32))
            with open(image_path, "rb+") as handle:
                os.fsync(handle.fileno())
            buffer = io.BytesIO()
            np.save(buffer, labels.astype(np.float32), allow_pickle=False)
            atomic_write_bytes(self.directory / f"{split}_labels.npy", buffer.getvalue())
            sha[image_path.name] = sha256_file(image_path)
            sha[f"{split}_labels.npy"] = hashlib.sha256(buffer.getvalue()).hexdigest()
            if self._factor_names:
                table = self._factors.get(split)
                if table is None or not np.all(np.isfinite(table)):
                    raise DataError(f"{split}: factors were never filled or are not finite")
                buffer = io.BytesIO()
                np.save(buffer, table, allow_pickle=False)
                atomic_write_bytes(self.directory / f"{split}_factors.npy", buffer.getvalue())
                sha[f"{split}_factors.npy"] = hashlib.sha256(buffer.getvalue()).hexdigest()
            counts[split + "_total"] = int(len(labels))
            if split in PER_SILO_SPLITS:
                per_silo = list(self._counts[split]) + [0] * (self.num_silos - len(self._counts[split]))
                counts[split] = per_silo
                offsets[split] = np.concatenate([[0], np.cumsum(per_silo)[:-1]]).astype(int).tolist()
                if sum(per_silo) != len(labels):
                    raise DataError(f"{split}: per-silo counts add to {sum(per_silo)}, {len(labels)} frames written")
        manifest = dict(manifest)
        manifest.update(format=CACHE_FORMAT, sha256=sha, counts=counts, offsets=offsets,
                        image_size=self.image_size, num_silos=self.num_silos)
        if self._factor_names:
            manifest["factors"] = list(self._factor_names)
        atomic_write_json(self.directory / "manifest.json", manifest)
        return manifest

    def close(self) -> None:
        for handle in self._handles.values():
            handle.close()
        self._handles.clear()
