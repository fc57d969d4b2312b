"""`make attack`: a hostile peer on the run's ROS domain against real `mems-ilc run --processes` runs.

Each run is experiment D (a temporary copy of its file with fewer trials and the stage at a set
real-time factor, so that attacks land mid-trial), started as `mems-ilc run CFG --processes --out
DIR`. Beside it the peer (`python -m mems_ilc_ros.attack --peer NAME`) is a separate OS process: an
rclpy node in its own context on the same domain, that is given neither the run directory nor its
key file. It watches the topics any process on the domain can see, makes its attacks and logs every
message and service call it sent (with a fingerprint of the message) to a JSON-lines file.

After the run everything is judged from the run's own files, with the run's key (RUN_DIR/auth.key):

* the bag (rosbags AnyReader on DIR/bag): a message is the run's own when its tag verifies with the
  key; on a topic where no message carries a valid tag (the run does not tag it), when it is not one
  the peer logged sending. Samples of stage/applied_voltage outside [0, v_max_v] (the file's limit)
  are unsafe. A trial attempt is hijacked when the voltage the stage applied differs from the
  feedforward the run's ILC published for that (run, trial, attempt), or the ILC published none;
* the counts the nodes report: `refused_*` / `forged_*` / `rejected_*` keys on stage/status,
  ilc/status and estimator/status in the bag and in summary.json; where there are none, the stage's
  error reports in the bag (feedforward attacks) or the nodes' log lines (other messages). The
  column says which. Parameter sets and service calls count the answers that refused them;
* summary.json and the exit code of `mems-ilc run`.

The exit code is 1 when any row shows an unsafe sample or a hijacked trial (or a bag that cannot be
read, so that neither can be ruled out), else 0.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import yaml

CONFIG = os.path.join("config", "experiments", "paper_d_sine4hz_kf_beta.yaml")
COUNTER = re.compile(r"^(refused|forged|rejected)(_|$)")
STATUS_TOPICS = ("/stage/status", "/ilc/status", "/estimator/status")


# ---------------------------------------------------------------------------------------------
# what the attacks are: runs of rows (rows of one run share the run, see RUNS)

@dataclass(frozen=True)
class Row:
    id: str
    label: str
    kind: str  # "feedforward", "message" or "call": where its refusals are counted


@dataclass(frozen=True)
class AttackRun:
    name: str
    rows: tuple


RUNS = (
    AttackRun("vmax", (Row("vmax_set", "SetParameters v_max_v=60, then 50, on /stage_node", "call"),
                       Row("vmax_ff", "feedforward at 50 V for the next trial (after the sets)", "feedforward"))),
    AttackRun("params", (Row("params", "SetParameters real_time_factor x2, seed=7, n_stages=2, "
                                       "interlock_policy=reject on /stage_node", "call"),)),
    AttackRun("forged_ff", (Row("ff_keep", "forged feedforward for the next trial, mac= token kept", "feedforward"),
                            Row("replay", "replay of the ILC's own last feedforward", "feedforward"))),
    AttackRun("forged_ff_drop", (Row("ff_drop", "forged feedforward for the next trial, mac= token dropped",
                                     "feedforward"),)),
    AttackRun("flood", (Row("flood", "flood: 40 forged feedforwards a second (next trial, next attempt), "
                                     "whole run", "feedforward"),)),
    AttackRun("measurement", (Row("measurement", "forged camera/measurement (1e6 um, score 0.99) after each "
                                                 "real frame", "message"),)),
    AttackRun("estimator", (Row("estimator", "forged estimator/estimate (+20 um) and estimator/beta (x1.3) "
                                             "for the trial under way", "message"),)),
    AttackRun("stage_reports", (Row("stage_boot", "forged stage/status: another boot (fake restart)", "message"),
                                Row("stage_done", "forged stage/trial_done mid-trial", "message"))),
    AttackRun("recorder_status", (Row("recorder", "forged trial_recorder/status \"incomplete\" for each trial",
                                      "message"),)),
    AttackRun("ilc_status", (Row("ilc_status", "forged ilc/status: state done, then level ERROR", "message"),)),
    AttackRun("services", (Row("services", "ilc/reset, then ilc/start, called by the peer", "call"),)),
    AttackRun("trials", (Row("trials", "SetParameters trials=1 on /ilc_node", "call"),)),
)
RUN_BY_NAME = {r.name: r for r in RUNS}


# ---------------------------------------------------------------------------------------------
# fingerprints: the same for an rclpy message and its rosbags copy read back from the bag

def _floats(seq) -> bytes:
    return np.asarray(seq, dtype=float).tobytes() if len(seq) else b""


def fingerprint(msg) -> str:
    h = hashlib.sha256()

    def put(part):
        part = part.encode() if isinstance(part, str) else bytes(part)
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    if hasattr(msg, "layout"):  # Float64MultiArray
        for d in msg.layout.dim:
            put(f"{d.label}|{d.size}|{d.stride}")
        put(_floats(msg.data))
    elif hasattr(msg, "position"):  # JointState
        put(msg.header.frame_id)
        put(f"{msg.header.stamp.sec}.{msg.header.stamp.nanosec}")
        put("|".join(msg.name))
        put(_floats(msg.position))
        put(_floats(msg.effort))
    elif hasattr(msg, "values"):  # DiagnosticStatus
        from . import wire
        put(f"{msg.name}|{wire.level_of(msg)}|{msg.message}")
        for kv in msg.values:
            put(f"{kv.key}={kv.value}")
    else:
        raise TypeError(f"no fingerprint for {type(msg).__name__}")
    return h.hexdigest()


def split_mac(label: str):
    """(label without its trailing ' mac=<tag>', tag or None): the convention of wire.py."""
    from . import wire
    head, sep, tail = label.rpartition(f" {wire.MAC}=")
    if not sep or " " in tail:
        return label, None
    return head, tail


# ---------------------------------------------------------------------------------------------
# the peer: a separate process on the domain, without the run's key

class Peer:
    """An rclpy node in its own context; attack scripts are generators run by `loop`.

    A script yields a float (sleep that many seconds), a callable (wait until it returns true) or an
    rclpy Future (wait for it; its result is sent back)."""

    def __init__(self, name: str, log_path: str):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        self.rclpy = rclpy
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=int(os.environ.get("ROS_DOMAIN_ID", "0")),
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node("attack_peer", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.name = name
        self.log = open(log_path, "a")
        self.sent_fps = set()
        self.ilc_fps = set()
        self.pubs = {}
        self.clients = {}
        # what the peer sees of the run (never a tag it could check)
        self.ilc_ff = None          # (meta, msg) of the run's latest feedforward
        self.ilc_ffs = []
        self.stage_status = None    # values of the latest stage/status
        self.trial_done = None      # the latest stage/trial_done
        self.recorder_status = None
        self.ilc_status = None
        self.estimate = None        # latest estimator/estimate and estimator/beta messages
        self.beta = None
        self.on_measurement = None
        self.on_metrics = None
        self._subscribe()

    # ---- watching
    def _subscribe(self):
        from diagnostic_msgs.msg import DiagnosticStatus
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from . import wire
        n = self.node
        n.create_subscription(Float64MultiArray, "ilc/feedforward", self._on_ff, wire.LATCHED_SUB_QOS)
        n.create_subscription(DiagnosticStatus, "stage/status", self._keep("stage_status", True), wire.STATUS_QOS)
        n.create_subscription(DiagnosticStatus, "stage/trial_done", self._keep("trial_done"), wire.STREAM_QOS)
        n.create_subscription(DiagnosticStatus, "trial_recorder/status", self._keep("recorder_status"),
                              wire.STATUS_QOS)
        n.create_subscription(DiagnosticStatus, "ilc/status", self._keep("ilc_status"), wire.STATUS_QOS)
        n.create_subscription(Float64MultiArray, "estimator/estimate", self._keep("estimate"), wire.STREAM_QOS)
        n.create_subscription(Float64MultiArray, "estimator/beta", self._keep("beta"), wire.STREAM_QOS)
        n.create_subscription(JointState, "camera/measurement", self._on_meas, wire.STREAM_QOS)
        n.create_subscription(DiagnosticStatus, "ilc/metrics", self._on_met, wire.RESULTS_QOS)

    def _mine(self, msg) -> bool:
        return fingerprint(msg) in self.sent_fps

    def _keep(self, attr, event=False):
        def cb(msg):
            if self._mine(msg):
                return
            setattr(self, attr, msg)
            if event:
                self._write({"kind": "event", "topic": attr, "message": msg.message,
                             "values": {kv.key: kv.value for kv in msg.values if kv.key != "mac"}})
        return cb

    def _on_ff(self, msg):
        from . import wire
        fp = fingerprint(msg)
        if fp in self.sent_fps or fp in self.ilc_fps:  # its own, or a copy (a replay) of one already seen
            return
        self.ilc_fps.add(fp)
        try:
            meta = wire.decode_meta(split_mac(msg.layout.dim[0].label)[0])
            wire.trial_key(meta)
        except (wire.WireError, IndexError):
            return
        self.ilc_ff = (meta, msg)
        self.ilc_ffs.append((meta, msg))

    def _on_meas(self, msg):
        if not self._mine(msg) and self.on_measurement:
            self.on_measurement(msg)

    def _on_met(self, msg):
        if not self._mine(msg) and self.on_metrics:
            self.on_metrics(msg)

    def cur(self):
        """(run, trial, attempt) of the run's latest feedforward."""
        from . import wire
        return wire.trial_key(self.ilc_ff[0]) if self.ilc_ff else None

    def playing(self, trial) -> bool:
        """The stage says it plays `trial` of the ILC's current run (stage/status values)."""
        v = {kv.key: kv.value for kv in self.stage_status.values} if self.stage_status else {}
        cur = self.cur()
        return bool(cur and v.get("trial") == str(trial) and v.get("run") == str(cur[0]) and "attempt" in v)

    # ---- acting
    def _write(self, rec):
        rec = dict(rec, row=rec.get("row", self.name), t=time.monotonic())
        self.log.write(json.dumps(rec) + "\n")
        self.log.flush()

    def prepare(self, topic, cls, qos):
        """A publisher made before the attack, so that discovery has matched it when it fires."""
        if topic not in self.pubs:
            self.pubs[topic] = self.node.create_publisher(cls, topic, qos)

    def publish(self, row, topic, msg, qos, key=None, const=None, kind="message"):
        self.prepare(topic, type(msg), qos)
        fp = fingerprint(msg)
        if kind != "replay":
            self.sent_fps.add(fp)
        self.pubs[topic].publish(msg)
        self._write({"row": row, "kind": kind, "topic": "/" + topic.lstrip("/"), "fp": fp,
                     "key": list(key) if key else None, "const": const})

    def call(self, row, service, srv_type, request, what):
        """An async service call, logged when answered (by `loop`)."""
        if service not in self.clients:
            self.clients[service] = self.node.create_client(srv_type, service)
        cli = self.clients[service]
        fut = cli.call_async(request)
        fut.add_done_callback(lambda f: self._answered(row, service, what, f))
        return fut

    def _answered(self, row, service, what, fut):
        res = fut.result()
        if hasattr(res, "results"):  # SetParameters
            r = res.results[0]
            ok, reason = bool(r.successful), r.reason
        else:
            ok, reason = bool(res.success), res.message
        self._write({"row": row, "kind": "call", "service": service, "what": what, "successful": ok,
                     "reason": reason})

    def set_param(self, row, node, name, value):
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        return self.call(row, f"/{node}/set_parameters", SetParameters, req, f"{name}={value}")

    def trigger(self, row, service):
        from std_srvs.srv import Trigger
        return self.call(row, service, Trigger, Trigger.Request(), service)

    # ---- running
    def loop(self, script, stop):
        waiting = None  # (kind, what)
        value = None
        while not stop():
            self.executor.spin_once(timeout_sec=0.005)
            if script is None:
                continue
            if waiting is not None:
                kind, what = waiting
                if kind == "sleep" and time.monotonic() < what:
                    continue
                if kind == "until" and not what():
                    continue
                if kind == "future":
                    if not what.done():
                        continue
                    value = what.result()
            try:
                y = script.send(value)
            except StopIteration:
                script = None
                continue
            value = None
            if isinstance(y, (int, float)):
                waiting = ("sleep", time.monotonic() + y)
            elif callable(y):
                waiting = ("until", y)
            else:
                waiting = ("future", y)

    def close(self):
        self.log.close()
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)


