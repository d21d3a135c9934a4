#!/usr/bin/env bash
# CI check of the shipped Slurm files under a real Slurm: starts the one-node cluster
# of ci-cluster.sh, submits deploy/slurm/evaluate.sbatch (the 16-task array, with a
# small EPISODES) and deploy/slurm/merge.sbatch (--dependency=afterok on it), both
# unchanged, waits for them, and checks that the merged evaluate.{json,md,png}
# equal those of the unsharded `cbfd evaluate` byte for byte. The cluster is stopped
# by pid on any exit.
#
#   CBFD=path/to/cbfd EPISODES=32 deploy/slurm/ci-check.sh
#
# CBFD defaults to target/release/cbfd of this checkout; it is copied into the state
# folder first, so a rebuild during the run does not change it under the jobs.
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
SRC=${CBFD:-$ROOT/target/release/cbfd}
EPISODES=${EPISODES:-32}
JOB_TIMEOUT=${SLURM_CI_JOB_TIMEOUT:-900}
export SLURM_CI_DIR=${SLURM_CI_DIR:-/tmp/cbfd-slurm}
CLUSTER=$ROOT/deploy/slurm/ci-cluster.sh
WORK=$SLURM_CI_DIR/check
T0=$SECONDS

log() { echo "ci-check: $*" >&2; }
[[ -x $SRC ]] || {
  log "error: no cbfd binary at $SRC (build it, or set CBFD)"
  exit 1
}

trap '"$CLUSTER" stop' EXIT
trap 'exit 130' INT TERM
"$CLUSTER" start >/dev/null
export SLURM_CONF=$SLURM_CI_DIR/slurm.conf
T_UP=$SECONDS

rm -rf "$WORK"
mkdir -p "$WORK"
cp "$SRC" "$WORK/cbfd"
export CBFD=$WORK/cbfd
export CONFIG=$ROOT/config/water_vehicle.toml
export EPISODES
export RESULTS=$WORK/results
cd "$ROOT"

job=$(sbatch --parsable --export=ALL --output="$WORK/slurm-%A_%a.out" \
  deploy/slurm/evaluate.sbatch)
merge=$(sbatch --parsable --export=ALL --output="$WORK/slurm-%j.out" \
  --dependency="afterok:$job" deploy/slurm/merge.sbatch)
log "submitted evaluate array job $job and merge job $merge ($EPISODES episodes per cell)"

# The unsharded run, on the same 2 cores meanwhile (Slurm's tasks run one at a time).
timeout "$JOB_TIMEOUT" "$CBFD" evaluate --config config/water_vehicle.toml --episodes "$EPISODES" --seed 1 \
  --out "$WORK/unsharded" --json >"$WORK/unsharded.stdout" 2>"$WORK/unsharded.stderr"
T_UNSHARDED=$SECONDS

# `scontrol show job` (no accounting storage here): one line per array task (pending
# tasks share one line). These never fail, so that set -e does not end the wait.
show() { scontrol -o show job "$1" 2>/dev/null || true; }
states() { show "$1" | grep -o 'JobState=[A-Z_]*' | cut -d= -f2 | sort | uniq -c | awk '{ printf "%s%s %s", (NR > 1 ? ", " : ""), $1, $2 }'; }
state_of() { show "$1" | grep -o 'JobState=[A-Z_]*' | head -n 1 | cut -d= -f2; }
dump() {
  local f
  { show "$job"; show "$merge"; } | awk '{ for (i = 1; i <= NF; i++)
    if ($i ~ /^(JobId|ArrayTaskId|JobState|Reason|ExitCode|RunTime)=/) printf "%s ", $i; print "" }' >&2
  for f in "$WORK"/slurm-*.out; do
    [[ -f $f ]] || continue
    echo "----- $f" >&2
    tail -n 20 "$f" >&2
  done
  tail -n 30 "$SLURM_CI_DIR"/log/slurmctld.log "$SLURM_CI_DIR"/log/slurmd.log >&2 || true
}
last=""
while :; do
  m=$(state_of "$merge")
  e=$(states "$job")
  case $m in
  COMPLETED) break ;;
  PENDING | CONFIGURING | RUNNING | COMPLETING) ;;
  *)
    log "error: merge job $merge ended ${m:-unknown to scontrol} (evaluate tasks: $e)"
    dump
    exit 1
    ;;
  esac
  # A failed task makes afterok unsatisfiable (ci-cluster.sh has Slurm cancel the
  # merge then); do not wait for that.
  if show "$job" | grep -qvE 'JobState=(PENDING|CONFIGURING|RUNNING|COMPLETING|COMPLETED) '; then
    log "error: an evaluate task did not complete (evaluate tasks: $e; merge: $m)"
    dump
    exit 1
  fi
  if ((SECONDS - T_UNSHARDED > JOB_TIMEOUT)); then
    log "error: the jobs did not finish in $JOB_TIMEOUT s (evaluate tasks: $e; merge: $m)"
    dump
    exit 1
  fi
  now="evaluate tasks: $e; merge: $m"
  [[ $now != "$last" ]] && log "$now"
  last=$now
  sleep 1
done
T_JOBS=$SECONDS
if [[ $(show "$job" | grep -c 'JobState=COMPLETED ') != 16 ]]; then
  log "error: not all 16 evaluate tasks completed"
  dump
  exit 1
fi
log "all 16 evaluate tasks and the merge completed"

ok=1
for f in evaluate.json evaluate.md evaluate.png; do
  if cmp "$RESULTS/merged/$f" "$WORK/unsharded/$f"; then
    log "merged $f equals the unsharded run's ($(wc -c <"$WORK/unsharded/$f") bytes)"
  else
    log "error: merged $f differs from the unsharded run's:"
    diff "$RESULTS/merged/$f" "$WORK/unsharded/$f" | head -n 40 >&2 || true
    ok=0
  fi
done
# --json prints the cells that evaluate.json holds.
if ! python3 -c 'import json,sys; a=json.load(open(sys.argv[1])); b=json.load(open(sys.argv[2])); sys.exit(a!=b)' \
  "$RESULTS/merged/evaluate.json" "$WORK/unsharded.stdout"; then
  log "error: the merged evaluate.json differs from the unsharded run's --json output"
  ok=0
fi
log "times: cluster up $((T_UP - T0)) s, unsharded run $((T_UNSHARDED - T_UP)) s," \
  "Slurm jobs $((T_JOBS - T_UP)) s after submission, total $((SECONDS - T0)) s"
((ok)) || exit 1
log "OK: 16 Slurm array tasks + afterok merge = the unsharded evaluate"
