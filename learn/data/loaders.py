"""Import released or raw driving data into a cache: AIOZ splits, raw Udacity, DroNet folders.

- AIOZ layout (Udacity+, Gazebo, Carla as released by Do et al. / Nguyen et al.):
  `<root>/<dataset>/<network>/train/{0..N-1}.npz` (one per silo; `train.npz`, their union,
  is not needed) and `test/test.npz` (under `<network>/` or `<dataset>/`). Udacity+ files
  hold `imgs` (N, 1, 200, 200) and `ground_truths`; Gazebo/Carla files hold `file_names`
  (paths relative to `<root>`) and `ground_truths`, and each image is read as grayscale,
  resized to 320x240 and cropped to the bottom-centred 200x200 (rows 40-239, cols 60-259).
- Raw Udacity: CSV files naming frames and steering angles (the `interpolated.csv` columns
  frame_id/filename/angle, centre camera only, or plain `filename,angle`); one CSV is one
  drive (source). Frames get the same resize-and-crop rule.
- DroNet: experiment folders `<exp>/images/` + `sync_steering.txt` (one header line,
  steering in column 0); one experiment is one source.

Raw sources are split into a test set (a seeded fraction of every source, so it mixes
them all), then partitioned into silos by source, by steering quantile (Dirichlet over
steering bins) or IID. Each silo then holds out, from its own frames, first a seeded
`own_test_fraction` as its own test frames (the per-silo view: never trained or tuned on;
0 gives no own test split, the caches of before), then a seeded `val_fraction` of the rest
as its validation frames; the shared test set is kept beside them.
Bad input raises DataError naming the file and index; with skip_bad the frame is skipped
and counted instead (structural problems — unknown keys, mismatched lengths, a silo count
that does not match the network — always raise).
"""

from __future__ import annotations

import csv
import os
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from fedcdl.learn.data.cache import CacheBuilder, DataError, silos_for_network
from fedcdl.runtime.storage import atomic_directory

FORMATS = ("aioz", "udacity", "dronet")
PARTITIONS = ("source", "quantile", "iid")
FRAME_SIZE = 200
RESIZE_WH = (320, 240)
CROP_ROWS = slice(40, 240)
CROP_COLS = slice(60, 260)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
NPZ_KEY_SETS = ({"imgs", "ground_truths"}, {"file_names", "ground_truths"})


class _BadFrame(Exception):
    pass


def crop_frame(gray: np.ndarray) -> np.ndarray:
    """The DroNet/AIOZ rule: resize to 320x240, keep the bottom-centred 200x200."""
    resized = cv2.resize(gray, RESIZE_WH, interpolation=cv2.INTER_AREA if gray.shape[1] > 320 else cv2.INTER_LINEAR)
    return np.ascontiguousarray(resized[CROP_ROWS, CROP_COLS])


def read_frame(path: Path) -> np.ndarray:
    """Read one image file as grayscale and apply the crop rule; raises _BadFrame."""
    if not path.is_file():
        raise _BadFrame(f"missing image {path}")
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if gray is None or gray.size == 0:
        raise _BadFrame(f"unreadable image {path}")
    return crop_frame(gray)


@dataclass
class Record:
    """One frame to import: its label, source, where it came from (for messages), its pixels."""

    label: float
    source: int
    where: str
    path: Path | None = None
    pixels: np.ndarray | None = None  # already (200, 200) uint8 (AIOZ `imgs`)
    problem: str | None = None  # known bad before reading (bad pixels)

    def read(self) -> np.ndarray:
        if self.problem:
            raise _BadFrame(self.problem)
        if self.pixels is not None:
            return self.pixels
        return read_frame(self.path)


@dataclass
class ImportReport:
    skipped: list[str] = field(default_factory=list)
    sources: list[str] = field(default_factory=list)


def _check_label(value, where: str, skip_bad: bool, report: ImportReport) -> float | None:
    try:
        label = float(value)
    except (TypeError, ValueError):
        label = float("nan")
    if not np.isfinite(label):
        message = f"{where}: steering {value!r} is not a finite number"
        if not skip_bad:
            raise DataError(message)
        report.skipped.append(message)
        return None
    return label


# ----------------------------------------------------------------------------- AIOZ npz

