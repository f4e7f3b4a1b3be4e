#!/usr/bin/env bash
# The figures of docs/results.md from the trial folders under runs/exp.
set -euo pipefail
U=${USG:-target/release/usg}; E=runs/exp; O=docs/results
fixed="fixed evader, 3 seeds=$E/v-r2-s1-pdrm-0,$E/v-r2-s1-pdrm-1,$E/v-r2-s1-pdrm-2"
l1="learning UGVs (scenario 1)=$E/L-s1-pdrm-0"; l2="learning UGVs (scenario 2)=$E/L-s2-pdrm-0"
paper="paper's 15 inputs, fixed evader=$E/d-r2-s1-pdrm-0"
"$U" curves --group "$fixed" --group "$l1" --group "$l2" --group "$paper" --window 40 \
  --title "PDRM-MADDPG team reward per episode (40-episode mean)" --out $O/pdrm-reward-400.png
"$U" curves --group "$fixed" --group "$l1" --group "$l2" --group "$paper" --file validation.csv \
  --column win_scripted --window 3 --x-step 5000 --x-label "UAV updates" \
  --title "validation win rate against the scripted evader (3-point mean)" --out $O/pdrm-validation-400.png
"$U" curves --group "$l1" --group "$l2" --where opponent=0 --window 15 \
  --title "team reward in the training episodes against the scripted evader (15-episode mean)" \
  --out $O/pdrm-reward-vs-scripted-400.png
# The long run (scenario 1, UGV learner at a quarter rate, resumed from U4-s1-pdrm-0 at 400
# episodes; its validation.csv has one extra row at the resume, 89,951 updates).
long="scenario 1, slower UGV learner=$E/U4L-s1-pdrm-0"
"$U" curves --group "$long" --file validation.csv --column win_scripted --window 3 --x-step 5000 \
  --x-label "UAV updates" --title "long run: validation win rate against the scripted evader (3-point mean)" \
  --out $O/pdrm-long-validation-scripted.png
"$U" curves --group "$long" --file validation.csv --column win_self --window 3 --x-step 5000 \
  --x-label "UAV updates" --title "long run: validation win rate against the current UGVs (3-point mean)" \
  --out $O/pdrm-long-validation-self.png
"$U" curves --group "$long" --window 40 --title "long run: team reward per episode (40-episode mean)" \
  --out $O/pdrm-long-reward.png
"$U" curves --group "$long" --where opponent=0 --window 15 \
  --title "long run: team reward, episodes against the scripted evader (15-episode mean)" \
  --out $O/pdrm-long-reward-vs-scripted.png
