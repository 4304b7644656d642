"""`fedcdl data ...`: build, import, export and inspect driving-data caches.

Heavy modules (numpy, OpenCV, matplotlib) are imported inside the commands so that
`fedcdl --help` stays fast. Bad input exits non-zero with the DataError message, which
names the file and index; no cache folder is left behind.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(help="Build, import and inspect driving data caches.", no_args_is_help=True)


class Format(str, Enum):
    aioz = "aioz"
    udacity = "udacity"
    dronet = "dronet"


class Partition(str, Enum):
    source = "source"
    quantile = "quantile"
    iid = "iid"


class Preset(str, Enum):
    tiny = "tiny"
    small = "small"
    gaia = "gaia"


def _fail(message: str) -> None:
    """Bad input (a missing folder, a malformed cache): one line, exit 2 as every usage error."""
    from fedcdl.cli.common import fail

    raise fail(message)


@app.command()
def synth(
    out: Path = typer.Option(..., "--out", help="Cache folder to create."),
    preset: Preset = typer.Option(Preset.gaia, help="Sizes: tiny (tests), small (demo), gaia (paper-like)."),
    silos: Optional[int] = typer.Option(None, help="Number of silos (vehicles). [default: the preset's]"),
    per_silo: Optional[int] = typer.Option(None, "--per-silo", help="Train frames per silo. [default: the preset's]"),
    seed: int = typer.Option(0, help="Seed: the same seed gives byte-identical arrays."),
    heterogeneity: Optional[float] = typer.Option(
        None, "--heterogeneity", "-H", min=0.0, max=1.0,
        help="0 deals the fleet's frames IID over the silos, 1 gives every silo its own vehicle's frames "
             "alone (every axis at its strongest). [default: the tables' non-IID set, "
             "HETEROGENEITY_DEFAULT in learn/data/synth.py]"),
    iid: bool = typer.Option(False, "--iid", help="Same as --heterogeneity 0. [default: off]"),
    axes: Optional[str] = typer.Option(
        None, "--axes", help="Comma-separated heterogeneity axes to switch on (default all): calibration, "
                             "mount, traffic, conditions, label_skew, quantity. [default: all]"),
    image_size: Optional[int] = typer.Option(None, "--image-size", help="Square frame size in pixels. [default: the preset's]"),
    test_size: Optional[int] = typer.Option(None, "--test-size", help="Frames in the shared test split. [default: the preset's]"),
    val_fraction: Optional[float] = typer.Option(None, "--val-fraction", help="Held-out frames per silo / per_silo. [default: the preset's]"),
    overwrite: bool = typer.Option(False, help="Replace an existing cache folder."),
) -> None:
    """Render a synthetic driving cache at heterogeneity H (see learn/data/synth.py)."""
    import time

    from fedcdl.learn.data import DataError, synthesize_preset

    started = time.perf_counter()
    try:
        path = synthesize_preset(out, preset.value, silos=silos, per_silo=per_silo, seed=seed, iid=iid,
                                 heterogeneity=heterogeneity, image_size=image_size, test_size=test_size,
                                 val_fraction=val_fraction, overwrite=overwrite,
                                 axes=tuple(a.strip() for a in axes.split(",") if a.strip()) if axes else None)
    except (DataError, FileExistsError) as error:
        _fail(str(error))
    from fedcdl.learn.data import open_dataset

    dataset = open_dataset(path)
    counts = dataset.manifest["counts"]
    seconds = time.perf_counter() - started
    frames = counts["train_total"] + counts["val_total"] + counts["test_total"]
    typer.echo(f"wrote {path}: heterogeneity {dataset.manifest['heterogeneity']:g}, "
               f"{dataset.num_silos} silos, {counts['train_total']} train, {counts['val_total']} val, "
               f"{counts['test_total']} test frames of {dataset.image_size}x{dataset.image_size} "
               f"in {seconds:.1f} s ({frames / seconds:.0f} frames/s)")


@app.command("import")
def import_(
    format: Format = typer.Option(..., "--format", help="aioz (released splits), udacity (raw CSV), dronet."),
    root: Path = typer.Option(..., "--root", help="Source folder (or a CSV file for udacity)."),
    out: Path = typer.Option(..., "--out", help="Cache folder to create."),
    network: str = typer.Option("gaia", help="Underlay network; fixes the number of silos."),
    partition: Optional[Partition] = typer.Option(None, help="source, quantile or iid. [default: source]"),
    silos: Optional[int] = typer.Option(None, help="Must match the network's silo count if given. [default: the network's]"),
    skip_bad: bool = typer.Option(False, "--skip-bad", help="Skip and count bad frames instead of failing. [default: off]"),
    dataset: Optional[str] = typer.Option(None, help="AIOZ dataset folder under --root (e.g. driving_gazebo). [default: the only one there]"),
    val_fraction: float = typer.Option(0.1, "--val-fraction", help="Held-out fraction per silo."),
    test_fraction: float = typer.Option(0.1, "--test-fraction", help="Raw sources: test share of every source."),
    own_test_fraction: float = typer.Option(0.1, "--own-test-fraction",
                                            help="Each silo's own test frames: this share of its own frames, held "
                                                 "out before validation (0: none)."),
    alpha: float = typer.Option(0.5, help="Dirichlet concentration of --partition quantile."),
    seed: int = typer.Option(0),
    overwrite: bool = typer.Option(False, help="Replace an existing cache folder."),
) -> None:
    """Convert the AIOZ release layout, raw Udacity or DroNet folders into a cache."""
    from fedcdl.learn.data import DataError
    from fedcdl.learn.data.loaders import import_dataset

    try:
        path, report = import_dataset(format.value, root, out, network=network, silos=silos,
                                      partition_method=partition.value if partition else None, skip_bad=skip_bad,
                                      val_fraction=val_fraction, test_fraction=test_fraction,
                                      own_test_fraction=own_test_fraction, alpha=alpha,
                                      seed=seed, dataset=dataset, overwrite=overwrite)
    except (DataError, FileExistsError) as error:
        _fail(str(error))
    from fedcdl.learn.data import open_dataset

    counts = open_dataset(path).manifest["counts"]
    typer.echo(f"wrote {path}: train {counts['train']}, val {counts['val_total']}, test {counts['test_total']}; "
               f"skipped {len(report.skipped)} bad frames")
    for line in report.skipped[:5]:
        typer.echo(f"  skipped {line}")


class ExportFormat(str, Enum):
    aioz = "aioz"


@app.command()
def export(
    cache: Path = typer.Argument(..., help="Cache folder to export (200x200 frames)."),
    format: ExportFormat = typer.Option(..., "--format", help="aioz: Gazebo/Carla file_names layout + PNGs."),
    out: Path = typer.Option(..., "--out", help="Folder to create (new or empty)."),
    dataset: str = typer.Option("synthetic", help="Dataset folder name under --out."),
    network: Optional[str] = typer.Option(None, help="Network folder name. [default: from the silo count]"),
) -> None:
    """Write a cache in the AIOZ layout that `data import --format aioz` and the reference code read."""
    from fedcdl.learn.data import DataError
    from fedcdl.learn.data.export import export_aioz

    try:
        written = export_aioz(cache, out, dataset_name=dataset, network=network)
    except DataError as error:
        _fail(str(error))
    typer.echo(f"wrote {written} (file_names relative to {out}); read back with "
               f"`fedcdl data import --format aioz --root {out} --dataset {dataset}`")


@app.command()
def inspect(
    directory: Path = typer.Argument(..., help="Cache folder."),
    out: Optional[Path] = typer.Option(None, "--out", help="Where to write the PNGs. [default: the cache folder]"),
    verify: bool = typer.Option(False, help="Also check the sha256 of the image files."),
    pictures: bool = typer.Option(True, help="Write data_samples.png and data_histograms.png."),
) -> None:
    """Per-silo table (count, steering mean/std, brightness), non-IID scores per axis, sample frames and histograms."""
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from fedcdl.learn.data import DataError, open_dataset
    from fedcdl.learn.data.inspect import (AXIS_MEASURES, heterogeneity_scores, non_iid_score, silo_distributions, silo_stats,
                                   write_histograms, write_sample_frames)

    try:
        dataset = open_dataset(directory, verify=verify)
    except DataError as error:
        _fail(str(error))
    distributions = silo_distributions(dataset)
    h = dataset.manifest.get("heterogeneity")
    kind = f"heterogeneity {h:g}" if h is not None else ("IID" if dataset.iid else "non-IID")
    table = Table(title=f"{directory} — {dataset.source}, {kind}, "
                        f"{dataset.image_size}x{dataset.image_size}, test {len(dataset.test())} frames")
    for name in ("silo", "train", "val", "steering mean", "steering std", "brightness"):
        table.add_column(name, justify="right")
    for row in silo_stats(dataset, distributions):
        table.add_row(str(row.silo), str(row.train), str(row.val), f"{row.steering_mean:+.3f}",
                      f"{row.steering_std:.3f}", f"{row.brightness_mean:.3f}")
    console = Console(width=100)
    console.print(table)
    scores = heterogeneity_scores(dataset, distributions)
    axes = Table(title="non-IID scores (mean over silo pairs; IID floor: the same frames dealt evenly)")
    for name in ("axis", "score", "IID floor", "ratio", "measure"):
        axes.add_column(name, justify="left" if name in ("axis", "measure") else "right")
    measures = dict(AXIS_MEASURES, brightness="W1 of frame brightness (pixels; not in overall)",
                    overall="mean of the axes scored")
    if dataset.factors("train") is None:
        measures["label_skew"] = "W1 of labels / 2 (no true steering in this cache)"
    for axis, measure in measures.items():
        if axis not in scores:
            axes.add_row(axis, "-", "-", "-", "no per-frame factors in this cache")
            continue
        value = scores[axis]
        ratio = f"{value['ratio']:.1f}x" if np.isfinite(value["ratio"]) else "-"
        axes.add_row(axis, f"{value['score']:.4f}", f"{value['iid_floor']:.4f}", ratio, measure)
    console.print(axes)
    score = non_iid_score(distributions)
    console.print(f"non-IID score {scores['overall']['score']:.4f} (overall); v1 score {score['score']:.4f} = "
                  f"steering W1 {score['steering_w1']:.4f} + brightness W1 {score['brightness_w1']:.4f}, "
                  f"IID floor {score['iid_floor']:.4f}")
    if pictures:
        target = out or directory
        samples = write_sample_frames(dataset, Path(target) / "data_samples.png")
        histograms = write_histograms(dataset, Path(target) / "data_histograms.png")
        console.print(f"wrote {samples} and {histograms}")
