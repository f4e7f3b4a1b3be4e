#!/usr/bin/env bash
# One-variable test of the replay on resume: CC1-s1-pdrm-0 (400 episodes, fixed opponent)
# resumed against the same fixed opponent to 540 episodes, with its replay pools (R1) and
# without (R0).
set -uo pipefail
cd "$(dirname "$0")/../.."
U=${USG:-target/release/usg}; S=runs/exp/CC1-s1-pdrm-0
for v in R1 R0; do
  D=runs/exp/$v-s1-pdrm-0; rm -rf $D; mkdir -p $D
  cp -r $S/{checkpoint.usgc,best.usgc,episodes.csv,validation.csv,tb} $D/
  [ $v = R1 ] && cp $S/replay-*.bin $D/
  start=$(date +%s)
  $U train --algo pdrm-maddpg --scenario 1 --episodes 540 --actors 2 --seed 0 --scripted-ugvs 1 \
    --out $D --config bench/exp/default.toml > $D/train.json 2> $D/train.log
  echo "$v $(( $(date +%s) - start )) s"
  rm -f $D/replay-*.bin
done
