"""How the graph's data travel in standard ROS 2 messages (SI units, REP 103).

Series (feedforward, applied voltage, ground truth, exposure positions, estimates, beta) are
std_msgs/Float64MultiArray with a three-dimensional layout:

    dim[0]  label "run=<r> trial=<j> t0_ns=<ns> rate_hz=<f> start=<k0> [more key=value]", size 1
    dim[1]  label "stage",  size n   (stride K)
    dim[2]  label "sample", size K   (stride 1)

`run` tells one experiment run (a start after a reset) from another, `trial` is 1-based, `t0_ns`
the sim time of the trial's sample k = 0, `rate_hz` the sample rate of the series and `start` the
index of its first sample on that rate's grid. Values are volts or metres.

Timestamped events carry the same keys in `header.frame_id` ("run=1 trial=3 frame=5"):
the camera trigger (std_msgs/Header) and the camera measurement (sensor_msgs/JointState, one
name per stage, position in metres, NaN for a rejected match, effort = NCC match score).
Trial reports and metrics are diagnostic_msgs/DiagnosticStatus with key/value pairs (floats
written with repr, so they read back exactly).
"""
from __future__ import annotations

from array import array

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

UM = 1e-6  # metres per micrometre

# A trial's feedforward: a late subscriber still gets the last one.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Subscribing to a latched topic: the last one on joining, and no message lost in a burst.
LATCHED_SUB_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Streams inside a trial: nothing may be lost or reordered.
STREAM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
# Per-trial results: kept for late joiners (a restarted ILC's first metrics reach the driver and
# the recorder even if it published them before discovery had matched them).
RESULTS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Status: latched so a driver that subscribes late sees the current state.
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
SENSOR_QOS = qos_profile_sensor_data


class WireError(ValueError):
    """A message that does not follow the conventions above."""


def encode_meta(meta: dict) -> str:
    for k, v in meta.items():
        if " " in str(k) or " " in str(v) or "=" in str(k):
            raise WireError(f"meta key/value {k!r}={v!r} may not contain spaces")
    return " ".join(f"{k}={v}" for k, v in meta.items())


def decode_meta(text: str) -> dict:
    out = {}
    for token in text.split():
        if "=" not in token:
            raise WireError(f"meta token {token!r} is not key=value (in {text!r})")
        k, v = token.split("=", 1)
        out[k] = v
    return out


def meta_int(meta: dict, key: str) -> int:
    try:
        return int(meta[key])
    except (KeyError, ValueError):
        raise WireError(f"meta needs an integer {key!r}, got {meta}") from None


def trial_key(meta: dict) -> tuple[int, int, int]:
    """(run, trial, attempt) that a message's meta names; attempt 1 when it says none."""
    return meta_int(meta, "run"), meta_int(meta, "trial"), int(meta.get("attempt", 1))


def meta_float(meta: dict, key: str) -> float:
    try:
        return float(meta[key])
    except (KeyError, ValueError):
        raise WireError(f"meta needs a number {key!r}, got {meta}") from None


def series_msg(meta: dict, values: np.ndarray, scale: float = 1.0) -> Float64MultiArray:
    """values (n, K) in core units times scale (e.g. UM for um -> m)."""
    values = np.atleast_2d(np.asarray(values, dtype=float))
    n, k = values.shape
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=encode_meta(meta), size=1, stride=n * k),
                      MultiArrayDimension(label="stage", size=n, stride=k),
                      MultiArrayDimension(label="sample", size=k, stride=1)]
    msg.layout.data_offset = 0
    data = values * scale if scale != 1.0 else values
    msg.data = array("d", np.ascontiguousarray(data).tobytes())
    return msg


def parse_series(msg: Float64MultiArray, scale: float = 1.0):
    """(meta, values (n, K)) with values divided by scale; WireError on a malformed layout."""
    dims = msg.layout.dim
    if len(dims) != 3 or dims[1].label != "stage" or dims[2].label != "sample" or dims[0].size != 1:
        raise WireError("series layout must be [meta(1), stage(n), sample(K)]")
    n, k = dims[1].size, dims[2].size
    data = np.frombuffer(msg.data, dtype=float) if len(msg.data) else np.zeros(0)
    if msg.layout.data_offset != 0 or data.size != n * k:
        raise WireError(f"series holds {data.size} values, layout says {n} x {k}")
    values = data.reshape(n, k)
    if scale != 1.0:
        values = values / scale
    return decode_meta(dims[0].label), values


def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def set_stamp(stamp, ns: int):
    stamp.sec, stamp.nanosec = divmod(int(ns), 1_000_000_000)


def measurement_msg(meta: dict, t_ns: int, x_um, score) -> JointState:
    msg = JointState()
    set_stamp(msg.header.stamp, t_ns)
    msg.header.frame_id = encode_meta(meta)
    x_um = np.asarray(x_um, dtype=float)
    msg.name = [f"stage{i}" for i in range(len(x_um))]
    msg.position = array("d", (x_um * UM).tobytes())
    msg.effort = array("d", np.asarray(score, dtype=float).tobytes())
    return msg


def parse_measurement(msg: JointState):
    """(meta, t_ns, x_um (n,) NaN where rejected, score (n,))."""
    x = np.frombuffer(msg.position, dtype=float) if len(msg.position) else np.zeros(0)
    score = np.frombuffer(msg.effort, dtype=float) if len(msg.effort) else np.zeros(0)
    if len(msg.name) != x.size or score.size != x.size:
        raise WireError("measurement needs one position and one score per stage name")
    return decode_meta(msg.header.frame_id), stamp_ns(msg.header.stamp), x / UM, score


def status_msg(name: str, level: int, message: str, values: dict) -> DiagnosticStatus:
    msg = DiagnosticStatus()
    msg.level = bytes([level]) if isinstance(level, int) else level
    msg.name = name
    msg.message = message
    msg.hardware_id = "mems_ilc_ros"
    msg.values = [KeyValue(key=str(k), value=(repr(float(v)) if isinstance(v, (float, np.floating)) else str(v)))
                  for k, v in values.items()]
    return msg


def status_values(msg: DiagnosticStatus) -> dict:
    return {kv.key: kv.value for kv in msg.values}


def level_of(msg: DiagnosticStatus) -> int:
    lv = msg.level
    return lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv)


OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
