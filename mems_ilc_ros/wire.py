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
from collections import Counter
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension

from . import cdr
from .core import auth
from .core.learner import METRIC_KEYS
from .core.trial_cycle import TrialId

UM = 1e-6  # metres per micrometre
MAC = "mac"  # the key of a message's tag (core/auth.py): the last meta token / key value
IMAGE_TYPE = "sensor_msgs/msg/Image"  # the ROS type of every image topic (its readers on the graph, a bag's frames)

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
# /diagnostics: what diagnostic_updater offers (keep last, reliable, volatile)
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
# plot streams: one message per sample, a trial's worth in a burst (the estimate comes whole)
PLOT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=20000, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


@dataclass(frozen=True)
class Topic:
    """One topic of the graph: its type, the QoS its publisher offers and its readers ask for, who
    publishes it and who reads it ("driver" is mems-ilc's own node, "sim" nodes use sim time)."""

    name: str
    type: type
    qos: QoSProfile
    sub_qos: QoSProfile
    publisher: str
    subscribers: tuple
    what: str
    recorded: bool = True


def _topics():
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image
    F, D = Float64MultiArray, DiagnosticStatus
    S, L, LS, R, ST = STREAM_QOS, LATCHED_QOS, LATCHED_SUB_QOS, RESULTS_QOS, STATUS_QOS
    J, P = JointState, PLOT_QOS
    rows = [
        ("ilc/feedforward", F, L, LS, "ilc_node", ("stage_node", "estimator_node"), "the trial's input u_j (V)"),
        ("ilc/reference", F, L, LS, "ilc_node", (), "the run's reference r(k) (m) and its rates"),
        ("ilc/metrics", D, R, R, "ilc_node", ("driver",), "a trial's scores (m), beta, refused counts"),
        ("ilc/status", D, ST, ST, "ilc_node", ("driver",), "the cycle's state and phase, refused counts"),
        ("ilc/command", D, S, S, "driver", ("ilc_node",), "start / reset of a mems-ilc run (tagged), and its seq"),
        ("stage/applied_voltage", F, S, S, "stage_node", ("estimator_node", "ilc_node"), "u(k) as applied (V)"),
        ("stage/ground_truth", F, S, S, "stage_node", ("ilc_node",), "the simulated device's x at f_g (m)"),
        ("stage/camera_trigger", Header, S, S, "stage_node", (),
         "trigger instants (stamp), frame ids; read by camera_node with frame_source: topic"),
        ("sim/exposure", F, S, S, "stage_node", ("camera_node",),
         "tip positions over the exposures of a tick's frames (m)"),
        ("stage/trial_done", D, S, S, "stage_node", ("estimator_node", "ilc_node"), "a trial played, interlock counts"),
        ("stage/status", D, ST, ST, "stage_node", ("ilc_node", "driver"), "state, limits, refused counts, boot"),
        ("camera/measurement", JointState, S, S, "camera_node", ("estimator_node", "ilc_node"),
         "matched positions (m, NaN: rejected) and scores at the trigger stamps"),
        ("camera/image_raw", Image, SENSOR_QOS, SENSOR_QOS, "camera_node", (), "rendered frames (mono8)"),
        ("camera/frames", Image, SENSOR_QOS, SENSOR_QOS, "camera driver", ("camera_node",),
         "a camera's frames (mono8, mono16, rgb8, bgr8; its own clock's stamps); read with frame_source: topic"),
        ("camera/status", D, ST, ST, "camera_node", ("ilc_node",),
         "frames matched, rejected; pairing counts (frames unpaired, doubled, triggers without frame)"),
        ("estimator/estimate", F, S, S, "estimator_node", ("ilc_node",), "x(k|K_f) at f_i (m), eq. 18-19"),
        ("estimator/beta", F, S, S, "estimator_node", ("ilc_node",), "beta per stage (eq. 21) and its flags"),
        ("estimator/mean_residual", F, S, S, "estimator_node", (), "mean residual of eq. 20 (m)"),
        ("estimator/status", D, ST, ST, "estimator_node", ("driver",), "frames used, beta passes"),
        ("trial_recorder/status", D, ST, ST, "trial_recorder", ("ilc_node", "driver"), "trials on disk"),
        ("/clock", Clock, S, S, "stage_node", ("sim",), "sim time"),
        ("/diagnostics", DiagnosticArray, DIAGNOSTICS_QOS, DIAGNOSTICS_QOS, "every node", (),
         "one DiagnosticStatus per node, numeric values (about 1 Hz and on each state change)"),
        # plot streams (publish_plot_streams): one JointState per sample, stamped in sim time, m
        ("plot/reference", J, P, P, "ilc_node", (), "r(k) at f_i, each trial, one message per sample"),
        ("plot/ground_truth", J, P, P, "stage_node", (), "x at f_g, one message per sample"),
        ("plot/estimate", J, P, P, "estimator_node", (), "x(k|K_f) at f_i, one message per sample"),
        ("plot/measurement", J, P, P, "camera_node", (), "matched x at f_c (NaN: rejected), one per frame"),
    ]
    # the recorder records every topic but the frames (record_images), its own status and /diagnostics
    unrecorded = ("camera/image_raw", "camera/frames", "trial_recorder/status", "/diagnostics")
    return {r[0]: Topic(*r, recorded=r[0] not in unrecorded) for r in rows}


