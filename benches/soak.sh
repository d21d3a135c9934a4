#!/usr/bin/env bash
# The load test of docs/robustness.md: the plant at 1 kHz (realtime clock) against a
# controller, with a recorder attached, for MINUTES minutes. Samples every process's
# RSS every 10 s and prints the plant's summary (deadline misses, lateness) and the
# RSS at the start and the end of the run.
#
#   benches/soak.sh [MINUTES=10] [POLICY=exact] [OUT=runs/soak]
set -euo pipefail
minutes=${1:-10}
policy=${2:-exact}
out=${3:-runs/soak}
cbfd=${CBFD:-target/release/cbfd}
mkdir -p "$out"
# An episode at 1 kHz is about 11 s of wall time (the goal is ~11 s away).
episodes=$(( minutes * 60 / 11 ))
instance="soak$$"
"$cbfd" up --config config/water_vehicle.toml --instance "$instance" --policy "$policy" \
    --clock realtime --rate 1000 --episodes "$episodes" --disturbance random \
    --record "$out/soak.rrd" --record-every 10 --record-no-footer --json \
    > "$out/summary.json" 2> "$out/up.log" &
up=$!
# Whatever happens to this script, the daemon it started stops (by its id).
trap 'kill -INT "$up" 2>/dev/null || true' EXIT
echo "time_s,pid,role,rss_kb" > "$out/rss.csv"
start=$(date +%s)
while kill -0 "$up" 2>/dev/null; do
    now=$(( $(date +%s) - start ))
    { grep -o '\[up\] [a-z]* started (pid [0-9]*)' "$out/up.log" 2>/dev/null || true; } |
        while read -r _ role _ _ pid; do
            pid=${pid%)}
            rss=$(awk '/^VmRSS/ {print $2}' "/proc/$pid/status" 2>/dev/null || true)
            if [ -n "$rss" ]; then echo "$now,$pid,$role,$rss" >> "$out/rss.csv"; fi
        done
    sleep 10
done
wait "$up"
echo "summary: $out/summary.json"
python3 - "$out" <<'PY'
import csv, json, sys
out = sys.argv[1]
s = json.load(open(f"{out}/summary.json"))
print(f"episodes {s['episodes']}, steps {s['steps']}, deadline misses {s.get('deadline_misses')}, "
      f"lateness {s.get('lateness_us')}, round trip {s.get('round_trip_us')}")
rows = list(csv.DictReader(open(f"{out}/rss.csv")))
for role in sorted({r['role'] for r in rows}):
    rs = [r for r in rows if r['role'] == role]
    # the first sample after 30 s (warm) against the last
    warm = next((r for r in rs if int(r['time_s']) >= 30), rs[0])
    print(f"{role}: RSS {warm['rss_kb']} kB at {warm['time_s']} s -> {rs[-1]['rss_kb']} kB at {rs[-1]['time_s']} s")
PY
