#!/usr/bin/env bash
# A curriculum trial: train against the fixed scripted evader for E1 episodes (trial
# NAME1), then resume that run, replay pools included, against learning UGVs up to E2
# episodes in all with the opponent mix MIX (trial NAME2). Both stages are tested by
# run.sh as usual and appended to runs/exp/trials.jsonl.
# Usage: bench/exp/curriculum.sh NAME1 NAME2 ALGO SCENARIO SEED E1 E2 MIX [CONFIG] [USG]
# e.g.   bench/exp/curriculum.sh CC1-s1-pdrm-0 CC2-s1-pdrm-0 pdrm-maddpg 1 0 400 800 0.25:0.25
set -euo pipefail
N1=$1; N2=$2; ALGO=$3; SC=$4; SEED=$5; E1=$6; E2=$7; MIX=$8; CONFIG=${9:-}; USG=${10:-${USG:-target/release/usg}}
here=$(dirname "$0")
"$here/run.sh" "$N1" "$ALGO" "$SC" "$SEED" "$E1" 1 "$CONFIG" "$USG"
# The second stage continues a copy of the first (run.sh's `copy:RUN`).
"$here/run.sh" "$N2" "$ALGO" "$SC" "$SEED" "$E2" "$MIX" "$CONFIG" "$USG" "copy:runs/exp/$N1"