TOPICS = _topics()


def match_events(node, kind: str):
    """Event callbacks ("pub" or "sub") that call node._on_matched() when the endpoint matches or loses
    a peer (diagnostics.Diagnostics sets it: the node's match report goes out after the events queued)."""
    from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks

    def on_matched(_info):
        hook = getattr(node, "_on_matched", None)
        if hook is not None:
            hook()
    return (PublisherEventCallbacks if kind == "pub" else SubscriptionEventCallbacks)(matched=on_matched)


def publisher(node, name: str):
    """node's publisher of topic `name`, with the table's type and QoS."""
    t = TOPICS[name]
    return node.create_publisher(t.type, name, t.qos, event_callbacks=match_events(node, "pub"))


def subscribe(node, name: str, callback, topic: str | None = None, qos: QoSProfile | None = None):
    """node's subscription to `name` (on `topic` when remapped), with the table's type and QoS (or qos).
    A topic of a type in RAW_TYPES hands its callback the message's CDR bytes, which the parse
    functions below read (cdr.py): rclpy does not build its message object."""
    t = TOPICS[name]
    if t.type is DiagnosticStatus:
        callback = _status_reader(node, name, callback)
    return node.create_subscription(t.type, topic or name, callback, qos or t.sub_qos,
                                    event_callbacks=match_events(node, "sub"), raw=t.type in RAW_TYPES)


def _status_reader(node, name: str, callback):
    """callback of a status topic, handed the status its CDR bytes hold (cdr.DiagnosticStatus: the fields
    and values of rclpy's, read-only; one decode in the process for all its readers, none for a status
    the process wrote). Bytes that are no status (rclpy would drop them, or hand over a string cut at a NUL
    or with its bad bytes replaced, whose tag then fails) are not handed over: a node with a
    malformed_status(topic) method is told (the ILC counts them as its cycle counts refused messages),
    else they are counted in the node's refused counts (malformed_<topic>) where it keeps them by name;
    logged the first time."""
    dropped = [0]

    def on_bytes(data):
        try:
            msg = status_of(data)
        except WireError as exc:
            dropped[0] += 1
            told = getattr(node, "malformed_status", None)
            refused = getattr(node, "refused", None)
            if callable(told):
                told(name)
            elif isinstance(refused, Counter):
                refused[f"malformed_{name}"] += 1
            if dropped[0] == 1:
                node.get_logger().warn(f"{name}: {exc}: dropped (later ones are counted only)")
            return
        return callback(msg)
    return on_bytes


# A node's match report (in its /diagnostics values): for each of its publishers of a graph topic the
# readers its writer has matched, for each subscription the writers its reader has matched. A sample
# reaches a reader only once both ends have matched (and a volatile one only if sent after that), so
# a run starts when every writer and reader of the graph's nodes has matched all of its counterparts.
MATCH_READERS, MATCH_WRITERS, MATCH_REPORT = "matched_readers:", "matched_writers:", "match_report"
UNMATCHED_TOPICS = ("/clock", "/diagnostics")  # /clock's readers are rclpy's time sources, unreported


def _relative(topic_name: str, namespace: str) -> str:
    prefix = namespace.rstrip("/") + "/"
    return topic_name[len(prefix):] if topic_name.startswith(prefix) else topic_name


def match_counts(node) -> dict:
    """{MATCH_READERS + topic: n, MATCH_WRITERS + topic: n} over node's endpoints on the graph's topics
    (names relative to the node's namespace, as in TOPICS), plus MATCH_REPORT: 1."""
    ns = node.get_namespace()
    out = {MATCH_REPORT: 1}
    for endpoints, prefix, matched in ((node.publishers, MATCH_READERS, lambda e: e.get_subscription_count()),
                                       (node.subscriptions, MATCH_WRITERS, lambda e: e.get_publisher_count())):
        for e in endpoints:
            t = _relative(e.topic_name, ns)
            if t in TOPICS and t not in UNMATCHED_TOPICS:
                out[prefix + t] = out.get(prefix + t, 0) + matched(e)
    return out


def unmatched(reports: dict) -> list:
    """What keeps a graph from being wholly matched, given {node: match report} of every node of it: for
    each topic, every writer among them must have matched at least as many readers as there are
    readers among them, and every reader as many writers (peers outside the graph may add to both)."""
    writers, readers = {}, {}
    for node, rep in reports.items():
        for k, n in rep.items():
            if k.startswith(MATCH_READERS):
                writers.setdefault(k[len(MATCH_READERS):], {})[node] = int(n)
            elif k.startswith(MATCH_WRITERS):
                readers.setdefault(k[len(MATCH_WRITERS):], {})[node] = int(n)
    out = []
    for topic in sorted(set(writers) | set(readers)):
        w, r = writers.get(topic, {}), readers.get(topic, {})
        out += [f"{topic}: {node}'s writer has matched {n} of {len(r)} readers ({', '.join(sorted(r))})"
                for node, n in sorted(w.items()) if n < len(r)]
        out += [f"{topic}: {node}'s reader has matched {n} of {len(w)} writers ({', '.join(sorted(w))})"
                for node, n in sorted(r.items()) if n < len(w)]
    return out


