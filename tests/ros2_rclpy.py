"""ROS 2 peers that cbfd did not write: rclpy on Fast DDS (the ROS 2 wheels of the
Python registry, `rmw_fastrtps_cpp`, ROS 2's default middleware). Run by
`tests/ros2.rs`, one mode per call, in the DDS domain ROS_DOMAIN_ID; each prints
one JSON object per line.

    python ros2_rclpy.py filter CASES_JSON    # a robot and a teleop ask the filter
    python ros2_rclpy.py drive X Y YAW SECONDS [direct]  # a closed loop at 50 Hz
    python ros2_rclpy.py timeouts             # the filter's fail-safe, timed
    python ros2_rclpy.py nan                  # NaN odometry
    python ros2_rclpy.py graph NODE NS        # what the ROS graph lists of a node
    python ros2_rclpy.py controller STATES_JSON  # `cbfd ros2 controller`'s controls
    python ros2_rclpy.py latency SAMPLES      # odometry -> cmd_vel, p50 and p99
    python ros2_rclpy.py echo                 # /cbfd/state, /cbfd/control, /diagnostics
"""

import json
import math
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

NS = "/cbfd"


def odometry(x, y, yaw, speed=0.0, stamp_ns=None):
    m = Odometry()
    stamp_ns = time.time_ns() if stamp_ns is None else stamp_ns
    m.header.stamp.sec = stamp_ns // 1_000_000_000
    m.header.stamp.nanosec = stamp_ns % 1_000_000_000
    m.header.frame_id = "odom"
    m.child_frame_id = "base_link"
    m.pose.pose.position.x = float(x)
    m.pose.pose.position.y = float(y)
    m.pose.pose.orientation.z = math.sin(yaw / 2.0)
    m.pose.pose.orientation.w = math.cos(yaw / 2.0)
    m.twist.twist.linear.x = float(speed)
    return m


def twist(linear_x, angular_z):
    t = Twist()
    t.linear.x = float(linear_x)
    t.angular.z = float(angular_z)
    return t


def stamp_of(header):
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