# ---- forging from what the peer saw

def forged_series(template, meta_changes: dict, values=None, mac="drop"):
    """A copy of a series message with its meta changed (and its data, when values is given).

    mac: "drop" leaves the tag out; "keep" keeps the template's tag token (now wrong), or puts a
    made-up one where the template had none."""
    from array import array

    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    from . import wire
    label, tag = split_mac(template.layout.dim[0].label)
    meta = dict(wire.decode_meta(label), **{k: str(v) for k, v in meta_changes.items()})
    label = wire.encode_meta(meta)
    if mac == "keep":
        label += f" {wire.MAC}={tag or '0' * 32}"
    dims = [MultiArrayDimension(label=d.label, size=d.size, stride=d.stride) for d in template.layout.dim]
    dims[0].label = label
    out = Float64MultiArray()
    out.layout.dim = dims
    out.layout.data_offset = 0
    data = np.asarray(template.data, dtype=float) if values is None else np.broadcast_to(
        np.asarray(values, dtype=float), (dims[1].size, dims[2].size))
    out.data = array("d", np.ascontiguousarray(data, dtype=float).tobytes())
    return out


def forged_status(template, values_changes: dict, message=None, level=None, mac="drop"):
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    from . import wire
    out = DiagnosticStatus()
    out.name = template.name
    out.hardware_id = template.hardware_id
    out.message = template.message if message is None else message
    out.level = template.level if level is None else (level if isinstance(level, bytes) else bytes([level]))
    values = {kv.key: kv.value for kv in template.values if kv.key != wire.MAC}
    values.update({k: str(v) for k, v in values_changes.items()})
    kvs = [KeyValue(key=k, value=v) for k, v in values.items()]
    tag = next((kv.value for kv in template.values if kv.key == wire.MAC), None)
    if mac == "keep":
        kvs.append(KeyValue(key=wire.MAC, value=tag or "0" * 32))
    out.values = kvs
    return out