class WireError(ValueError):
    """A message that does not follow the conventions above."""


class AuthFailure(WireError):
    """A message without the run's tag, or with a wrong one: not from a node of this run."""


# the types whose CDR bytes cdr.py writes and reads: a camera frame's trigger, measurement and exposure,
# every series, and every status (a status topic's reader is handed the decoded status: _status_reader);
# the builders below give their bytes with raw=True, for a publisher to send as they are
RAW_TYPES = {Header: cdr.header_spare, JointState: cdr.joint_state_spare,
             Float64MultiArray: cdr.float64_multi_array_spare,
             DiagnosticStatus: cdr.diagnostic_status_spare}  # each: (message, bytes after its last field)
_BYTES = (bytes, bytearray, memoryview)


def decode(cls, data, strict: bool = False):
    """The message of type cls in CDR bytes data (a raw subscription's): for RAW_TYPES cdr.py's decoded
    message (strict: refusing spare bytes after it, as rosbags does), else rclpy's. WireError for bytes
    that are no message of the type."""
    read = RAW_TYPES.get(cls)
    if read is not None:
        return _raw(cls, lambda: read(data), strict)
    try:
        return deserialize_message(bytes(data), cls)
    except Exception as exc:  # noqa: BLE001 - bytes from any peer: rclpy's errors name no one type
        raise WireError(f"bytes that do not decode as {ros_type_name(cls)}: {exc}") from None


def _raw(cls, make, strict: bool):
    """The message of make()'s (message, spare bytes); WireError as decode."""
    try:
        return cdr.checked(make(), strict)
    except cdr.CdrError as exc:
        raise WireError(f"bytes that do not decode as {ros_type_name(cls)}: {exc}") from None


def _is_own(cls, data) -> bool:
    """A writer of this process made data: cdr.py's bytes of a cls message, no byte after."""
    return type(data) is bytes and (cls, data) in _own


def _strict(cls, data):
    """The message of a RAW_TYPES type in data, refusing more than 3 bytes after it (WireError); kept."""
    read = RAW_TYPES[cls]
    return _raw(cls, lambda: _decoded(read, data) if type(data) is bytes else read(data), True)


def check_decodes(cls, data: bytes) -> None:
    """decode(cls, data, strict=True) without the message: WireError for bytes that are no message of a
    RAW_TYPES type, or hold more than 3 bytes after it. The decode is kept for the parses of the same
    bytes (below): the recorder checks what the other nodes parse."""
    if not _is_own(cls, data):
        _strict(cls, data)


def decode_checked(cls, data: bytes):
    """check_decodes(cls, data) and the message: one decode (none for a writer's own bytes, whose decode is
    kept), for the recorder, which reads a status's values after it checks it."""
    return _message(data, cls) if _is_own(cls, data) else _strict(cls, data)


def ros_type_name(cls) -> str:
    """'std_msgs/msg/Float64MultiArray' for std_msgs.msg.Float64MultiArray."""
    return f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"


def _message(msg, cls):
    """msg itself, or the message its CDR bytes hold (for the parses below, which only read it: the message
    of bytes is kept for their next reader)."""
    if type(msg) is bytes:
        read = RAW_TYPES[cls]
        return _raw(cls, lambda: _decoded(read, msg), False)
    return decode(cls, msg) if isinstance(msg, _BYTES) else msg


def _split_mac(text: str):
    """(text without its trailing ' mac=<tag>', tag or None)."""
    head, sep, tail = text.rpartition(f" {MAC}=")
    if not sep or " " in tail:
        return text, None
    return head, tail


def _check_tag(key, tag_hex, what, *parts):
    if key is not None and not auth.verify(key, tag_hex, *parts):
        raise AuthFailure(f"{what}: {'no' if not tag_hex else 'wrong'} tag (not from a node of this run)")


