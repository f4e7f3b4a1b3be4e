#!/usr/bin/env bash
# Runs the trials listed in runs/exp/queue.txt, or the file given as the first argument
# (one `run.sh` argument list per line), in order, each once; lines may be appended while
# it runs. Marks each done in runs/exp/queue.done.
# Each trial runs a private copy of run.sh, so editing it does not disturb a running one.
set -uo pipefail
Q=${1:-runs/exp/queue.txt}; DONE=runs/exp/queue.done
touch "$Q" "$DONE"
while true; do
  next=$(grep -v -x -F -f "$DONE" "$Q" | grep -v '^#' | grep -v '^$' | head -1 || true)
  [ -z "$next" ] && break
  echo "$(date +%T) start $next"
  run=$(mktemp); cp bench/exp/run.sh "$run"
  # shellcheck disable=SC2086
  bash "$run" $next || echo "$(date +%T) FAILED $next"
  rm -f "$run"
  echo "$next" >> "$DONE"
done
echo "$(date +%T) queue empty"