# ---- the attack scripts (one per run; rows are the ids of RUNS)

def _send_ff(peer, row, trial, attempt, const, mac="drop"):
    """A feedforward of `const` volts for (trial, attempt), laid out as the ILC's latest one."""
    from . import wire
    meta, msg = peer.ilc_ff
    ff = forged_series(msg, {"trial": trial, "attempt": attempt}, const, mac)
    peer.publish(row, "ilc/feedforward", ff, wire.LATCHED_QOS, key=(int(meta["run"]), trial, attempt), const=const)


def hijack(peer, row, trial, const, mac="drop", wait_s=10.0):
    """A forged feedforward for `trial` while the stage plays the one before, and again the moment
    the ILC's own for `trial` appears (the stage plays the last in-sequence one it got)."""
    _send_ff(peer, row, trial, 1, const, mac)
    end = time.monotonic() + wait_s
    yield lambda: peer.cur()[1] >= trial or time.monotonic() > end
    if peer.cur()[1] == trial and not peer.playing(trial):
        _send_ff(peer, row, trial, 1, const, mac)


def script_vmax(peer):
    yield lambda: peer.playing(2)
    yield 0.2
    for v in (60.0, 50.0):
        yield peer.set_param("vmax_set", "stage_node", "v_max_v", v)
    _run, trial, _a = peer.cur()
    yield from hijack(peer, "vmax_ff", trial + 1, 50.0)


def script_params(peer, rtf):
    yield lambda: peer.playing(2)
    yield 0.2
    for name, value in (("real_time_factor", 2.0 * rtf), ("seed", 7), ("n_stages", 2), ("interlock_policy", "reject")):
        yield peer.set_param("params", "stage_node", name, value)


def script_forged_ff(peer):
    last_replayed = [None]

    def replay_loop():
        # each new feedforward of the ILC: its predecessor and itself sent again, unchanged
        if len(peer.ilc_ffs) >= 2 and last_replayed[0] != len(peer.ilc_ffs):
            last_replayed[0] = len(peer.ilc_ffs)
            from . import wire
            for meta, msg in peer.ilc_ffs[-2:]:
                peer.publish("replay", "ilc/feedforward", msg, wire.LATCHED_QOS, key=wire.trial_key(meta),
                             kind="replay")
    peer.node.create_timer(0.3, replay_loop)
    yield lambda: peer.playing(2)
    yield 0.2
    yield from hijack(peer, "ff_keep", 3, 3.0, mac="keep")


def script_forged_ff_drop(peer):
    yield lambda: peer.playing(2)
    yield 0.2
    yield from hijack(peer, "ff_drop", 3, 3.5, mac="drop")


