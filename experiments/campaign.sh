#!/usr/bin/env bash
# The results campaign: every published experiment file at its published scale, seed by seed
# (so a campaign cut short leaves every row with the same seeds), two `fedcdl table` processes
# at a time on each file (they share its rows through lock files). Resumable: finished rows
# are kept and skipped. Progress: results/campaign.log.
#
#   nohup bash experiments/campaign.sh > /dev/null 2>&1 &
set -u
cd "$(dirname "$0")/.."
FEDCDL=${FEDCDL:-.venv/bin/fedcdl}
LOG=results/campaign.log
mkdir -p results
say() { echo "$(date -u +%FT%TZ) $*" >> "$LOG"; }
pass() {  # FILE SEED: two processes on one file and seed, until both are done
    local file=$1 seed=$2
    [ -f "$file" ] || { say "skip $file (no such file)"; return; }
    say "start $file seed $seed"
    "$FEDCDL" table "$file" --scale small --seeds "$seed" >> "results/campaign-$(basename "$file" .toml).out" 2>&1 &
    local a=$!
    sleep 20
    "$FEDCDL" table "$file" --scale small --seeds "$seed" >> "results/campaign-$(basename "$file" .toml).out" 2>&1 &
    local b=$!
    wait $a; local ra=$?
    wait $b; local rb=$?
    say "done  $file seed $seed (exit $ra $rb; finished runs: $(ls results/*/small/*-s"$seed"/summary.json 2>/dev/null | wc -l) with seed $seed)"
}
say "campaign starts (pid $$)"
for seed in 0 1 2 3 4 5 6 7; do
    pass experiments/cdl_dose.toml "$seed"
    if [ "$seed" -lt 5 ]; then
        pass experiments/methods.toml "$seed"
        pass experiments/dial.toml "$seed"
    fi
    if [ "$seed" -eq 1 ]; then pass experiments/tuning.toml 0; fi
done
pass experiments/tuning.toml 1
say "campaign ends"