# In one process (the graph's) the same bytes reach every reader of a topic: the estimator, the ILC and the
# recorder each parse every frame's measurement, and two or three nodes each series. Bytes decoded, or
# parsed under a key, give the same result every time, so the last bytes are kept with their result,
# whose arrays no reader can write (unless it asks for another scale: its own array; each reader gets its
# own meta dict, and a decoded message never leaves this module); a writer keeps the parse of its own
# bytes (_seed). Only bytes are kept (a raw subscription's message, not a message object, which its holder
# may change), up to KEPT_BYTES each (a frame's messages are 0.2 KB for one stage, 1.9 KB for 64; a long
# trial's series of many stages, hundreds of MB, would be held after its readers are done), the last
# _KEPT of each kind (a tick's frames are all measured, and sent, before the first is read): at most
# about 64 MB in all (a kept parse holds the bytes of its own key and of the decode it read or its writer's
# copy, and the writers' bytes are kept apart). A status's decode is its strings, one Python object each,
# about ten times its bytes for short ones: a status's is kept up to STATUS_KEPT_BYTES (a run's statuses are
# 0.2-2 KB; a 256-stage trial's metrics about 60 KB), a peer's 64 of them about 25 MB. What fails is not
# kept: it fails again.
_KEPT = 64
KEPT_BYTES = 1 << 18
STATUS_KEPT_BYTES = 1 << 14
_parsed, _decodes, _own = {}, {}, {}
_seeding = [True]  # the writers keep their parse (_seed): keep_own_parses


def keep_own_parses(on: bool) -> None:
    """Whether the writers keep the parse of their own bytes for readers in this process (on by default).
    run_node turns it off in a process of one node, where no reader takes the node's own messages from it:
    each kept parse cost its writer 2-11 us (a trigger, a measurement) for nobody. The readers' memo is
    kept either way, and so is a status's decode (status_msg): the node's own /diagnostics reads it."""
    _seeding[0] = bool(on)
    if not on:
        _parsed.clear(), _own.clear()


def _keep(memo: dict, k, v):
    if k not in memo and len(memo) >= _KEPT:
        del memo[next(iter(memo))]  # the oldest
    memo[k] = v
    return v


def _kept(memo: dict, k, make):
    got = memo.get(k)
    return _keep(memo, k, make()) if got is None else got


def _seed(parse, key, data: bytes, result, cls) -> bytes:
    """data, with what parse(data, key) gives kept for its readers in this process: a writer's own bytes
    (raw=True) of a message of type cls, whose parse it knows without decoding them or checking their tag
    (it made both), the same result, bit for bit (tested against the parse of the bytes); and that they
    are cdr.py's bytes of a cls message, for check_decodes."""
    if type(key) is bytes and len(data) <= KEPT_BYTES and _seeding[0]:
        try:
            got = result()
        except WireError:  # a meta the parse refuses (say, a tab in a value): its readers refuse it, nothing kept
            return data
        _keep(_parsed, (parse, key, data), got)
        _keep(_own, (cls, data), True)
    return data


def _decoded(read, data: bytes):
    """read(data): (message, spare bytes), kept."""
    limit = STATUS_KEPT_BYTES if read is cdr.diagnostic_status_spare else KEPT_BYTES
    return _kept(_decodes, (read, data), lambda: read(data)) if len(data) <= limit else read(data)


def _memoized(parse):
    def parse_bytes(msg, key):
        if type(msg) is not bytes or len(msg) > KEPT_BYTES or not (key is None or type(key) is bytes):
            return parse(msg, key)
        return _kept(_parsed, (parse, key, msg), lambda: parse(msg, key))
    return parse_bytes


def encode_meta(meta: dict) -> str:
    for k, v in meta.items():
        sk, sv = str(k), str(v)
        if " " in sk or " " in sv or "=" in sk or "\x00" in sk or "\x00" in sv:
            raise WireError(f"meta key/value {k!r}={v!r} may not contain spaces, NULs or '=' in the key")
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


def trial_key(meta: dict) -> TrialId:
    """(run, trial, attempt) that a message's meta names; attempt 1 when it says none."""
    try:
        attempt = int(meta.get("attempt", 1))
    except ValueError:
        raise WireError(f"meta needs an integer 'attempt', got {meta}") from None
    return TrialId(meta_int(meta, "run"), meta_int(meta, "trial"), attempt)


def format_keys(keys) -> str:
    """Trial keys as text: 'run:trial:attempt,...' (trial_recorder/status)."""
    return ",".join(f"{r}:{t}:{a}" for r, t, a in keys)


def parse_keys(text: str) -> set:
    """The inverse of format_keys; WireError on a malformed key."""
    out = set()
    for part in filter(None, (text or "").split(",")):
        try:
            r, t, a = part.split(":")
            out.add(TrialId(int(r), int(t), int(a)))
        except ValueError:
            raise WireError(f"trial key {part!r} is not run:trial:attempt") from None
    return out


def meta_float(meta: dict, key: str) -> float:
    try:
        return float(meta[key])
    except (KeyError, ValueError):
        raise WireError(f"meta needs a number {key!r}, got {meta}") from None


def series_msg(meta: dict, values: np.ndarray, scale: float = 1.0, key: bytes | None = None, raw: bool = False):
    """values (n, K) in core units times scale (e.g. UM for um -> m); tagged with key (core/auth.py).
    A Float64MultiArray, or with raw its CDR bytes."""
    values = np.atleast_2d(np.asarray(values, dtype=float))
    n, k = values.shape
    data = np.ascontiguousarray(values * scale if scale != 1.0 else values).tobytes()
    label = encode_meta(meta)
    if key is not None:
        label += f" {MAC}={auth.tag(key, label, f'{n}x{k}', data)}"
    dims = ((label, 1, n * k), ("stage", n, k), ("sample", k, 1))
    if raw:
        return _seed(_series, key, cdr.float64_multi_array(dims, data),
                     lambda: _series_result(_split_mac(label)[0], np.frombuffer(data, dtype=float), n, k),
                     Float64MultiArray)
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=a, size=b, stride=c) for a, b, c in dims]
    msg.layout.data_offset = 0
    msg.data = array("d", data)
    return msg


