#!/usr/bin/env bash
# scripts/slurm_grid.sh OUT — a gridlight run whose workers are a Slurm job array, on this machine.
#
# As root on Debian 12: installs Slurm and MUNGE (and gridlight's own packages), writes a one-node
# Slurm configuration for this machine (its cores and memory) under OUT — the machine's /etc/slurm and
# /etc/munge are left as they are: the daemons run on their own configuration, key, sockets and
# ports —, starts munged, slurmctld and slurmd, serves a run (builtin Cornell box, MQS, a deadline of
# about 80 s, a token file) and submits the workers as `sbatch --array`, one task per worker, the way
# docs/deploy.md says. Slurm's files (its daemons run as root) are under OUT/slurm; munged runs as
# user munge, which may not be able to enter OUT's parents (a `mktemp -d` or root's home is 0700), so
# its key, socket, log and seed are in a private folder of its own, /run/gridlight-munge.XXXXXX (or
# under /tmp), logged at start and removed on the way out.
#
# Mid-run it preempts part of the grid as a cluster does and checks that each preemption did what it
# should: `scancel` of one array task while its worker renders (it holds a job), which the master must
# count as lost samples before anything else is preempted (`samples_lost_after_scancel`, from the
# master's progress log); then `scontrol requeue` of another rendering task — the array's tasks that
# never started are held meanwhile, so the CPU it frees goes to it — which must run again and register
# with the master again (`requeued_task_registrations`: the registrations in that task's report of its
# second run, OUT/logs/worker-T-1.json; the report name carries SLURM_RESTART_COUNT). At the end it
# checks the outputs from the EXRs (`gridlight-master check`: every frame, spp sums = the summary's, no
# pixel above the passes handed out). Last line on stdout, one JSON object: workers_submitted,
# workers_preempted (preemptions that took effect), workers_seen, samples_accepted, samples_lost,
# overshoot_s, cancelled_task, samples_lost_after_scancel, requeued_task, requeued_task_registrations,
# requeued_task_finished, munge_dir, ok. Every daemon it started is stopped on the way out, however it
# ends.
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
DEADLINE_S=80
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

# The workers compile their pipelines when they register, inside the deadline: a cold Mesa shader
# cache (a new build) made that 70 s here on a busy 2-core machine before the traversal was written
# with one call site per body (docs/perf.md), and still takes about 15 s. One tiny
# render first fills the cache they share (same user, same HOME).
log "warming the shader cache: one 8x8 render"
"$BIN/gridlight-worker" render --scene builtin:cornell --frames 0..1 --width 8 --height 8 --spp 1 \
  --out "$OUT/warm" >&2

# --- private state: nothing of the machine's own configuration is touched -------------------------
S="$OUT/slurm"
rm -rf "$S" "$OUT/munge" "$OUT/run" "$OUT/logs"
mkdir -p "$S"/{state,spool,log,run} "$OUT/logs" "$OUT/cache"
# munged's folder: every folder above it must let user munge through and be safe by munged's rules
# (owned by root or munge, not writable by others unless sticky) — /run is, and so is /tmp (1777).
MUNGE_PARENT=/run
[ -d /run ] && [ -w /run ] || MUNGE_PARENT=/tmp
M=$(mktemp -d "$MUNGE_PARENT/gridlight-munge.XXXXXX")
log "munged's key, socket, log and seed: $M"
PIDS=()
# A daemon's pid from its pid file, stopped (TERM, then KILL after 5 s).
stop_pidfile() {
  local f=$1 pid i
  [ -s "$f" ] || return 0
  pid=$(cat "$f")
  kill "$pid" 2>/dev/null || return 0
  for i in $(seq 50); do kill -0 "$pid" 2>/dev/null || return 0; sleep 0.1; done
  kill -9 "$pid" 2>/dev/null
  return 0
}
cleanup() {
  local p
  set +e
  for p in "${PIDS[@]}"; do kill "$p" 2>/dev/null; done
  [ -n "${JOB:-}" ] && SLURM_CONF="$S/slurm.conf" scancel "$JOB" 2>/dev/null
  # Slurm first (it talks to munged while it stops), then munged, then munge's folder.
  stop_pidfile "$S/run/slurmd.pid"
  stop_pidfile "$S/run/slurmctld.pid"
  stop_pidfile "$M/run/munged.pid"
  for p in "${PIDS[@]}"; do kill -9 "$p" 2>/dev/null; done
  # The array's workers, should any outlive slurmd.
  pkill -f "gridlight-worker connect --master http://127.0.0.1:${PORT:-0}" 2>/dev/null
  case "$M" in
    "$MUNGE_PARENT"/gridlight-munge.*) rm -rf "$M" ;;
  esac
  return 0
}
trap cleanup EXIT

