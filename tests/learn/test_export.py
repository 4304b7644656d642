"""`fedcdl export` / `predict`: the global backbone leaves the simulator as TorchScript that
torch.jit.load alone runs, with the same predictions. TEST DATA ONLY: random frames."""

from __future__ import annotations

import json

import cv2
import numpy as np
import torch

from fedcdl.launch.engine import run_cll
from fedcdl.learn.export import export_run, load_global_backbone, predict_files, prepare_frame
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import RunConfig, TrainConfig
from fedcdl.learn.evaluate import predict


def _finished_run(tmp_path, toy_dataset, model="dronet", algo="cdl"):
    ds = toy_dataset(silos=3, per_silo=12, size=32, test=8)
    config = RunConfig(run_id="exp", mode="cll", algo=algo, model=model, silos=3, rounds=2,
                       train=TrainConfig(batch_size=4)).validate()
    run_dir = RunDir(tmp_path / "run").create()
    config.save(run_dir.config)
    run_cll(config, run_dir, dataset=ds)
    return run_dir, ds


def test_torchscript_export_reproduces_the_models_predictions(tmp_path, toy_dataset):
    run_dir, ds = _finished_run(tmp_path, toy_dataset)
    paths = export_run(run_dir.root, tmp_path / "model.pt")
    model, facts = load_global_backbone(run_dir.root)
    expected = predict(model, ds.test().images)
    loaded = torch.jit.load(str(paths["torchscript"]))  # no fedcdl import needed to run this
    with torch.no_grad():
        got = loaded(torch.from_numpy(np.ascontiguousarray(ds.test().images))).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    sidecar = json.loads(paths["sidecar"].read_text())
    assert sidecar["architecture"] == "dronet" and sidecar["image_size"] == [32, 32]
    assert sidecar["input"]["dtype"] == "uint8" and "255" in sidecar["input"]["normalisation"]
    assert sidecar["parameters"] == sum(p.numel() for p in model.parameters())  # the backbone only
    from safetensors.numpy import load_file

    weights = load_file(str(paths["weights"]))
    assert not any(name.startswith("sub") for name in weights)
    assert set(weights) == set(k for k, v in model.state_dict().items() if v.is_floating_point())


def test_predict_reads_images_and_applies_the_crop_rule(tmp_path, toy_dataset):
    run_dir, ds = _finished_run(tmp_path, toy_dataset, algo="plain")
    paths = export_run(run_dir.root, tmp_path / "model.pt")
    frame = ds.test().images[0, 0]
    exact = tmp_path / "exact.png"
    cv2.imwrite(str(exact), frame)
    camera = tmp_path / "camera.png"
    cv2.imwrite(str(camera), np.random.default_rng(0).integers(0, 256, (480, 640), dtype=np.uint8))
    result = predict_files(paths["torchscript"], [exact, camera])
    model, _ = load_global_backbone(run_dir.root)
    # the exact frame passes through unchanged: the traced model's value is the eager one's
    # (TorchScript may fuse ops after its profiling run: equal to float rounding, not bit for bit)
    np.testing.assert_allclose(result.steering[0], predict(model, frame[None, None])[0], rtol=1e-5, atol=1e-6)
    assert len(result.steering) == 2 and all(np.isfinite(result.steering))
    assert all(ms > 0 for ms in result.latency_ms)
    # the camera frame went through the rule written out by hand (docs/DESIGN.md): resized to
    # 320x240, rows 40-239 and cols 60-259 kept, then down to the model's input size
    size = frame.shape[0]
    camera_pixels = cv2.imread(str(camera), cv2.IMREAD_GRAYSCALE)
    by_hand = cv2.resize(cv2.resize(camera_pixels, (320, 240), interpolation=cv2.INTER_AREA)[40:240, 60:260],
                         (size, size), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(prepare_frame(camera_pixels, size), by_hand)
    np.testing.assert_allclose(result.steering[1], predict(model, by_hand[None, None])[0], rtol=1e-5, atol=1e-6)
    # on a 320x240 frame the rule is the crop alone: exactly the window's pixels, nothing else
    marked = np.random.default_rng(1).integers(0, 256, (240, 320), dtype=np.uint8)
    np.testing.assert_array_equal(prepare_frame(marked, 200), marked[40:240, 60:260])
