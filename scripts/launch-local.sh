#!/usr/bin/env bash
# Start a coordinator and N workers by hand on this machine (what
# `navthinker train` does for you), e.g. to watch each process's log.
#
#   scripts/launch-local.sh N [--config FILE ...] [coordinator options ...]
#
# Logs go to <run dir>/logs/. Ctrl-C stops the job: the coordinator tells
# the workers to stop, rank 0 writes a checkpoint, everyone exits.
set -euo pipefail
n="${1:?usage: scripts/launch-local.sh N [--config FILE ...] [coordinator options]}"
shift
bin="${NAVTHINKER_BIN:-target/release/navthinker}"
[ -x "$bin" ] || cargo build --release
run_dir=""
prev=""
for a in "$@"; do
  if [ "$prev" = "--run-dir" ] || [ "$prev" = "--resume" ]; then run_dir="$a"; fi
  prev="$a"
done
logs="${run_dir:-runs}/logs"
mkdir -p "$logs"
threads=$(( $(nproc) / n )); [ "$threads" -ge 1 ] || threads=1
# One token for this job, in the environment of its processes (not on their command lines).
if [ -z "${NAVTHINKER_TOKEN:-}" ]; then
  NAVTHINKER_TOKEN="$(head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n')"
fi
export NAVTHINKER_TOKEN

# The coordinator prints "coordinator listening on ADDR" first.
coproc COORD { exec "$bin" coordinator --listen 127.0.0.1:0 --workers "$n" "$@" 2>"$logs/coordinator.log"; }
coord_pid=$COORD_PID
read -r line <&"${COORD[0]}"
addr="${line#coordinator listening on }"
echo "coordinator $coord_pid at $addr (log: $logs/coordinator.log)"
pids=()
for i in $(seq 0 $((n - 1))); do
  RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-$threads}" OMP_NUM_THREADS="${OMP_NUM_THREADS:-$threads}" "$bin" worker --coordinator "$addr" --name "worker-$i" 2>"$logs/worker-$i.log" &
  pids+=($!)
  echo "worker-$i ${pids[-1]} (log: $logs/worker-$i.log)"
done
trap 'kill -TERM "$coord_pid" 2>/dev/null || true' INT TERM
# The coordinator's outcome (its remaining stdout).
cat <&"${COORD[0]}" || true
wait "$coord_pid" || status=$?
wait "${pids[@]}" 2>/dev/null || true
exit "${status:-0}"