free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }

# munged runs as user munge, with its key, socket, log and state in $M, owned by munge. The folder
# itself must be 0755 (munged wants every client able to reach the socket); key, log and seed are 0700.
mkdir -p "$M"/{etc,run,log,lib}
dd if=/dev/urandom of="$M/etc/munge.key" bs=1 count=1024 status=none
chown -R munge:munge "$M"
chmod 700 "$M/etc" "$M/lib" "$M/log"
chmod 755 "$M" "$M/run"
chmod 400 "$M/etc/munge.key"
SOCK="$M/run/munge.socket.2"
runuser -u munge -- /usr/sbin/munged --key-file="$M/etc/munge.key" --socket="$SOCK" \
  --pid-file="$M/run/munged.pid" --log-file="$M/log/munged.log" --seed-file="$M/lib/munged.seed"
for _ in $(seq 50); do [ -S "$SOCK" ] && break; sleep 0.1; done
[ -S "$SOCK" ] || {
  log "munged did not start: $(tail -3 "$M/log/munged.log" 2>/dev/null)"
  exit 1
}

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
AuthInfo=socket=$SOCK,cred_expire=10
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
# to the queue and runs again as a new worker). Each is done to a task whose worker renders (its log
# says its scene is ready: from then on it holds a job but for the instants between two), and each is
# checked to have done what it should.
running_tasks() { squeue -h -j "$JOB" -t RUNNING -o %i | sed -n "s/^${JOB}_\([0-9]*\)$/\1/p"; }
task_state() { squeue -h -j "${JOB}_$1" -o %T 2>/dev/null | head -1; }
rendering() { grep -q "scene ready" "$OUT/logs/worker-${JOB}_$1.out" 2>/dev/null; }
# The master's samples lost so far, from its last progress line (one every 10 s without a terminal).
master_lost() {
  grep -o '/ lost [0-9][0-9]*' "$OUT/logs/master.log" 2>/dev/null | tail -1 | awk '{ print $3 }' | grep . \
    || echo 0
}
# A running task other than $1 whose worker renders, waited for up to $2 s.
rendering_task() {
  local t i
  for i in $(seq $(($2 * 2))); do
    for t in $(running_tasks); do
      [ "$t" != "$1" ] && rendering "$t" && { echo "$t"; return 0; }
    done
    sleep 0.5
  done
  return 1
}
PREEMPTED=0
CANCELLED=
LOST_AFTER_SCANCEL=0
REQUEUED=
sleep 10
if C=$(rendering_task none 30); then
  sleep 2
  LOST_BEFORE=$(master_lost)
  log "scancel ${JOB}_$C (the master's progress log says $LOST_BEFORE samples lost so far)"
  if scancel "${JOB}_$C"; then
    CANCELLED=$C
    for _ in $(seq 40); do
      case "$(task_state "$C")" in RUNNING | COMPLETING) sleep 0.5 ;; *) break ;; esac
    done
    case "$(task_state "$C")" in
      RUNNING | COMPLETING) log "${JOB}_$C is still running after scancel" ;;
      *) PREEMPTED=$((PREEMPTED + 1)) ;;
    esac
    # Its worker is gone: the master drops it after its heartbeat timeout and counts the job it held
    # as lost, which its next progress line shows (at most ~16 s later).
    for _ in $(seq 50); do
      L=$(master_lost)
      [ "$L" -gt "$LOST_BEFORE" ] && break
      sleep 0.5
    done
    LOST_AFTER_SCANCEL=$(($(master_lost) - LOST_BEFORE))
    log "after the scancel the master has lost $LOST_AFTER_SCANCEL samples more"
  fi
