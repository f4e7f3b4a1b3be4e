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
