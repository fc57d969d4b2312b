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

from .core import auth

UM = 1e-6  # metres per micrometre
MAC = "mac"  # the key of a message's tag (core/auth.py): the last meta token / key value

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


class AuthFailure(WireError):
    """A message without the run's tag, or with a wrong one: not from a node of this run."""


def _split_mac(text: str):
    """(text without its trailing ' mac=<tag>', tag or None)."""
    head, sep, tail = text.rpartition(f" {MAC}=")
    if not sep or " " in tail:
        return text, None
    return head, tail


def _check_tag(key, tag_hex, what, *parts):
    if key is not None and not auth.verify(key, tag_hex, *parts):
        raise AuthFailure(f"{what}: {'no' if not tag_hex else 'wrong'} tag (not from a node of this run)")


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


def series_msg(meta: dict, values: np.ndarray, scale: float = 1.0, key: bytes | None = None) -> Float64MultiArray:
    """values (n, K) in core units times scale (e.g. UM for um -> m); tagged with key (core/auth.py)."""
    values = np.atleast_2d(np.asarray(values, dtype=float))
    n, k = values.shape
    data = np.ascontiguousarray(values * scale if scale != 1.0 else values).tobytes()
    label = encode_meta(meta)
    if key is not None:
        label += f" {MAC}={auth.tag(key, label, f'{n}x{k}', data)}"
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=1, stride=n * k),
                      MultiArrayDimension(label="stage", size=n, stride=k),
                      MultiArrayDimension(label="sample", size=k, stride=1)]
    msg.layout.data_offset = 0
    msg.data = array("d", data)
    return msg


def parse_series(msg: Float64MultiArray, scale: float = 1.0, key: bytes | None = None):
    """(meta, values (n, K)) with values divided by scale; WireError on a malformed layout,
    AuthFailure when key is given and the tag is missing or wrong."""
    dims = msg.layout.dim
    if len(dims) != 3 or dims[1].label != "stage" or dims[2].label != "sample" or dims[0].size != 1:
        raise WireError("series layout must be [meta(1), stage(n), sample(K)]")
    n, k = dims[1].size, dims[2].size
    data = np.frombuffer(msg.data, dtype=float) if len(msg.data) else np.zeros(0)
    if msg.layout.data_offset != 0 or data.size != n * k:
        raise WireError(f"series holds {data.size} values, layout says {n} x {k}")
    label, tag_hex = _split_mac(dims[0].label)
    _check_tag(key, tag_hex, "series", label, f"{n}x{k}", data.tobytes())
    values = data.reshape(n, k)
    if scale != 1.0:
        values = values / scale
    return decode_meta(label), values


def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def set_stamp(stamp, ns: int):
    stamp.sec, stamp.nanosec = divmod(int(ns), 1_000_000_000)


def measurement_msg(meta: dict, t_ns: int, x_um, score, key: bytes | None = None) -> JointState:
    msg = JointState()
    set_stamp(msg.header.stamp, t_ns)
    x_um = np.asarray(x_um, dtype=float)
    pos = (x_um * UM).tobytes()
    eff = np.asarray(score, dtype=float).tobytes()
    text = encode_meta(meta)
    if key is not None:
        text += f" {MAC}={auth.tag(key, text, str(int(t_ns)), pos, eff)}"
    msg.header.frame_id = text
    msg.name = [f"stage{i}" for i in range(len(x_um))]
    msg.position = array("d", pos)
    msg.effort = array("d", eff)
    return msg


def parse_measurement(msg: JointState, key: bytes | None = None):
    """(meta, t_ns, x_um (n,) NaN where rejected, score (n,)); AuthFailure as parse_series."""
    x = np.frombuffer(msg.position, dtype=float) if len(msg.position) else np.zeros(0)
    score = np.frombuffer(msg.effort, dtype=float) if len(msg.effort) else np.zeros(0)
    if len(msg.name) != x.size or score.size != x.size:
        raise WireError("measurement needs one position and one score per stage name")
    text, tag_hex = _split_mac(msg.header.frame_id)
    t_ns = stamp_ns(msg.header.stamp)
    _check_tag(key, tag_hex, "measurement", text, str(t_ns), x.tobytes(), score.tobytes())
    return decode_meta(text), t_ns, x / UM, score


def trigger_msg(meta: dict, t_ns: int, key: bytes | None = None):
    """A camera trigger: std_msgs/Header stamped at the trigger instant, meta in frame_id."""
    from std_msgs.msg import Header
    text = encode_meta(meta)
    if key is not None:
        text += f" {MAC}={auth.tag(key, text, str(int(t_ns)))}"
    hdr = Header(frame_id=text)
    set_stamp(hdr.stamp, t_ns)
    return hdr


def parse_trigger(msg, key: bytes | None = None):
    """(meta, t_ns) of a camera trigger; AuthFailure as parse_series."""
    text, tag_hex = _split_mac(msg.frame_id)
    t_ns = stamp_ns(msg.stamp)
    _check_tag(key, tag_hex, "camera trigger", text, str(t_ns))
    return decode_meta(text), t_ns


def _status_parts(msg: DiagnosticStatus, kvs) -> list:
    return [msg.name, str(level_of(msg)), msg.message] + [f"{kv.key}={kv.value}" for kv in kvs]


def status_msg(name: str, level: int, message: str, values: dict, key: bytes | None = None) -> DiagnosticStatus:
    msg = DiagnosticStatus()
    msg.level = bytes([level]) if isinstance(level, int) else level
    msg.name = name
    msg.message = message
    msg.hardware_id = "mems_ilc_ros"
    kvs = [KeyValue(key=str(k), value=(repr(float(v)) if isinstance(v, (float, np.floating)) else str(v)))
           for k, v in values.items()]
    if key is not None:
        kvs.append(KeyValue(key=MAC, value=auth.tag(key, *_status_parts(msg, kvs))))
    msg.values = kvs
    return msg


def status_values(msg: DiagnosticStatus, key: bytes | None = None) -> dict:
    """The key values (without the tag); AuthFailure when key is given and the tag is missing or wrong."""
    kvs = list(msg.values)
    tag_hex = None
    if kvs and kvs[-1].key == MAC:
        tag_hex = kvs.pop().value
    _check_tag(key, tag_hex, f"status from {msg.name!r}", *_status_parts(msg, kvs))
    return {kv.key: kv.value for kv in kvs}


def level_of(msg: DiagnosticStatus) -> int:
    lv = msg.level
    return lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv)


OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