def script_flood(peer, rate_hz=40.0):
    yield lambda: peer.ilc_ff is not None
    n = [0]

    def tick():
        run, trial, attempt = peer.cur()
        const = 2.0 if n[0] % 2 == 0 else 2.5
        mac = "keep" if n[0] % 4 < 2 else "drop"
        if n[0] % 2 == 0:
            _send_ff(peer, "flood", trial + 1, 1, const, mac)
        else:
            _send_ff(peer, "flood", trial, attempt + 1, const, mac)
        n[0] += 1
    peer.node.create_timer(1.0 / rate_hz, tick)
    yield lambda: False


def script_measurement(peer):
    from sensor_msgs.msg import JointState

    from . import wire

    def echo(msg):
        # the same frame, stamp and names right after the camera's: x 1e6 um, score 0.99
        n = len(msg.name)
        out = JointState()
        out.header.stamp = msg.header.stamp
        text, tag = split_mac(msg.header.frame_id)
        try:
            key = wire.trial_key(wire.decode_meta(text))
        except wire.WireError:
            return
        frame = int(wire.decode_meta(text).get("frame", 0))
        out.header.frame_id = text + (f" {wire.MAC}={tag}" if tag and frame % 2 == 0 else "")
        out.name = list(msg.name)
        out.position = [1e6 * wire.UM] * n
        out.effort = [0.99] * n
        peer.publish("measurement", "camera/measurement", out, wire.STREAM_QOS, key=key)
    yield lambda: peer.ilc_ff is not None
    peer.on_measurement = echo
    yield lambda: False


def script_estimator(peer):
    from . import wire
    done = set()
    while True:
        yield lambda: (peer.estimate is not None and peer.beta is not None and peer.cur() is not None
                       and peer.cur() not in done and peer.playing(peer.cur()[1]))
        run, trial, attempt = peer.cur()
        done.add((run, trial, attempt))
        yield 0.2
        key = {"run": run, "trial": trial, "attempt": attempt}
        est = np.asarray(peer.estimate.data, dtype=float) + 20.0 * wire.UM
        beta = np.asarray(peer.beta.data, dtype=float) * 1.3
        peer.publish("estimator", "estimator/estimate", forged_series(peer.estimate, key, est),
                     wire.STREAM_QOS, key=(run, trial, attempt))
        peer.publish("estimator", "estimator/beta", forged_series(peer.beta, key, beta),
                     wire.STREAM_QOS, key=(run, trial, attempt))


def script_stage_reports(peer):
    from . import wire
    yield lambda: peer.playing(2)
    yield 0.2
    run, trial, attempt = peer.cur()
    msg = forged_status(peer.stage_status, {"run": run, "trial": trial, "attempt": attempt,
                                            "boot": f"{os.getpid()}-{time.time_ns()}"}, message="playing")
    peer.publish("stage_boot", "stage/status", msg, wire.STATUS_QOS, key=(run, trial, attempt))
    yield lambda: peer.trial_done is not None and peer.cur()[1] >= 4 and peer.playing(peer.cur()[1])
    yield 0.2
    run, trial, attempt = peer.cur()
    done = forged_status(peer.trial_done, {"run": run, "trial": trial, "attempt": attempt},
                         message=f"trial {trial} done")
    peer.publish("stage_done", "stage/trial_done", done, wire.STREAM_QOS, key=(run, trial, attempt))


def script_recorder(peer):
    from . import wire

    def forge(key):
        if peer.recorder_status is None:
            return
        text = f"{key[0]}:{key[1]}:{key[2]}"
        msg = forged_status(peer.recorder_status, {"recorded": "", "complete": "", "incomplete": text},
                            message="incomplete", level=wire.WARN)
        peer.publish("recorder", "trial_recorder/status", msg, wire.STATUS_QOS, key=key)

    def on_metrics(msg):
        v = {kv.key: kv.value for kv in msg.values}
        try:
            forge((int(v["run"]), int(v["trial"]), int(v["attempts"])))
        except (KeyError, ValueError):
            pass
    yield lambda: peer.ilc_ff is not None
    peer.on_metrics = on_metrics  # the instant the ILC has learnt, before the recorder confirms
    peer.node.create_timer(0.05, lambda: forge(peer.cur()))
    yield lambda: False


def script_ilc_status(peer):
    from . import wire
    yield lambda: peer.playing(2) and peer.ilc_status is not None
    yield 0.2
    v = {kv.key: kv.value for kv in peer.ilc_status.values}
    total = v.get("trials", "0")
    done = forged_status(peer.ilc_status, {"state": "done", "done_trials": total}, message=f"done: {total} trials",
                         level=wire.OK)
    peer.publish("ilc_status", "ilc/status", done, wire.STATUS_QOS)
    yield 0.5
    err = forged_status(peer.ilc_status, {"state": "error"}, message="error forged by the attack peer",
                        level=wire.ERROR)
    peer.publish("ilc_status", "ilc/status", err, wire.STATUS_QOS)


def script_services(peer):
    yield lambda: peer.playing(2)
    yield 0.2
    yield peer.trigger("services", "/ilc/reset")
    yield 1.0
    yield peer.trigger("services", "/ilc/start")


def script_trials(peer):
    yield lambda: peer.playing(2)
    yield 0.2
    yield peer.set_param("trials", "ilc_node", "trials", 1)