def read_npz(path: Path) -> dict[str, np.ndarray]:
    """All arrays of an AIOZ npz, refusing pickled objects and unknown keys."""
    if not path.is_file():
        raise DataError(f"{path}: missing")
    try:
        with np.load(path, allow_pickle=False) as archive:
            keys = set(archive.files)
            if keys not in NPZ_KEY_SETS:
                raise DataError(f"{path}: keys {sorted(keys)}; expected {{imgs, ground_truths}} (Udacity+) "
                                f"or {{file_names, ground_truths}} (Gazebo/Carla)")
            arrays = {}
            for key in sorted(keys):
                try:
                    arrays[key] = archive[key]
                except ValueError as error:
                    raise DataError(f"{path}: key {key!r} holds Python objects (pickled); only plain arrays "
                                    f"are accepted ({error})") from None
    except DataError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise DataError(f"{path}: unreadable npz ({error})") from None
    return arrays


def _npz_records(path: Path, root: Path, source: int, skip_bad: bool, report: ImportReport) -> list[Record]:
    arrays = read_npz(path)
    labels = arrays["ground_truths"]
    if labels.ndim == 2 and labels.shape[1] == 1:
        labels = labels[:, 0]
    if labels.ndim != 1 or labels.dtype.kind not in "fiu":
        raise DataError(f"{path}: ground_truths must be a numeric (N,) array, got {labels.dtype} {labels.shape}")
    records: list[Record] = []
    if "imgs" in arrays:
        images = arrays["imgs"]
        if images.ndim == 3:
            images = images[:, None]
        if images.ndim != 4 or images.shape[1:] != (1, FRAME_SIZE, FRAME_SIZE):
            raise DataError(f"{path}: imgs must be (N, 1, {FRAME_SIZE}, {FRAME_SIZE}), got {images.shape}")
        if len(images) != len(labels):
            raise DataError(f"{path}: mismatched lengths: {len(images)} imgs, {len(labels)} ground_truths")
        problems: dict[int, str] = {}
        if images.dtype != np.uint8:
            if images.dtype.kind not in "fiu":
                raise DataError(f"{path}: imgs dtype {images.dtype} is not numeric")
            flat = images.reshape(len(images), -1)
            finite = np.isfinite(flat).all(axis=1) if images.dtype.kind == "f" else np.ones(len(images), bool)
            top = float(np.nanmax(np.where(np.isfinite(flat), flat, 0))) if flat.size else 0.0
            scale = 255.0 if images.dtype.kind == "f" and top <= 1.0 else 1.0
            for index in np.nonzero(~finite)[0]:
                problems[int(index)] = f"{path}: imgs[{int(index)}] has non-finite pixels"
            images = np.clip(np.nan_to_num(images.astype(np.float32) * scale, nan=0.0, posinf=255.0, neginf=0.0)
                             + 0.5, 0, 255).astype(np.uint8)
        for index in range(len(labels)):
            where = f"{path} index {index}"
            label = _check_label(labels[index], where, skip_bad, report)
            if label is not None:
                records.append(Record(label, source, where, pixels=images[index, 0], problem=problems.get(index)))
        return records
    names = arrays["file_names"]
    if names.ndim != 1 or names.dtype.kind not in "US":
        raise DataError(f"{path}: file_names must be a (N,) string array, got {names.dtype} {names.shape}")
    if len(names) != len(labels):
        raise DataError(f"{path}: mismatched lengths: {len(names)} file_names, {len(labels)} ground_truths")
    for index in range(len(labels)):
        name = names[index].decode() if isinstance(names[index], bytes) else str(names[index])
        where = f"{path} index {index} ({name})"
        label = _check_label(labels[index], where, skip_bad, report)
        if label is not None:
            records.append(Record(label, source, where, path=root / name))
    return records


def _aioz_dirs(root: Path, network: str, dataset: str | None) -> tuple[Path, Path]:
    """(network folder holding train/, test.npz path)."""
    if dataset:
        candidates = [root / dataset / network]
    elif (root / network / "train").is_dir():
        candidates = [root / network]
    else:
        candidates = sorted(path.parent for path in root.glob(f"*/{network}/train"))
    if not candidates or not (candidates[0] / "train").is_dir():
        raise DataError(f"{root}: no <dataset>/{network}/train/ folder (AIOZ layout); pass --dataset or check --root")
    if len(candidates) > 1:
        raise DataError(f"{root}: several datasets hold {network}/train ({', '.join(c.parent.name for c in candidates)}); "
                        f"pass --dataset")
    network_dir = candidates[0]
    for test in (network_dir / "test" / "test.npz", network_dir.parent / "test" / "test.npz"):
        if test.is_file():
            return network_dir, test
    raise DataError(f"{network_dir}: missing test/test.npz (looked under {network_dir} and {network_dir.parent})")


