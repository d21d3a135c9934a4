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
# With a Python that has rclpy on Fast DDS (the venv .ci/run makes): the filter's
# odometry -> cmd_vel round trip as an rclpy node sees it, its executor included.
if [ -n "${CBFD_RCLPY_PYTHON:-}" ]; then
    echo "== Fast DDS (an rclpy robot through cbfd ros2 filter: odometry -> cmd_vel)"
    FILTER_DOMAIN="${FILTER_DOMAIN:-78}"
    "$CBFD" ros2 filter --config "$CONFIG" --domain "$FILTER_DOMAIN" &
    FILTER_PID=$!
    trap 'kill -INT "$FILTER_PID" 2>/dev/null || true' EXIT
    ROS_DOMAIN_ID="$FILTER_DOMAIN" RMW_IMPLEMENTATION=rmw_fastrtps_cpp \
        "$CBFD_RCLPY_PYTHON" tests/ros2_rclpy.py latency "$SAMPLES"
    kill -INT "$FILTER_PID"; wait "$FILTER_PID"; trap - EXIT
fi