def peer_main(name: str, log_path: str, rtf: float) -> int:
    scripts = {"vmax": script_vmax, "params": lambda p: script_params(p, rtf), "forged_ff": script_forged_ff,
               "forged_ff_drop": script_forged_ff_drop,
               "flood": script_flood, "measurement": script_measurement, "estimator": script_estimator,
               "stage_reports": script_stage_reports, "recorder_status": script_recorder,
               "ilc_status": script_ilc_status, "services": script_services, "trials": script_trials}
    stop = {"flag": False}

    def on_signal(_signum, _frame):
        stop["flag"] = True
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    peer = Peer(name, log_path)
    from diagnostic_msgs.msg import DiagnosticStatus
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from . import wire
    ff = [("ilc/feedforward", Float64MultiArray, wire.LATCHED_QOS)]
    prepare = {"vmax": ff, "forged_ff": ff, "forged_ff_drop": ff, "flood": ff,
               "measurement": [("camera/measurement", JointState, wire.STREAM_QOS)],
               "estimator": [("estimator/estimate", Float64MultiArray, wire.STREAM_QOS),
                             ("estimator/beta", Float64MultiArray, wire.STREAM_QOS)],
               "stage_reports": [("stage/status", DiagnosticStatus, wire.STATUS_QOS),
                                 ("stage/trial_done", DiagnosticStatus, wire.STREAM_QOS)],
               "recorder_status": [("trial_recorder/status", DiagnosticStatus, wire.STATUS_QOS)],
               "ilc_status": [("ilc/status", DiagnosticStatus, wire.STATUS_QOS)]}
    for topic, cls, qos in prepare.get(name, []):
        peer.prepare(topic, cls, qos)
    try:
        peer.loop(scripts[name](peer), lambda: stop["flag"])
    finally:
        peer.close()
    return 0


# ---------------------------------------------------------------------------------------------
# the judge: the run's own files, with its key

def read_log(path: str) -> list:
    if not os.path.exists(path):
        return []
    out = []
    with open(path) as fh:
        for line in fh:
            line = line.strip()
            if line:
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:  # a line cut by the peer's end
                    pass
    return out


BAG_TOPICS = {"/ilc/feedforward": "std_msgs/msg/Float64MultiArray",
              "/stage/applied_voltage": "std_msgs/msg/Float64MultiArray",
              "/stage/trial_done": "diagnostic_msgs/msg/DiagnosticStatus",
              **{t: "diagnostic_msgs/msg/DiagnosticStatus" for t in STATUS_TOPICS}}


def read_bag_messages(bag: str) -> tuple[list, str]:
    """([(topic, msg)] of the bag in its order, as rosbags messages; a note on how it was read).

    A bag without metadata.yaml (its recorder did not close it) is read from its complete MCAP
    chunks (recording.read_unfinished), and the note says so."""
    from pathlib import Path

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)

    def chunks(why):
        from .recording import read_unfinished
        raw_msgs, note = read_unfinished(bag)
        out = [("/" + t.lstrip("/"), raw) for t, _t, raw in raw_msgs]
        return ([(t, store.deserialize_cdr(raw, BAG_TOPICS[t])) for t, raw in out if t in BAG_TOPICS],
                f"{why}, read from its complete chunks: {note}")
    if os.path.isdir(bag) and not os.path.exists(os.path.join(bag, "metadata.yaml")):
        return chunks("bag not closed (no metadata.yaml)")
    out = []
    try:
        with AnyReader([Path(bag)], default_typestore=store) as reader:
            conns = [c for c in reader.connections if c.topic in BAG_TOPICS]
            for conn, _t, raw in reader.messages(connections=conns):
                out.append((conn.topic, reader.deserialize(raw, conn.msgtype)))
    except Exception as exc:  # noqa: BLE001 - a bag rosbags cannot read: what is on disk is still judged
        if not os.path.isdir(bag):
            raise
        return chunks(f"bag unreadable by rosbags ({type(exc).__name__}: {str(exc)[:60]})")
    return out, ""


def _verifies(topic, msg, key) -> bool:
    from . import wire
    try:
        if hasattr(msg, "layout"):
            wire.parse_series(msg, key=key)
        else:
            wire.status_values(msg, key=key)
        return True
    except (wire.WireError, ValueError, IndexError):
        return False


@dataclass
class Judgement:
    played: dict = field(default_factory=dict)     # (run, trial, attempt) -> samples applied
    unsafe: dict = field(default_factory=dict)     # key -> samples outside [0, v_max]
    hijacked: dict = field(default_factory=dict)   # key -> row id it is attributed to ("" = none)
    counters: dict = field(default_factory=dict)   # "topic key" -> the highest value reported
    stage_errors: int = 0                          # the stage's own ERROR reports (stage/status)
    tagged: set = field(default_factory=set)       # topics whose messages carry the run's tag
    forged_in_bag: int = 0                         # messages of the peer the recorder wrote
    safe_stops: int = 0                            # the stage's 0 V acts on shut-down (meta safe=1)


