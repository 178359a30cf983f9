#!/usr/bin/env bash
# scripts/slurm_grid.sh OUT — a gridlight run whose workers are a Slurm job array, on this machine.
#
# As root on Debian 12: installs Slurm and MUNGE (and gridlight's own packages), writes a one-node
# Slurm configuration for this machine (its cores and memory) under OUT — the machine's /etc/slurm and
# /etc/munge are left as they are: the daemons run on OUT's configuration, key, sockets and ports —,
# starts munged, slurmctld and slurmd, serves a run (builtin Cornell box, MQS, a deadline of about
# 60 s, a token file) and submits the workers as `sbatch --array`, one task per worker, the way
# docs/deploy.md says. Mid-run it preempts part of the grid as a cluster does (`scancel` of one array
# task, `scontrol requeue` of another), then checks the outputs from the EXRs (`gridlight-master
# check`: every frame, spp sum = samples_accepted, no pixel above the passes handed out). Last line on
# stdout, one JSON object: workers_submitted, workers_preempted, workers_seen, samples_accepted,
# samples_lost, overshoot_s, ok. Every daemon it started is stopped on the way out, however it ends.
#
# GRIDLIGHT_BIN: where gridlight-master and gridlight-worker are (default: the checkout's
# target/release, built with `cargo build --release --locked --bins` when missing).
set -euo pipefail

if [ $# -ne 1 ]; then
  echo "usage: $0 OUT" >&2
  exit 2
fi
if [ "$(id -u)" -ne 0 ]; then
  echo "slurm_grid.sh: run as root (it installs packages and starts slurmd/slurmctld as SlurmUser=root)" >&2
  exit 2
fi
ROOT=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$1"
OUT=$(cd "$1" && pwd)
BIN=${GRIDLIGHT_BIN:-$ROOT/target/release}
WORKERS=4
DEADLINE_S=60
log() { echo "slurm_grid: $*" >&2; }

# --- packages ---------------------------------------------------------------------------------------
export DEBIAN_FRONTEND=noninteractive
# python3 picks free ports and writes the last line's JSON.
if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v munged >/dev/null \
  || ! command -v python3 >/dev/null; then
  log "installing slurm-wlm, munge and python3"
  apt-get update -q >&2
  apt-get install -y -q slurm-wlm munge python3 >&2
fi
bash "$ROOT/scripts/setup.sh" >&2
if [ ! -x "$BIN/gridlight-master" ] || [ ! -x "$BIN/gridlight-worker" ]; then
  log "building gridlight (cargo build --release --locked --bins)"
  (cd "$ROOT" && cargo build --release --locked --bins >&2)
fi

# --- private state: nothing of the machine's own configuration is touched -------------------------
S="$OUT/slurm"
M="$OUT/munge"
rm -rf "$S" "$M" "$OUT/run" "$OUT/logs"
mkdir -p "$S"/{state,spool,log,run} "$M"/{etc,run,log,lib} "$OUT/logs" "$OUT/cache"
PIDS=()
cleanup() {
  local p
  set +e
  for p in "${PIDS[@]}"; do kill "$p" 2>/dev/null; done
  [ -n "${JOB:-}" ] && SLURM_CONF="$S/slurm.conf" scancel "$JOB" 2>/dev/null
  for f in "$S/run/slurmd.pid" "$S/run/slurmctld.pid" "$M/run/munged.pid"; do
    [ -s "$f" ] && kill "$(cat "$f")" 2>/dev/null
  done
  sleep 1
  for p in "${PIDS[@]}"; do kill -9 "$p" 2>/dev/null; done
  for f in "$S/run/slurmd.pid" "$S/run/slurmctld.pid" "$M/run/munged.pid"; do
    [ -s "$f" ] && kill -9 "$(cat "$f")" 2>/dev/null
  done
  # The array's workers, should any outlive slurmd.
  pkill -f "gridlight-worker connect --master http://127.0.0.1:${PORT:-0}" 2>/dev/null
  return 0
}
trap cleanup EXIT

free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }

# munged runs as user munge, with its key, socket, log and state in OUT, owned by munge.
dd if=/dev/urandom of="$M/etc/munge.key" bs=1 count=1024 status=none
chown -R munge:munge "$M"
chmod 700 "$M/etc" "$M/lib" "$M/log"
chmod 755 "$M" "$M/run"
chmod 400 "$M/etc/munge.key"
SOCK="$M/run/munge.socket.2"
runuser -u munge -- /usr/sbin/munged --key-file="$M/etc/munge.key" --socket="$SOCK" \
  --pid-file="$M/run/munged.pid" --log-file="$M/log/munged.log" --seed-file="$M/lib/munged.seed"
for _ in $(seq 50); do [ -S "$SOCK" ] && break; sleep 0.1; done
[ -S "$SOCK" ] || { log "munged did not start (see $M/log/munged.log)"; exit 1; }

