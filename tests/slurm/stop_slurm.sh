#!/usr/bin/env bash
# Stop the daemons that tests/slurm/start_slurm.sh STATE_DIR started (by their pid files),
# newest first: slurmd, slurmctld, slurmdbd, MariaDB, munged.  Safe to call more than once.
set -uo pipefail
STATE=${1:?usage: stop_slurm.sh STATE_DIR}
[ -d "$STATE/run" ] || exit 0
if [ -f "$STATE/env.sh" ] && command -v scancel >/dev/null; then
    . "$STATE/env.sh"
    timeout 10 scancel --quiet --user "$(id -un)" >/dev/null 2>&1
fi
for name in slurmd slurmctld slurmdbd mariadbd munged; do
    pidfile=$STATE/run/$name.pid
    [ -s "$pidfile" ] || continue
    pid=$(cat "$pidfile")
    # only a live process of that name (a stale pid file may name someone else's process now)
    if [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$name" ]; then
        kill -TERM "$pid" 2>/dev/null
        for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.2; done
        kill -0 "$pid" 2>/dev/null && kill -KILL "$pid" 2>/dev/null
    fi
    rm -f "$pidfile"
done
# the /etc/slurm/slurm.conf link that start_slurm.sh made, if it still points here
conf=$(cd "$STATE" && pwd)/etc/slurm.conf
if [ -L /etc/slurm/slurm.conf ] && [ "$(readlink /etc/slurm/slurm.conf)" = "$conf" ]; then
    rm -f /etc/slurm/slurm.conf
fi
exit 0
