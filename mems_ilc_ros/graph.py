"""Run an experiment through the node graph: the four nodes in one process, or one process each.

A small driver node plays the lab user: it waits until the graph is connected, calls ilc/start,
collects ilc/metrics and stops when ilc/status says done, or raises GraphError naming what is
missing (a node that never came up, a trial that did not complete).
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Callable

import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import Trigger

from . import wire
from .core.auth import create_key_file, load_key
from .core.params import GRAPH_NODES, NODES
from .wire import summary_from_metrics

PACKAGE = "mems_ilc_ros"

# topic -> (minimum subscribers, who should be listening) before a run may start
CONNECTIONS = {
    "ilc/feedforward": (1, "stage_node"),
    "sim/exposure": (1, "camera_node"),
    "stage/applied_voltage": (1, "estimator_node"),
    "camera/measurement": (2, "estimator_node and ilc_node"),
    "stage/ground_truth": (1, "ilc_node"),
    "stage/trial_done": (2, "estimator_node and ilc_node"),
    "estimator/estimate": (1, "ilc_node"),
}


class GraphError(RuntimeError):
    """The graph could not run the experiment; the message says what was missing."""


class GraphInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped the run between two callbacks; .summary holds the completed trials."""

    def __init__(self, signum, summary):
        super().__init__(f"signal {signum}")
        self.signum = signum
        self.summary = summary


class _StopFlag:
    """SIGINT / SIGTERM set a flag that the run loop reads between callbacks (main thread only),
    so no callback is cut in half and the recorder can close the bag with everything in it."""

    def __init__(self):
        self.signum = None
        self._old = {}

    def install(self):
        import threading
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._set)
        return self

    def _set(self, signum, _frame):
        self.signum = signum

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def write_param_file(params: dict, path: str) -> str:
    """The effective parameters as a ROS 2 parameter file (one block per node, sim time on)."""
    doc = {}
    for node in NODES:
        values = dict(params[node])
        values["use_sim_time"] = node != "stage_node"  # stage_node publishes /clock
        doc[node] = {"ros__parameters": values}
    with open(path, "w") as fh:
        fh.write("# Effective parameters of this run (mems-ilc writes them; ros2 run can load them).\n")
        yaml.safe_dump(doc, fh, sort_keys=False)
    return path


