#!/usr/bin/env bash
# Start a throwaway single-node Slurm (munged, [slurmdbd + MariaDB,] slurmctld, slurmd) on this
# machine, everything (config, keys, sockets, state, logs, pid files) inside STATE_DIR.
#
#   tests/slurm/start_slurm.sh STATE_DIR     # start; prints "ready" when the node is idle
#   tests/slurm/stop_slurm.sh  STATE_DIR     # stop everything this script started
#
# Afterwards `. STATE_DIR/env.sh` points the Slurm clients (sbatch, squeue, sacct, ...) at it.
# Needs root (daemons run as root, packages come from apt-get).  Nothing is written outside
# STATE_DIR except the installed packages (and MariaDB's own files when accounting=slurmdbd).
#
# Environment:
#   VOLPIPE_SLURM_ACCOUNTING  slurmdbd (default: real job accounting for sacct, via slurmdbd and
#                             a private MariaDB server) or none (no sacct; poll with squeue)
#   VOLPIPE_SLURM_TIMEOUT     seconds to wait for each daemon / for the node to be idle (60)
#
# Exit status: 0 ready; 2 cannot run here (not root, no apt-get, packages unavailable);
#              3 a daemon failed to start or the node did not become idle (see STATE_DIR/log/).
set -uo pipefail

STATE=${1:?usage: start_slurm.sh STATE_DIR}
HERE=$(cd "$(dirname "$0")" && pwd)
ACCOUNTING=${VOLPIPE_SLURM_ACCOUNTING:-slurmdbd}
TIMEOUT=${VOLPIPE_SLURM_TIMEOUT:-60}
SYSTEM_CONF=/etc/slurm/slurm.conf

cannot() { echo "start_slurm: cannot run here: $*" >&2; exit 2; }
failed() {
    echo "start_slurm: failed: $*" >&2
    "$HERE/stop_slurm.sh" "$STATE"
    exit 3
}

[ "$(id -u)" -eq 0 ] || cannot "needs root (daemons and apt-get), running as uid $(id -u)"
case $ACCOUNTING in slurmdbd|none) ;; *) cannot "VOLPIPE_SLURM_ACCOUNTING=$ACCOUNTING (use slurmdbd or none)";; esac

# ---------------------------------------------------------------- layout
mkdir -p "$STATE" || cannot "cannot create $STATE"
STATE=$(cd "$STATE" && pwd)
mkdir -p "$STATE"/{etc,log,run,spool/ctld,spool/d,munge}
chmod 700 "$STATE/munge"

# ---------------------------------------------------------------- packages
need=(slurmctld slurmd slurm-client munge)
[ "$ACCOUNTING" = slurmdbd ] && need+=(slurmdbd mariadb-server)
missing=()
for p in "${need[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    command -v apt-get >/dev/null || cannot "apt-get not found (need: ${missing[*]})"
    export DEBIAN_FRONTEND=noninteractive
    # Keep the packages' own service scripts from starting system-wide daemons while installing.
    POLICY=/usr/sbin/policy-rc.d
    made_policy=
    if [ ! -e "$POLICY" ]; then
        printf '#!/bin/sh\nexit 101\n' >"$POLICY" && chmod 755 "$POLICY" && made_policy=1
    fi
    install() { timeout 600 apt-get install -y -q --no-install-recommends "${missing[@]}"; }
    echo "start_slurm: apt-get install ${missing[*]}" >&2
    ok=1
    if ! install >"$STATE/log/apt.log" 2>&1; then
        timeout 300 apt-get update -q >>"$STATE/log/apt.log" 2>&1
        install >>"$STATE/log/apt.log" 2>&1 || ok=
    fi
    [ -n "$made_policy" ] && rm -f "$POLICY"
    [ -n "$ok" ] || cannot "apt-get install ${missing[*]} failed (log: $STATE/log/apt.log)"
