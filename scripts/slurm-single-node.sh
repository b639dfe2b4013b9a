#!/usr/bin/env bash
# A single-node SLURM cluster on this machine (Debian 12's slurm-wlm 22.05 + munge), for
# trying `tetrapipe build --dask-cluster dask_jobqueue.SLURMCluster` for real: one node
# (this host, all its CPUs), one partition `debug`, no cgroups (proctrack/linuxproc, no
# task plugin), no accounting database, daemons run as root. Rerunnable: it stops the
# daemons it started before, rewrites the config, and starts them again.
#
#   sudo scripts/slurm-single-node.sh          # install (apt) if needed, configure, start
#   sudo scripts/slurm-single-node.sh stop     # stop slurmd, slurmctld, munged
#
# Then: sinfo; srun hostname; squeue. Logs: /var/log/slurm/{slurmctld,slurmd}.log.
# For a test or a demo only: not a production configuration.
set -euo pipefail

CONF_DIR=/etc/slurm
SPOOL=/var/spool/slurm
LOGS=/var/log/slurm
HOST=$(hostname -s)
CPUS=$(nproc)
MEM_MB=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 1024 ))

stop() {
    for d in slurmd slurmctld munged; do
        if pid=$(pgrep -x "$d" | head -1) && [ -n "$pid" ]; then
            kill "$pid" || true
            for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
        fi
    done
}

if [ "${1:-}" = stop ]; then
    stop
    exit 0
fi

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    apt-get update
    DEBIAN_FRONTEND=noninteractive apt-get install -y slurm-wlm munge
fi

stop

# munge: a key (the package makes one; make one if it did not), its dirs owned by munge
if [ ! -s /etc/munge/munge.key ]; then
    dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key status=none
fi
mkdir -p /run/munge /var/lib/munge /var/log/munge
chown -R munge:munge /etc/munge /run/munge /var/lib/munge /var/log/munge
chmod 0700 /etc/munge /var/lib/munge /var/log/munge
chmod 0400 /etc/munge/munge.key
chmod 0755 /run/munge
su -s /bin/sh munge -c /usr/sbin/munged
for _ in $(seq 50); do [ -S /run/munge/munge.socket.2 ] && break; sleep 0.1; done
munge -n | unmunge > /dev/null

mkdir -p "$SPOOL/ctld" "$SPOOL/d" "$LOGS"
cat > "$CONF_DIR/slurm.conf" <<EOF
ClusterName=tetrapipe-single
SlurmctldHost=$HOST
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$SPOOL/ctld
SlurmdSpoolDir=$SPOOL/d
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=$LOGS/slurmctld.log
SlurmdLogFile=$LOGS/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
MpiDefault=none
SlurmctldTimeout=30
SlurmdTimeout=60
InactiveLimit=0
KillWait=10
MinJobAge=60
NodeName=$HOST CPUs=$CPUS RealMemory=$MEM_MB State=UNKNOWN
PartitionName=debug Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
# no cgroup.conf: proctrack/linuxproc and task/none need none
rm -f "$CONF_DIR/cgroup.conf"

/usr/sbin/slurmctld
/usr/sbin/slurmd
for _ in $(seq 100); do
    if sinfo -h -o '%T' 2>/dev/null | grep -qE '^(idle|mixed|allocated)'; then break; fi
    sleep 0.2
done
scontrol update nodename="$HOST" state=resume 2>/dev/null || true
sinfo
srun -N1 -n1 hostname
