#!/bin/bash
# run_fed.sh SCRATCH NAME SEED CACHE [FLAGS...]: fedcdl's DroNet DFL on the Gaia ring, R rounds (env R,
# default 300), memory bus, one thread; FLAGS change one thing (docs/REFERENCE.md section 4).
# Output: SCRATCH/fedruns/NAME-sSEED-rR/ (a fedcdl run directory; summary.json has rmse and mae)
set -euo pipefail
S=$(cd "$1" && pwd); NAME=$2; SEED=$3; CACHE=$4; shift 4; R=${R:-300}
FEDCDL=$(cd "$(dirname "$0")/../.." && pwd); BIN=${FEDCDL_BIN:-$FEDCDL/.venv/bin}
OUT=$S/fedruns/$NAME-s$SEED-r$R
mkdir -p "$S/fedruns"
/usr/bin/time -v -o "$OUT.time.txt" env OMP_NUM_THREADS=1 "$BIN/fedcdl" run --mode dfl --algo plain \
  --model dronet --topology gaia --overlay ring --bus memory --rounds "$R" --batch-size 32 --local-steps 1 \
  --eval-every 50 --checkpoint-every 0 --data "$S/cache/$CACHE" --seed "$SEED" --out "$OUT" "$@" > "$OUT.log" 2>&1
"$BIN/python" -c "import json, sys; s = json.load(open(sys.argv[1])); print(json.dumps({k: s.get(k) for k in ('rmse', 'mae', 'rounds', 'seed', 'wall_s')}))" "$OUT/summary.json"
