#!/usr/bin/env bash
# Trains every (scenario, algorithm, seed) of docs/results.md, then evaluates each on
# held-out seeds 0..EVAL-1 against the scripted evader and against its own trained UGVs.
# Usage: bench/results.sh [EPISODES] [EVAL] [USG]   (defaults 300, 1000, target/release/usg)
set -euo pipefail
EPISODES=${1:-300}
EVAL=${2:-1000}
USG=${3:-target/release/usg}
OUT=runs/results
mkdir -p "$OUT"
for s in 1 2; do
  for algo in pdrm-maddpg maddpg; do
    for seed in 0 1 2; do
      d="$OUT/s$s-$algo-$seed"
      if [ ! -f "$d/done" ]; then
        start=$(date +%s)
        "$USG" train --algo "$algo" --scenario "$s" --episodes "$EPISODES" --actors 2 \
          --seed "$seed" --out "$d" > "$d.train.json" 2> "$d.train.log"
        echo $(( $(date +%s) - start )) > "$d/train_seconds"
        touch "$d/done"
      fi
      "$USG" eval --uav "$d" --ugv scripted --scenario "$s" --episodes "$EVAL" --seed 0 --json > "$d.eval-scripted.json"
      "$USG" eval --uav "$d" --ugv "$d" --scenario "$s" --episodes "$EVAL" --seed 0 --json > "$d.eval-trained.json"
      echo "$(date +%T) $d $(cat "$d/train_seconds") s: $(python3 -c "import json;a=json.load(open('$d.eval-scripted.json'));b=json.load(open('$d.eval-trained.json'));print(f\"vs scripted {a['win_rate']*100:.1f}%, vs trained UGVs {b['win_rate']*100:.1f}%\")")"
    done
  done
done
