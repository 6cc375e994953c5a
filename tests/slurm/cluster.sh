#!/usr/bin/env bash
# A real single-node Slurm cluster for the tests, started without systemd.
#
#   tests/slurm/cluster.sh start DIR   # munged + slurmctld + slurmd, state under DIR; prints
#                                      # `export SLURM_CONF=DIR/slurm.conf` and waits for idle
#
# Memory is enforced when the machine lets slurmd use cgroups (task/cgroup with
# ConstrainRAMSpace: a job that outgrows its --mem is killed, OUT_OF_MEMORY); where it cannot
# (no writable cgroup hierarchy), the cluster starts with task/none instead. Either way it also
# prints `export PIPELINE_SLURM_MEMORY=cgroup|none: REASON`, and DIR/memory-enforcement says the
# same.
#   tests/slurm/cluster.sh stop DIR    # stops exactly the daemons `start` recorded in DIR/pids
#
# Needs Debian's slurmctld, slurmd, slurm-client and munge packages (installing them starts no
# service). Runs as root (SlurmUser=root), as CI does.
set -euo pipefail

command=${1:?usage: cluster.sh start|stop DIR}
dir=${2:?usage: cluster.sh start|stop DIR}

alive() { # a pid that exists and is not a zombie
    [[ -r /proc/$1/stat ]] && [[ $(awk '{print $3}' "/proc/$1/stat") != Z ]]
}

stop() {
    [[ -f $dir/pids ]] || return 0
    while read -r pid; do
        alive "$pid" && kill "$pid" 2>/dev/null || true
    done < "$dir/pids"
    for _ in $(seq 50); do
        local left=0
        while read -r pid; do alive "$pid" && left=1; done < "$dir/pids"
        [[ $left == 0 ]] && break
        sleep 0.1
    done
    while read -r pid; do alive "$pid" && kill -9 "$pid" 2>/dev/null || true; done < "$dir/pids"
    rm -f "$dir/pids"
}

start() {
    mkdir -p "$dir"/{munge-key,munge-run,state,spool,log}
    dir=$(cd "$dir" && pwd)
    chmod 700 "$dir/munge-key"
    chmod 755 "$dir/munge-run"
    : > "$dir/pids"
    dd if=/dev/urandom of="$dir/munge-key/munge.key" bs=1024 count=1 status=none
    chmod 400 "$dir/munge-key/munge.key"
    munged --force --key-file="$dir/munge-key/munge.key" --socket="$dir/munge-run/munge.socket" \
        --pid-file="$dir/munge-run/munged.pid" --log-file="$dir/log/munged.log" --seed-file="$dir/munge-key/seed"
    for _ in $(seq 50); do [[ -s $dir/munge-run/munged.pid ]] && break; sleep 0.05; done
    cat "$dir/munge-run/munged.pid" >> "$dir/pids"

    local host node memory
    local proctrack=proctrack/cgroup task=task/cgroup
    host=$(hostname -s)
    cat > "$dir/cgroup.conf" <<CONF
CgroupPlugin=autodetect
ConstrainRAMSpace=yes
ConstrainSwapSpace=yes
AllowedRAMSpace=100
AllowedSwapSpace=0
CONF
    # The node's topology as slurmd sees it, memory a little below it (or the node drains).
    node=$(slurmd -C | head -1 | sed -e "s/NodeName=[^ ]*/NodeName=$host/" -e 's/ RealMemory=[0-9]*//' -e 's/ UpTime=.*//')
    memory=$(slurmd -C | head -1 | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p')
    cat > "$dir/slurm.conf" <<CONF
ClusterName=pipeline-test
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
AuthType=auth/munge
AuthInfo=socket=$dir/munge-run/munge.socket
CredType=cred/munge
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
SlurmctldPort=16817
SlurmdPort=16818
ProctrackType=$proctrack
TaskPlugin=$task
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/filetxt
JobCompLoc=$dir/log/jobcomp.txt
MinJobAge=3600
SchedulerParameters=batch_sched_delay=0
ReturnToService=2
$node RealMemory=$((memory * 9 / 10)) NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=test Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
    export SLURM_CONF=$dir/slurm.conf
    if ! { daemons && memory_is_enforced; }; then
        # No cgroups to be had here: the same cluster without memory enforcement.
        stop_daemons
        rm -f "$dir/slurmd.pid" "$dir/slurmctld.pid"
        [[ -s $dir/memory-enforcement ]] ||
            echo "none: slurmd could not use cgroups here (see $dir/log/slurmd.log)" > "$dir/memory-enforcement"
        sed -i -e "s|^ProctrackType=.*|ProctrackType=proctrack/linuxproc|" -e "s|^TaskPlugin=.*|TaskPlugin=task/none|" \
            "$SLURM_CONF"
        daemons || { echo "the Slurm node did not become idle; logs in $dir/log" >&2; sinfo >&2 || true; stop; return 1; }
    fi
    echo "export SLURM_CONF=$SLURM_CONF"
    echo "export PIPELINE_SLURM_MEMORY='$(cat "$dir/memory-enforcement")'"
}

# Starts slurmctld and slurmd and waits for the node to be idle (false if it never is).
daemons() {
    slurmctld -f "$SLURM_CONF"
    for _ in $(seq 100); do [[ -s $dir/slurmctld.pid ]] && break; sleep 0.05; done
    cat "$dir/slurmctld.pid" >> "$dir/pids"
    slurmd -f "$SLURM_CONF" 2>>"$dir/log/slurmd.stderr" || return 1
    for _ in $(seq 100); do [[ -s $dir/slurmd.pid ]] && break; sleep 0.05; done
    cat "$dir/slurmd.pid" >> "$dir/pids"
    for _ in $(seq 200); do
        sinfo -h -o %T 2>/dev/null | grep -qx idle && return 0
        sleep 0.05
    done
    return 1
}

# With task/cgroup running: a job that allocates past its --mem must be killed.
memory_is_enforced() {
    grep -q '^TaskPlugin=task/cgroup' "$SLURM_CONF" || return 1
    sinfo -h -o %T 2>/dev/null | grep -qx idle || return 1
    local out
    out=$(timeout 60 srun --mem=32 -t 1 python3 -c 'b = bytearray(256 << 20); print("survived")' 2>&1) || true
    if [[ $out == *survived* ]]; then
        echo "none: task/cgroup ran but did not stop a job at its --mem" > "$dir/memory-enforcement"
        return 1
    fi
    echo "cgroup" > "$dir/memory-enforcement"
}

stop_daemons() {
    for f in slurmd.pid slurmctld.pid; do
        [[ -s $dir/$f ]] && kill "$(cat "$dir/$f")" 2>/dev/null || true
    done
    sleep 1
}

case $command in
    start) start ;;
    stop) stop ;;
    *) echo "usage: cluster.sh start|stop DIR" >&2; exit 2 ;;
esac
