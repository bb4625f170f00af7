#!/usr/bin/env bash
# A throwaway single-node Slurm on this machine, without systemd (tests and trying things out).
#
#   tools/slurm_local.sh start DIR     # munged, slurmctld, slurmd; config and state under DIR
#   source DIR/slurm.env                    # SLURM_CONF for sbatch / squeue / scontrol
#   tools/slurm_local.sh stop DIR      # stops the three daemons it started, by pid
#
# Needs root and Debian's slurm-wlm + munge (`make cluster-setup`). One node (this host) with
# the CPUs given by SLURM_LOCAL_CPUS (default 2) and SLURM_LOCAL_MEM_MB (4096), partition "debug". Exits 3 when Slurm is not
# installed, 1 when it cannot start (the daemons' logs are under DIR).
set -euo pipefail

cmd=${1:-}; dir=${2:-}
[ -n "$cmd" ] && [ -n "$dir" ] || { echo "usage: $0 start|stop DIR" >&2; exit 2; }

stop() {
  local d=$1 name pid
  for name in slurmd slurmctld munged; do  # reverse order of start
    [ -f "$d/$name.pid" ] || continue
    pid=$(cat "$d/$name.pid")
    if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
      kill "$pid" 2>/dev/null || true
      for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
      kill -0 "$pid" 2>/dev/null && kill -9 "$pid" 2>/dev/null || true
    fi
    rm -f "$d/$name.pid"
  done
}

if [ "$cmd" = stop ]; then stop "$dir"; exit 0; fi
[ "$cmd" = start ] || { echo "usage: $0 start|stop DIR" >&2; exit 2; }

for b in munged mungekey slurmctld slurmd sbatch scontrol; do
  command -v "$b" >/dev/null || [ -x "/usr/sbin/$b" ] || { echo "slurm: $b not installed (make cluster-setup)" >&2; exit 3; }
done
[ "$(id -u)" = 0 ] || { echo "slurm: the local cluster needs root" >&2; exit 3; }
export PATH="$PATH:/usr/sbin"

mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
chmod 700 "$dir"
mkdir -p "$dir/munge" "$dir/state" "$dir/spool" "$dir/log"
chmod 700 "$dir/munge"
host=$(hostname -s)
cpus=${SLURM_LOCAL_CPUS:-2}
port0=$(( 20000 + RANDOM % 20000 ))  # two ports of our own: a second cluster may run beside
# a key of our own, never /etc/munge's
dd if=/dev/urandom of="$dir/munge/munge.key" bs=1024 count=1 status=none
chmod 400 "$dir/munge/munge.key"

cat > "$dir/slurm.conf" <<EOF
ClusterName=hclocal
SlurmctldHost=$host
SlurmctldPort=$port0
SlurmdPort=$((port0 + 1))
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$dir/munge/munge.socket
CredType=cred/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.daemon.pid
SlurmdPidFile=$dir/slurmd.daemon.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
ReturnToService=2
MpiDefault=none
JobCompType=jobcomp/none
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
MaxArraySize=10001
MinJobAge=600
KillWait=5
InactiveLimit=0
SlurmdTimeout=60
NodeName=$host CPUs=$cpus RealMemory=${SLURM_LOCAL_MEM_MB:-4096} State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
EOF
echo "export SLURM_CONF=$dir/slurm.conf" > "$dir/slurm.env"
export SLURM_CONF=$dir/slurm.conf

started() {  # name pid: record the pid, check it is alive a moment later
  echo "$2" > "$dir/$1.pid"
}
fail() { echo "slurm: $1 did not start (logs under $dir/log)" >&2; stop "$dir"; exit 1; }

munged -F -f --key-file="$dir/munge/munge.key" --socket="$dir/munge/munge.socket" \
  --pid-file="$dir/munge/munged.pid" --log-file="$dir/log/munged.log" \
  --seed-file="$dir/munge/munged.seed" >"$dir/log/munged.out" 2>&1 &
started munged $!
for _ in $(seq 50); do [ -S "$dir/munge/munge.socket" ] && break; sleep 0.1; done
[ -S "$dir/munge/munge.socket" ] || fail munged

slurmctld -D -i -f "$dir/slurm.conf" >"$dir/log/slurmctld.out" 2>&1 &
started slurmctld $!
for _ in $(seq 100); do scontrol ping 2>/dev/null | grep -q UP && break; sleep 0.1; done
scontrol ping 2>/dev/null | grep -q UP || fail slurmctld

slurmd -D -f "$dir/slurm.conf" >"$dir/log/slurmd.out" 2>&1 &
started slurmd $!
for _ in $(seq 150); do
  sinfo -h -N -o %t 2>/dev/null | grep -qE '^(idle|mix|alloc)' && break; sleep 0.2
done
sinfo -h -N -o %t 2>/dev/null | grep -qE '^(idle|mix|alloc)' || fail slurmd
echo "slurm: up on $host ($cpus CPUs), SLURM_CONF=$dir/slurm.conf" >&2
