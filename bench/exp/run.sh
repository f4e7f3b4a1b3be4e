#!/usr/bin/env bash
# One training trial of docs/results.md, resumable and extendable: train (or resume) to
# EPISODES, then test
# the final checkpoint and best.usgc on the held-out TEST seeds 0…999 against the scripted
# evader, and the final one against its own final UGVs. Appends one JSON line to
# runs/exp/trials.jsonl.
# Usage: bench/exp/run.sh NAME ALGO SCENARIO SEED EPISODES SCRIPTED_UGVS[:PAST_UGVS[:PAST_UAVS]] [CONFIG] [USG] [INIT_FROM] [EXTRA]
# EXTRA (the 10th argument): more `usg train` flags, comma-separated (`--commander,oracle,--ask-every,5`);
# `-` for none, and for INIT_FROM too when only EXTRA is given.
# (the opponent mix: probabilities of the scripted evader, of a past UGV snapshot and of a
# past UAV snapshot against the current UGVs, per episode; the last needs uav_pool_every)
# INIT_FROM (the 9th argument, or the environment) starts a fresh trial from another run's
# networks (`usg train --init-from`).
# `copy:RUN` as INIT_FROM continues a copy of RUN instead (below).
# A trial of an algorithm with CI (`pdrm-maddpg-ci`, `acs-acl`, `fre-ale`) is also tested with the oracle commander in the loop
# (test-final-scripted-ci.json), and every trial with the oracle asked every 5 s (test-final-scripted-oracle5.json).
set -euo pipefail
NAME=$1; ALGO=$2; SC=$3; SEED=$4; EPISODES=$5; MIX=$6
IFS=: read -r SCRIPTED PAST PAST_UAVS <<< "$MIX"
PAST=${PAST:-0}; PAST_UAVS=${PAST_UAVS:-0}
CONFIG=${7:-}; USG=${8:-${USG:-target/release/usg}}; INIT_FROM=${9:-${INIT_FROM:-}}
[ "$INIT_FROM" = - ] && INIT_FROM=
EXTRA=${10:-}; [ "$EXTRA" = - ] && EXTRA=
extra=(); [ -n "$EXTRA" ] && IFS=, read -r -a extra <<< "$EXTRA"
D=runs/exp/$NAME
mkdir -p "$D"
cfg=(); [ -n "$CONFIG" ] && cfg=(--config "$CONFIG")
# INIT_FROM as `copy:RUN` forks RUN instead: its folder (checkpoint, replay and opponent pools,
# counters, logs) is copied to NAME once, and NAME resumes from it (with this line's CONFIG).
if [ "${INIT_FROM#copy:}" != "$INIT_FROM" ]; then
  SRC=${INIT_FROM#copy:}; INIT_FROM=
  if [ ! -f "$D/checkpoint.usgc" ]; then
    # RUN may still be training in another queue: wait (up to 3 h) for its end.
    for _ in $(seq 360); do [ -f "$SRC/trained" ] && break; sleep 30; done
    [ -f "$SRC/trained" ] || { echo "run.sh: $SRC has not finished training; nothing to copy" >&2; exit 1; }
    cp -a "$SRC/." "$D/"
    # The copy is not trained to this line's EPISODES yet: drop RUN's marker, so that a fork
    # of this fork waits for this line's training, not for RUN's.
    rm -f "$D"/test-*.json "$D"/compare-*.json "$D"/crossplay-*.json "$D/trained"
  fi
fi
init=(); [ -n "$INIT_FROM" ] && [ ! -f "$D/checkpoint.usgc" ] && init=(--init-from "$INIT_FROM")
# Trained already to EPISODES or more: only the tests run again. A larger EPISODES than the
# last training reached extends the trial from its checkpoint.
done_eps=0
if [ -f "$D/trained" ]; then
  done_eps=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["episodes"])' "$D/train.json" 2>/dev/null || echo 0)
fi
if [ "$done_eps" -lt "$EPISODES" ]; then
  start=$(date +%s)
  "$USG" train --algo "$ALGO" --scenario "$SC" --episodes "$EPISODES" --actors 2 --seed "$SEED" \
    --scripted-ugvs "$SCRIPTED" --past-ugvs "$PAST" --past-uavs "$PAST_UAVS" --out "$D" "${cfg[@]}" "${init[@]}" "${extra[@]}" > "$D/train.json" 2>> "$D/train.log"
  echo $(( $(date +%s) - start )) >> "$D/train_seconds"
  touch "$D/trained"
