"""Data benchmark: generator frames/s (one core), loader samples/s, vs one training step.

Run:  python bench/bench_data.py [--frames 2000] [--silos 11]
Prints, measured in this one run: scene-generator frames/s at 200x200 on one core
(target >= 1,000; every vehicle of the fleet in turn, so every condition: a vehicle's frames
do not depend on the heterogeneity H, which only deals them), memmap loader samples/s for shuffled batches of 32 converted to float
torch tensors, and the time of one Adam step of a ResNet-8 (DroNet trunk, defined inline)
at batch 32 on 1x200x200 — so the ratio says whether data can keep up with training.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2200, help="frames to render for the generator timing")
    parser.add_argument("--silos", type=int, default=11)
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2
    import numpy as np
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    from fedcdl.learn.data import open_dataset, synthesize
    from fedcdl.learn.data.scenes import SceneRenderer, make_profiles, render_frames
    from fedcdl.learn.data.synth import BATCH_FRAMES

    profiles = make_profiles(args.silos, 0)
    renderers = [SceneRenderer(p, 0, 200) for p in profiles]
    per_profile = max(BATCH_FRAMES, args.frames // args.silos)
    render_frames(profiles[0], renderers[0], np.random.default_rng(0), BATCH_FRAMES)  # warm-up
    started = time.perf_counter()
    count = 0
    for profile, renderer in zip(profiles, renderers):
        rng = np.random.default_rng(profile.silo)
        for _ in range(per_profile // BATCH_FRAMES):
            count += len(render_frames(profile, renderer, rng, BATCH_FRAMES)[1])
    generator_fps = count / (time.perf_counter() - started)

    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        path = synthesize(Path(tmp) / "cache", silos=args.silos, per_silo=200, test_size=220, val_fraction=0.1)
        synth_seconds = time.perf_counter() - started
        ds = open_dataset(path)
        split = ds.union_train()
        started = time.perf_counter()
        samples = 0
        for images, labels in split.batches(32, shuffle=True, seed=0):
            x = torch.from_numpy(images.astype(np.float32) / 255.0)
            y = torch.from_numpy(np.array(labels))
            samples += len(y)
        loader_sps = samples / (time.perf_counter() - started)

    net = resnet8()
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-5)
    x = torch.rand(32, 1, 200, 200)
    y = torch.rand(32)
    for _ in range(2):
        _train_step(net, optimiser, x, y)
    steps = 5
    started = time.perf_counter()
    for _ in range(steps):
        _train_step(net, optimiser, x, y)
    step_s = (time.perf_counter() - started) / steps

    print(f"generator:      {generator_fps:8.0f} frames/s   (200x200, one core, {count} frames; target >= 1000)")
    print(f"synthesize():   {(args.silos * 220 + 220) / synth_seconds:8.0f} frames/s   (cache build incl. the deal, "
          f"writes, hashing)")
    print(f"loader:         {loader_sps:8.0f} samples/s  (memmap, shuffled batch 32 -> float torch tensor)")
    print(f"train step:     {step_s * 1000:8.1f} ms         (ResNet-8, {sum(p.numel() for p in net.parameters()):,} "
          f"params, Adam, batch 32, one thread) = {32 / step_s:.0f} samples/s")
    print(f"ratios:         loader / training = {loader_sps * step_s / 32:.0f}x, "
          f"generator / training = {generator_fps * step_s / 32:.1f}x")
    print("rerun:          python bench/bench_data.py")


def resnet8():
    import torch.nn as nn

    class Block(nn.Module):
        def __init__(self, cin, cout):
            super().__init__()
            self.body = nn.Sequential(nn.BatchNorm2d(cin), nn.ReLU(), nn.Conv2d(cin, cout, 3, 2, 1),
                                      nn.BatchNorm2d(cout), nn.ReLU(), nn.Conv2d(cout, cout, 3, 1, 1))
            self.shortcut = nn.Conv2d(cin, cout, 1, 2)

        def forward(self, x):
            return self.body(x) + self.shortcut(x)

    return nn.Sequential(nn.Conv2d(1, 32, 5, 2, 2), nn.MaxPool2d(3, 2), Block(32, 32), Block(32, 64),
                         Block(64, 128), nn.Flatten(), nn.ReLU(), nn.Dropout(0.5), nn.Linear(6272, 1))


def _train_step(net, optimiser, x, y):
    optimiser.zero_grad()
    loss = ((net(x).squeeze(1) - y) ** 2).mean()
    loss.backward()
    optimiser.step()


if __name__ == "__main__":
    main()
