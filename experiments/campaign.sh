#!/usr/bin/env bash
# The results campaign: the published experiment files at their published scale, seed by seed
# (a campaign cut short leaves every row of a file with the same seeds), in the order below
# (the headline methods table first), two `fedcdl table` processes at a time on each file and
# seed (they share its rows through lock files). Resumable: finished rows are kept and skipped.
# Progress: results/campaign.log.
#
#   nohup bash experiments/campaign.sh > /dev/null 2>&1 &
set -u
cd "$(dirname "$0")/.."
FEDCDL=${FEDCDL:-.venv/bin/fedcdl}
LOG=results/campaign.log
mkdir -p results
say() { echo "$(date -u +%FT%TZ) $*" >> "$LOG"; }
pass() {  # FILE SEED: two processes on one file and seed, until both are done
    local file=experiments/$1.toml seed=$2
    [ -f "$file" ] || { say "skip $file (no such file)"; return; }
    say "start $file seed $seed"
    "$FEDCDL" table "$file" --scale small --seeds "$seed" >> "results/campaign-$1.out" 2>&1 &
    local a=$!
    sleep 20
    "$FEDCDL" table "$file" --scale small --seeds "$seed" >> "results/campaign-$1.out" 2>&1 &
    local b=$!
    wait $a; local ra=$?
    wait $b; local rb=$?
    say "done  $file seed $seed (exit $ra $rb; $(ls results/"$1"/small/*/summary.json 2>/dev/null | wc -l) runs of $1 finished)"
}
say "campaign starts (pid $$)"
QUEUE=${QUEUE:-"methods:0 cdl_dose:0 methods:1 cdl_dose:1 methods:2 cdl_dose:2 dial:0 methods:3 cdl_dose:3 dial:1
methods:4 cdl_dose:4 dial:2 cdl_dose:5 dial:3 cdl_dose:6 dial:4 cdl_dose:7 tuning:0 tuning:1"}
for item in $QUEUE; do
    pass "${item%%:*}" "${item##*:}"
done
say "campaign ends"