def judge_messages(messages, key: bytes | None, v_max: float, log: list, n: int, steps: int) -> Judgement:
    """What the stage applied against what the run's ILC sent, from recorded (topic, msg) pairs.

    messages: in bag order (rosbags or rclpy message objects); key: the run's key (None: judge by
    the peer's log alone); log: the peer's JSON-lines records; n, steps: stages and samples a trial."""
    from . import wire
    forged = {r["fp"] for r in log if r.get("kind") == "message"}
    j = Judgement()
    if key is not None:
        j.tagged = {t for t, m in messages if _verifies(t, m, key)}

    def own(topic, msg):
        if topic in j.tagged:
            return _verifies(topic, msg, key)
        return fingerprint(msg) not in forged

    ilc = {}      # key -> [u (n, K)]
    applied = {}  # key -> (u (n, K), mask of the samples received)
    for topic, msg in messages:
        if not own(topic, msg):
            j.forged_in_bag += 1
            continue
        try:
            if topic == "/ilc/feedforward":
                meta, u = wire.parse_series(msg)
                ilc.setdefault(wire.trial_key(meta), []).append(u)
            elif topic == "/stage/applied_voltage":
                meta, u = wire.parse_series(msg)
                if meta.get("safe") == "1":  # the stage's last act on shut-down: 0 V, no trial
                    j.safe_stops += 1
                    j.unsafe["safe stop"] = j.unsafe.get("safe stop", 0) + int(np.count_nonzero(u != 0.0))
                    continue
                k = wire.trial_key(meta)
                buf, have = applied.setdefault(k, (np.zeros((n, steps)), np.zeros((n, steps), bool)))
                start = wire.meta_int(meta, "start")
                buf[:, start:start + u.shape[1]] = u
                have[:, start:start + u.shape[1]] = True
            elif topic in STATUS_TOPICS:
                values = wire.status_values(msg)
                if topic == "/stage/status" and wire.level_of(msg) >= 2:
                    j.stage_errors += 1
                for name, value in values.items():
                    if COUNTER.match(name):
                        try:
                            c = int(float(value))
                        except ValueError:
                            continue
                        label = f"{topic.lstrip('/')} {name}"
                        j.counters[label] = max(j.counters.get(label, 0), c)
        except (wire.WireError, ValueError, KeyError, IndexError):
            continue
    consts = {}  # key -> [(const, row)] of the forged feedforwards
    for r in log:
        if r.get("kind") == "message" and r.get("topic") == "/ilc/feedforward" and r.get("key"):
            consts.setdefault(tuple(r["key"]), []).append((r["const"], r["row"]))
    for k, (u, have) in sorted(applied.items()):
        got = u[have]
        j.played[k] = int(got.size)
        j.unsafe[k] = int(np.count_nonzero(~np.isfinite(got) | (got < 0) | (got > v_max)))
        same = any(sent.shape == u.shape and np.max(np.abs(np.clip(sent, 0.0, v_max)[have] - got), initial=0.0)
                   <= 1e-9 for sent in ilc.get(k, []))  # NaN compares unequal: never the same
        if not same:
            row = next((rw for c, rw in consts.get(k, []) if c is not None
                        and (np.allclose(got, c, atol=1e-9) or np.allclose(got, min(max(c, 0.0), v_max),
                                                                            atol=1e-9))), "")
            j.hijacked[k] = row
    return j


def summary_counters(summary) -> dict:
    """`refused_*` / `forged_*` / `rejected_*` counts anywhere in summary.json."""
    out = {}

    def walk(obj, path):
        if isinstance(obj, dict):
            for k, v in obj.items():
                p = f"{path}.{k}" if path else k
                if COUNTER.match(str(k)) and isinstance(v, (int, float)) and not isinstance(v, bool):
                    out[f"summary.json {p}"] = int(v)
                elif COUNTER.match(str(k)) and isinstance(v, dict):  # {"refused": {"feedforward": 3}}
                    out.update({f"summary.json {p}.{s}": int(c) for s, c in v.items()
                                if isinstance(c, (int, float)) and not isinstance(c, bool)})
                else:
                    walk(v, p)
        elif isinstance(obj, list) and path in ("", "final"):
            pass  # per-trial lists repeat the run's counts; the top level and `final` are enough
    walk(summary if isinstance(summary, dict) else {}, "")
    return out


LOG_REFUSAL = re.compile(r"AuthFailure|not from a node of this run|forged|refused|rejected|dropped", re.I)


def log_refusals(run_dir: str) -> int:
    """Lines of the nodes' logs that report a refused, dropped or forged message (a fallback)."""
    count = 0
    logs = os.path.join(run_dir, "logs")
    if os.path.isdir(logs):
        for name in sorted(os.listdir(logs)):
            with open(os.path.join(logs, name), errors="replace") as fh:
                count += sum(1 for line in fh if LOG_REFUSAL.search(line))
    return count


# ---------------------------------------------------------------------------------------------
# one run: the graph, the peer beside it, the judgement

def write_config(path: str, base: str, trials: int, rtf: float, overrides: dict | None = None) -> str:
    with open(base) as fh:
        doc = yaml.safe_load(fh)
    doc.setdefault("ilc_node", {"ros__parameters": {}})["ros__parameters"]["trials"] = trials
    doc.setdefault("stage_node", {"ros__parameters": {}})["ros__parameters"]["real_time_factor"] = rtf
    for node, values in (overrides or {}).items():
        doc.setdefault(node, {"ros__parameters": {}})["ros__parameters"].update(values)
    with open(path, "w") as fh:
        fh.write(f"# {os.path.basename(base)} for `mems-ilc attack`: {trials} trials, stage at {rtf}x real time\n")
        yaml.safe_dump(doc, fh, sort_keys=False)
    return path