def parse_series(msg, scale: float = 1.0, key: bytes | None = None):
    """(meta, values (n, K)) with values divided by scale, of a Float64MultiArray or its CDR bytes;
    WireError on a malformed layout, AuthFailure when key is given and the tag is missing or wrong."""
    meta, values = _parse_series(msg, key)
    return dict(meta), (values / scale if scale != 1.0 else values)


def _series(msg, key):
    """parse_series's (meta, values) in the message's own units; values not writeable."""
    msg = _message(msg, Float64MultiArray)
    dims = msg.layout.dim
    if len(dims) != 3 or dims[1].label != "stage" or dims[2].label != "sample" or dims[0].size != 1:
        raise WireError("series layout must be [meta(1), stage(n), sample(K)]")
    n, k = dims[1].size, dims[2].size
    data = np.frombuffer(msg.data, dtype=float) if len(msg.data) else np.zeros(0)
    if msg.layout.data_offset != 0 or data.size != n * k:
        raise WireError(f"series holds {data.size} values, layout says {n} x {k}")
    label, tag_hex = _split_mac(dims[0].label)
    _check_tag(key, tag_hex, "series", label, f"{n}x{k}", data.tobytes())
    return _series_result(label, data, n, k)


def _series_result(label: str, data: np.ndarray, n: int, k: int):
    """_series's result from the label without its tag and the values read (series_msg's seed too)."""
    values = data.reshape(n, k)
    values.flags.writeable = False
    return decode_meta(label), values


_parse_series = _memoized(_series)


def exposure_frames(meta: dict, x, frames_per_trial: int | None = None) -> int:
    """How many frames a sim/exposure message holds (meta frames, 1 without): its samples (n, frames * M) are
    the exposures of frames `frame`, `frame` + 1, ... one after another. WireError for a count that does not
    divide the samples, or (frames_per_trial given) that runs past the trial's last frame."""
    frames = meta_int(meta, "frames") if "frames" in meta else 1
    if frames < 1 or x.shape[1] == 0 or x.shape[1] % frames:
        raise WireError(f"sim/exposure: {x.shape[1]} samples are not {frames} frames' exposures")
    first = meta_int(meta, "frame")
    if frames_per_trial is not None and not 0 <= first <= frames_per_trial - frames:
        raise WireError(f"sim/exposure: frames {first} to {first + frames - 1} of a trial of {frames_per_trial}")
    return frames


def split_exposures(meta: dict, x, frames_per_trial: int | None = None) -> list:
    """[(frame, (n, M) samples)] of a sim/exposure message, each frame's samples contiguous; WireError as
    exposure_frames."""
    frames = exposure_frames(meta, x, frames_per_trial)
    return [(f, np.ascontiguousarray(part))
            for f, part in enumerate(np.split(x, frames, axis=1), start=meta_int(meta, "frame"))]


def exposure_runs(exposures) -> list:
    """[(first frame, count, samples (n, count * M))]: the exposures [(frame, (n, M) samples)] of a tick
    as few sim/exposure messages as hold them, one per run of consecutive frames whose samples have
    the same shape (a driver's frames need not be either)."""
    out = []
    for f, x in exposures:
        last = out[-1] if out else None
        if last is not None and f == last[0] + len(last[1]) and x.shape == last[1][0].shape:
            last[1].append(x)
        else:
            out.append((f, [x]))
    return [(f, len(xs), np.concatenate(xs, axis=1)) for f, xs in out]


def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def set_stamp(stamp, ns: int):
    stamp.sec, stamp.nanosec = divmod(int(ns), 1_000_000_000)


def measurement_msg(meta: dict, t_ns: int, x_um, score, key: bytes | None = None, raw: bool = False):
    """A camera measurement: a JointState, or with raw its CDR bytes."""
    x_um = np.asarray(x_um, dtype=float)
    pos = (x_um * UM).tobytes()
    eff = np.asarray(score, dtype=float).tobytes()
    text = encode_meta(meta)
    if key is not None:
        text += f" {MAC}={auth.tag(key, text, str(int(t_ns)), pos, eff)}"
    names = [f"stage{i}" for i in range(len(x_um))]
    if raw:
        data = cdr.joint_state(t_ns, text, names, pos, b"", eff)
        if len(names) * 8 != len(pos) or len(eff) != len(pos):  # what the parse refuses: nothing kept
            return data
        return _seed(_measurement, key, data, lambda: _measurement_result(
            _split_mac(text)[0], int(t_ns), np.frombuffer(pos, dtype=float), np.frombuffer(eff, dtype=float)), JointState)
    msg = JointState()
    set_stamp(msg.header.stamp, t_ns)
    msg.header.frame_id = text
    msg.name = names
    msg.position = array("d", pos)
    msg.effort = array("d", eff)
    return msg