fi
exes=(munged slurmctld slurmd sinfo sbatch squeue sacct python3)
[ "$ACCOUNTING" = slurmdbd ] && exes+=(slurmdbd sacctmgr mariadb-install-db mariadbd mariadb)
for exe in "${exes[@]}"; do
    command -v "$exe" >/dev/null || cannot "$exe not found (packages: ${need[*]})"
done

# Free TCP ports (another Slurm on this machine would hold the default ones).
read -r CTLD_PORT D_PORT DBD_PORT DB_PORT < <(python3 - <<'EOF'
import socket
socks = [socket.socket() for _ in range(4)]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*(s.getsockname()[1] for s in socks))
EOF
)
[ -n "${DB_PORT:-}" ] || failed "could not pick free TCP ports"

HOST=$(hostname -s)
# `slurmd -C` prints this node's real figures: "NodeName=... CPUs=... RealMemory=..." (+ UpTime).
NODE=$(slurmd -C 2>/dev/null | grep -m1 '^NodeName=') || failed "slurmd -C printed no NodeName line"
NODE=$(sed -E "s/^NodeName=[^ ]+/NodeName=$HOST/; s/ UpTime=.*//" <<<"$NODE")

# ---------------------------------------------------------------- munge
MUNGE_SOCKET=$STATE/munge/munge.socket
dd if=/dev/urandom of="$STATE/munge/munge.key" bs=1 count=1024 status=none
chmod 400 "$STATE/munge/munge.key"
munged --key-file="$STATE/munge/munge.key" --socket="$MUNGE_SOCKET" \
    --pid-file="$STATE/run/munged.pid" --log-file="$STATE/log/munged.log" \
    --seed-file="$STATE/munge/munged.seed" --force \
    || failed "munged did not start (log: $STATE/log/munged.log)"

wait_for() {  # wait_for WHAT COMMAND... : retry COMMAND until it succeeds or TIMEOUT passes
    local what=$1; shift
    local t0=$SECONDS
    until "$@" >/dev/null 2>&1; do
        [ $((SECONDS - t0)) -lt "$TIMEOUT" ] || failed "$what not ready after ${TIMEOUT}s (logs: $STATE/log/)"
        sleep 0.5
    done
}

# ---------------------------------------------------------------- accounting (slurmdbd + MariaDB)
if [ "$ACCOUNTING" = slurmdbd ]; then
    DB_SOCKET=$STATE/run/mysqld.sock
    mkdir -p "$STATE/mysql"
    mariadb-install-db --no-defaults --datadir="$STATE/mysql" --user=root --auth-root-authentication-method=normal \
        --skip-test-db >"$STATE/log/mariadb-install.log" 2>&1 \
        || failed "mariadb-install-db (log: $STATE/log/mariadb-install.log)"
    mariadbd --no-defaults --datadir="$STATE/mysql" --user=root --socket="$DB_SOCKET" \
        --port="$DB_PORT" --bind-address=127.0.0.1 --pid-file="$STATE/run/mariadbd.pid" \
        --log-error="$STATE/log/mariadbd.log" --innodb-buffer-pool-size=64M \
        --skip-name-resolve >/dev/null 2>&1 &
    wait_for "MariaDB" mariadb --no-defaults --socket="$DB_SOCKET" -uroot -e "select 1"
    mariadb --no-defaults --socket="$DB_SOCKET" -uroot -e \
        "CREATE DATABASE IF NOT EXISTS slurm_acct_db;" \
        || failed "cannot create the accounting database"
    cat >"$STATE/etc/slurmdbd.conf" <<EOF
AuthType=auth/munge
AuthInfo=socket=$MUNGE_SOCKET
DbdHost=localhost
DbdAddr=127.0.0.1
DbdPort=$DBD_PORT
SlurmUser=root
LogFile=$STATE/log/slurmdbd.log
PidFile=$STATE/run/slurmdbd.pid
StorageType=accounting_storage/mysql
StorageHost=127.0.0.1
StorageLoc=slurm_acct_db
StorageUser=root
StoragePort=$DB_PORT
EOF
    chmod 600 "$STATE/etc/slurmdbd.conf"
    # slurmdbd reads the slurmdbd.conf that sits beside $SLURM_CONF.
    SLURM_CONF=$STATE/etc/slurm.conf MYSQL_UNIX_PORT=$DB_SOCKET slurmdbd \
        || failed "slurmdbd did not start (log: $STATE/log/slurmdbd.log)"
    ACCT_LINES="AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=127.0.0.1
