"""Run an experiment through the node graph: the nodes in one process, or one process each (GraphRun).

A small driver node plays the lab user: it waits until the graph is connected, calls ilc/start,
collects ilc/metrics and stops when ilc/status says done, or raises GraphError naming what is
missing (a node that never came up, a trial that did not complete, a reset mid-run).
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import rclpy
import yaml
from rclpy.context import Context
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from . import launch_file, wire
from .core.auth import create_key_file, load_key
from .core.params import GRAPH_NODES, NODES
from .wire import summary_from_metrics
from .node_common import EXECUTORS, PARENT_PID_ENV, SliceSpinner, make_executor
from .run_errors import GraphError, one_line  # noqa: F401 - graph.GraphError / graph.one_line for its users

DISCOVERY_ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE"
PEERS_ENV = "ROS_STATIC_PEERS"

PACKAGE = "mems_ilc_ros"

def _connections() -> dict:
    """topic -> (readers needed, who) before a run may start: the graph nodes that read it (wire.TOPICS)."""
    out = {}
    for t in wire.TOPICS.values():
        readers = [r for r in t.subscribers if r in GRAPH_NODES]
        if t.publisher in GRAPH_NODES and readers:
            out[t.name] = (len(readers), " and ".join(readers))
    return out


CONNECTIONS = _connections()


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


def process_age_s() -> float | None:
    """Seconds since this process started, imports and interpreter start-up included (Linux's /proc,
    to 1/100 s); None where there is no /proc."""
    try:
        with open("/proc/self/stat") as fh:
            start_ticks = int(fh.read().rsplit(")", 1)[1].split()[19])  # field 22: starttime
        with open("/proc/uptime") as fh:
            uptime_s = float(fh.read().split()[0])
        return uptime_s - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def write_param_file(params: dict, path: str) -> str:
    """The effective parameters as a ROS 2 parameter file (one block per node, sim time on)."""
    from .bag_yaml import DUMPER  # here, not at import: a core run never loads the recorder's YAML
    doc = {}
    for node in NODES:
        values = dict(params[node])
        values["use_sim_time"] = node != "stage_node"  # stage_node publishes /clock
        doc[f"/**/{node}"] = {"ros__parameters": values}  # any namespace the node runs in
    with open(path, "w") as fh:
        fh.write("# Effective parameters of this run (mems-ilc writes them; ros2 run can load them).\n")
        # libyaml's emitter (bag_yaml's): yaml.safe_dump's text (tested) in a fifth of its time
        yaml.dump(doc, fh, Dumper=DUMPER, sort_keys=False)
    return path


class Driver(Node):
    """The lab user: calls ilc/start, collects ilc/metrics, follows ilc/status.

    The run is finished when ilc/status says state `done` and the driver holds the metrics of the
    `done_trials` it names; the number of trials is read from ilc/status (`trials`), so a `trials`
    lowered at run time ends the run where ilc_node ends it. Once a run is under way, ilc/status
    back at `idle` or with another `run` number means the run was reset (or ilc_node restarted
    without its state file): `reset` then holds (completed trials, True for an ilc/reset).
    """

    def __init__(self, context, recording=False, total=0, key: bytes | None = None, duration_s: float = 0.0,
                 nodes: tuple = ()):
        super().__init__("mems_ilc_driver", context=context)
        self.nodes = tuple(nodes)  # the graph's nodes, whose match reports must show every endpoint matched
        self.match_reports = {}    # node -> its last match report (wire.match_counts, from /diagnostics)
        self.local_nodes = [self]  # nodes of this process whose endpoints count too (the driver, a live view)
        self.key = key          # the run's key: what does not carry its tag is counted, never followed
        self.forged = 0
        self.recording = recording
        self.records = {}
        self.state = None
        self.status = ""
        self.total = total
        self.done_trials = None
        self.started = False  # ilc/start was called: from now on ilc/status is followed
        self.run = None       # the run number ilc_node gave this run
        self.reset = None
        self.errors = []
        self.notes = []
        self.stage_state = ("", {})
        self.stage_state_at = 0.0
        self.ilc_counts = {}  # the refused_* / count_* values of ilc_node's last state (cumulative)
        self.first_play_at = None  # when the stage said it plays trial 1 of this run (after its start-up checks)
        self.last_progress = time.monotonic()
        self.recorded_metrics = 0
        for topic, handler in (("ilc/metrics", self._on_metrics), ("ilc/status", self._on_status),
                               ("stage/status", self._on_other), ("estimator/status", self._on_other),
                               ("trial_recorder/status", self._on_recorder)):
            wire.subscribe(self, topic, self._tagged(handler))
        # every node's report, not only the last few of a burst at start-up (a volatile topic, depth 10)
        wire.subscribe(self, "/diagnostics", self._on_diagnostics, qos=QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
        self.command = wire.publisher(self, "ilc/command")  # start / reset, tagged: only this driver's count
        self.replies = {}  # seq -> (success, message) of ilc_node's answers
        self.progress = None
        self.clock_ns = None  # the stage's last /clock, followed in long trials only (for progress lines)
        if duration_s >= LONG_TRIAL_S:
            wire.subscribe(self, "/clock", self._on_clock)

    def _on_diagnostics(self, msg):
        """Keep the match report of each of the graph's nodes (a readiness check only: it is never
        acted on once the run has started)."""
        for st in msg.status:
            node = st.name.removeprefix("mems_ilc_ros: ")
            if node in self.nodes and any(kv.key == wire.MATCH_REPORT for kv in st.values):
                try:
                    self.match_reports[node] = {kv.key: int(float(kv.value)) for kv in st.values
                                                if kv.key.startswith((wire.MATCH_READERS, wire.MATCH_WRITERS))}
                except ValueError:
                    pass

    def unmatched(self) -> list:
        """What of the graph's endpoints (this driver's and a live view's included) has not matched its
        counterparts yet."""
        silent = [n for n in self.nodes if n not in self.match_reports]
        if silent:
            return [f"no match report from {', '.join(silent)} yet (its /diagnostics)"]
        local = {n.get_name(): wire.match_counts(n) for n in self.local_nodes}
        return wire.unmatched({**self.match_reports, **local})

    def _on_clock(self, msg):
        self.clock_ns = wire.stamp_ns(msg.clock)  # shown, never acted on: /clock carries no tag

    def malformed_status(self, _topic):
        """wire.subscribe: bytes on a status topic that are no status: counted with the forged ones."""
        self.forged += 1

    def _tagged(self, handler):
        def on_message(msg):
            try:
                wire.status_values(msg, key=self.key)
            except wire.AuthFailure:
                self.forged += 1
                return
            handler(msg)
        return on_message

    def _on_metrics(self, msg):
        s = summary_from_metrics(msg)
        self.records[s["trial"]] = s
        self.last_progress = time.monotonic()
        if self.progress:
            self.progress(s)

    def send_command(self, command: str) -> int:
        """Publish a tagged command for ilc_node; its answer arrives in self.replies[seq]. A start says
        (matched=1) that every endpoint of the graph has matched, so the stage need not wait again."""
        seq = len(self.replies) + 1
        self.replies[seq] = None
        values = {"command": command, "seq": seq}
        if command == "start" and self.nodes and not self.unmatched():
            values["matched"] = 1
        self.command.publish(wire.status_msg("mems_ilc_driver", wire.OK, command, values, key=self.key, raw=True))
        return seq

    def _on_status(self, msg):
        v = wire.status_values(msg)
        if "reply" in v:  # ilc_node's answer to a command of this driver
            self.replies[int(v["reply"])] = (v.get("success") == "1", msg.message)
            return
        self.status = msg.message
        if wire.level_of(msg) >= 2:
            self.errors.append(f"ilc_node: {msg.message}")
        if "state" not in v:  # a note (a trial repeated, a resume), not a change of state
            return
        try:
            run = int(v.get("run", -1))
            self.total = int(v.get("trials", self.total))
            self.done_trials = int(v["done_trials"]) if "done_trials" in v else None
        except ValueError:
            return self.errors.append(f"ilc_node: unreadable ilc/status values {v}")
        self.state = v["state"]
        self.ilc_counts = {k: val for k, val in v.items() if k.startswith(("refused_", "count_"))}
        if not self.started:
            return
        if self.run is None and self.state == "running":
            self.run = run
        elif self.run is not None and self.reset is None and (self.state == "idle" or run != self.run):
            self.reset = (len(self.records), run > self.run)

    def finished(self) -> bool:
        need = self.total if self.done_trials is None else self.done_trials
        return self.state == "done" and len(self.records) >= need

    def _on_recorder(self, msg):
        self.recorded_metrics = int(wire.status_values(msg).get("ilc_metrics", 0))

    def _on_other(self, msg):
        if msg.name == "stage_node":
            self.stage_state = (msg.message, wire.status_values(msg))
            self.stage_state_at = time.monotonic()
            if self.started and self.first_play_at is None and self.stage_state[1].get("state") == "playing":
                self.first_play_at = self.stage_state_at
        # the other nodes' errors (a refused feedforward, a trial without its input) are for the
        # ILC to handle; it reports on ilc/status what makes the experiment fail
        if wire.level_of(msg) >= 2:
            self.notes.append(f"{msg.name}: {msg.message}")

    def missing_connections(self):
        out = []
        for topic, (need, who) in CONNECTIONS.items():
            if self.recording and wire.TOPICS[topic].recorded:
                need, who = need + 1, who + " and trial_recorder"
            if self.count_subscribers(topic) < need:
                out.append(f"{topic} has {self.count_subscribers(topic)} of {need} subscribers ({who})")
        if self.count_publishers("ilc/metrics") < 1:
            out.append("nobody publishes ilc/metrics (ilc_node)")
        if self.count_subscribers("ilc/command") < 1:
            out.append("nobody reads ilc/command (ilc_node)")
        # active: it plays trial 1 of the run at once (its feedforward says the graph has matched)
        if self.stage_state[1].get("lifecycle") != "active":
            out.append(f"stage_node is not active (lifecycle {self.stage_state[1].get('lifecycle', '?')})")
        return out


LONG_TRIAL_S = 30.0      # trials at least this long report their progress while they play ...
PROGRESS_EVERY_S = 5.0   # ... every this many wall seconds
# the trials spin in slices of this many wall seconds (node_common.SliceSpinner): the driver's checks (a
# signal, a node gone, a stall, the end) run between slices, about this late at most; with an on_spin hook
# the graph spins a callback at a time
PLAY_SLICE_S = 0.005
CONNECT_SLICE_S = 0.002  # the wait for a connected graph checks it about this often
# the one-process graph makes its nodes in this order, after the driver: a reader made after the writer of
# a latched topic got its history 60-70 ms later in this graph of ~150 endpoints (a message sent with both
# there arrives at once), so the readers of what the start waits on come first: the driver and ilc_node
# read stage/status, the recorder every topic (ilc_node's reader of the recorder's status comes after it)
CREATE_ORDER = ("trial_recorder", "ilc_node", "stage_node", "camera_node", "estimator_node")


def _progress_printer(driver, progress):
    def show(s):
        est = s["rms_estimator_um"]
        parts = [f"trial {s['trial']:3d}/{driver.total}", f"rms10 {s['rms_10hz_um']:.3f} um",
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
    executor: object  # node_common.make_executor's
    kill: Callable[[str], None]
    restart: Callable[[str], None]


class GraphRun:
    """One run of an experiment through the node graph: the nodes in this process, or one process each.

        run = GraphRun(params, processes=True, run_dir="runs/d")
        summary = run.run()        # start(), play(), close(); or call them one by one

    start() writes RUN_DIR/auth.key (the run's key) and graph_params.yaml, starts the nodes and waits
    until the graph is connected; play() calls ilc/start and spins until ilc/status says done;
    close() shuts the graph down, the recorder last, and returns what went wrong on the way (a node
    that exited with an error, a bag that is not closed and readable). summary() gives the completed
    trials at any time, so a run that ends early still has its record.

    Started nodes discover only on localhost (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) unless
    network=True (SUBNET; a ROS_STATIC_PEERS of the environment is kept), or static_peers names addresses
    (a list or 'a;b'; ROS_STATIC_PEERS with LOCALHOST: the peers are asked by unicast, no multicast needed).
    Without network, ROS_STATIC_PEERS is cleared. In processes mode each node runs in a session of its own, so a
    terminal's Ctrl-C reaches only this process, which then stops the nodes in order; a node also
    ends when this process dies (node_common.run_node).
    """

    STARTUP_TIMEOUT_S = 30.0  # the default wait for a connected graph
    STOP_TIMEOUT_S = 10.0     # a node that has not exited this long after SIGINT is killed
    RECORDER_STOP_S = 30.0    # the recorder closes the bag; it gets longer
    CATCH_UP_S = 5.0          # at shut-down, the recorder may confirm trials the driver has seen
    MATCH_WAIT_S = 10.0       # endpoints unmatched this long after every node is there: start all the same

    def __init__(self, params: dict, processes: bool = False, progress=None, domain_id=None,
                 run_dir: str | None = None, startup_timeout_s: float | None = None, record: bool | None = None,
                 on_spin=None, network: bool = False, live_port: int | None = None, executor: str = EXECUTORS[0],
                 wrap=None, static_peers=None):
        if executor not in EXECUTORS:
            raise ValueError(f"executor {executor!r}: one of {', '.join(EXECUTORS)}")
        self.executor_kind = executor  # what the driver and the in-process nodes spin on (make_executor)
        self.params = {k: dict(v) for k, v in params.items()}
        self.wrap = wrap  # processes mode: (node name, argv) -> the argv started, e.g. on a test host
        self.ip = self.params["ilc_node"]
        self.processes = bool(processes)
        self.record = bool(self.params["trial_recorder"]["record"] if record is None else record)
        self.progress, self.on_spin = progress, on_spin
        self.domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0")) if domain_id is None else int(domain_id)
        self.run_dir, self.tmp = run_dir, None
        self.startup_timeout_s = self.STARTUP_TIMEOUT_S if startup_timeout_s is None else startup_timeout_s
        if isinstance(static_peers, str):
            static_peers = static_peers.split(";")
        self.static_peers = ";".join(p.strip() for p in (static_peers or ()) if p.strip())
        self.discovery = "SUBNET" if network and not self.static_peers else "LOCALHOST"
        self._discovery_env = {DISCOVERY_ENV: self.discovery}
        if self.static_peers or not network:  # a run on this machine alone reaches no peer the shell names
            self._discovery_env[PEERS_ENV] = self.static_peers
        self.ctx = self.executor = self.driver = self.handle = None
        self.nodes, self.children, self.killed = [], {}, set()
        self.stop = _StopFlag()
        self.t_launch = self.t_start = None
        self.cold_start_s = None  # process start to ilc/start
        self.problems = []
        self._closed = False
        self._env_before = {}
        self.live_port = live_port  # serve the run to Foxglove on ws://127.0.0.1:live_port (live.py)

    # ---- start-up
    def _prepare_files(self):
        if self.run_dir is None:
            self.tmp = self.run_dir = tempfile.mkdtemp(prefix="mems_ilc_")
        os.makedirs(self.run_dir, exist_ok=True)
        if self.processes:
            os.makedirs(os.path.join(self.run_dir, "logs"), exist_ok=True)
        rec = self.params["trial_recorder"]
        if self.record:
            rec["bag_path"] = self.bag_path
        rec["record"] = self.record
        key_file = os.path.join(self.run_dir, "auth.key")  # the run's key: only its own nodes can drive the stage
        if not os.path.exists(key_file):
            create_key_file(key_file)
        self.key = load_key(key_file)
        for node in self.params:
            self.params[node]["auth_key_file"] = os.path.abspath(key_file)
        self.params["ilc_node"]["commands_need_tag"] = True  # start and reset only from this run's driver
        self.param_file = write_param_file(self.params, os.path.join(self.run_dir, "graph_params.yaml"))

    @property
    def bag_path(self) -> str:
        return os.path.abspath(os.path.join(self.run_dir, "bag"))

    @property
    def names(self) -> tuple:
        return GRAPH_NODES + (("trial_recorder",) if self.record else ())

    def start(self):
        """Files, rclpy, the nodes; returns once the graph is connected (GraphError names what is not)."""
        self.t_launch = time.monotonic()
        self._prepare_files()
        self._env_before = {k: os.environ.get(k) for k in self._discovery_env}
        os.environ.update(self._discovery_env)  # read by rcl at init, here and in every child
        self.ctx = Context()
        # no rclpy signal handlers: Ctrl-C / SIGTERM set a flag read between callbacks, and the
        # graph stays up while the recorder writes what is in flight and closes the bag
        rclpy.init(context=self.ctx, args=["--ros-args", "--params-file", self.param_file],
                   domain_id=self.domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.executor = make_executor(self.ctx, self.executor_kind)
        self.stop.install()
        # the driver first: its readers of the nodes' latched topics are there when the nodes send (made
        # after them, the driver got the stage's status 60-70 ms late: see CREATE_ORDER)
        self.driver = Driver(self.ctx, recording=self.record, total=self.ip["trials"], key=self.key,
                             duration_s=self.ip["duration_s"] if self.progress else 0.0, nodes=self.names)
        if self.live_port is not None:  # the view too, before the nodes: it reads their latched topics
            from . import live
            view = live.attach(self.ctx, self.executor, self.params, port=self.live_port, key=self.key)
            self.driver.local_nodes.append(view)  # the view's readers match before trial 1 too
        if self.processes:
            self.launch = launch_file.graph_processes(self.param_file, self.record)
            for name in self.names:
                self._launch(name)
        else:
            self._create_nodes()
        if self.progress:
            self.driver.progress = _progress_printer(self.driver, self.progress)
        for n in self.nodes + [self.driver]:
            self.executor.add_node(n)
        self.handle = GraphHandle(self.driver, self.executor, self.kill, self.restart)
        self._wait_connected()

    def _create_nodes(self):
        from .camera_node import CameraNode
        from .estimator_node import EstimatorNode
        from .ilc_node import IlcNode
        from .stage_node import StageNode
        from .trial_recorder import TrialRecorder
        classes = {"stage_node": StageNode, "camera_node": CameraNode, "estimator_node": EstimatorNode,
                   "ilc_node": IlcNode, "trial_recorder": TrialRecorder}
        made = {}
        try:
            for name in CREATE_ORDER:
                if name in self.names:
                    made[name] = classes[name](context=self.ctx)
        finally:  # the nodes made before one that failed are destroyed by close() too (the bag closed)
            self.nodes.extend(made[name] for name in self.names if name in made)  # the recorder last

    def _launch(self, name, mode="w"):
        log = open(self._log(name), mode)
        argv = self.launch[name].argv if self.wrap is None else self.wrap(name, self.launch[name].argv)
        env = dict(os.environ, ROS_DOMAIN_ID=str(self.domain_id), **self._discovery_env,
                   **{PARENT_PID_ENV: str(os.getpid())})
        env.setdefault("OPENBLAS_NUM_THREADS", "1")  # as mems-ilc itself (cli.py): one BLAS thread a node
        try:
            # the command line the package's launch file gives this node (launch_file.py reads it)
            proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True)  # the terminal's Ctrl-C is for mems-ilc alone
        except BaseException:
            log.close()
            raise
        self.children[name] = (proc, log)

    def _log(self, name):
        return os.path.join(self.run_dir, "logs", f"{name}.log")

    def _check_children(self):
        for name, (proc, _log) in self.children.items():
            if name not in self.killed and proc.poll() is not None:
                raise GraphError(f"{name} exited with code {proc.returncode} (log: {self._log(name)})")

    def _wait_connected(self):
        """Until every node is there and every endpoint matched (the match reports). Endpoints still
        unmatched MATCH_WAIT_S after the rest is there start the run all the same, without the start's
        matched=1 (the stage then waits for its readers itself), with a note saying which."""
        deadline = time.monotonic() + self.startup_timeout_s
        connected_at = None
        # the checks once a slice: once per callback (spin_once) they took a third of the wait, the match
        # events of ~80 endpoints each followed by a count of every topic's readers
        slices = SliceSpinner(self.driver, self.executor, CONNECT_SLICE_S)
        try:
            while True:
                if self.stop.signum:
                    raise GraphInterrupted(self.stop.signum, self.summary())
                slices.spin()
                self._check_children()
                base = self.driver.missing_connections()
                missing = base or self.driver.unmatched()
                if not missing:
                    return
                if not base:
                    connected_at = connected_at or time.monotonic()
                    if time.monotonic() - connected_at > self.MATCH_WAIT_S:
                        self.driver.notes.append(f"started with endpoints unmatched after {self.MATCH_WAIT_S:.0f} s: "
                                                 + "; ".join(missing))
                        return
                if time.monotonic() > deadline:
                    raise GraphError(f"graph not connected after {self.startup_timeout_s:.0f} s: "
                                     + "; ".join(missing))
        finally:
            slices.destroy()

    # ---- an on_spin hook's tools (processes mode)
    def kill(self, name):
        """SIGKILL one node's process: nothing of it gets to clean up."""
        proc, log = self.children[name]
        self.killed.add(name)
        proc.kill()
        proc.wait()
        log.close()

    def restart(self, name):
        self._launch(name, "a")
        self.killed.discard(name)

    # ---- the trials
    def play(self) -> dict:
        """ilc/start, then spin until ilc/status says done; GraphError names why it cannot finish."""
        self.t_start = time.monotonic()
        self.cold_start_s = process_age_s()
        self.driver.started = True
        reply, end = None, time.monotonic() + 10.0
        while reply is None and time.monotonic() < end:  # sent again until answered: the first may precede
            seq = self.driver.send_command("start")      # the ILC's match of this publisher (a second start
            until = time.monotonic() + 1.0               # is answered "already running")
            while self.driver.replies[seq] is None and time.monotonic() < until:
                self.executor.spin_once(timeout_sec=0.02)
                if self.on_spin:  # a short run may play whole before the answer is taken
                    self.on_spin(self.handle)
            reply = next((r for r in self.driver.replies.values() if r is not None), None)
        if reply is None or not reply[0]:
            raise GraphError(f"ilc/start failed: {reply[1] if reply else 'no answer from ilc_node'}")
        stall = 3 * self.ip["wait_timeout_s"] + self.ip["duration_s"] + 30.0
        self.driver.last_progress = self._shown = time.monotonic()
        self._shown_at = None
        # with an on_spin hook, a callback at a time: a hook acts on states that last a few ms in a fast run
        self._slices = None if self.on_spin else SliceSpinner(self.driver, self.executor, PLAY_SLICE_S)
        try:
            while not self.driver.finished():
                self._step(stall)
        finally:
            if self._slices is not None:
                self._slices.destroy()
        if self.record:  # the bag holds every trial before the graph goes down
            if not self._catch_up(10.0):
                raise GraphError(f"trial_recorder wrote {self.driver.recorded_metrics} of "
                                 f"{len(self.driver.records)} trials")
        return self.summary()

    def _step(self, stall):
        d = self.driver
        if self.stop.signum:
            raise GraphInterrupted(self.stop.signum, self.summary())
        if self._slices is not None:
            self._slices.spin()  # every callback of a slice, then the checks below
        else:
            self.executor.spin_once(timeout_sec=0.05)
            self.on_spin(self.handle)
        self._check_children()
        if d.errors:
            raise GraphError("; ".join(dict.fromkeys(d.errors + d.notes[-3:])))
        if d.reset is not None:
            done, by_reset = d.reset
            raise GraphError(f"ilc/reset mid-run after {done} trials" if by_reset else
                             f"ilc_node went back to idle (restarted without state_file?) after {done} trials")
        if time.monotonic() - d.last_progress > stall:
            raise GraphError(f"no trial completed for {stall:.0f} s; ilc_node says: {d.status!r}")
        if d.clock_ns is not None and time.monotonic() - self._shown >= PROGRESS_EVERY_S:
            self._show_trial_progress()

    def _show_trial_progress(self):
        """One line on the trial under way: how much of it is simulated, at what real-time factor."""
        from .stage_node import trial_t0_ns
        d, now = self.driver, time.monotonic()
        trial, duration = len(d.records) + 1, self.ip["duration_s"]
        done_s = min(max((d.clock_ns - trial_t0_ns(trial, duration)) / 1e9, 0.0), duration)
        if self._shown_at is not None and done_s > self._shown_at[1]:
            rate = f"  {(done_s - self._shown_at[1]) / (now - self._shown_at[0]):.1f}x real time"
        else:
            rate = ""
        self.progress(f"trial {trial:3d}/{d.total}  {done_s:.0f} of {duration:g} s simulated{rate}")
        self._shown, self._shown_at = now, (now, done_s)

    def _catch_up(self, timeout_s, both: bool = False) -> bool:
        """Spin until the recorder confirms every trial the driver has seen (or timeout_s passes); with
        both, also until the driver has the metrics of every trial the recorder has (a run stopped by a
        signal: summary.json then holds what the bag holds)."""
        end = time.monotonic() + timeout_s
        d = self.driver
        while (d.recorded_metrics < len(d.records) or (both and d.recorded_metrics > len(d.records))) \
                and time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)
        return d.recorded_metrics >= len(d.records)

    def summary(self) -> dict:
        """The completed trials so far, as summary.json holds them (the same dict as the core runner's).

        wall_s: startup (start() to ilc/start), trials (ilc/start to now), cold_start (the process's
        start to ilc/start, imports included; None where /proc is missing or before ilc/start) and
        to_first_play (ilc/start to the stage playing trial 1: its checks before it plays)."""
        records = self.driver.records if self.driver is not None else {}
        trials = [records[j] for j in sorted(records)]
        now = time.monotonic()
        t_launch = self.t_launch if self.t_launch is not None else now
        t_start = self.t_start if self.t_start is not None else now
        out = {"experiment": self.ip["experiment"], "seed": self.ip["seed"], "backend": "graph",
               "processes": self.processes, "trials": trials, "final": dict(trials[-1]) if trials else None,
               "wall_s": {"startup": t_start - t_launch, "trials": now - t_start, "cold_start": self.cold_start_s,
                          "to_first_play": self._to_first_play()}}
        refused = self.refused()
        if refused:
            out["refused"] = refused
        return out

    def _to_first_play(self) -> float | None:
        d = self.driver
        if d is None or d.first_play_at is None or self.t_start is None:
            return None
        return d.first_play_at - self.t_start

    def refused(self) -> dict:
        """What the run's nodes refused or counted as not theirs: the stage's last refused_* counts,
        the ILC's (its last trial's metrics, or its last state if that is later: the counts only grow)
        and the driver's own."""
        out = {}
        if self.driver is None:
            return out
        for k, v in self.driver.stage_state[1].items():
            if k.startswith("refused_"):
                out[f"stage_{k[8:]}"] = int(v)
        last = dict(self.driver.records[max(self.driver.records)]) if self.driver.records else {}
        for k, v in self.driver.ilc_counts.items():
            try:
                last[k] = max(int(v), int(last.get(k, 0)))
            except ValueError:
                pass
        out.update({f"ilc_{k[8:]}": v for k, v in last.items() if k.startswith("refused_")})
        out.update({f"ilc_{k}": v for k, v in last.items() if k.startswith("count_")})
        if self.driver.forged:
            out["driver_forged"] = self.driver.forged
        return out

    # ---- shut-down
    def close(self) -> list:
        """Shut the graph down (safe to call twice); returns the problems found on the way, one line each."""
        if self._closed:
            return self.problems
        self._closed = True
        if self.record and self.driver is not None and self.executor is not None:
            try:
                self._stop_the_trials()
                self._catch_up(self.CATCH_UP_S if self.processes else 2.0, both=True)
            except Exception as exc:  # noqa: BLE001 - an in-process node's callback failed; shut down anyway
                self.problems.append(f"at shut-down: {one_line(exc)}")
        if self.executor is not None:
            self.executor.shutdown()
        self._destroy(self.nodes)
        self._stop_children()
        if self.driver is not None:  # a live view too: every node of this process's context is destroyed
            self._destroy(self.driver.local_nodes[1:] + [self.driver])
        if self.ctx is not None:
            rclpy.try_shutdown(context=self.ctx)
        self._restore_env()
        if self.record and self.t_start is not None:
            self._check_bag()
        if self.tmp:
            shutil.rmtree(self.tmp, ignore_errors=True)
        self.stop.restore()  # only now: a second Ctrl-C does not cut the shut-down short
        return self.problems

    def _stop_the_trials(self):
        """ilc_node first, before the recorder's catch-up: no trial's metrics go out after it (one that
        did, after the catch-up, reached the bag but not summary.json), and what it sent before is
        acknowledged by the driver and the recorder (node_common.run_node), which go on spinning."""
        if not self.processes:
            for n in self.nodes:
                if n.get_name() == "ilc_node":
                    self.executor.remove_node(n)
            return
        child = self.children.get("ilc_node")
        if child is None or "ilc_node" in self.killed or child[0].poll() is not None:
            return
        child[0].send_signal(signal.SIGINT)
        end = time.monotonic() + self.STOP_TIMEOUT_S  # _reap says so if it has not stopped by then
        while child[0].poll() is None and time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)

    def _destroy(self, nodes):
        """In-process nodes in the order given (the recorder is last in self.nodes and closes the bag)."""
        for n in nodes:
            try:
                n.destroy_node()
            except Exception as exc:  # noqa: BLE001 - every node is destroyed, every failure reported
                self.problems.append(f"{n.get_name()} failed at shut-down: {one_line(exc)}")

    def _stop_children(self):
        """SIGINT to the graph's nodes, then to the recorder once they are down; wait for each."""
        graph = [n for n in self.children if n != "trial_recorder"]
        for group in (graph, [n for n in self.children if n == "trial_recorder"]):
            for name in group:
                proc, _log = self.children[name]
                if proc.poll() is None:
                    proc.send_signal(signal.SIGINT)
            for name in group:
                self._reap(name)

    def _reap(self, name):
        proc, log = self.children[name]
        timeout = self.RECORDER_STOP_S if name == "trial_recorder" else self.STOP_TIMEOUT_S
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            self.problems.append(f"{name} did not stop within {timeout:.0f} s of SIGINT and was killed")
        if name not in self.killed and proc.returncode != 0:
            self.problems.append(f"{name} exited with code {proc.returncode} (log: {self._log(name)})")
        if not log.closed:
            log.close()

    def _restore_env(self):
        for k, v in self._env_before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

    def _check_bag(self):
        """A finished bag: rosbags' AnyReader opens it, and it holds the metrics of every trial."""
        from rosbags.highlevel import AnyReader

        from .bag_yaml import libyaml_in_rosbags
        from .trial_recorder import bag_typestore
        try:
            with libyaml_in_rosbags(), \
                    AnyReader([Path(self.bag_path)], default_typestore=bag_typestore()) as reader:
                conns = [c for c in reader.connections if c.topic.endswith("ilc/metrics")]
                metrics = sum(c.msgcount for c in conns)
                # decoded only when the bag may hold a trial the driver lacks
                raws = [raw for _c, _t, raw in reader.messages(connections=conns)] \
                    if self.driver is not None and metrics > len(self.driver.records) else []
        except Exception as exc:  # noqa: BLE001 - whatever the reader says, the bag is not usable
            self.problems.append(f"the bag {self.bag_path} is not closed and readable ({one_line(exc)})")
            return
        self._take_from_bag(raws)
        done = len(self.driver.records) if self.driver is not None else 0
        if metrics < done:
            self.problems.append(f"the bag {self.bag_path} holds {metrics} of {done} trials")

    def _take_from_bag(self, raws):
        """The metrics of a trial that reached the bag but not the driver (it went out as the run was
        stopped), into the driver's records: summary.json then holds every trial the bag holds. Only
        this run's, with its tag."""
        from diagnostic_msgs.msg import DiagnosticStatus
        from rclpy.serialization import deserialize_message
        d = self.driver
        for raw in raws:
            msg = deserialize_message(bytes(raw), DiagnosticStatus)
            try:
                v = wire.status_values(msg, key=self.key)
                if d.run is not None and v.get("run") != str(d.run):
                    continue
                s = summary_from_metrics(msg, key=self.key)
            except wire.WireError:  # a peer's (AuthFailure is one) or unreadable: never taken
                continue
            if s["trial"] not in d.records:
                d.records[s["trial"]] = s

    def run(self) -> dict:
        """start(), play() and close(); the summary, or the error with the graph shut down.

        A problem found at shut-down (see close) is a GraphError even after every trial completed."""
        try:
            self.start()
            summary = self.play()
        except BaseException:
            self.close()
            raise
        problems = self.close()
        if problems:
            raise GraphError("; ".join(problems))
        return summary


def run_graph(params: dict, processes: bool = False, progress=None, domain_id=None, run_dir: str | None = None,
              startup_timeout_s: float | None = None, record: bool | None = None, on_spin=None,
              network: bool = False, live_port: int | None = None, executor: str = EXECUTORS[0],
              wrap=None) -> dict:
    """Run every trial through the graph (GraphRun); returns the same summary dict as the core runner.

    With recording (the trial_recorder's `record` parameter, unless `record` says otherwise) the
    bag goes to RUN_DIR/bag. With live_port the run is served to Foxglove on ws://127.0.0.1:live_port.
    executor: what this process spins on (node_common.EXECUTORS; the nodes of processes mode spin on
    the first).
    """
    return GraphRun(params, processes=processes, progress=progress, domain_id=domain_id, run_dir=run_dir,
                    startup_timeout_s=startup_timeout_s, record=record, on_spin=on_spin, network=network,
                    live_port=live_port, executor=executor, wrap=wrap).run()