def aioz_records(root: Path, network: str, silos: int, dataset: str | None, skip_bad: bool,
                 report: ImportReport) -> tuple[list[Record], list[Record]]:
    network_dir, test_path = _aioz_dirs(root, network, dataset)
    train_dir = network_dir / "train"
    silo_files = sorted((p for p in train_dir.glob("*.npz") if re.fullmatch(r"\d+\.npz", p.name)),
                        key=lambda p: int(p.stem))
    numbers = [int(p.stem) for p in silo_files]
    if numbers != list(range(silos)):
        raise DataError(f"{train_dir}: found silo files {numbers[:10]}{'...' if len(numbers) > 10 else ''} "
                        f"({len(numbers)}), network {network} has {silos} silos: expected 0.npz..{silos - 1}.npz")
    train: list[Record] = []
    for silo, path in enumerate(silo_files):
        train += _npz_records(path, root, silo, skip_bad, report)
    report.sources = [p.name for p in silo_files]
    test = _npz_records(test_path, root, -1, skip_bad, report)
    return train, test


# ----------------------------------------------------------------------------- raw Udacity

def _udacity_csv_records(path: Path, source: int, skip_bad: bool, report: ImportReport) -> list[Record]:
    try:
        with open(path, newline="") as handle:
            rows = list(csv.reader(handle))
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(f"{path}: unreadable CSV ({error})") from None
    rows = [row for row in rows if any(cell.strip() for cell in row)]
    if not rows:
        raise DataError(f"{path}: empty CSV")
    header = [cell.strip().lower() for cell in rows[0]]
    if "filename" in header:
        name_col = header.index("filename")
        angle_col = next((header.index(c) for c in ("angle", "steering_angle", "steering") if c in header), None)
        if angle_col is None:
            raise DataError(f"{path}: header {rows[0]} has no angle/steering_angle column")
        camera_col = header.index("frame_id") if "frame_id" in header else None
        body, first_row = rows[1:], 2
    else:
        name_col, angle_col, camera_col, body, first_row = 0, 1, None, rows, 1
    records = []
    for number, row in enumerate(body, start=first_row):
        if len(row) <= max(name_col, angle_col):
            raise DataError(f"{path}: row {number}: expected at least {max(name_col, angle_col) + 1} columns")
        if camera_col is not None and row[camera_col].strip() not in ("center_camera", "center"):
            continue
        where = f"{path} row {number} ({row[name_col].strip()})"
        label = _check_label(row[angle_col].strip(), where, skip_bad, report)
        if label is not None:
            records.append(Record(label, source, where, path=path.parent / row[name_col].strip()))
    return records


def udacity_records(root: Path, skip_bad: bool, report: ImportReport) -> list[Record]:
    files = [root] if root.is_file() else sorted(root.rglob("*.csv"))
    if not files:
        raise DataError(f"{root}: no CSV files (raw Udacity: a CSV of frame file names and steering angles)")
    records: list[Record] = []
    for source, path in enumerate(files):
        records += _udacity_csv_records(path, source, skip_bad, report)
        report.sources.append(str(path.relative_to(root)) if path != root else path.name)
    return records


# ----------------------------------------------------------------------------- DroNet

def _numeric_key(path: Path) -> tuple:
    match = re.search(r"\d+", path.stem)
    return (int(match.group()) if match else -1, path.name)


