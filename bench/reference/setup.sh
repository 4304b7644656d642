#!/bin/bash
# setup.sh SCRATCH [CDL_REPO]: the reference code (aioz-ai/CDL, snapshot f082079) in SCRATCH/aioz-cdl,
# edited to run on a CPU with torch 2.13, plus three switches of ours (docs/REFERENCE.md section 1),
# its venv, the exported synthetic Gaia set and the ring. Nothing of the reference enters this repo.
# CDL_REPO: a clone URL or path (default https://github.com/aioz-ai/CDL).
set -euo pipefail
S=$(mkdir -p "$1" && cd "$1" && pwd); REPO=${2:-https://github.com/aioz-ai/CDL}
HERE=$(cd "$(dirname "$0")" && pwd); FEDCDL=$(cd "$HERE/../.." && pwd)
PY=${PYTHON:-$FEDCDL/.venv/bin/python}
SITE=$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')

[ -d "$S/aioz-cdl" ] || git clone -q "$REPO" "$S/aioz-cdl"
cd "$S/aioz-cdl"
git checkout -q f082079 2>/dev/null || echo "note: snapshot f082079 not found, using $(git rev-parse --short HEAD)"
git checkout -q -- .   # idempotent: start from the snapshot's files
# the CPU edits
sed -i "s/torch.device('cuda:0')/torch.device('cpu')/" models/driving/CDL_FADNet.py
sed -i "s/, squared = False)/)/; s/batch_acc = acc.item()/batch_acc = float(acc)/; s/epoch_rmse += rmse.item()/epoch_rmse += float(rmse)/; s/epoch_mae += mae.item()/epoch_mae += float(mae)/" models/driving/CDL_FADNet.py
sed -i '/^import torchvision.transforms as transforms$/d; /^transformations = transforms.Compose/d' loaders/driving.py loaders/complex_driving.py
sed -i '/self.transform = transforms.Compose(\[/,/\])/d' loaders/driving.py
sed -i '/^import cvxpy as cp$/d; s/from_numpy_matrix(/from_numpy_array(/; s/import mean_absolute_error, mean_squared_error$/import mean_absolute_error, root_mean_squared_error/; s/metric = \[mean_squared_error,/metric = [root_mean_squared_error,/' utils/utils.py
sed -i 's/from_numpy_matrix(/from_numpy_array(/' graph_utils/utils/utils.py graph_utils/utils/evaluate_throughput.py
# the switches: --model ResNet8, --seed S, --save_only
cp "$HERE/resnet8_switch.py" models/driving/resnet8_switch.py
"$PY" "$HERE/switches.py" .

# its venv: fedcdl's torch through a .pth file, plus what the reference imports
if [ ! -x "$S/refvenv/bin/python" ]; then
  "$PY" -m venv "$S/refvenv"
  RSITE=$("$S/refvenv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
  echo "$SITE" > "$RSITE/zz_fedcdl_venv.pth"
  "$S/refvenv/bin/pip" install -q scikit-learn tqdm tensorboard
fi

# the data: a built-in synthetic Gaia set at 200x200, exported in the AIOZ layout, imported back twice
FED="$(dirname "$PY")/fedcdl"
cd "$FEDCDL"
[ -f "$S/cache/synth-gaia600/manifest.json" ] || $FED data synth --out "$S/cache/synth-gaia600" --preset gaia --per-silo 600 --val-fraction 0 --test-size 1500 --seed 0
[ -d "$S/aioz-export/synthetic" ] || $FED data export "$S/cache/synth-gaia600" --format aioz --out "$S/aioz-export"
[ -f "$S/cache/imported-val10/manifest.json" ] || $FED data import --format aioz --root "$S/aioz-export" --network gaia --out "$S/cache/imported-val10"
[ -f "$S/cache/imported-val0/manifest.json" ] || $FED data import --format aioz --root "$S/aioz-export" --network gaia --val-fraction 0 --out "$S/cache/imported-val0"
mkdir -p "$S/aioz-cdl/data" "$S/aioz-cdl/graph_utils/results/gaia/driving_gazebo"
ln -sfn "$S/aioz-export/synthetic" "$S/aioz-cdl/data/driving_gazebo"   # <experiment>/<network>/{train,test}
ln -sfn "$S/aioz-export/synthetic" "$S/aioz-cdl/data/synthetic"        # file_names are relative to data/
"$PY" "$HERE/make_ring_gml.py" "$S/aioz-cdl/graph_utils/results/gaia/driving_gazebo/ring.gml"
"$S/refvenv/bin/python" "$HERE/check_same_function.py" "$S" "$S/cache/imported-val0"
echo "ready: $S (run_ref.sh / run_fed.sh next)"
