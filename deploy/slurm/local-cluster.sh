#!/usr/bin/env bash
# A one-node SLURM cluster on loopback, in one folder, for trying the templates and for the
# end-to-end test (tests/tests/e2e/slurm.rs). Needs Debian's `slurm-wlm` and `munge`
# (`apt-get install slurm-wlm munge`) and root (slurmd runs jobs as their user).
#
#   deploy/slurm/local-cluster.sh start DIR    # writes DIR/slurm.conf, starts munged, slurmctld, slurmd
#   export SLURM_CONF=DIR/slurm.conf            # then sbatch, squeue, scancel, sacct talk to it
#   deploy/slurm/local-cluster.sh stop DIR     # ends the three daemons by the ids in DIR/*.pid
#
# Nothing outside DIR is written: its own munge key and socket, state and spool folders, logs.
# The node takes the machine's CPU count and memory; ports are free ones picked at start.
# `RequeueExit=75` makes a job that exits 75 (what ott3r does after SIGTERM) go back to the
# queue; copy that line into a real cluster's slurm.conf for the same behaviour there.
# `cred_expire=10` shortens how long a requeued job waits before it may start again (120 s
# by default), so the test's requeues take seconds.
set -euo pipefail
CMD=${1:?usage: local-cluster.sh start|stop DIR}
DIR=${2:?usage: local-cluster.sh start|stop DIR}
mkdir -p "$DIR"
DIR=$(cd "$DIR" && pwd)

stop() {
  for d in slurmd slurmctld munged; do
    if [ -f "$DIR/$d.pid" ]; then
      pid=$(cat "$DIR/$d.pid")
      kill "$pid" 2>/dev/null || true
      for _ in $(seq 1 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
      kill -9 "$pid" 2>/dev/null || true
      rm -f "$DIR/$d.pid"
    fi
  done
}

free_port() {
  python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

case "$CMD" in
  stop) stop; exit 0 ;;
  start) ;;
  *) echo "usage: local-cluster.sh start|stop DIR" >&2; exit 2 ;;
esac

for b in munged mungekey slurmctld slurmd sbatch; do
  command -v "$b" >/dev/null 2>&1 || { echo "local-cluster.sh: \`$b\` not found: apt-get install slurm-wlm munge" >&2; exit 3; }
done
mkdir -p "$DIR/munge" "$DIR/state" "$DIR/spool" "$DIR/log"
chmod 700 "$DIR/munge"
[ -f "$DIR/munge/munge.key" ] || mungekey --create --keyfile="$DIR/munge/munge.key" >/dev/null
chmod 600 "$DIR/munge/munge.key"
SOCK="$DIR/munge/munge.socket"
munged --force --key-file="$DIR/munge/munge.key" --socket="$SOCK" \
  --pid-file="$DIR/munged.pid" --log-file="$DIR/log/munged.log" --seed-file="$DIR/munge/seed"

HOST=$(hostname -s)
CPUS=$(nproc)
MEM_MB=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 * 9 / 10 ))
cat >"$DIR/slurm.conf" <<EOF
ClusterName=ott3r-local
SlurmctldHost=$HOST(127.0.0.1)
SlurmctldPort=$(free_port)
SlurmdPort=$(free_port)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$SOCK,cred_expire=10
CredType=cred/munge
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool/%n
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=1
JobCompType=jobcomp/none
AccountingStorageType=accounting_storage/none
ReturnToService=2
SlurmdTimeout=10
SlurmctldTimeout=10
InactiveLimit=0
KillWait=30
MinJobAge=300
JobRequeue=1
RequeueExit=75
NodeName=$HOST NodeAddr=127.0.0.1 CPUs=$CPUS RealMemory=$MEM_MB State=UNKNOWN
PartitionName=local Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
export SLURM_CONF="$DIR/slurm.conf"
slurmctld -f "$DIR/slurm.conf" -i
slurmd -f "$DIR/slurm.conf" -N "$HOST"
# Ready when the node is idle.
for _ in $(seq 1 300); do
  if sinfo -h -N -o '%t' 2>/dev/null | grep -qE '^(idle|mix|alloc)'; then
    echo "SLURM_CONF=$DIR/slurm.conf"
    exit 0
  fi
  sleep 0.1
done
echo "local-cluster.sh: the node did not become idle in 30 s; logs in $DIR/log" >&2
sinfo -N -l >&2 || true
exit 4
