"""The trained model leaves the simulator: the global backbone as TorchScript + safetensors + JSON.

``export_run(run_dir, out)`` writes three files a robot can load without this project:

- ``out`` (``.pt``): TorchScript of the backbone in eval mode (BN running statistics, no
  dropout; no sub-network: only the backbone is the driving model). Input: ``uint8`` tensor
  (B, 1, H, W), grayscale 0..255; output: float32 (B,) steering. Load with ``torch.jit.load``.
- ``out.safetensors``: the same weights as named float32 arrays (parameters and BN buffers).
- ``out.json``: the sidecar: architecture, image size, input layout and normalisation, the
  frame rule for camera images of another size, provenance (run id, RMSE), file hashes.

``predict`` reads image files (grayscale; docs/DESIGN.md's resize-and-crop rule when not HxW) and
returns steering per image with the per-frame latency.
"""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT_VERSION = 1
FRAME_RULE = ("grayscale; if not HxW: resize to 320x240 (W x H), keep the bottom-centred 200x200 "
              "(rows 40-239, cols 60-259), then resize to HxW when H != 200")


def sidecar_path(out: Path) -> Path:
    return out.with_suffix(".json")


def weights_path(out: Path) -> Path:
    return out.with_suffix(".safetensors")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_global_backbone(run_dir: Path) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The run's global backbone in eval mode, and facts about it (model, image size, run)."""
    from safetensors.numpy import load_file

    from fedcdl.runtime.settings import RunConfig
    from fedcdl.learn.learner import init_model, load_state_arrays, model_recipe
    from fedcdl.runtime.rundir import RunDir

    layout = RunDir(Path(run_dir))
    if not layout.global_backbone.exists():
        raise FileNotFoundError(f"{layout.global_backbone}: missing; did the run finish?")
    config = RunConfig.load(layout.config)
    from safetensors import safe_open

    with safe_open(str(layout.global_backbone), framework="numpy") as handle:
        metadata = handle.metadata() or {}
    image_size = int(metadata.get("image_size", 200))
    model = init_model(config.model, image_size, config.seed, model_recipe(config.train))
    load_state_arrays(model, load_file(str(layout.global_backbone)))
    model.eval()
    facts = {"model": config.model, "image_size": image_size, "run_id": config.run_id, "mode": config.mode,
             "algo": config.algo, "input_norm": config.train.input_norm}
    if layout.summary.exists():
        summary = json.loads(layout.summary.read_text())
        facts.update(rmse=summary.get("rmse"), mae=summary.get("mae"))
    return model, facts


def export_run(run_dir: str | Path, out: str | Path) -> dict[str, Path]:
    from safetensors.numpy import save

    from fedcdl.learn.learner import state_arrays
    from fedcdl.runtime.storage import atomic_write_bytes, atomic_write_text

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model, facts = load_global_backbone(Path(run_dir))
    size = facts["image_size"]
    example = torch.zeros(1, 1, size, size, dtype=torch.uint8)
    with torch.no_grad(), warnings.catch_warnings():
        # TorchScript is deprecated in recent torch in favour of torch.export, but it is still the
        # one format that C++ libtorch and every torch >= 1.x on a robot loads with one call.
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.freeze(torch.jit.trace(model, example, check_trace=False))
        scripted.save(str(out))
    arrays = {name: np.ascontiguousarray(v) for name, v in state_arrays(model).items()}
    atomic_write_bytes(weights_path(out), save(arrays, metadata={"model": facts["model"], "image_size": str(size)}))
    sidecar = {
        "format": "fedcdl-steering", "format_version": FORMAT_VERSION,
        "architecture": facts["model"], "image_size": [size, size],
        "input": {"layout": "NCHW", "shape": [None, 1, size, size], "dtype": "uint8", "channels": "grayscale",
                  "normalisation": ("max(0, (x / 255.0 - 0.5) / 0.5)" if facts.get("input_norm") == "reference"
                                    else "x / 255.0") + " (done inside the model: feed raw uint8 pixels)",
                  "frame_rule": FRAME_RULE},
        "output": {"shape": [None], "dtype": "float32", "meaning": "steering (the training labels' units)"},
        "torchscript": out.name, "weights": weights_path(out).name,
        "parameters": int(sum(p.numel() for p in model.parameters())),
        "provenance": facts,
        "sha256": {out.name: _sha256(out), weights_path(out).name: _sha256(weights_path(out))},
    }
    atomic_write_text(sidecar_path(out), json.dumps(sidecar, indent=2) + "\n")
    return {"torchscript": out, "weights": weights_path(out), "sidecar": sidecar_path(out)}


def prepare_frame(gray: np.ndarray, size: int) -> np.ndarray:
    """A grayscale frame as the model's (size, size) uint8 input (docs/DESIGN.md's crop rule if needed)."""
    import cv2

    if gray.shape == (size, size):
        return gray
    from fedcdl.learn.data.loaders import crop_frame

    frame = crop_frame(gray)
    if frame.shape != (size, size):
        frame = cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)
    return frame


def read_image(path: str | Path, size: int) -> np.ndarray:
    import cv2

    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if gray is None:
        raise ValueError(f"{path}: not an image cv2 can read")
    return prepare_frame(gray, size)


@dataclass
class Predictions:
    steering: list[float]
    latency_ms: list[float]  # per frame, batch of one, after one warm-up


def predict_files(model_file: str | Path, images: list[str | Path], threads: int = 1) -> Predictions:
    """Steering for each image with the exported TorchScript model, one frame at a time."""
    torch.set_num_threads(threads)
    model_file = Path(model_file)
    sidecar = json.loads(sidecar_path(model_file).read_text()) if sidecar_path(model_file).exists() else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        model = torch.jit.load(str(model_file))
    model.eval()
    size = int((sidecar.get("image_size") or [None])[0] or 0)
    if not size:  # no sidecar: read the size from the traced graph's example input
        raise ValueError(f"{sidecar_path(model_file)}: missing; it names the model's image size")
    frames = [read_image(path, size) for path in images]
    steering, latency = [], []
    with torch.no_grad():
        if frames:
            model(torch.from_numpy(frames[0][None, None]))  # warm-up (TorchScript profiling run)
        for frame in frames:
            start = time.perf_counter()
            value = model(torch.from_numpy(np.ascontiguousarray(frame[None, None])))
            latency.append((time.perf_counter() - start) * 1e3)
            steering.append(float(value.reshape(-1)[0]))
    return Predictions(steering, latency)
