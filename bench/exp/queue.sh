#!/usr/bin/env bash
# Runs the trials listed in runs/exp/queue.txt (one `run.sh` argument list per line), in
# order, each once; lines may be appended while it runs. Marks each done in queue.done.
set -uo pipefail
Q=runs/exp/queue.txt; DONE=runs/exp/queue.done
touch "$Q" "$DONE"
while true; do
  next=$(grep -v -x -F -f "$DONE" "$Q" | grep -v '^#' | grep -v '^$' | head -1 || true)
  [ -z "$next" ] && break
  echo "$(date +%T) start $next"
  # shellcheck disable=SC2086
  bench/exp/run.sh $next || echo "$(date +%T) FAILED $next"
  echo "$next" >> "$DONE"
done
echo "$(date +%T) queue empty"