# One node: this machine's cores and memory (a little kept back for the daemons and the master).
NODE=$(hostname -s)
CPUS=$(nproc)
MEM_MB=$(awk '/MemTotal/ { printf "%d", $2 / 1024 * 0.9 }' /proc/meminfo)
CTLD_PORT=$(free_port)
SLURMD_PORT=$(free_port)
cat > "$S/slurm.conf" <<EOF
# Written by scripts/slurm_grid.sh for one run; the machine's /etc/slurm is not used.
ClusterName=gridlight
SlurmctldHost=$NODE
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$SOCK
StateSaveLocation=$S/state
SlurmdSpoolDir=$S/spool
SlurmctldPidFile=$S/run/slurmctld.pid
SlurmdPidFile=$S/run/slurmd.pid
SlurmctldLogFile=$S/log/slurmctld.log
SlurmdLogFile=$S/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
MpiDefault=none
JobRequeue=1
SchedulerType=sched/backfill
SchedulerParameters=bf_interval=1,sched_interval=1
InactiveLimit=0
KillWait=5
NodeName=$NODE CPUs=$CPUS RealMemory=$MEM_MB State=UNKNOWN
PartitionName=gridlight Nodes=$NODE Default=YES MaxTime=INFINITE State=UP
EOF
export SLURM_CONF="$S/slurm.conf"
# -f on the command line too: the daemons are then recognisably this run's.
/usr/sbin/slurmctld -i -f "$S/slurm.conf"
/usr/sbin/slurmd -f "$S/slurm.conf"
for _ in $(seq 100); do
  sinfo -h -o %t 2>/dev/null | grep -Eq '^(idle|mix|alloc)' && break
  sleep 0.2
done
sinfo -h -o %t | grep -Eq '^(idle|mix|alloc)' || {
  log "the node did not come up: $(sinfo 2>&1 | tail -1) (see $S/log)"
  exit 1
}
log "slurm up: node $NODE, $CPUS CPUs, ${MEM_MB} MB"

# --- the run ----------------------------------------------------------------------------------------
head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$OUT/token"
chmod 600 "$OUT/token"
PORT=$(free_port)
"$BIN/gridlight-master" serve --scene builtin:cornell --frames 0..24 --width 64 --height 48 \
  --method mqs --deadline "${DEADLINE_S}s" --listen "127.0.0.1:$PORT" --token-file "$OUT/token" \
  --out "$OUT/run" 2> "$OUT/logs/master.log" &
MASTER=$!
PIDS+=("$MASTER")

# The array job, as docs/deploy.md gives it: one task per worker, requeued if preempted.
cat > "$OUT/gridlight-worker.sbatch" <<EOF
#!/bin/sh
#SBATCH --job-name=gridlight-worker
#SBATCH --array=0-$((WORKERS - 1))
#SBATCH --cpus-per-task=1
#SBATCH --mem=1G
#SBATCH --requeue
#SBATCH --time=$(( DEADLINE_S / 60 + 5 ))
#SBATCH --output=$OUT/logs/worker-%A_%a.out
exec "$BIN/gridlight-worker" connect --master http://127.0.0.1:$PORT --token-file "$OUT/token" \\
  --name "slurm-\${SLURM_ARRAY_JOB_ID}_\${SLURM_ARRAY_TASK_ID}-\${SLURM_RESTART_COUNT:-0}" \\
  --cache "$OUT/cache" --report "$OUT/logs/worker-\${SLURM_ARRAY_TASK_ID}-\${SLURM_RESTART_COUNT:-0}.json"
EOF
JOB=$(sbatch --parsable "$OUT/gridlight-worker.sbatch")
JOB=${JOB%%;*}
log "submitted array job $JOB ($WORKERS tasks)"

# Mid-run, the cluster takes part of the grid back: one task cancelled, one requeued (it goes back
# to the queue and runs again as a new worker).
running_tasks() { squeue -h -j "$JOB" -t RUNNING -o %i | sed -n "s/^${JOB}_\([0-9]*\)$/\1/p"; }
PREEMPTED=0
sleep 20
T=$(running_tasks | head -1)
if [ -n "$T" ]; then
  log "scancel ${JOB}_$T"
  scancel "${JOB}_$T" && PREEMPTED=$((PREEMPTED + 1))
fi
sleep 8
T=$(running_tasks | head -1)
if [ -n "$T" ]; then
  log "scontrol requeue ${JOB}_$T"
  scontrol requeue "${JOB}_$T" && PREEMPTED=$((PREEMPTED + 1))
  # Slurm holds a requeued job back a while; let it run again as soon as a CPU is free.
  scontrol update JobId="${JOB}_$T" StartTime=now >&2 2>/dev/null || true
fi

MASTER_RC=0
wait "$MASTER" || MASTER_RC=$?
PIDS=()
log "master exited $MASTER_RC"
# Workers hear "stop" and exit 0; tasks still pending (never started) are cancelled.
for _ in $(seq 30); do
  [ -z "$(squeue -h -j "$JOB" -t RUNNING -o %i 2>/dev/null)" ] && break
  sleep 1
done
scancel "$JOB" 2>/dev/null || true
squeue -j "$JOB" >&2 2>/dev/null || true

CHECK_RC=0
CHECK=$("$BIN/gridlight-master" check "$OUT/run" 2> "$OUT/logs/check.log") || CHECK_RC=$?
[ -n "$CHECK" ] || CHECK='{}'
python3 - "$CHECK" "$WORKERS" "$PREEMPTED" "$MASTER_RC" "$CHECK_RC" <<'PY'
import json, sys
check = json.loads(sys.argv[1])
workers, preempted, master_rc, check_rc = map(int, sys.argv[2:6])
overshoot = check.get("overshoot_s")
ok = (master_rc == 0 and check_rc == 0 and check.get("ok") is True and preempted >= 2
      and overshoot is not None and overshoot <= 1.0 and check.get("samples_accepted", 0) > 0)
print(json.dumps({
    "workers_submitted": workers,
    "workers_preempted": preempted,
    "workers_seen": check.get("workers_seen", 0),
    "samples_accepted": check.get("samples_accepted", 0),
    "samples_lost": check.get("samples_lost", 0),
    "overshoot_s": overshoot,
    "ok": ok,
}))
sys.exit(0 if ok else 1)
PY