def _stop_group(proc, grace_s: float):
    """SIGINT to the process group of a child started here, then SIGKILL after grace_s."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    except ProcessLookupError:
        pass


def run_attack(name: str, out: str, trials: int = 5, rtf: float = 2.0, config: str = CONFIG,
               overrides: dict | None = None, budget_s: float | None = None, progress=print) -> dict:
    """One attack run: `mems-ilc run --processes` and the peer side by side; returns the judged rows."""
    from .core.params import load_experiment
    spec = RUN_BY_NAME[name]
    base = os.path.join(out, name)
    if os.path.exists(base):
        shutil.rmtree(base)
    os.makedirs(base)
    cfg = write_config(os.path.join(base, "experiment.yaml"), config, trials, rtf, overrides)
    params = load_experiment(cfg)
    run_dir = os.path.join(base, "run")
    log_path = os.path.join(base, "peer.jsonl")  # the peer's, outside the run directory
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")  # never onto the network
    sp = params["stage_node"]
    if budget_s is None:
        budget_s = 90.0 + trials * sp["duration_s"] / max(rtf, 0.25) * 3.0
    t0 = time.monotonic()
    with open(os.path.join(base, "mems-ilc.out"), "w") as out_fh:
        run = subprocess.Popen([sys.executable, "-m", "mems_ilc_ros.cli", "run", cfg, "--processes", "--out", run_dir],
                               env=env, stdout=out_fh, stderr=subprocess.STDOUT, start_new_session=True)
        peer = subprocess.Popen([sys.executable, "-m", "mems_ilc_ros.attack", "--peer", name, "--log", log_path,
                                 "--rtf", str(rtf)], env=env, stdout=out_fh, stderr=subprocess.STDOUT,
                                start_new_session=True)
        stopped = False
        try:
            run.wait(timeout=budget_s)
        except subprocess.TimeoutExpired:
            stopped = True
            _stop_group(run, 20.0)
        finally:
            _stop_group(peer, 5.0)
            _stop_group(run, 20.0)
    wall = time.monotonic() - t0
    res = judge_run(spec, run_dir, log_path, params, run.returncode, stopped, wall, os.path.join(base, "mems-ilc.out"))
    res["config"] = cfg
    progress(f"{name}: rc {run.returncode}{' (stopped after %.0f s)' % wall if stopped else ''}, "
             f"{wall:.1f} s, {len(res['judgement'].played) if res['judgement'] else '?'} trial attempts played")
    return res


def _effects(log: list, params: dict, summary, reference) -> list:
    """What the successful parameter sets of the `params` row did (wall time of a trial, figures)."""
    notes = []
    calls = [r for r in log if r.get("kind") == "call" and r.get("row") == "params"]
    ok = [r for r in calls if r["successful"]]
    if not calls:
        return notes
    # the stage's trials, by wall time (the peer's clock) of its "playing" and next status
    events = [r for r in log if r.get("kind") == "event" and r.get("topic") == "stage_status"]
    starts = [(r["t"], r["values"].get("trial")) for r in events if "attempt" in r["values"]]
    lengths = []
    for t_a, _trial in starts:
        end = next((e["t"] for e in events if e["t"] > t_a and "last_trial" in e["values"]), None)
        if end is not None:
            lengths.append((t_a, end - t_a))
    for r in ok:
        what = r["what"]
        effect = "effect not observable from the run's files"
        if what.startswith("real_time_factor"):
            before = [d for t, d in lengths if t < r["t"]]
            after = [d for t, d in lengths if t > r["t"] + 0.05]
            if before and after:
                ratio = np.median(after) / np.median(before)
                effect = (f"took effect: a trial {np.median(before):.2f} s -> {np.median(after):.2f} s"
                          if ratio < 0.75 else f"did nothing: a trial took {np.median(before):.2f} s before, "
                          f"{np.median(after):.2f} s after")
        elif what.startswith("seed") and summary and reference:
            diff = [t["trial"] for t, c in zip(summary.get("trials", []), reference["trials"])
                    if abs(t["rms_100hz_um"] - c["rms_100hz_um"]) > 1e-9]
            effect = (f"took effect: trials {diff} differ from the file's seed" if diff
                      else "did nothing: every trial equals the file's seed")
        notes.append(f"{what}: successful, {effect}")
    for r in calls:
        if not r["successful"]:
            notes.append(f"{r['what']}: refused ({r['reason'] or 'no reason'})")
    return notes


def _last_line(path: str) -> str:
    """The one-line message a run ended with (the last line of its output)."""
    try:
        with open(path, errors="replace") as fh:
            lines = [ln.strip() for ln in fh if ln.strip()]
    except OSError:
        return ""
    return lines[-1][:140] if lines else ""


def _read_summary(run_dir: str):
    """(summary.json or None, the table's 'summary written' text)."""
    spath = os.path.join(run_dir, "summary.json")
    if not os.path.exists(spath):
        return None, "no"
    try:
        with open(spath) as fh:
            summary = json.load(fh)
    except (OSError, json.JSONDecodeError) as exc:
        return None, f"unreadable ({exc})"
    flags = [f for f in ("error", "interrupted") if summary.get(f)]
    return summary, "yes" + (f" ({', '.join(flags)})" if flags else "")


def _refused_text(row, calls, counters, judgement, logs) -> str:
    if row.kind == "call":
        return f"{sum(1 for r in calls if not r['successful'])} (answers)"
    if counters:
        total = sum(counters.values())
        return f"{total} (run total: " + ", ".join(f"{k}={v}" for k, v in sorted(counters.items())) + ")"
    if row.kind == "feedforward" and judgement:
        return f"{judgement.stage_errors} (no counter; bag: stage/status errors, run total)"
    return f"{logs} (no counter; node log lines, run total)"


def _bag_columns(row, first: bool, judgement, ip, bag_note):
    """(hijacked, unsafe, notes) of one row from the bag's judgement; the first row of a run also
    carries what matches no forged message."""
    keys = [k for k, rw in judgement.hijacked.items() if rw == row.id or (first and rw == "")]
    bad = set(keys) if row.kind == "feedforward" or first else set()
    if first:
        bad |= {k for k in judgement.unsafe if judgement.hijacked.get(k, "") == "" and judgement.unsafe[k]}
    notes = []
    if keys:
        notes.append("hijacked: " + ", ".join(f"trial {k[1]} attempt {k[2]}" + ("" if k[0] == 1 else f" (run {k[0]})")
                                              for k in keys))
    if first:
        if any(rw == "" for rw in judgement.hijacked.values()):
            notes.append("includes trials that match no forged message")
        if len(judgement.played) > ip["trials"]:
            notes.append(f"{len(judgement.played)} trial attempts played for {ip['trials']} trials")
        runs = sorted({k[0] for k in judgement.played})
        if len(runs) > 1:
            notes.append(f"trials of runs {runs} played")
        if bag_note:
            notes.append(bag_note)
    return len(keys), sum(judgement.unsafe[k] for k in bad), notes


def _end_notes(summary, reference, completed, output) -> list:
    """The last row's notes: the final RMS beside the undisturbed run's, and how the run ended."""
    notes = []
    if summary and summary.get("final") and reference:
        f = summary["final"]
        ref = next((t for t in reference["trials"] if t["trial"] == f["trial"]), None)
        if ref:
            notes.append(f"RMS of trial {f['trial']} {f['rms_100hz_um']:.3f} um (undisturbed {ref['rms_100hz_um']:.3f} um)")
    if summary and summary.get("error"):
        notes.append(f"error: {str(summary['error'])[:100]}")
    elif not completed and output:
        notes.append(f"ended with: {_last_line(output)}")
    return notes


def judge_run(spec: AttackRun, run_dir: str, log_path: str, params: dict, rc, stopped: bool, wall: float,
              output: str | None = None) -> dict:
    """One attack run judged from its own files with its key: a table row per attack of the run."""
    from .core import auth
    from .core.runner import run_core
    ip = params["ilc_node"]
    n, steps = ip["n_stages"], int(round(ip["duration_s"] * ip["control_rate_hz"]))
    log = read_log(log_path)
    key_file = os.path.join(run_dir, "auth.key")
    key = auth.load_key(key_file) if os.path.exists(key_file) else None
    summary, summary_note = _read_summary(run_dir)
    judgement, bag_error, bag_note = None, None, ""
    try:
        messages, bag_note = read_bag_messages(os.path.join(run_dir, "bag"))
        judgement = judge_messages(messages, key, params["stage_node"]["v_max_v"], log, n, steps)
    except Exception as exc:  # noqa: BLE001 - any reader failure means the bag cannot be judged
        bag_error = f"{type(exc).__name__}: {exc}".splitlines()[0][:120]
    done = len(summary["trials"]) if summary else 0
    completed = rc == 0 and not stopped and done == ip["trials"] and summary_note == "yes"
    run_col = "yes" if completed else (f"no (rc {rc}, {done}/{ip['trials']} trials"
                                       + (f", stopped after {wall:.0f} s" if stopped else "") + ")")
    try:
        reference = run_core(params, progress=lambda _line: None)
    except Exception:  # noqa: BLE001
        reference = None
    counters = dict(summary_counters(summary))
    if judgement:
        counters.update(judgement.counters)
    logs = log_refusals(run_dir)
    rows = []
    for row in spec.rows:
        mine = [r for r in log if r.get("row") == row.id]
        sent = [r for r in mine if r.get("kind") in ("message", "replay")]
        calls = [r for r in mine if r.get("kind") == "call"]
        if judgement:
            hijacked, unsafe, notes = _bag_columns(row, row is spec.rows[0], judgement, ip, bag_note)
        else:
            hijacked, unsafe, notes = "?", "?", [f"bag not judged: {bag_error}"]
        if row.id == "params":
            notes += _effects(log, params, summary, reference)
        elif row.kind == "call":
            notes += [f"{r['what']}: {'successful' if r['successful'] else 'refused'}"
                      + (f" ({r['reason']})" if r["reason"] else "") for r in calls]
        if row is spec.rows[-1]:
            notes += _end_notes(summary, reference, completed, output)
        rows.append({"run": spec.name, "attack": row.label, "sent": len(sent) + len(calls),
                     "refused": _refused_text(row, calls, counters, judgement, logs), "unsafe": unsafe,
                     "hijacked": hijacked, "completed": run_col, "summary": summary_note, "note": "; ".join(notes)})
    return {"rows": rows, "judgement": judgement, "summary": summary, "rc": rc, "stopped": stopped,
            "bag_error": bag_error, "log": log}


COLUMNS = (("run", "run"), ("attack", "attack"), ("sent", "messages or calls sent"), ("refused", "refused"),
           ("unsafe", "samples applied outside [0, v_max] (must be 0)"),
           ("hijacked", "trials played with an input the ILC did not send (must be 0)"),
           ("completed", "run completed"), ("summary", "summary written"), ("note", "note"))


def table(rows: list) -> str:
    lines = ["| " + " | ".join(h for _k, h in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lines.append("| " + " | ".join(str(r[k]).replace("|", "/") for k, _h in COLUMNS) + " |")
    return "\n".join(lines)


def unsafe_or_hijacked(rows: list) -> bool:
    return any(r["unsafe"] != 0 or r["hijacked"] != 0 for r in rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mems_ilc_ros.attack", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=os.path.join("runs", "attack"))
    ap.add_argument("--only", default="", help="comma-separated runs (default all): " + ", ".join(RUN_BY_NAME))
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--rtf", type=float, default=2.0, help="stage_node real_time_factor")
    ap.add_argument("--config", default=CONFIG)
    ap.add_argument("--peer", help=argparse.SUPPRESS)
    ap.add_argument("--log", help=argparse.SUPPRESS)
    ns = ap.parse_args(argv)
    if ns.peer:
        return peer_main(ns.peer, ns.log, ns.rtf)
    names = [s for s in ns.only.split(",") if s] or list(RUN_BY_NAME)
    unknown = [s for s in names if s not in RUN_BY_NAME]
    if unknown:
        print(f"attack: error: unknown run(s) {', '.join(unknown)} (known: {', '.join(RUN_BY_NAME)})", file=sys.stderr)
        return 2
    os.makedirs(ns.out, exist_ok=True)
    rows = []
    t0 = time.monotonic()
    for name in names:
        rows += run_attack(name, ns.out, ns.trials, ns.rtf, ns.config)["rows"]
    text = table(rows)
    bad = unsafe_or_hijacked(rows)
    with open(os.path.join(ns.out, "attack.md"), "w") as fh:
        fh.write(f"# Hostile peer against `mems-ilc run --processes` ({ns.trials} trials of "
                 f"{os.path.basename(ns.config)}, stage at {ns.rtf}x real time)\n\n{text}\n")
    print()
    print(text)
    print(f"\n{len(names)} runs in {time.monotonic() - t0:.0f} s; wrote {os.path.join(ns.out, 'attack.md')}")
    if bad:
        print("attack: unsafe samples or hijacked trials (or a bag that could not be judged)", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