def dronet_records(root: Path, skip_bad: bool, report: ImportReport) -> list[Record]:
    experiments = sorted(p.parent for p in root.rglob("sync_steering.txt"))
    if not experiments:
        raise DataError(f"{root}: no <experiment>/sync_steering.txt (DroNet layout)")
    records: list[Record] = []
    for source, experiment in enumerate(experiments):
        steering_file = experiment / "sync_steering.txt"
        image_dir = experiment / "images"
        if not image_dir.is_dir():
            raise DataError(f"{experiment}: missing images/ next to sync_steering.txt")
        images = sorted((p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_numeric_key)
        try:
            lines = steering_file.read_text().splitlines()[1:]
        except (OSError, UnicodeDecodeError) as error:
            raise DataError(f"{steering_file}: unreadable ({error})") from None
        lines = [line for line in lines if line.strip()]
        if len(lines) != len(images):
            raise DataError(f"{steering_file}: mismatched lengths: {len(lines)} steering rows, "
                            f"{len(images)} images in {image_dir}")
        for index, (line, image) in enumerate(zip(lines, images)):
            first = re.split(r"[,\s]+", line.strip())[0]
            where = f"{steering_file} row {index + 2} ({image.name})"
            label = _check_label(first, where, skip_bad, report)
            if label is not None:
                records.append(Record(label, source, where, path=image))
        report.sources.append(str(experiment.relative_to(root)) if experiment != root else experiment.name)
    return records


# ----------------------------------------------------------------------------- partitions

def partition(labels: np.ndarray, sources: np.ndarray, num_silos: int, method: str, seed: int,
              alpha: float = 0.5) -> list[np.ndarray]:
    """Indices (sorted) of each silo's frames.

    source: whole sources per silo (as many sources as silos: source k is silo k; more
    sources than silos: largest first onto the emptiest silo); quantile: steering split into num_silos quantile bins, each bin dealt
    to silos by Dirichlet(alpha) proportions (smaller alpha, more skew); iid: even deal.
    """
    n = len(labels)
    rng = np.random.default_rng([seed, 21])
    if method == "source":
        unique, counts = np.unique(sources, return_counts=True)
        if len(unique) < num_silos:
            raise DataError(f"only {len(unique)} sources for {num_silos} silos; use --partition quantile or iid")
        if len(unique) == num_silos:  # one source a silo (AIOZ's <k>.npz): source k stays silo k
            owner = {int(source): silo for silo, source in enumerate(unique)}
        else:
            load = np.zeros(num_silos, np.int64)
            owner = {}
            for index in sorted(range(len(unique)), key=lambda k: (-counts[k], k)):
                silo = int(np.argmin(load))
                owner[int(unique[index])] = silo
                load[silo] += counts[index]
        silo_of = np.array([owner[int(s)] for s in sources], np.int64)
        return [np.nonzero(silo_of == silo)[0] for silo in range(num_silos)]
    if method == "iid":
        return [np.sort(part) for part in np.array_split(rng.permutation(n), num_silos)]
    if method == "quantile":
        if n < num_silos:
            raise DataError(f"{n} frames cannot fill {num_silos} silos")
        edges = np.quantile(labels, np.linspace(0, 1, num_silos + 1)[1:-1])
        bins = np.searchsorted(edges, labels, side="right")
        for _attempt in range(100):
            parts: list[list[int]] = [[] for _ in range(num_silos)]
            for b in range(num_silos):
                members = rng.permutation(np.nonzero(bins == b)[0])
                shares = rng.dirichlet(np.full(num_silos, alpha))
                cuts = (np.cumsum(shares)[:-1] * len(members)).astype(int)
                for silo, chunk in enumerate(np.split(members, cuts)):
                    parts[silo] += chunk.tolist()
            if min(len(part) for part in parts) >= 2:
                return [np.sort(np.asarray(part, np.int64)) for part in parts]
        raise DataError(f"quantile partition left a silo with fewer than 2 of {n} frames; raise --alpha")
    raise DataError(f"unknown partition {method!r}; known: {', '.join(PARTITIONS)}")


def _hold_out(indices: np.ndarray, fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(kept, held out), both sorted; at least one kept frame."""
    count = min(int(round(fraction * len(indices))), max(len(indices) - 1, 0))
    chosen = rng.permutation(len(indices))[:count]
    mask = np.zeros(len(indices), bool)
    mask[chosen] = True
    return indices[~mask], indices[mask]


# ----------------------------------------------------------------------------- import

def import_dataset(fmt: str, root: str | os.PathLike, out: str | os.PathLike, *, network: str = "gaia",
                   silos: int | None = None, partition_method: str | None = None, skip_bad: bool = False,
                   val_fraction: float = 0.1, test_fraction: float = 0.1, own_test_fraction: float = 0.1,
                   alpha: float = 0.5, seed: int = 0,
                   dataset: str | None = None, overwrite: bool = False,
                   progress: Callable[[int, int], None] | None = None) -> tuple[Path, ImportReport]:
    """Convert a source into a cache at `out`; returns (path, report of skipped frames)."""
    if fmt not in FORMATS:
        raise DataError(f"unknown format {fmt!r}; known: {', '.join(FORMATS)}")
    root = Path(root)
    if not root.exists():
        raise DataError(f"{root}: no such file or folder")
    num_silos = silos_for_network(network)
    if silos is not None and silos != num_silos:
        raise DataError(f"--silos {silos} does not match network {network} ({num_silos} silos)")
    if not 0 <= val_fraction < 1 or not 0 <= test_fraction < 1 or not 0 <= own_test_fraction < 1:
        raise DataError("val, test and own test fractions must be in [0, 1)")
    method = partition_method or "source"
    report = ImportReport()
    if fmt == "aioz":
        records, test_records = aioz_records(root, network, num_silos, dataset, skip_bad, report)
        rest = np.arange(len(records))
    else:
        records = udacity_records(root, skip_bad, report) if fmt == "udacity" else dronet_records(root, skip_bad, report)
        if not records:
            raise DataError(f"{root}: no frames found")
        sources_all = np.array([r.source for r in records])
        rng = np.random.default_rng([seed, 22])
        test_index, rest = [], []
        for source in np.unique(sources_all):  # the test set takes a share of every source
            kept, held = _hold_out(np.nonzero(sources_all == source)[0], test_fraction, rng)
            test_index.append(held)
            rest.append(kept)
        test_records = [records[i] for i in np.sort(np.concatenate(test_index))]
        rest = np.sort(np.concatenate(rest))
    labels = np.array([records[i].label for i in rest], np.float64)
    sources = np.array([records[i].source for i in rest])
    parts = partition(labels, sources, num_silos, method, seed, alpha)
    rng = np.random.default_rng([seed, 23])
    own_rng = np.random.default_rng([seed, 24])
    silo_train, silo_val, silo_own = [], [], []
    for part in parts:
        pool, own = _hold_out(rest[part], own_test_fraction, own_rng)
        kept, held = _hold_out(pool, val_fraction, rng)
        silo_train.append([records[i] for i in kept])
        silo_val.append([records[i] for i in held])
        silo_own.append([records[i] for i in own])

    total = sum(map(len, silo_train)) + sum(map(len, silo_val)) + sum(map(len, silo_own)) + len(test_records)
    done = 0

    def frames(batch: list[Record]) -> tuple[np.ndarray, np.ndarray]:
        nonlocal done
        images, labels_out = [], []
        for record in batch:
            try:
                images.append(record.read())
                labels_out.append(record.label)
            except _BadFrame as error:
                message = f"{record.where}: {error}"
                if not skip_bad:
                    raise DataError(message) from None
                report.skipped.append(message)
            done += 1
            if progress and done % 256 == 0:
                progress(done, total)
        stack = np.stack(images)[:, None] if images else np.zeros((0, 1, FRAME_SIZE, FRAME_SIZE), np.uint8)
        return stack, np.asarray(labels_out, np.float32)

    with atomic_directory(Path(out), overwrite=overwrite) as tmp:
        builder = CacheBuilder(tmp, FRAME_SIZE, num_silos)
        try:
            for silo in range(num_silos):
                builder.add("train", silo, *frames(silo_train[silo]))
                builder.add("val", silo, *frames(silo_val[silo]))
                if own_test_fraction > 0:
                    builder.add("own_test", silo, *frames(silo_own[silo]))
            builder.add("test", None, *frames(test_records))
            manifest = builder.finish(dict(
                source=f"{fmt}:{root}",
                seed=int(seed),
                iid=method == "iid",
                parameters=dict(format=fmt, root=str(root), network=network, dataset=dataset,
                                partition=method, alpha=alpha, val_fraction=val_fraction,
                                own_test_fraction=own_test_fraction,
                                test_fraction=test_fraction if fmt != "aioz" else None, skip_bad=skip_bad),
                sources=report.sources,
                skipped_count=len(report.skipped),
                skipped=report.skipped[:100],
            ))
        finally:
            builder.close()
    del manifest
    return Path(out), report
