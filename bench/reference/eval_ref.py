"""Score a reference run as fedcdl's DFL observer scores its own: the mean of the silos' saved
models (parameters and BN running statistics averaged), eval mode, pooled unrounded RMSE / MAE
over the cache's test frames. Checks first that the reference's loader sees the cache's pixels.
usage (the reference venv's python): eval_ref.py SCRATCH RUN_DIR ROUND CACHE -> RUN_DIR/eval_round_R.json"""
import glob
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

scratch, run, rnd, cache = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
REF = os.path.join(scratch, "aioz-cdl")
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, REF)
from fedcdl.learn.data.cache import open_dataset                   # noqa: E402
from loaders.complex_driving import load_img               # noqa: E402
from models.driving.resnet8_switch import ResNet8          # noqa: E402

dataset = open_dataset(cache)
test = dataset.test()
x, y = test.images, test.labels.astype(np.float64)
n_test = len(y)
names = np.load(os.path.join(REF, "data", "driving_gazebo", "gaia", "test", "test.npz"))["file_names"]
for k in list(range(16)) + list(range(n_test - 16, n_test)):
    img = load_img(os.path.join(REF, "data", str(names[k])), True, (320, 240), (200, 200))
    if not np.array_equal(img, x[k].astype(np.float32)):
        raise SystemExit(f"test frame {k}: the reference's loader reads other pixels than {cache}")

paths = sorted(glob.glob(os.path.join(run, f"round_{rnd}", "model_silo_*.pth")))
if len(paths) != dataset.num_silos:
    raise SystemExit(f"{run}/round_{rnd}: expected {dataset.num_silos} silo models (the cache's silos), "
                     f"found {len(paths)}")
states = [torch.load(p, map_location="cpu", weights_only=True)["model_state"] for p in paths]
mean = {k: (sum(s[k].double() for s in states) / len(states)).to(states[0][k].dtype)
        if states[0][k].is_floating_point() else states[0][k] for k in states[0]}
net = ResNet8()
net.load_state_dict(mean)
net.eval()
with torch.no_grad():
    p = np.concatenate([net.infer(torch.from_numpy(x[i:i + 100].astype(np.float32))).squeeze(-1).double().numpy()
                        for i in range(0, n_test, 100)])
out = {"round": rnd, "rmse": float(np.sqrt(np.mean((p - y) ** 2))), "mae": float(np.mean(np.abs(p - y))),
       "n_test": int(n_test), "silos": len(paths)}
tmp = os.path.join(run, f".eval_round_{rnd}.json.tmp")
with open(tmp, "w") as f:
    json.dump(out, f, indent=1)
os.replace(tmp, os.path.join(run, f"eval_round_{rnd}.json"))
print(json.dumps(out))
