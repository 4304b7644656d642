"""`fedcdl export RUN_DIR --out FILE` and `fedcdl predict FILE IMAGE...`."""

from __future__ import annotations

from pathlib import Path

import typer

from fedcdl.cli.common import fail


def export(run_dir: Path = typer.Argument(..., help="a finished run directory"),
           out: Path = typer.Option(..., help="TorchScript file to write, e.g. model.pt (+ .safetensors, .json)")) -> None:
    """Write the run's global backbone as TorchScript + safetensors + a JSON sidecar."""
    from fedcdl.learn.export import export_run

    try:
        paths = export_run(run_dir, out)
    except (ValueError, FileNotFoundError) as err:
        raise fail(str(err)) from None
    for kind, path in paths.items():
        print(f"{kind}: {path}")


def predict(model: Path = typer.Argument(..., help="TorchScript file written by `fedcdl export`"),
            images: list[Path] = typer.Argument(..., help="image files"),
            threads: int = typer.Option(1, min=1, help="CPU threads (1: the per-core latency)")) -> None:
    """Print the steering the exported model predicts for each image, and the per-frame latency."""
    from fedcdl.learn.export import predict_files

    try:
        result = predict_files(model, list(images), threads=threads)
    except (ValueError, FileNotFoundError, RuntimeError) as err:
        raise fail(str(err)) from None
    for path, steering, ms in zip(images, result.steering, result.latency_ms):
        print(f"{path}\t{steering:+.5f}\t{ms:.2f} ms")
    if result.latency_ms:
        import numpy as np

        print(f"# {len(result.latency_ms)} frames, latency per frame on {threads} thread(s): "
              f"median {np.median(result.latency_ms):.2f} ms, mean {np.mean(result.latency_ms):.2f} ms")