def parse_measurement(msg, key: bytes | None = None):
    """(meta, t_ns, x_um (n,) NaN where rejected, score (n,)) of a JointState or its CDR bytes;
    AuthFailure as parse_series. The arrays are not writeable."""
    meta, t_ns, x, score = _parse_measurement(msg, key)
    return dict(meta), t_ns, x, score


def _frozen(a: np.ndarray) -> np.ndarray:
    """a's values over bytes: not writeable, and no reader can make it so (an array that owns its data can)."""
    return np.frombuffer(a.tobytes(), dtype=a.dtype).reshape(a.shape)


def _measurement(msg, key):
    msg = _message(msg, JointState)
    x = np.frombuffer(msg.position, dtype=float) if len(msg.position) else np.zeros(0)
    score = np.frombuffer(msg.effort, dtype=float) if len(msg.effort) else np.zeros(0)
    if len(msg.name) != x.size or score.size != x.size:
        raise WireError("measurement needs one position and one score per stage name")
    text, tag_hex = _split_mac(msg.header.frame_id)
    t_ns = stamp_ns(msg.header.stamp)
    _check_tag(key, tag_hex, "measurement", text, str(t_ns), x.tobytes(), score.tobytes())
    return _measurement_result(text, t_ns, x, score)


def _measurement_result(text: str, t_ns: int, x: np.ndarray, score: np.ndarray):
    """_measurement's result from the text without its tag, the stamp and the values read (in metres; the
    seed of measurement_msg too)."""
    score.flags.writeable = False
    return decode_meta(text), t_ns, _frozen(x / UM), score


_parse_measurement = _memoized(_measurement)


def trigger_msg(meta: dict, t_ns: int, key: bytes | None = None, raw: bool = False):
    """A camera trigger: std_msgs/Header stamped at the trigger instant, meta in frame_id; with raw its
    CDR bytes."""
    text = encode_meta(meta)
    if key is not None:
        text += f" {MAC}={auth.tag(key, text, str(int(t_ns)))}"
    if raw:
        return _seed(_trigger, key, cdr.header(t_ns, text), lambda: (decode_meta(_split_mac(text)[0]), int(t_ns)),
                     Header)
    hdr = Header(frame_id=text)
    set_stamp(hdr.stamp, t_ns)
    return hdr


def parse_trigger(msg, key: bytes | None = None):
    """(meta, t_ns) of a camera trigger or its CDR bytes; AuthFailure as parse_series."""
    meta, t_ns = _parse_trigger(msg, key)
    return dict(meta), t_ns


def _trigger(msg, key):
    msg = _message(msg, Header)
    text, tag_hex = _split_mac(msg.frame_id)
    t_ns = stamp_ns(msg.stamp)
    _check_tag(key, tag_hex, "camera trigger", text, str(t_ns))
    return decode_meta(text), t_ns  # trigger_msg's seed: the same of its text and stamp


_parse_trigger = _memoized(_trigger)


HARDWARE_ID = "mems_ilc_ros"  # every status's hardware_id


def _tag_parts(name: str, level: int, message: str, pairs) -> list:
    """What a status's tag covers: its name, level, message and (key, value) pairs, in order."""
    return [name, str(level), message] + [f"{k}={v}" for k, v in pairs]


def _status_parts(msg: DiagnosticStatus, kvs) -> list:
    return _tag_parts(msg.name, level_of(msg), msg.message, ((kv.key, kv.value) for kv in kvs))


def status_msg(name: str, level: int, message: str, values: dict, key: bytes | None = None, raw: bool = False):
    """A status: rclpy's DiagnosticStatus, or with raw its CDR bytes (cdr.py), whose decode is kept for its
    readers in the process (the publisher's own /diagnostics among them), made from what was written."""
    lv = level if isinstance(level, int) else level[0]
    kvs = [(str(k), repr(float(v)) if isinstance(v, (float, np.floating)) else str(v)) for k, v in values.items()]
    if not raw:
        msg = DiagnosticStatus(name=name, message=message, hardware_id=HARDWARE_ID)
        msg.level = bytes([lv])
        if key is not None:
            kvs.append((MAC, auth.tag(key, *_tag_parts(name, lv, message, kvs))))
        msg.values = [KeyValue(key=k, value=v) for k, v in kvs]
        return msg
    if "\x00" in name or "\x00" in message or any("\x00" in k or "\x00" in v for k, v in kvs):
        # rclpy's message sends a string up to its first NUL: so do these bytes, and the tag covers them
        name, message = _c_string(name), _c_string(message)
        kvs = [(_c_string(k), _c_string(v)) for k, v in kvs]
    if key is not None:
        kvs.append((MAC, auth.tag(key, *_tag_parts(name, lv, message, kvs))))
    try:
        data = cdr.diagnostic_status(lv, name, message, HARDWARE_ID, kvs)
    except cdr.CdrError as exc:
        raise WireError(f"status {name!r}: {exc}") from None
    if len(data) <= KEPT_BYTES:
        status = cdr.DiagnosticStatus(bytes([lv]), name, message, HARDWARE_ID, tuple(cdr.KeyValue(*kv) for kv in kvs))
        _keep(_decodes, (RAW_TYPES[DiagnosticStatus], data), (status, 0))
        _keep(_own, (DiagnosticStatus, data), True)
    return data


