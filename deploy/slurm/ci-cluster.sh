#!/usr/bin/env bash
# A real one-node Slurm cluster for CI, so that deploy/slurm/*.sbatch are run by
# Slurm itself (sbatch, arrays, --dependency) and not only by bash (tests/deploy.rs).
#
#   deploy/slurm/ci-cluster.sh [start]   install Slurm + munge from Debian's packages if
#                                        missing, start munged, slurmctld and slurmd, wait
#                                        for the node to be idle, print `export SLURM_CONF=..`
#   deploy/slurm/ci-cluster.sh stop      cancel the cluster's jobs, then stop exactly the
#                                        daemons it started (by the pids in its pid files)
#   deploy/slurm/ci-cluster.sh status    the daemons' pids and `sinfo`
#
# For a root shell on Debian 12 with no systemd: the daemons run in the background of
# this script, not as services. Everything (slurm.conf, state, spool, logs, pids, a
# private munge socket) lives in $SLURM_CI_DIR (default /tmp/cbfd-slurm); callers source
# $SLURM_CI_DIR/env, or export SLURM_CONF=$SLURM_CI_DIR/slurm.conf, to use sbatch/squeue.
# All traffic is on the loopback address.
set -euo pipefail

DIR=${SLURM_CI_DIR:-/tmp/cbfd-slurm}
CTLD_PORT=${SLURM_CI_CTLD_PORT:-6817}
SLURMD_PORT=${SLURM_CI_SLURMD_PORT:-6818}
TIMEOUT=${SLURM_CI_TIMEOUT:-60}
MUNGE_KEY=/etc/munge/munge.key
CONF=$DIR/slurm.conf
export SLURM_CONF=$CONF

log() { echo "ci-cluster: $*" >&2; }
die() { log "error: $*"; exit 1; }

# The pid in $DIR/NAME.pid if that process is alive and still is NAME (a pid that was
# reused by another program is not ours).
pid_of() {
  local f=$DIR/$1.pid pid
  [[ -s $f ]] || return 1
  pid=$(<"$f")
  [[ $pid =~ ^[0-9]+$ ]] || return 1
  kill -0 "$pid" 2>/dev/null || return 1
  [[ $(cat "/proc/$pid/comm" 2>/dev/null) == "$1" ]] || return 1
  echo "$pid"
}

# Whether the pid in $DIR/NAME.pid is alive (just after the start, before its exec,
# the process is not yet called NAME).
alive() { [[ -s $DIR/$1.pid ]] && kill -0 "$(<"$DIR/$1.pid")" 2>/dev/null; }

