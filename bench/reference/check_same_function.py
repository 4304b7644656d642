"""fedcdl's DroNet built with REFERENCE_RECIPE computes the reference's ResNet-8: the reference's
initial weights (seed 1234) loaded into DroNet give the same eval-mode outputs on 64 test frames.
usage (the reference venv's python): check_same_function.py SCRATCH CACHE"""
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, os.path.join(sys.argv[1], "aioz-cdl"))
from fedcdl.learn.data.cache import open_dataset              # noqa: E402
from fedcdl.learn.learner import init_model                    # noqa: E402
from fedcdl.learn.models.dronet import REFERENCE_RECIPE       # noqa: E402
from models.driving.resnet8_switch import ResNet8      # noqa: E402

torch.manual_seed(1234)
ref = ResNet8().eval()
ours = init_model("dronet", 200, 0, REFERENCE_RECIPE).eval()
rename = {"conv1": "stem", "fc": "head"}
for k in (1, 2, 3):
    rename.update({f"res_block{k}.batch_norm": f"stage{k}.bn1", f"res_block{k}.conv2d": f"stage{k}.conv1",
                   f"res_block{k}.batch_norm_1": f"stage{k}.bn2", f"res_block{k}.conv2d_2": f"stage{k}.conv2",
                   f"conv{k + 1}": f"stage{k}.shortcut"})
state = {}
for name, value in ref.state_dict().items():
    module, leaf = name.rsplit(".", 1)
    state[f"{rename[module]}.{leaf}"] = value
ours.load_state_dict(state, strict=True)
x = np.ascontiguousarray(open_dataset(sys.argv[2]).test().images[:64])
with torch.no_grad():
    a = ref.infer(torch.from_numpy(x.astype(np.float32))).squeeze(-1)
    b = ours(torch.from_numpy(x))
diff = float((a - b).abs().max())
print(json.dumps({"max_abs_diff": diff, "max_abs_output": float(a.abs().max())}))
if not diff < 1e-6:
    raise SystemExit(f"DroNet with REFERENCE_RECIPE differs from the reference's ResNet-8 by {diff}")