AccountingStoragePort=$DBD_PORT
AccountingStoragePass=$MUNGE_SOCKET
JobAcctGatherType=jobacct_gather/linux"
else
    ACCT_LINES="AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none"
fi

# ---------------------------------------------------------------- slurm.conf
CLUSTER=volpipe
cat >"$STATE/etc/slurm.conf" <<EOF
# Single-node test cluster written by tests/slurm/start_slurm.sh
ClusterName=$CLUSTER
SlurmctldHost=$HOST(127.0.0.1)
SlurmctldPort=$CTLD_PORT
SlurmdPort=$D_PORT
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$MUNGE_SOCKET
CredType=cred/munge
StateSaveLocation=$STATE/spool/ctld
SlurmdSpoolDir=$STATE/spool/d
SlurmctldPidFile=$STATE/run/slurmctld.pid
SlurmdPidFile=$STATE/run/slurmd.pid
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
MpiDefault=none
SwitchType=switch/none
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=2
MinJobAge=600
DefMemPerCPU=1000
KillWait=5
InactiveLimit=0
Waittime=0
$ACCT_LINES
JobCompType=jobcomp/filetxt
JobCompLoc=$STATE/log/jobcomp.txt
$NODE State=UNKNOWN
PartitionName=main Nodes=$HOST Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
EOF

cat >"$STATE/env.sh" <<EOF
export SLURM_CONF=$STATE/etc/slurm.conf
EOF
export SLURM_CONF=$STATE/etc/slurm.conf
# The default path must lead here too: snakemake-executor-plugin-slurm-jobstep (0.6.1) drops
# every SLURM_* variable, SLURM_CONF included, before the srun it runs inside each job, so that
# srun finds the cluster only through /etc/slurm/slurm.conf.  A link, removed by stop_slurm.sh.
if [ -e "$SYSTEM_CONF" ] || [ -L "$SYSTEM_CONF" ]; then
    [ "$(readlink "$SYSTEM_CONF")" = "$SLURM_CONF" ] \
        || failed "$SYSTEM_CONF exists (a Slurm installation of this machine?); not touching it"
else
    mkdir -p "$(dirname "$SYSTEM_CONF")" && ln -s "$SLURM_CONF" "$SYSTEM_CONF" \
        || failed "cannot link $SYSTEM_CONF"
fi

if [ "$ACCOUNTING" = slurmdbd ]; then
    wait_for "slurmdbd" sacctmgr -i list cluster
    sacctmgr -i add cluster "$CLUSTER" >/dev/null 2>&1
    sacctmgr -i add account volpipe Description=volpipe-tests Organization=volpipe >/dev/null 2>&1
    sacctmgr -i add user root Account=volpipe DefaultAccount=volpipe >/dev/null 2>&1
fi

slurmctld -c -f "$SLURM_CONF" || failed "slurmctld did not start (log: $STATE/log/slurmctld.log)"
slurmd -f "$SLURM_CONF" || failed "slurmd did not start (log: $STATE/log/slurmd.log)"

# The node must show up idle (not down/drained/unknown) within the timeout.
node_idle() { sinfo -h -N -n "$HOST" -o '%T' | grep -qx 'idle'; }
wait_for "node $HOST idle in sinfo" node_idle
if [ "$ACCOUNTING" = slurmdbd ]; then
    wait_for "sacct" sacct -X -n --clusters all --starttime now-1hour -o JobIdRaw
fi
echo "start_slurm: ready ($NODE, accounting=$ACCOUNTING, SLURM_CONF=$SLURM_CONF)" >&2
echo ready
