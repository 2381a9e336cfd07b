#!/usr/bin/env bash
# A real one-node Slurm cluster on this machine (Debian's slurm-wlm: slurmctld, slurmd, munge), to
# run scripts/slurm_array.sh on the real engine instead of a stand-in.
#
#   scripts/slurm_local.sh up      # install (apt-get, as root) if missing, configure, start, wait for the node
#   scripts/slurm_local.sh down    # stop slurmd and slurmctld (munged stays; configuration and state stay in $SLURM_LOCAL)
#   scripts/slurm_local.sh status  # sinfo
#
# Everything lives under $SLURM_LOCAL (default /tmp/rims-slurm): slurm.conf, state, logs. The node
# is this machine with its real core count and 90 % of its memory; processes are tracked by
# /proc (proctrack/linuxproc) and not confined (task/none), so no cgroups are needed — this is a
# test bed for the job logic (arrays, dependencies, requeues, cancels), not a production setup.
set -euo pipefail

dir=${SLURM_LOCAL:-/tmp/rims-slurm}
conf="$dir/slurm.conf"
host=$(hostname -s)

install() {
    if command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null; then
        return
    fi
    if [[ $(id -u) -ne 0 ]]; then
        echo "$0: slurm-wlm is not installed and installing it needs root (apt-get install slurm-wlm munge)" >&2
        exit 1
    fi
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null
}

configure() {
    mkdir -p "$dir/state" "$dir/spool" "$dir/log"
    local cpus mem_mb
    cpus=$(nproc)
    mem_mb=$(awk '/MemTotal/ { printf "%d", $2 / 1024 * 0.9 }' /proc/meminfo)
    cat > "$conf" <<EOF
ClusterName=rims-local
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
MpiDefault=none
ReturnToService=2
SlurmctldTimeout=30
SlurmdTimeout=30
InactiveLimit=0
MinJobAge=300
KillWait=5
JobAcctGatherType=jobacct_gather/none
NodeName=$host CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=local Nodes=$host Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
EOF
}

start_munge() {
    if pgrep -x munged >/dev/null; then
        return
    fi
    mkdir -p /etc/munge /var/lib/munge /var/log/munge /run/munge
    if [[ ! -s /etc/munge/munge.key ]]; then
        dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key status=none
    fi
    chown -R munge: /etc/munge /var/lib/munge /var/log/munge /run/munge 2>/dev/null || true
    chmod 0400 /etc/munge/munge.key
    if id munge >/dev/null 2>&1; then
        su -s /bin/sh munge -c munged 2>/dev/null || munged --force
    else
        munged --force
    fi
}

up() {
    install
    configure
    start_munge
    export SLURM_CONF="$conf"
    pgrep -f "slurmctld.*$conf" >/dev/null || slurmctld -f "$conf"
    pgrep -f "slurmd.*$conf" >/dev/null || slurmd -f "$conf"
    for _ in $(seq 1 60); do
        if sinfo -h -o "%T" 2>/dev/null | grep -qE "^(idle|mixed|allocated)"; then
            echo "slurm up: $(sinfo -h -o '%P %D node(s) %c CPUs %m MB %T')"
            echo "export SLURM_CONF=$conf"
            return
        fi
        sleep 1
    done
    echo "$0: the node did not come up; see $dir/log/" >&2
    sinfo >&2 || true
    exit 1
}

down() {
    for daemon in slurmd slurmctld; do
        pkill -f "$daemon.*$conf" 2>/dev/null || true
    done
    for _ in $(seq 1 20); do
        pgrep -f "slurm(ctld|d).*$conf" >/dev/null || break
        sleep 0.5
    done
    echo "slurm down"
}

case "${1:-}" in
    up) up ;;
    down) down ;;
    status) SLURM_CONF="$conf" sinfo ;;
    *)
        echo "usage: $0 up|down|status" >&2
        exit 2
        ;;
esac