class Peer:
    """One rclpy node with the filter's topics from the other side."""

    def __init__(self, name, cmd_vel=NS + "/cmd_vel"):
        self.node = rclpy.create_node(name)
        self.odom = self.node.create_publisher(Odometry, NS + "/odom", 10)
        self.nominal = self.node.create_publisher(Twist, NS + "/cmd_vel_nominal", 10)
        self.cmd_vel = []  # (arrival time, Twist)
        self.records = []
        self.diagnostics = []
        self.controls = []
        self.node.create_subscription(Twist, cmd_vel, lambda m: self.cmd_vel.append((time.monotonic(), m)), 100)
        self.node.create_subscription(DiagnosticArray, NS + "/control_status", self.records.append, 100)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 100)
        self.node.create_subscription(Float64MultiArray, NS + "/control", self.controls.append, 100)

    def spin(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(self.node, timeout_sec=0.002)

    def record_for(self, stamp):
        for d in self.records:
            if stamp_of(d.header) == stamp and d.status:
                return d.status[0]
        return None


def level(status):
    """A status's level as an int (rclpy gives a ROS `byte` as one-byte bytes)."""
    v = status.level
    return v[0] if isinstance(v, (bytes, bytearray)) else int(v)


def values(status):
    return {kv.key: kv.value for kv in status.values}


def same(text, expected):
    """Whether a record's `[a, b]` equals `expected` (the command this case sent, and
    not the last case's, which may still be the filter's latest)."""
    try:
        got = json.loads(text)
    except (TypeError, ValueError):
        return False
    return len(got) == len(expected) and all(abs(a - b) <= 1e-12 for a, b in zip(got, expected))


def mode_filter(cases):
    """Each case: a state (x, y, yaw, speed) and a nominal (linear_x, angular_z). The
    teleop's command goes first; then the robot's odometry, until the filter's record
    for it says it filtered this command. Prints the record and the cmd_vel after it."""
    peer = Peer("rclpy_robot")
    for case in cases:
        (x, y, yaw, speed), (lin, ang) = case["state"], case["nominal"]
        deadline = time.monotonic() + 20.0
        found = None
        while found is None and time.monotonic() < deadline:
            peer.nominal.publish(twist(lin, ang))
            peer.spin(0.02)
            stamp = time.time_ns()
            peer.cmd_vel.clear()
            peer.odom.publish(odometry(x, y, yaw, speed, stamp))
            until = time.monotonic() + 0.3
            while found is None and time.monotonic() < until:
                peer.spin(0.005)
                r = peer.record_for(stamp)
                if r is not None and level(r) <= 1 and same(values(r).get("u_ref"), case["u_ref"]):
                    found = r
        if found is None:
            print(json.dumps({"error": "no record of the filtered command", "case": case}))
            sys.exit(1)
        peer.spin(0.05)  # the cmd_vel was written before the record
        t = peer.cmd_vel[-1][1]
        print(json.dumps({
            "values": values(found),
            "cmd_vel": [t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z],
        }), flush=True)


def mode_drive(x, y, yaw, seconds, direct):
    """A unicycle integrated at 50 Hz from cmd_vel, publishing Odometry; a teleop
    asking for straight ahead at 1 m/s. `direct`: the teleop drives the robot itself."""
    node = rclpy.create_node("rclpy_sim")
    odom = node.create_publisher(Odometry, NS + "/odom", 10)
    nominal_topic = NS + "/cmd_vel" if direct else NS + "/cmd_vel_nominal"
    nominal = node.create_publisher(Twist, nominal_topic, 10)
    latest = {"cmd": None}
    node.create_subscription(Twist, NS + "/cmd_vel", lambda m: latest.__setitem__("cmd", m), 10)
    # Discovery: wait until a moving command comes back (before the teleop's first
    # command reaches it, the filter answers with the stop command), at most 20 s.
    start_wait = time.monotonic()
    while (latest["cmd"] is None or is_stop(latest["cmd"])) and time.monotonic() - start_wait < 20.0:
        nominal.publish(twist(1.0, 0.0))
        odom.publish(odometry(x, y, yaw))
        rclpy.spin_once(node, timeout_sec=0.02)
    dt = 0.02
    t = 0.0
    next_tick = time.monotonic()
    while t < seconds:
        nominal.publish(twist(1.0, 0.0))
        cmd = latest["cmd"] or twist(0.0, 0.0)
        v, w = cmd.linear.x, cmd.angular.z
        x += v * math.cos(yaw) * dt
        y += v * math.sin(yaw) * dt
        yaw = math.atan2(math.sin(yaw + w * dt), math.cos(yaw + w * dt))
        t += dt
        odom.publish(odometry(x, y, yaw, v))
        print(json.dumps({"t": t, "x": [x, y, yaw], "v": v, "w": w}), flush=True)
        next_tick += dt
        while time.monotonic() < next_tick:
            rclpy.spin_once(node, timeout_sec=max(0.0, next_tick - time.monotonic()))


def is_stop(t):
    return all(v == 0.0 for v in (t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z))


def mode_timeouts():
    """Odometry at 50 Hz and a nominal command at 20 Hz; then the command stops, then
    (with the command back) the odometry stops. Prints how long after each stop the
    filter's stop command came."""
    peer = Peer("rclpy_robot")
    x, y, yaw = 8.5, 8.0, -2.0

    def run(seconds, with_odom, with_nominal):
        end = time.monotonic() + seconds
        k = 0
        while time.monotonic() < end:
            if with_odom:
                peer.odom.publish(odometry(x, y, yaw))
            if with_nominal and k % 2 == 0:
                peer.nominal.publish(twist(1.0, 0.3))
            k += 1
            peer.spin(0.02)

    def moving():
        return peer.cmd_vel and not is_stop(peer.cmd_vel[-1][1])

    deadline = time.monotonic() + 20.0
    while not moving() and time.monotonic() < deadline:
        run(0.2, True, True)
    if not moving():
        print(json.dumps({"error": "the filter never sent a moving command"}))
        sys.exit(1)
    result = {}
    for what, odom_on, nominal_on in (("nominal", True, False), ("state", False, True)):
        run(0.5, True, True)
        moving_before = moving()
        peer.cmd_vel.clear()
        stopped_at = time.monotonic()
        run(1.5, odom_on, nominal_on)
        first_stop = next((t for t, m in peer.cmd_vel if is_stop(m)), None)
        moving_after_stop = any(not is_stop(m) for t, m in peer.cmd_vel if first_stop is not None and t > first_stop)
        result[what] = {
            "moving_before": moving_before,
            "stop_after_s": None if first_stop is None else first_stop - stopped_at,
            "moving_after_stop": moving_after_stop,
            "warn": any(level(s) == 1 and "stop" in s.message for d in peer.diagnostics for s in d.status),
        }
        peer.diagnostics.clear()
    print(json.dumps(result), flush=True)


def mode_nan():
    """Good odometry, then odometry with a NaN position: an ERROR on /diagnostics and
    the stop command, and no moving command after it."""
    peer = Peer("rclpy_robot")
    deadline = time.monotonic() + 20.0
    while not (peer.cmd_vel and not is_stop(peer.cmd_vel[-1][1])) and time.monotonic() < deadline:
        peer.nominal.publish(twist(1.0, 0.3))
        peer.odom.publish(odometry(8.5, 8.0, -2.0))
        peer.spin(0.05)
    peer.cmd_vel.clear()
    peer.diagnostics.clear()
    sent = time.monotonic()
    for _ in range(10):
        peer.nominal.publish(twist(1.0, 0.3))
        peer.odom.publish(odometry(float("nan"), 8.0, -2.0))
        peer.spin(0.02)
    peer.spin(0.3)
    errors = [s for d in peer.diagnostics for s in d.status if level(s) == 2]
    print(json.dumps({
        "commands": len(peer.cmd_vel),
        "all_stop": all(is_stop(m) for t, m in peer.cmd_vel),
        "first_after_s": peer.cmd_vel[0][0] - sent if peer.cmd_vel else None,
        "errors": [{"name": s.name, "message": s.message, "values": values(s)} for s in errors],
    }), flush=True)


def mode_graph(name, namespace):
    """The node's publishers and subscriptions as the ROS graph lists them."""
    node = rclpy.create_node("rclpy_graph")
    deadline = time.monotonic() + 20.0
    pubs, subs = [], []
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
        names = node.get_node_names_and_namespaces()
        if (name, namespace) in names:
            pubs = node.get_publisher_names_and_types_by_node(name, namespace)
            subs = node.get_subscriber_names_and_types_by_node(name, namespace)
            if pubs and subs:
                break
    print(json.dumps({
        "nodes": node.get_node_names_and_namespaces(),
        "publishers": {t: types for t, types in pubs},
        "subscriptions": {t: types for t, types in subs},
    }), flush=True)


def mode_controller(states):
    """States on /cbfd/state with a stamp label; the controller's controls back."""
    node = rclpy.create_node("rclpy_plant")
    pub = node.create_publisher(Float64MultiArray, NS + "/state", 10)
    controls = []
    node.create_subscription(Float64MultiArray, NS + "/control", controls.append, 100)
    for x in states:
        found = None
        deadline = time.monotonic() + 20.0
        while found is None and time.monotonic() < deadline:
            stamp = time.time_ns()
            label = "stamp=%d.%09d" % (stamp // 1_000_000_000, stamp % 1_000_000_000)
            m = Float64MultiArray()
            m.layout.dim = [MultiArrayDimension(label=label, size=len(x), stride=len(x))]
            m.data = [float(v) for v in x]
            pub.publish(m)
            until = time.monotonic() + 0.3
            while found is None and time.monotonic() < until:
                rclpy.spin_once(node, timeout_sec=0.005)
                found = next((c for c in controls if c.layout.dim and c.layout.dim[0].label == label), None)
        if found is None:
            print(json.dumps({"error": "no control", "state": x}))
            sys.exit(1)
        print(json.dumps({"state": x, "control": list(found.data)}), flush=True)


def mode_latency(samples):
    """The round trip odometry -> cmd_vel through the filter, as an rclpy node sees
    it (its own executor included): p50 and p99 over `samples`, in microseconds."""
    peer = Peer("rclpy_robot")
    deadline = time.monotonic() + 20.0
    while not (peer.cmd_vel and not is_stop(peer.cmd_vel[-1][1])) and time.monotonic() < deadline:
        peer.nominal.publish(twist(1.0, 0.3))
        peer.odom.publish(odometry(8.5, 8.0, -2.0))
        peer.spin(0.05)
    rtts = []
    for k in range(samples):
        if k % 20 == 0:
            peer.nominal.publish(twist(1.0, 0.3))
            peer.spin(0.001)
        peer.cmd_vel.clear()
        t0 = time.monotonic()
        peer.odom.publish(odometry(8.5, 8.0, -2.0))
        until = t0 + 1.0
        while not peer.cmd_vel and time.monotonic() < until:
            rclpy.spin_once(peer.node, timeout_sec=0.001)
        if peer.cmd_vel:
            rtts.append(peer.cmd_vel[0][0] - t0)
    rtts.sort()
    pick = lambda q: rtts[min(len(rtts) - 1, int(q * len(rtts)))] * 1e6
    print(json.dumps({"samples": len(rtts), "p50_us": pick(0.5), "p99_us": pick(0.99)}), flush=True)


def mode_echo():
    """What `ros2 topic echo` would show, with ROS's default QoS: every state and
    control on /cbfd, and /diagnostics, until 3 s pass with nothing new (at most
    120 s). Says "echo ready" on stderr once subscribed, then prints the states, the
    controls, and the statuses' names."""
    node = rclpy.create_node("rclpy_echo")
    states, controls, statuses = [], [], set()
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Float64MultiArray, NS + "/state", lambda m: states.append(list(m.data)), qos)
    node.create_subscription(Float64MultiArray, NS + "/control", lambda m: controls.append(list(m.data)), qos)
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: statuses.update(s.name for s in m.status), qos)
    print("echo ready", file=sys.stderr, flush=True)
    start = last = time.monotonic()
    seen = 0
    while time.monotonic() - start < 120.0:
        rclpy.spin_once(node, timeout_sec=0.05)
        if len(states) + len(controls) != seen:
            seen, last = len(states) + len(controls), time.monotonic()
        elif seen and time.monotonic() - last > 3.0:
            break
    print(json.dumps({"states": states, "controls": controls, "statuses": sorted(statuses)}), flush=True)


def main():
    rclpy.init()
    mode, args = sys.argv[1], sys.argv[2:]
    try:
        if mode == "filter":
            mode_filter(json.loads(args[0]))
        elif mode == "drive":
            mode_drive(float(args[0]), float(args[1]), float(args[2]), float(args[3]), len(args) > 4)
        elif mode == "timeouts":
            mode_timeouts()
        elif mode == "nan":
            mode_nan()
        elif mode == "graph":
            mode_graph(args[0], args[1])
        elif mode == "echo":
            mode_echo()
        elif mode == "latency":
            mode_latency(int(args[0]))
        elif mode == "controller":
            mode_controller(json.loads(args[0]))
        else:
            sys.exit("unknown mode " + mode)
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