def _c_string(text: str) -> str:
    return text.split("\x00", 1)[0]


def status_of(msg):
    """The status msg is (rclpy's, or cdr.py's) or its CDR bytes hold (cdr.DiagnosticStatus); WireError for
    bytes that are no status."""
    return _message(msg, DiagnosticStatus) if isinstance(msg, _BYTES) else msg


def status_values(msg, key: bytes | None = None) -> dict:
    """The key values (without the tag) of a status or its bytes; AuthFailure when key is given and the tag
    is missing or wrong."""
    msg = status_of(msg)
    kvs = list(msg.values)
    tag_hex = None
    if kvs and kvs[-1].key == MAC:
        tag_hex = kvs.pop().value
    _check_tag(key, tag_hex, f"status from {msg.name!r}", *_status_parts(msg, kvs))
    return {kv.key: kv.value for kv in kvs}


def numeric(value) -> str | None:
    """value as a number's text (repr of the float, so it reads back exactly), or None if it is none."""
    if isinstance(value, (bool, np.bool_)):
        return str(int(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    try:
        return repr(float(value))
    except (TypeError, ValueError):
        return None


def diagnostics_msg(node: str, level: int, message: str, values: dict, t_ns: int,
                    hardware_id: str = HARDWARE_ID):
    """/diagnostics: a DiagnosticArray stamped t_ns with one status named 'mems_ilc_ros: <node>', whose key
    values are the numeric ones of values (text values such as a path are left out; the message says the
    state in words for the diagnostics tools)."""
    from diagnostic_msgs.msg import DiagnosticArray
    status = DiagnosticStatus(name=f"mems_ilc_ros: {node}", message=message, hardware_id=hardware_id)
    status.level = bytes([level]) if isinstance(level, int) else level
    status.values = [KeyValue(key=str(k), value=text) for k, v in values.items()
                     if k != MAC and (text := numeric(v)) is not None]
    arr = DiagnosticArray(status=[status])
    set_stamp(arr.header.stamp, t_ns)
    return arr


def parse_diagnostics(msg) -> dict:
    """{status name: (level, message, hardware_id, {key: float})}; WireError on a value that is not a number."""
    out = {}
    for st in msg.status:
        try:
            values = {kv.key: float(kv.value) for kv in st.values}
        except ValueError:
            raise WireError(f"/diagnostics status {st.name!r} has a value that is not a number") from None
        out[st.name] = (level_of(st), st.message, st.hardware_id, values)
    return out


def plot_samples(t_ns, values_m: np.ndarray, names=None) -> list:
    """One sensor_msgs/JointState per sample (plot/*): stamped t_ns[i], position[s] = values_m[s, i] (m),
    one name per stage. JointState is the stamped standard message with named float arrays that
    PlotJuggler and Foxglove plot against header.stamp without a custom parser."""
    values_m = np.atleast_2d(np.asarray(values_m, dtype=float))
    n = values_m.shape[0]
    names = list(names) if names is not None else [f"stage{i}" for i in range(n)]
    out = []
    for i, t in enumerate(np.asarray(t_ns, dtype=np.int64)):
        msg = JointState(name=names)
        set_stamp(msg.header.stamp, int(t))
        msg.position = array("d", values_m[:, i].tobytes())
        out.append(msg)
    return out


def level_of(msg: DiagnosticStatus) -> int:
    lv = msg.level
    return lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv)


OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


# ---- beta (estimator/beta): beta per stage, with the estimator's flags as values
def beta_msg(base: dict, beta, correction: bool, clamped, key: bytes | None = None, raw: bool = False):
    flags = ",".join(str(int(bool(c))) for c in np.atleast_1d(clamped))
    return series_msg(dict(base, correction=int(bool(correction)), clamped=flags),
                      np.asarray(beta, dtype=float)[:, None], key=key, raw=raw)


def parse_beta(msg, key: bytes | None = None):
    """(meta, beta (n,), correction, clamped (n,) bool)."""
    meta, b = parse_series(msg, key=key)
    try:
        clamped = np.array([int(c) for c in str(meta.get("clamped", "")).split(",") if c], dtype=bool)
    except ValueError:
        raise WireError(f"beta flags {meta.get('clamped')!r} are not 0/1 per stage") from None
    if clamped.size != b.shape[0]:
        clamped = np.zeros(b.shape[0], bool) if not clamped.size else clamped
    return meta, b[:, 0].copy(), meta.get("correction") == "1", clamped


# ---- per-trial metrics (ilc/metrics): the summary of a trial in SI key values
def metrics_msg(run: int, summary: dict, record: dict | None = None, key: bytes | None = None, raw: bool = False):
    """A trial's summary (um) as SI key/values: <metric>_m, beta, s<i>/<metric>_m per stage, the cycle's
    refused_* counts, and record: what the trial's learning used (record_* counts, for the recorder)."""
    values = {"run": run, "trial": summary["trial"], "attempts": summary["attempts"], "learning": summary["learning"],
              "interlock_clipped": summary["interlock_clipped"], **(record or {})}
    values.update({k: v for k, v in summary.items() if k.startswith(("refused_", "count_"))})

    def put(prefix, d):
        for name in METRIC_KEYS:
            v = d[name]
            values[prefix + name[:-3] + "_m"] = "none" if v is None else float(v) * UM
        values[prefix + "beta"] = "none" if d["beta"] is None else float(d["beta"])

    put("", summary)
    for i, st in enumerate(summary.get("stages", [])):
        put(f"s{i}/", st)
    return status_msg("ilc_node", OK, f"trial {summary['trial']}", values, key=key, raw=raw)


def summary_from_metrics(msg: DiagnosticStatus, key: bytes | None = None) -> dict:
    """The inverse of metrics_msg: a trial summary in um, as summary.json holds it."""
    v = status_values(msg, key=key)

    def get(prefix):
        out = {}
        for name in METRIC_KEYS:
            raw = v[prefix + name[:-3] + "_m"]
            out[name] = None if raw == "none" else float(raw) / UM
        out["beta"] = None if v[prefix + "beta"] == "none" else float(v[prefix + "beta"])
        return out

    try:
        out = {"trial": int(v["trial"]), "attempts": int(v["attempts"]), "learning": v["learning"],
               "interlock_clipped": int(v["interlock_clipped"])}
        out.update(get(""))
        out.update({k: int(val) for k, val in v.items() if k.startswith(("refused_", "count_"))})
        stages = []
        while f"s{len(stages)}/beta" in v:
            stages.append(get(f"s{len(stages)}/"))
    except (KeyError, ValueError) as exc:
        raise WireError(f"ilc/metrics without a readable {exc}") from None
    if stages:
        out["stages"] = stages
    return out


def metrics_key(values: dict) -> TrialId:
    """The trial an ilc/metrics message reports: its attempts count is the attempt that completed it."""
    return TrialId(int(values["run"]), int(values["trial"]), int(values.get("attempts", 1)))


# ---- images (camera/image_raw)
def image_msg(frame: np.ndarray, t_ns: int, frame_id: str = "camera", encoding: str = "mono8"):
    """A frame as sensor_msgs/Image: (H, W) uint8 mono8 or uint16 mono16 (little-endian), (H, W, 3)
    uint8 rgb8 or bgr8."""
    from sensor_msgs.msg import Image
    from .core.vision import ENCODINGS
    channels, dtype = ENCODINGS[encoding]
    frame = np.ascontiguousarray(frame, dtype=np.dtype(dtype).newbyteorder("<"))
    if frame.shape[2:] != ((channels,) if channels > 1 else ()) or frame.ndim != (3 if channels > 1 else 2):
        raise WireError(f"a {encoding} frame needs shape (H, W{', 3' if channels > 1 else ''}), got {frame.shape}")
    msg = Image()
    set_stamp(msg.header.stamp, t_ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = frame.shape[:2]
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = frame.shape[1] * channels * frame.itemsize
    msg.data = frame.tobytes()
    return msg


def image_array(msg) -> np.ndarray:
    """The matcher's gray (uint8 (H, W)) of an Image in mono8, mono16, rgb8 or bgr8; WireError otherwise."""
    from .core.vision import VisionError, gray_frame
    try:
        return gray_frame(msg.data, msg.height, msg.width, msg.step, msg.encoding, bool(msg.is_bigendian))
    except VisionError as exc:
        raise WireError(str(exc)) from None


def _qos_text(q) -> str:
    if q is SENSOR_QOS:
        return "sensor data (best effort)"
    rel = "reliable" if q.reliability == ReliabilityPolicy.RELIABLE else "best effort"
    dur = ", transient local" if q.durability == DurabilityPolicy.TRANSIENT_LOCAL else ""
    return f"{rel}{dur}, depth {q.depth}"


def topic_table() -> str:
    """The README's topic table, made from TOPICS (test_wire checks that the README holds it)."""
    rows = ["| topic | type | publisher -> readers | QoS (offered) | content |", "|---|---|---|---|---|"]
    for t in TOPICS.values():
        readers = ", ".join(t.subscribers + (("trial_recorder",) if t.recorded else ())) or "-"
        kind = f"{t.type.__module__.split('.')[0]}/{t.type.__name__}"
        rows.append(f"| `{t.name}` | {kind} | {t.publisher} -> {readers} | {_qos_text(t.qos)} | "
                    f"{t.what.replace('|', '/')} |")
    return "\n".join(rows)
