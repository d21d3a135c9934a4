#!/usr/bin/env bash
# The state-to-control round trip over iceoryx2 and over DDS, one after the other in
# one run, each against a controller process the bench starts (docs/ros2.md).
#   bash benches/ros2_round_trip.sh [config] [samples]
set -euo pipefail
cd "$(dirname "$0")/.."
CONFIG="${1:-config/water_vehicle.toml}"
SAMPLES="${2:-20000}"
CBFD="${CBFD:-target/release/cbfd}"
echo "== iceoryx2 (cbfd bench, round trips through cbfd controller)"
"$CBFD" bench --config "$CONFIG" --policies exact --samples "$SAMPLES"
echo "== DDS (cbfd ros2 bench, round trips through cbfd ros2 controller)"
"$CBFD" ros2 bench --config "$CONFIG" --policy exact --samples "$SAMPLES" --domain "${DOMAIN:-77}"