def find_executable(name: str) -> str:
    """Where `ros2 run mems_ilc_ros <name>` would find it, else next to this Python (a venv's bin/)."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
        try:
            exe = os.path.join(get_package_prefix(PACKAGE), "lib", PACKAGE, name)
            if os.access(exe, os.X_OK):
                return exe
        except (PackageNotFoundError, ValueError, LookupError, OSError):  # OSError: no AMENT_PREFIX_PATH
            pass
    except ImportError:
        pass
    exe = os.path.join(os.path.dirname(sys.executable), name)
    if os.access(exe, os.X_OK):
        return exe
    found = shutil.which(name)
    if found:
        return found
    raise GraphError(f"executable {name!r} not found (install the package: make setup or colcon build)")


class Driver(Node):
    def __init__(self, context, recording=False):
        super().__init__("mems_ilc_driver", context=context)
        self.recording = recording
        self.records = {}
        self.state = None
        self.status = ""
        self.errors = []
        self.notes = []
        self.stage_state = ("", {})
        self.stage_state_at = 0.0
        self.last_progress = time.monotonic()
        self.create_subscription(DiagnosticStatus, "ilc/metrics", self._on_metrics, wire.RESULTS_QOS)
        self.create_subscription(DiagnosticStatus, "ilc/status", self._on_status, wire.STATUS_QOS)
        for topic in ("stage/status", "estimator/status"):
            self.create_subscription(DiagnosticStatus, topic, self._on_other, wire.STATUS_QOS)
        self.recorded_metrics = 0
        self.create_subscription(DiagnosticStatus, "trial_recorder/status", self._on_recorder, wire.STATUS_QOS)
        self.start = self.create_client(Trigger, "ilc/start")
        self.progress = None

    def _on_metrics(self, msg):
        s = summary_from_metrics(msg)
        self.records[s["trial"]] = s
        self.last_progress = time.monotonic()
        if self.progress:
            self.progress(s)

    def _on_status(self, msg):
        v = wire.status_values(msg)
        self.state = v.get("state")
        self.status = msg.message
        if wire.level_of(msg) >= 2:
            self.errors.append(f"ilc_node: {msg.message}")

    def _on_recorder(self, msg):
        self.recorded_metrics = int(wire.status_values(msg).get("ilc_metrics", 0))

    def _on_other(self, msg):
        if msg.name == "stage_node":
            self.stage_state = (msg.message, wire.status_values(msg))
            self.stage_state_at = time.monotonic()
        # the other nodes' errors (a refused feedforward, a trial without its input) are for the
        # ILC to handle; it reports on ilc/status what makes the experiment fail
        if wire.level_of(msg) >= 2:
            self.notes.append(f"{msg.name}: {msg.message}")

    def missing_connections(self):
        out = []
        for topic, (need, who) in CONNECTIONS.items():
            if self.recording:
                need, who = need + 1, who + " and trial_recorder"
            if self.count_subscribers(topic) < need:
                out.append(f"{topic} has {self.count_subscribers(topic)} of {need} subscribers ({who})")
        if self.count_publishers("ilc/metrics") < 1:
            out.append("nobody publishes ilc/metrics (ilc_node)")
        return out


def _progress_printer(total, progress):
    def show(s):
        est = s["rms_estimator_um"]
        parts = [f"trial {s['trial']:3d}/{total}", f"rms10 {s['rms_10hz_um']:.3f} um",
                 f"rms100 {s['rms_100hz_um']:.3f} um", f"max {s['max_abs_100hz_um']:.2f} um"]
        if est is not None:
            parts.append(f"est {est:.3f} um")
        if s["beta"] is not None:
            parts.append(f"beta {s['beta']:.4f}")
        progress("  ".join(parts))
    return show


@dataclass
class GraphHandle:
    """What an on_spin hook gets: the driver, the executor, and (processes mode) kill / restart a node."""

    driver: "Driver"
    executor: SingleThreadedExecutor
    kill: Callable[[str], None]
    restart: Callable[[str], None]


def _summary(ip, processes, driver, t_launch, t_start) -> dict:
    trials = [driver.records[j] for j in sorted(driver.records)]
    return {"experiment": ip["experiment"], "seed": ip["seed"], "backend": "graph",
            "processes": bool(processes), "trials": trials, "final": dict(trials[-1]) if trials else None,
            "wall_s": {"startup": t_start - t_launch, "trials": time.monotonic() - t_start}}


def run_graph(config: str, params: dict, processes: bool = False, progress=None, domain_id=None,
              run_dir: str | None = None, startup_timeout_s: float = 30.0, record: bool | None = None,
              on_spin=None, live_port: int | None = None) -> dict:
    """Run every trial through the graph; returns the same summary dict as the core runner.

    With recording (the trial_recorder's `record` parameter, unless `record` says otherwise) the
    bag goes to RUN_DIR/bag. With live_port the run is served to Foxglove on ws://127.0.0.1:live_port.
    """
    params = {k: dict(v) for k, v in params.items()}
    ip = params["ilc_node"]
    if record is None:
        record = params["trial_recorder"]["record"]
    total = ip["trials"]
    tmp = None
    if run_dir is None:
        tmp = tempfile.mkdtemp(prefix="mems_ilc_")
        run_dir = tmp
    os.makedirs(run_dir, exist_ok=True)
    if record:
        params["trial_recorder"]["bag_path"] = os.path.abspath(os.path.join(run_dir, "bag"))
    params["trial_recorder"]["record"] = bool(record)
    names = GRAPH_NODES + (("trial_recorder",) if record else ())
    key_file = os.path.join(run_dir, "auth.key")  # the run's key: only its own nodes can drive the stage
    if not os.path.exists(key_file):
        create_key_file(key_file)
    for node in params:
        params[node]["auth_key_file"] = os.path.abspath(key_file)
    pfile = write_param_file(params, os.path.join(run_dir, "graph_params.yaml"))
    if domain_id is None:
        domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0"))
    t_launch = time.monotonic()
    ctx = Context()
    # no rclpy signal handlers: Ctrl-C / SIGTERM unwind through `finally` with the graph still up,
    # so the recorder can write what is in flight and close the bag
    rclpy.init(context=ctx, args=["--ros-args", "--params-file", pfile], domain_id=domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    nodes, children = [], {}
    driver = None
    executor = SingleThreadedExecutor(context=ctx)
    stop = _StopFlag().install()
    try:
        killed = set()

        def launch(name, mode="w"):
            log = open(os.path.join(run_dir, "logs", f"{name}.log"), mode)
            children[name] = (subprocess.Popen([find_executable(name), "--ros-args", "--params-file", pfile],
                                               env=dict(os.environ, ROS_DOMAIN_ID=str(domain_id)), stdout=log,
                                               stderr=subprocess.STDOUT), log)

        if processes:
            os.makedirs(os.path.join(run_dir, "logs"), exist_ok=True)
            for name in names:
                launch(name)
        else:
            from .camera_node import CameraNode
            from .estimator_node import EstimatorNode
            from .ilc_node import IlcNode
            from .stage_node import StageNode
            from .trial_recorder import TrialRecorder
            classes = {"stage_node": StageNode, "camera_node": CameraNode, "estimator_node": EstimatorNode,
                       "ilc_node": IlcNode, "trial_recorder": TrialRecorder}
            for name in names:
                nodes.append(classes[name](context=ctx))
        driver = Driver(ctx, recording=record)
        if progress:
            driver.progress = _progress_printer(total, progress)
        for n in nodes + [driver]:
            executor.add_node(n)
        if live_port is not None:  # live.py: a node of this process serves the run to Foxglove
            from . import live
            live.attach(ctx, executor, params, port=live_port, key=load_key(key_file))

        def check_children():
            for name, (proc, _log) in children.items():
                if name not in killed and proc.poll() is not None:
                    raise GraphError(f"{name} exited with code {proc.returncode} "
                                     f"(log: {os.path.join(run_dir, 'logs', name + '.log')})")

        deadline = time.monotonic() + startup_timeout_s
        while True:
            if stop.signum:
                raise GraphInterrupted(stop.signum, None)
            executor.spin_once(timeout_sec=0.05)
            check_children()
            missing = driver.missing_connections()
            if not missing and driver.start.service_is_ready():
                break
            if time.monotonic() > deadline:
                what = missing + ([] if driver.start.service_is_ready() else ["service ilc/start (ilc_node)"])
                raise GraphError("graph not connected after "
                                 f"{startup_timeout_s:.0f} s: " + "; ".join(what))
        settle = time.monotonic() + (0.5 if processes else 0.05)
        while time.monotonic() < settle:  # let the publishers see the subscribers too
            executor.spin_once(timeout_sec=0.02)
        def kill(name):
            """SIGKILL one node's process (processes mode): nothing of it gets to clean up."""
            proc, log = children[name]
            killed.add(name)
            proc.kill()
            proc.wait()
            log.close()

        def restart(name):
            launch(name, "a")
            killed.discard(name)

        handle = GraphHandle(driver, executor, kill, restart)
        t_start = time.monotonic()
        fut = driver.start.call_async(Trigger.Request())
        executor.spin_until_future_complete(fut, timeout_sec=10.0)
        if not fut.done() or not fut.result().success:
            raise GraphError(f"ilc/start failed: {fut.result().message if fut.done() else 'no answer'}")
        stall = 3 * ip["wait_timeout_s"] + ip["duration_s"] + 30.0
        driver.last_progress = time.monotonic()
        while not (driver.state == "done" and len(driver.records) >= total):
            if stop.signum:
                raise GraphInterrupted(stop.signum, _summary(ip, processes, driver, t_launch, t_start))
            executor.spin_once(timeout_sec=0.05)
            if on_spin:
                on_spin(handle)
            check_children()
            if driver.errors:
                raise GraphError("; ".join(dict.fromkeys(driver.errors + driver.notes[-3:])))
            if time.monotonic() - driver.last_progress > stall:
                raise GraphError(f"no trial completed for {stall:.0f} s; ilc_node says: {driver.status!r}")
        if record:  # the bag holds every trial before the graph goes down
            end = time.monotonic() + 10.0
            while driver.recorded_metrics < len(driver.records) and time.monotonic() < end:
                executor.spin_once(timeout_sec=0.02)
            if driver.recorded_metrics < len(driver.records):
                raise GraphError(f"trial_recorder wrote {driver.recorded_metrics} of {len(driver.records)} trials")
        return _summary(ip, processes, driver, t_launch, t_start)
    finally:
        stop.restore()
        if record and driver is not None and not processes:
            end = time.monotonic() + 2.0  # let the recorder write every trial the driver has seen
            while driver.recorded_metrics < len(driver.records) and time.monotonic() < end:
                executor.spin_once(timeout_sec=0.02)
        executor.shutdown()
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)
        for name, (proc, log) in children.items():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for name, (proc, log) in children.items():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            if not log.closed:
                log.close()
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
