#!/usr/bin/env bash
# The results campaign: the published experiment files at their published scale, seed by seed
# (a campaign cut short leaves every row of a file with the same seeds), in the order below
# (the tuning grid first, its choice written into the methods file, then the headline methods
# table), two `fedcdl table` processes on each file and seed (`--jobs 2`: they share its rows
# through lock files), at the lowest CPU priority so the machine stays usable. Resumable:
# finished rows are kept and skipped.
# Progress: results/campaign.log.
#
#   nohup bash experiments/campaign.sh > /dev/null 2>&1 &
set -u
cd "$(dirname "$0")/.."
FEDCDL=${FEDCDL:-.venv/bin/fedcdl}
NICE=${NICE:-nice -n 19}
LOG=results/campaign.log
mkdir -p results
say() { echo "$(date -u +%FT%TZ) $*" >> "$LOG"; }
pass() {  # FILE SEED: the file's rows at that seed, two table processes sharing them out (--jobs 2)
    local file=experiments/$1.toml seed=$2
    [ -f "$file" ] || { say "skip $file (no such file)"; return; }
    say "start $file seed $seed"
    $NICE "$FEDCDL" table "$file" --scale small --seeds "$seed" --jobs 2 >> "results/campaign-$1.out" 2>&1
    say "done  $file seed $seed (exit $?; $(ls results/"$1"/small/*/summary.json 2>/dev/null | wc -l) runs of $1 finished)"
}
tune() {  # FILE: write the tuning file's choice (validation frames only) into the file it tunes
    say "tune experiments/$1.toml"
    $NICE "$FEDCDL" table "experiments/$1.toml" --scale small --report-only --tune >> "results/campaign-$1.out" 2>&1
    say "tuned experiments/$1.toml (exit $?)"
}
say "campaign starts (pid $$)"
QUEUE=${QUEUE:-"tuning:0 tuning:1 tune:tuning methods:0 methods:1 methods:2 cdl_dose:0 cdl_dose:1 methods:3
methods:4 cdl_dose:2 cdl_dose:3 cdl_dose:4 cdl_dose:5 cdl_dose:6 cdl_dose:7 dial:0 dial:1 dial:2 dial:3 dial:4
iid:0 backbones:0 iid:1 backbones:1 iid:2 backbones:2 noniid:0 noniid:1 noniid:2 topologies:0 topologies:1
topologies:2 noniid_methods:0 noniid_methods:1 noniid_methods:2"}
for item in $QUEUE; do
    case $item in
        tune:*) tune "${item#tune:}" ;;
        *) pass "${item%%:*}" "${item##*:}" ;;
    esac
done
say "campaign ends"