fi
"$USG" eval --uav "$D" --ugv scripted --scenario "$SC" --episodes 1000 --seed 0 --json > "$D/test-final-scripted.json" 2>/dev/null
"$USG" eval --uav "$D/best.usgc" --ugv scripted --scenario "$SC" --episodes 1000 --seed 0 --json > "$D/test-best-scripted.json" 2>/dev/null
"$USG" eval --uav "$D" --ugv "$D" --scenario "$SC" --episodes 1000 --seed 0 --json > "$D/test-final-self.json" 2>/dev/null
# best-both.usgc (the best by the lower of the two validation win rates; runs whose UGVs
# learn, builds that keep it): against the scripted evader and against the final UGVs.
if [ -f "$D/best-both.usgc" ]; then
  "$USG" eval --uav "$D/best-both.usgc" --ugv scripted --scenario "$SC" --episodes 1000 --seed 0 --json > "$D/test-bestboth-scripted.json" 2>/dev/null
  "$USG" eval --uav "$D/best-both.usgc" --ugv "$D" --scenario "$SC" --episodes 1000 --seed 0 --json > "$D/test-bestboth-self.json" 2>/dev/null
fi
# Every trial is also tested with the oracle asked every 5 s, whatever its training: what the
# commander's information alone gives a policy at test.
# (NO_ORACLE5=1 in the environment skips it, when the CPU is short.)
[ -n "${NO_ORACLE5:-}" ] || "$USG" eval --uav "$D" --ugv scripted --scenario "$SC" --episodes 1000 --seed 0 --commander oracle --ask-every 5 --json > "$D/test-final-scripted-oracle5.json" 2>/dev/null
if [ "$ALGO" = pdrm-maddpg-ci ] || [ "$ALGO" = acs-acl ] || [ "$ALGO" = fre-ale ]; then
  "$USG" eval --uav "$D" --ugv scripted --scenario "$SC" --episodes 1000 --seed 0 --commander oracle --json > "$D/test-final-scripted-ci.json" 2>/dev/null
fi
python3 - "$D" "$NAME" "$ALGO" "$SC" "$SEED" "$EPISODES" "$SCRIPTED" "$CONFIG" "$PAST" "$PAST_UAVS" "$EXTRA" <<'PY' >> runs/exp/trials.jsonl
import json, os, sys
d, name, algo, sc, seed, eps, scripted, config, past, past_uavs, extra = sys.argv[1:]
j = lambda f: json.load(open(f"{d}/{f}"))
c = json.load(open(f"{d}/train.json"))
secs = sum(int(x) for x in open(f"{d}/train_seconds").read().split())
out = dict(name=name, algo=algo, scenario=sc, seed=int(seed), episodes=int(eps), scripted_ugvs=float(scripted), past_ugvs=float(past), past_uavs=float(past_uavs),
           config=config, train_s=secs, uav_updates=c["uav_updates"])
if extra:
    out["extra"] = extra
diag = {}
for l in open(f"{d}/train.log", errors="replace"):
    if l.startswith("diagnostics (last values): "):
        for kv in l.split(": ", 1)[1].split(", "):
            k, v = kv.rsplit(" ", 1)
            diag[k] = float(v)
out["diagnostics"] = diag
for k in ["final-scripted", "best-scripted", "final-self", "bestboth-scripted", "bestboth-self"]:
    if k.startswith("bestboth") and not os.path.exists(f"{d}/test-{k}.json"):
        continue
    e = j(f"test-{k}.json")
    out[k] = dict(win=e["win_rate"], ci=e["win_ci"], team_reward=e["mean_team_reward"], lock_times=e["lock_times"],
                  lock_counts=e["lock_counts"], terms=e["mean_reward_terms"])
print(json.dumps(out))
PY
tail -1 runs/exp/trials.jsonl | python3 -c "import json,sys; t=json.load(sys.stdin); print(t['name'], t['train_s'],'s', t['uav_updates'],'upd', 'final %.1f%% best %.1f%% self %.1f%%' % tuple(100*t[k]['win'] for k in ['final-scripted','best-scripted','final-self']))"
