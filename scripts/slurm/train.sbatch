#!/usr/bin/env bash
# NavThinker DD-PPO training on Slurm: the coordinator on the first node,
# one worker per task (srun). Preemption is habitat's: Slurm sends USR1 90 s
# before the time limit (to the workers with --signal=USR1@90, to this script
# with --signal=B:USR1@90; both work): the job checkpoints and requeues
# itself. TERM (scancel) checkpoints and exits. A requeued job resumes from
# the newest checkpoint with the same counters.
#
#   sbatch --nodes 4 --ntasks-per-node 8 scripts/slurm/train.sbatch configs/my.toml runs/my-run
#
# The run directory must be on a filesystem every node sees. The shared
# secret comes from $NAVTHINKER_TOKEN or is generated into the run directory.
# TLS on the gRPC channel: set NAVTHINKER_TLS_CERT and NAVTHINKER_TLS_KEY
# (the coordinator's certificate for the first node) and NAVTHINKER_TLS_CA.
#SBATCH --job-name=navthinker
#SBATCH --signal=USR1@90
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=navthinker-%j.log
set -euo pipefail
config="${1:?usage: sbatch scripts/slurm/train.sbatch CONFIG RUN_DIR}"
run_dir="${2:?usage: sbatch scripts/slurm/train.sbatch CONFIG RUN_DIR}"
bin="${NAVTHINKER_BIN:-target/release/navthinker}"
port="${NAVTHINKER_PORT:-50051}"
mkdir -p "$run_dir"
if [ -z "${NAVTHINKER_TOKEN:-}" ]; then
  [ -s "$run_dir/token" ] || (umask 077; head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$run_dir/token")
  NAVTHINKER_TOKEN="$(cat "$run_dir/token")"
fi
export NAVTHINKER_TOKEN
head_node="$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)"
tls_coord=(); tls_worker=()
if [ -n "${NAVTHINKER_TLS_CERT:-}" ]; then
  tls_coord=(--tls-cert "$NAVTHINKER_TLS_CERT" --tls-key "${NAVTHINKER_TLS_KEY:?NAVTHINKER_TLS_KEY goes with NAVTHINKER_TLS_CERT}")
  tls_worker=(--tls-ca "${NAVTHINKER_TLS_CA:?NAVTHINKER_TLS_CA goes with NAVTHINKER_TLS_CERT}")
fi
workers="${SLURM_NTASKS:-1}"

if ls "$run_dir"/checkpoints/ckpt-*.mcap >/dev/null 2>&1; then
  coord_args=(coordinator --resume "$run_dir")
else
  coord_args=(--config "$config" coordinator --run-dir "$run_dir")
fi
# The coordinator runs in this batch step, on the first node.
"$bin" "${coord_args[@]}" --listen "0.0.0.0:$port" --workers "$workers" "${tls_coord[@]}" &
coord=$!

requeue=0
on_usr1() { requeue=1; kill -USR1 "$coord" 2>/dev/null || true; }
on_term() { kill -TERM "$coord" 2>/dev/null || true; }
trap on_usr1 USR1
trap on_term TERM

# One step per worker: Slurm cancels a whole step when one of its tasks is
# killed (even with --kill-on-bad-exit=0), so a worker that dies must be a
# step of its own for the others to go on.
steps=()
for i in $(seq 0 $((workers - 1))); do
  srun --ntasks=1 --nodes=1 --exact --kill-on-bad-exit=0 --cpus-per-task="${SLURM_CPUS_PER_TASK:-1}" \
    "$bin" worker --coordinator "$head_node:$port" --name "$SLURM_JOB_ID-$i" "${tls_worker[@]}" &
  steps+=($!)
done

# `wait` returns early when a trapped signal arrives: keep waiting for the coordinator.
# Its exit status 3 means "stopped by USR1 after a checkpoint": requeue.
rc=0
while kill -0 "$coord" 2>/dev/null; do wait "$coord" && rc=0 || rc=$?; done
for p in "${steps[@]}"; do wait "$p" || true; done
if [ "$requeue" = 1 ] || [ "$rc" = 3 ]; then
  echo "checkpointed before the time limit: requeueing $SLURM_JOB_ID"
  scontrol requeue "$SLURM_JOB_ID"
fi