show_logs() {
  local f
  for f in "$DIR"/log/*.log; do
    [[ -f $f ]] || continue
    echo "----- $f (last 40 lines)" >&2
    tail -n 40 "$f" >&2 || true
  done
}

install_slurm() {
  local pkgs=(slurmctld slurmd slurm-client munge) t0=$SECONDS
  if command -v slurmctld >/dev/null && command -v slurmd >/dev/null &&
    command -v sbatch >/dev/null && command -v munged >/dev/null; then
    return
  fi
  [[ $(id -u) == 0 ]] || die "Slurm is not installed and installing it needs root"
  export DEBIAN_FRONTEND=noninteractive
  # Without recommends: the 8 packages these need (10 s here), not 42 (HDF5, RRD, ..).
  local apt=(apt-get install -y -q --no-install-recommends "${pkgs[@]}")
  log "installing ${pkgs[*]} from Debian's packages"
  if ! compgen -G '/var/lib/apt/lists/*_Packages*' >/dev/null; then
    apt-get update -q >&2
  fi
  if ! "${apt[@]}" >&2; then
    log "install failed; running apt-get update and trying again"
    apt-get update -q >&2
    "${apt[@]}" >&2
  fi
  log "installed $(slurmd -V) in $((SECONDS - t0)) s"
}

start_munge() {
  if pid_of munged >/dev/null; then return; fi
  id munge >/dev/null 2>&1 || die "no munge user (is the munge package installed?)"
  if [[ ! -s $MUNGE_KEY ]]; then
    log "writing a munge key to $MUNGE_KEY"
    install -d -o munge -g munge -m 0700 "$(dirname "$MUNGE_KEY")"
    if command -v mungekey >/dev/null; then
      mungekey --create --keyfile="$MUNGE_KEY" --force
    else
      dd if=/dev/urandom of="$MUNGE_KEY" bs=1024 count=1 status=none
    fi
  fi
  chown munge:munge "$MUNGE_KEY"
  chmod 0400 "$MUNGE_KEY"
  # A munged of our own, on its own socket, so a system one (if any) is left alone.
  # munged refuses to run as root; setpriv execs it as munge, so $! is munged itself.
  install -d -o munge -g munge -m 0755 "$DIR/munge" # clients need x on it
  rm -f "$DIR/munge/munge.socket.2" "$DIR/munge/munge.socket.2.lock"
  setpriv --reuid=munge --regid=munge --init-groups \
    munged --foreground --key-file="$MUNGE_KEY" --socket="$DIR/munge/munge.socket.2" \
    --pid-file="$DIR/munge/munged.pid" --seed-file="$DIR/munge/munged.seed" \
    --log-file="$DIR/munge/munged.log" </dev/null >"$DIR/log/munged.out" 2>&1 &
  echo $! >"$DIR/munged.pid"
  local i
  for ((i = 0; i < 100; i++)); do
    [[ -S $DIR/munge/munge.socket.2 ]] && return
    alive munged || break
    sleep 0.1
  done
  cat "$DIR/log/munged.out" "$DIR/munge/munged.log" >&2 2>/dev/null || true
  die "munged did not start"
}

write_conf() {
  local host node mem
  host=$(hostname -s)
  # slurmd -C's first line: NodeName=.. CPUs=.. Boards=.. .. RealMemory=MiB. Keep a
  # tenth of the memory back so that --mem requests fit what the node reports.
  node=$(slurmd -C | head -n 1)
  [[ $node == NodeName=* ]] || die "unexpected \`slurmd -C\` output: $node"
  mem=$(sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' <<<"$node")
  node=${node/RealMemory=$mem/RealMemory=$((mem * 9 / 10))}
  cat >"$CONF" <<EOF
# Written by deploy/slurm/ci-cluster.sh: a one-node CI cluster in $DIR.
ClusterName=cbfd-ci
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$DIR/munge/munge.socket.2
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SchedulerType=sched/backfill
# Start the next array task as soon as one ends; cancel a job whose dependency can
# never be satisfied (a failed task under afterok) rather than leave it pending.
SchedulerParameters=sched_min_interval=0,batch_sched_delay=0
DependencyParameters=kill_invalid_depend
# Keep finished jobs in "scontrol show job" for an hour (there is no accounting).
MinJobAge=3600
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/run/slurmctld.pid
SlurmdPidFile=$DIR/run/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
# There is no /usr/bin/mail here (slurmctld logs an error for it).
MailProg=/bin/true
$node NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
  # slurmd 22.05 always loads a cgroup plugin (even with proctrack/linuxproc and
  # task/none), and it has no CgroupPlugin=disabled (a later Slurm has it: here it
  # fails with "cannot find cgroup plugin for disabled"). autodetect finds the v1
  # hierarchy of this machine; IgnoreSystemd keeps cgroup/v2 away from systemd's dbus.
  cat >"$DIR/cgroup.conf" <<EOF
CgroupPlugin=autodetect
IgnoreSystemd=yes
EOF
  echo "export SLURM_CONF=$CONF" >"$DIR/env"
}

start_daemon() { # NAME ARGS..
  local name=$1
  shift
  "$name" -D -f "$CONF" "$@" </dev/null >"$DIR/log/$name.out" 2>&1 &
  echo $! >"$DIR/$name.pid"
}

wait_idle() {
  local t0=$SECONDS state=""
  while ((SECONDS - t0 < TIMEOUT)); do
    local d
    for d in munged slurmctld slurmd; do
      if ! alive "$d"; then
        log "error: $d exited during start-up"
        show_logs
        cat "$DIR/log/$d.out" >&2 || true
        stop_cluster || true
        exit 1
      fi
    done
    state=$(sinfo -h -N -o '%t' 2>/dev/null | head -n 1 || true)
    if [[ $state == idle ]]; then return; fi
    sleep 0.5
  done
  log "error: the node is not idle after ${TIMEOUT} s (sinfo says '${state:-nothing}')"
  sinfo -N -l >&2 || true
  show_logs
  stop_cluster || true
  exit 1
}

start_cluster() {
  local t0=$SECONDS
  install_slurm
  mkdir -p "$DIR/log" "$DIR/run"
  if pid_of slurmctld >/dev/null && pid_of slurmd >/dev/null && pid_of munged >/dev/null &&
    [[ $(sinfo -h -N -o '%t' 2>/dev/null | head -n 1) == idle ]]; then
    log "already running in $DIR"
    echo "export SLURM_CONF=$CONF"
    return
  fi
  stop_cluster # whatever is left of an earlier start
  # A fresh cluster each time: no jobs recovered from an earlier run.
  rm -rf "$DIR/state" "$DIR/spool" "$DIR"/log/*
  mkdir -p "$DIR/state" "$DIR/spool" "$DIR/log" "$DIR/run"
  write_conf
  start_munge
  start_daemon slurmctld
  start_daemon slurmd
  wait_idle
  log "up in $((SECONDS - t0)) s: $(sinfo -h -N -o '%N %c CPUs %m MiB %t'), $(sinfo -V)"
  echo "export SLURM_CONF=$CONF"
}

stop_pids() { # NAME..: TERM to each (at once: each takes ~2 s to exit), wait up to
  # 20 s, then KILL
  local name pid i pids=()
  for name in "$@"; do
    if pid=$(pid_of "$name"); then
      kill -TERM "$pid" 2>/dev/null || true
      pids+=("$pid")
    fi
  done
  for pid in "${pids[@]}"; do
    for ((i = 0; i < 200; i++)); do
      kill -0 "$pid" 2>/dev/null || break
      sleep 0.1
    done
    if kill -0 "$pid" 2>/dev/null; then
      log "$(cat "/proc/$pid/comm" 2>/dev/null) ($pid) is still running after 20 s: killing it"
      kill -KILL "$pid" 2>/dev/null || true
      for ((i = 0; i < 50; i++)); do
        kill -0 "$pid" 2>/dev/null || break
        sleep 0.1
      done
    fi
  done
  for name in "$@"; do rm -f "$DIR/$name.pid"; done
}

stop_cluster() {
  # Jobs first, through Slurm, so no slurmstepd or job process outlives slurmd.
  if pid_of slurmctld >/dev/null && pid_of slurmd >/dev/null; then
    local jobs i
    jobs=$(squeue -h -o '%A' 2>/dev/null || true)
    if [[ -n $jobs ]]; then
      log "cancelling jobs: ${jobs//$'\n'/ }"
      # shellcheck disable=SC2086
      scancel $jobs 2>/dev/null || true
      for ((i = 0; i < 60; i++)); do
        [[ -z $(squeue -h -o '%A' 2>/dev/null) ]] && break
        sleep 0.5
      done
    fi
  fi
  stop_pids slurmd slurmctld munged
}

case ${1:-start} in
start) start_cluster ;;
stop) stop_cluster ;;
status)
  for d in munged slurmctld slurmd; do
    echo "$d: $(pid_of "$d" || echo 'not running')"
  done
  pid_of slurmctld >/dev/null && sinfo -N -l
  ;;
*)
  echo "usage: $0 [start|stop|status]" >&2
  exit 2
  ;;
esac
