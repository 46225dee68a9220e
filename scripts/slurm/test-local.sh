#!/usr/bin/env bash
# Run scripts/slurm/train.sbatch under a real, one-node Slurm on this
# machine and check what it promises:
#
#   1. --signal=USR1@90 before the time limit → rank 0 checkpoints → the
#      coordinator exits 3 → the script requeues the job → the requeued job
#      resumes from that checkpoint with the same counters;
#   2. a worker task killed → the job goes on with the others;
#   3. scancel → TERM → a checkpoint → the job ends.
#
# Needs root (it starts munged, slurmctld and slurmd on localhost) and the
# Debian packages slurm-wlm and munge (`apt-get install slurm-wlm munge`).
# Everything lives in a temporary directory and is torn down at the end.
# Not part of CI.
#
#   scripts/slurm/test-local.sh            # builds target/release/navthinker first
set -euo pipefail
cd "$(dirname "$0")/../.."
repo="$PWD"
for c in slurmctld slurmd munged sbatch; do
  command -v "$c" >/dev/null || { echo "missing $c: apt-get install slurm-wlm munge" >&2; exit 2; }
done
[ "$(id -u)" = 0 ] || { echo "run as root (it starts the Slurm daemons)" >&2; exit 2; }
cargo build --release --quiet
bin="$repo/target/release/navthinker"

work="$(mktemp -d /tmp/navthinker-slurm.XXXXXX)"
host="$(hostname -s)"
cpus="$(nproc)"
mem="$(awk '/MemTotal/ {print int($2 / 1024 * 0.8)}' /proc/meminfo)"
mkdir -p "$work"/{state,spool,log,munge,run}
conf="$work/slurm.conf"
cat > "$conf" <<EOF
ClusterName=navthinker-test
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$work/munge/munge.socket
CredType=cred/munge
StateSaveLocation=$work/state
SlurmdSpoolDir=$work/spool
SlurmctldPidFile=$work/slurmctld.pid
SlurmdPidFile=$work/slurmd.pid
SlurmctldLogFile=$work/log/slurmctld.log
SlurmdLogFile=$work/log/slurmd.log
SlurmctldPort=16817
SlurmdPort=16818
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
JobRequeue=1
KillWait=30
InactiveLimit=0
MinJobAge=600
NodeName=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=test Nodes=$host Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE:4
EOF
export SLURM_CONF="$conf"

pids=()
teardown() {
  scancel --quiet --full "${job:-0}" 2>/dev/null || true
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  sleep 1
  pkill -f "$bin" 2>/dev/null || true
  if [ "${KEEP:-0}" = 1 ]; then echo "kept $work"; else rm -rf "$work"; fi
}
trap teardown EXIT

# munge: a key of our own, the daemon on our own socket.
dd if=/dev/urandom bs=1 count=1024 of="$work/munge/munge.key" status=none
chmod 0400 "$work/munge/munge.key"
chown -R munge: "$work/munge" 2>/dev/null || true
munged --force --key-file="$work/munge/munge.key" --socket="$work/munge/munge.socket" \
  --pid-file="$work/munge/munged.pid" --log-file="$work/munge/munged.log" --seed-file="$work/munge/seed"
pids+=("$(cat "$work/munge/munged.pid")")
slurmctld -c -f "$conf" -D >/dev/null 2>&1 &
pids+=($!)
slurmd -f "$conf" -D >/dev/null 2>&1 &
pids+=($!)
for _ in $(seq 60); do
  sinfo -h -o %T 2>/dev/null | grep -q idle && break
  sleep 1
done
sinfo -h -o "%P %T %c" | grep -q idle || { echo "the node did not come up:"; tail -20 "$work/log/slurmctld.log" "$work/log/slurmd.log"; exit 1; }
echo "slurm up: $(sinfo -h -o '%P %D %T %c')"

run="$work/run/r"
log="$work/run/job.log"
fail() { echo "FAIL: $*"; echo "--- job log"; tail -60 "$log"; exit 1; }
wait_for() { # PATTERN SECONDS
  for _ in $(seq "$2"); do grep -q -- "$1" "$log" 2>/dev/null && return 0; sleep 1; done
  fail "no \`$1\` in the job log within $2 s"
}

# A 2-minute limit: Slurm's USR1 comes 90 s before it, 30 s into each run.
job=$(NAVTHINKER_BIN="$bin" NAVTHINKER_PORT=16851 RAYON_NUM_THREADS=1 RUST_LOG=warn,navthinker_coordinator=info \
  NAVTHINKER__TRAIN__UPDATES=100000 NAVTHINKER__TRAIN__EVAL__EVERY=0 NAVTHINKER__TRAIN__CHECKPOINT__EVERY=1000 \
  sbatch --parsable --chdir="$repo" --ntasks=2 --cpus-per-task=1 --time=2 --output="$log" \
  scripts/slurm/train.sbatch configs/smoke.toml "$run")
echo "submitted job $job"

# 1. USR1 → checkpoint → exit 3 → requeue → resume.
wait_for "update 3/" 120
echo "ok: training under Slurm"
# 2. One worker task killed: the other goes on (a new generation of 1).
victim=$(pgrep -f "$bin worker" | head -n 1)
kill -9 "$victim"
wait_for "left:" 30
wait_for "/100000: .*, 1 workers" 60
echo "ok: a killed worker task, the job went on"
wait_for "requeueing $job" 150
ck=$(ls "$run"/checkpoints/ckpt-*.mcap | sort -V | tail -n 1)
echo "ok: USR1 before the time limit: checkpoint $ck, requeued"
wait_for "resuming\|generation 1 (workers ready).*update [1-9]" 180
u=$(basename "$ck" .mcap); u=${u#ckpt-}
grep -q "generation 1 (workers ready): 2 workers, update $u" "$log" || fail "the requeued job did not start at update $u"
echo "ok: the requeued job resumed at update $u"
wait_for "update $((u + 2))/" 120
# 3. scancel → TERM → checkpoint → the end.
before=$(ls "$run"/checkpoints | wc -l)
scancel "$job"
for _ in $(seq 90); do squeue -h -j "$job" 2>/dev/null | grep -q . || break; sleep 1; done
squeue -h -j "$job" 2>/dev/null | grep -q . && fail "the job did not end after scancel"
newest=$(ls "$run"/checkpoints/ckpt-*.mcap | sort -V | tail -n 1)
[ "$newest" != "$ck" ] || fail "no checkpoint after scancel"
echo "ok: scancel → a checkpoint ($newest, $before checkpoint files before), the job ended"
echo "all Slurm checks passed"
