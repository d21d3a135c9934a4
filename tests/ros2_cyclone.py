"""A ROS 2 peer that cbfd did not write: Eclipse Cyclone DDS (its Python package),
speaking the ROS 2 wire as rmw_cyclonedds_cpp does (topic `rt/<ns>/<name>`, type
`<pkg>::msg::dds_::<Name>_`, XCDR1). Run by `tests/ros2.rs`.

    python ros2_cyclone.py DOMAIN STATES_JSON

Writes each state of STATES_JSON (a list of lists; an entry may be "nan" or "inf")
on rt/cbfd/state with its own source timestamp, reads what comes back on
rt/cbfd/control and rt/cbfd/control_status, and prints one JSON object per state:
the stamp it wrote, the control's data and label, the stamp read back, and the
diagnostic's level, message and values.
"""

import json
import sys
import time
from dataclasses import dataclass
from typing import List

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import float64, int32, sequence, uint8, uint32
import cyclonedds.idl.annotations as annotate
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
@annotate.final
class MultiArrayDimension_(IdlStruct, typename="std_msgs::msg::dds_::MultiArrayDimension_"):
    label: str
    size: uint32
    stride: uint32


@dataclass
@annotate.final
class MultiArrayLayout_(IdlStruct, typename="std_msgs::msg::dds_::MultiArrayLayout_"):
    dim: sequence[MultiArrayDimension_]
    data_offset: uint32


@dataclass
@annotate.final
class Float64MultiArray_(IdlStruct, typename="std_msgs::msg::dds_::Float64MultiArray_"):
    layout: MultiArrayLayout_
    data: sequence[float64]


@dataclass
@annotate.final
class Time_(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
@annotate.final
class Header_(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time_
    frame_id: str


@dataclass
@annotate.final
class KeyValue_(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str
    value: str


@dataclass
@annotate.final
class DiagnosticStatus_(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    level: uint8
    name: str
    message: str
    hardware_id: str
    values: sequence[KeyValue_]


@dataclass
@annotate.final
class DiagnosticArray_(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    header: Header_
    status: sequence[DiagnosticStatus_]


def label_stamp(label: str):
    """The ns of a control's `stamp=<sec>.<nanosec>` label, or None."""
    if not label.startswith("stamp=") or "." not in label:
        return None
    sec, nanosec = label[len("stamp="):].split(".")
    return int(sec) * 1_000_000_000 + int(nanosec)


def take_control(reader, stamp):
    """The control that answers the state stamped `stamp`, among those that came."""
    found = None
    for c in reader.take(16):
        label = c.layout.dim[0].label if c.layout.dim else ""
        t = label_stamp(label)
        # The RTPS clock has 2^-32 s ticks: a stamp comes back within 1 ns.
        if t is not None and abs(t - stamp) <= 1:
            found = {"data": list(c.data), "label": label, "label_stamp": t,
                     "source_timestamp": c.sample_info.source_timestamp}
    return found


def main() -> None:
    domain = int(sys.argv[1])
    states: List[List[float]] = [[float(v) for v in s] for s in json.loads(sys.argv[2])]
    xcdr1 = Policy.DataRepresentation(use_cdrv0_representation=True)
    stream = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1), xcdr1)
    reliable = Qos(
        Policy.Reliability.Reliable(duration(milliseconds=100)),
        Policy.History.KeepLast(100),
        xcdr1,
    )
    dp = DomainParticipant(domain)
    state_w = DataWriter(dp, Topic(dp, "rt/cbfd/state", Float64MultiArray_, qos=stream), qos=stream)
    control_r = DataReader(dp, Topic(dp, "rt/cbfd/control", Float64MultiArray_, qos=stream), qos=stream)
    diag_r = DataReader(dp, Topic(dp, "rt/cbfd/control_status", DiagnosticArray_, qos=reliable), qos=reliable)

    for x in states:
        # Discovery first, then each state until its diagnostic comes back.
        result = None
        deadline = time.time() + 20.0
        while result is None and time.time() < deadline:
            stamp = time.time_ns()
            sample = Float64MultiArray_(
                layout=MultiArrayLayout_(dim=[MultiArrayDimension_("x", len(x), len(x))], data_offset=0),
                data=x,
            )
            state_w.write(sample, timestamp=stamp)
            wait_until = time.time() + 0.5
            control = None
            while time.time() < wait_until:
                control = take_control(control_r, stamp) or control
                for d in diag_r.take(16):
                    t = d.header.stamp.sec * 1_000_000_000 + d.header.stamp.nanosec
                    # The RTPS clock has 2^-32 s ticks: a stamp comes back within 1 ns.
                    if abs(t - stamp) <= 1 and d.status:
                        s = d.status[0]
                        result = {
                            "sent_stamp": stamp,
                            "diagnostic_stamp": t,
                            "level": int(s.level),
                            "message": s.message,
                            "values": {kv.key: kv.value for kv in s.values},
                        }
                if result is not None:
                    # The control (if any) was written before its diagnostic.
                    time.sleep(0.05)
                    result["control"] = take_control(control_r, stamp) or control
                    break
                time.sleep(0.002)
        if result is None:
            print(json.dumps({"error": "no diagnostic within 20 s", "state": [str(v) for v in x]}))
            sys.exit(1)
        print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
