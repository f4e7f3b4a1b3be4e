#!/usr/bin/env bash
# The runs of docs/results.md. For every (scenario, algorithm, seed): train, then
#  * evaluate every snapshot and the final checkpoint on VALIDATION seeds 500000… against
#    the scripted evader (100 episodes each) and pick the best (model selection);
#  * evaluate the final checkpoint and the selected one on the held-out TEST seeds 0…EVAL-1
#    against the scripted evader, and the final one against its own trained UGVs.
# Usage: bench/results.sh [EPISODES] [EVAL] [USG]   (defaults 200, 1000, target/release/usg)
set -euo pipefail
EPISODES=${1:-200}
EVAL=${2:-1000}
USG=${3:-target/release/usg}
OUT=runs/results
mkdir -p "$OUT"
winrate() { python3 -c "import json,sys;d=json.load(open(sys.argv[1]));print(d['win_rate'], d['mean_team_reward'])" "$1"; }
for s in 1 2; do
  for algo in pdrm-maddpg maddpg; do
    for seed in 0 1 2; do
      d="$OUT/s$s-$algo-$seed"
      if [ ! -f "$d/done" ]; then
        rm -rf "$d"
        start=$(date +%s)
        "$USG" train --algo "$algo" --scenario "$s" --episodes "$EPISODES" --actors 2 \
          --seed "$seed" --scripted-ugvs 0 --out "$d" --config bench/results-learner.toml > "$d.train.json" 2> "$d.train.log"
        echo $(( $(date +%s) - start )) > "$d/train_seconds"
        touch "$d/done"
      fi
      best=""; bestw=-1
      echo "episode,win_rate,team_reward" > "$d/validation.csv"
      k=0
      for f in "$d"/snapshots/*.usgc "$d/checkpoint.usgc"; do
        [ -f "$f.val.json" ] || "$USG" eval --uav "$f" --ugv scripted --scenario "$s" --episodes 100 --seed 500000 --json > "$f.val.json" 2>/dev/null
        read -r w r < <(winrate "$f.val.json")
        k=$((k + 1)); [ "$f" = "$d/checkpoint.usgc" ] || echo "$k,$w,$r" >> "$d/validation.csv"
        if python3 -c "import sys; sys.exit(0 if $w > $bestw else 1)"; then best="$f"; bestw=$w; fi
      done
      echo "$best" > "$d/selected"
      "$USG" eval --uav "$d" --ugv scripted --scenario "$s" --episodes "$EVAL" --seed 0 --json > "$d.eval-scripted.json"
      "$USG" eval --uav "$d" --ugv "$d" --scenario "$s" --episodes "$EVAL" --seed 0 --json > "$d.eval-trained.json"
      "$USG" eval --uav "$best" --ugv scripted --scenario "$s" --episodes "$EVAL" --seed 0 --json > "$d.eval-selected.json"
      echo "$(date +%T) $d $(cat "$d/train_seconds") s: final vs scripted $(winrate "$d.eval-scripted.json"), vs trained $(winrate "$d.eval-trained.json"), selected $(basename "$best") vs scripted $(winrate "$d.eval-selected.json")"
    done
  done
done
