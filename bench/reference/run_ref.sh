#!/bin/bash
# run_ref.sh SCRATCH SEED ROUNDS: the reference's ResNet-8 main branch on the exported set, one thread,
# then eval_ref.py on the last round. Output: SCRATCH/refruns/ref-sSEED-rROUNDS/
set -euo pipefail
S=$(cd "$1" && pwd); SEED=$2; R=$3; HERE=$(cd "$(dirname "$0")" && pwd); OUT=$S/refruns/ref-s$SEED-r$R
mkdir -p "$OUT"
cd "$S/aioz-cdl"
/usr/bin/time -v -o "$OUT/time.txt" env OMP_NUM_THREADS=1 "$S/refvenv/bin/python" -W ignore main.py driving_gazebo \
  --network_name gaia --architecture ring --model ResNet8 --n_rounds "$R" --bz_train 32 --bz_test 32 --device cpu \
  --local_steps 1 --lr 0.001 --log_freq 1000 --seed "$SEED" --save_only --save_logg_path "$OUT" > "$OUT/stdout.txt" 2>&1
"$S/refvenv/bin/python" -W ignore "$HERE/eval_ref.py" "$S" "$OUT" "$R" "$S/cache/imported-val0"