else
  log "no task's worker was rendering 40 s in: nothing cancelled"
fi
# The requeued task must get its CPU back, start again and register before the run ends: with a 60 s
# deadline, done ~45 s in after the scancel's wait, it once ran again only after the master had
# finished; 80 s leave it half a minute.
if R=$(rendering_task "${CANCELLED:-none}" 15); then
  # The array's tasks that never started wait meanwhile, so the CPU the requeue frees goes back to
  # the requeued task (by job id they would come first). Each by its own id: a hold of the array
  # would hold its running tasks too, and the requeued one with them.
  HELD=$(squeue -h -r -j "$JOB" -t PENDING -o %i | tr '\n' ' ')
  for t in $HELD; do scontrol hold "$t" >&2 || true; done
  log "scontrol requeue ${JOB}_$R"
  if scontrol requeue "${JOB}_$R"; then
    REQUEUED=$R
    for _ in $(seq 60); do
      [ "$(task_state "$R")" = PENDING ] && break
      sleep 0.25
    done
    # Slurm holds a requeued job back until its old credential has expired (cred_expire + 1 s:
    # AuthInfo's cred_expire=10 above instead of the default 120). Forcing it to start sooner (it was
    # `scontrol update StartTime=now`) has slurmd kill it at once: "Job credential revoked".
    for _ in $(seq 60); do
      [ "$(task_state "$R")" = RUNNING ] && break
      sleep 0.5
    done
    if [ "$(task_state "$R")" = RUNNING ]; then
      PREEMPTED=$((PREEMPTED + 1))
      log "${JOB}_$R runs again ($(scontrol show job "${JOB}_$R" 2>/dev/null | grep -o 'Restarts=[0-9]*'))"
    else
      log "${JOB}_$R did not run again: $(task_state "$R")"
    fi
  fi
  for t in $HELD; do scontrol release "$t" >&2 || true; done
else
  log "no other task's worker was rendering: nothing requeued"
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
python3 - "$CHECK" "$WORKERS" "$PREEMPTED" "$MASTER_RC" "$CHECK_RC" "$JOB" "$CANCELLED" \
  "$LOST_AFTER_SCANCEL" "$REQUEUED" "$OUT/logs" "$M" <<'PY'
import glob, json, os, sys
check = json.loads(sys.argv[1])
workers, preempted, master_rc, check_rc = map(int, sys.argv[2:6])
job, cancelled, lost_after_scancel, requeued, logs, munge_dir = sys.argv[6:12]
lost_after_scancel = int(lost_after_scancel)
# The requeued task's own reports of its runs after the requeue (SLURM_RESTART_COUNT >= 1).
registrations, finished = 0, False
if requeued:
    for p in sorted(glob.glob(os.path.join(logs, f"worker-{requeued}-*.json"))):
        if p.endswith(f"-{requeued}-0.json"):
            continue
        with open(p) as f:
            r = json.load(f)
        registrations += len(r.get("registrations", []))
        finished = finished or r.get("finished") is True
overshoot = check.get("overshoot_s")
ok = (master_rc == 0 and check_rc == 0 and check.get("ok") is True and preempted >= 2
      and overshoot is not None and overshoot <= 1.0 and check.get("samples_accepted", 0) > 0
      and lost_after_scancel > 0 and registrations >= 1)
print(json.dumps({
    "workers_submitted": workers,
    "workers_preempted": preempted,
    "workers_seen": check.get("workers_seen", 0),
    "samples_accepted": check.get("samples_accepted", 0),
    "samples_lost": check.get("samples_lost", 0),
    "overshoot_s": overshoot,
    "cancelled_task": f"{job}_{cancelled}" if cancelled else None,
    "samples_lost_after_scancel": lost_after_scancel,
    "requeued_task": f"{job}_{requeued}" if requeued else None,
    "requeued_task_registrations": registrations,
    "requeued_task_finished": finished,
    "munge_dir": munge_dir,
    "ok": ok,
}))
sys.exit(0 if ok else 1)
PY
