#!/usr/bin/env bash
# The figures of one long run (Figs. 10 and 13 for it): validation win rates against the
# scripted evader and against the current UGVs, the validation team reward against the
# scripted evader, and the training team reward (all opponents; the scripted evader alone).
# Usage: bench/exp/long-figures.sh RUN_DIR LABEL OUT_PREFIX   (e.g. docs/results/s2-long)
# validation.csv gets a row at every `validate_every` UAV updates (its first row's count),
# plus one at each stop or fork (89,377, the end); those are dropped here, so that row k
# sits at (k+1)×validate_every.
set -euo pipefail
U=${USG:-target/release/usg}; RUN=$1; LABEL=$2; P=$3
T=$(mktemp -d); trap 'rm -rf "$T"' EXIT
STEP=$(python3 - "$RUN/validation.csv" "$T/validation.csv" <<'PY'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
step = int(rows[0]["uav_updates"])
w = csv.DictWriter(open(sys.argv[2], "w", newline=""), fieldnames=rows[0].keys())
w.writeheader()
w.writerows(r for r in rows if int(r["uav_updates"]) % step == 0)
print(step)
PY
)
cp "$RUN/episodes.csv" "$T/"
g="$LABEL=$T"
"$U" curves --group "$g" --file validation.csv --column win_scripted --window 3 --x-step "$STEP" \
  --x-label "UAV updates" --title "validation win rate against the scripted evader (3-point mean)" --out "$P-validation-scripted.png"
"$U" curves --group "$g" --file validation.csv --column win_self --window 3 --x-step "$STEP" \
  --x-label "UAV updates" --title "validation win rate against the current UGVs (3-point mean)" --out "$P-validation-self.png"
"$U" curves --group "$g" --file validation.csv --column team_reward_scripted --window 5 --x-step "$STEP" \
  --x-label "UAV updates" --title "validation team reward against the scripted evader (5-point mean)" --out "$P-validation-reward.png"
"$U" curves --group "$g" --window 100 --title "team reward per training episode, all opponents (100-episode mean)" \
  --out "$P-reward.png"
"$U" curves --group "$g" --where opponent=0 --window 50 \
  --title "team reward, training episodes against the scripted evader (50-episode mean)" --out "$P-reward-vs-scripted.png"
