"""`mems-ilc identify --backend graph`: the identification's tests played through the node graph, and
refitted from their bag.

The graph is stage_node (the simulated stage, unless a running stage is attached with its run's key
file), camera_node and trial_recorder, in this process, and IdentifyDriver: it plays the ILC's part
for the tests. Each test is one trial: a tagged feedforward on ilc/feedforward (run, trial, attempt
1, the test named in its meta: `test`, `offset_v`, `frequency_hz`, `test_samples`), padded with 0 V
to the stage's trial length. The driver collects the stage's applied voltage, ground truth and
trial_done and the camera's measurements of that trial, then publishes the trial's ilc/metrics with
what it used (record_* counts, which the recorder's ledger checks against the bag) and the design
and measurement chain as key values (design_*, chain_*), so the bag alone holds what the fit needs.
The recorder is the run's own trial_recorder, unchanged: it closes each trial on its ilc/metrics.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from . import wire
from .core import identify as idf
from .core.assembly import AssemblyError, TrialBuffer
from .core.auth import create_key_file, load_key
from .core.trial_cycle import record_counts
from .graph import DISCOVERY_ENV, GraphInterrupted, _StopFlag, write_param_file

DRIVER = "mems_ilc_identify"
# what the fit's chain takes from stage_node's parameters: an attached stage must have CONFIG's values
STAGE_CHAIN = ("control_rate_hz", "camera_rate_hz", "ground_truth_rate_hz", "duration_s", "exposure_s",
               "exposure_samples", "v_max_v", "n_stages")


class IdentifyDriver(Node):
    """Sends each test as a tagged feedforward and collects what the stage and the camera report of it."""

    def __init__(self, context, key: bytes, chain: idf.Chain, tests: idf.Tests, n_stages: int):
        super().__init__(DRIVER, context=context)
        self.key, self.chain, self.tests, self.n_stages = key, chain, tests, n_stages
        self.rates = chain.rates
        self.run = None            # the run number of these tests on the stage
        self.stage_runs = set()    # runs the stage named on stage/status
        self.current = None        # (test, TrialBuffer, sent at, done at)
        self.heard = 0.0           # when the stage last sent something of the current test
        self.stage_seen = False    # stage/status with this run's tag has arrived
        self.stage_said = ""       # its last stage/status message
        self.errors, self.forged = [], 0
        self.confirmed = set()     # trials the recorder has on disk
        self.recorder_boot = None
        self.pub_ff = wire.publisher(self, "ilc/feedforward")
        self.pub_metrics = wire.publisher(self, "ilc/metrics")
        for topic, handler in (("camera/measurement", self._on_frame), ("stage/applied_voltage", self._on_applied),
                               ("stage/ground_truth", self._on_truth), ("stage/trial_done", self._on_done),
                               ("stage/status", self._on_stage), ("trial_recorder/status", self._on_recorder)):
            wire.subscribe(self, topic, self._guarded(handler))

    def _guarded(self, handler):
        def on_message(msg):
            try:
                handler(msg)
            except wire.AuthFailure:
                self.forged += 1
            except (wire.WireError, AssemblyError, KeyError, ValueError):
                pass  # not a message of this run's tests
        return on_message

    def _mine(self, meta) -> TrialBuffer | None:
        if self.current is None or self.run is None:
            return None
        run, trial, attempt = wire.trial_key(meta)
        ok = (run, trial, attempt) == (self.run, self.current[0].trial, 1)
        return self.current[1] if ok else None

    def _on_frame(self, msg):
        meta, _t, x, score = wire.parse_measurement(msg, key=self.key)
        buf = self._mine(meta)
        if buf is not None:
            buf.add_frame(wire.meta_int(meta, "frame"), x, score)

    def _on_applied(self, msg):
        meta, u = wire.parse_series(msg, key=self.key)
        buf = self._mine(meta)
        if buf is not None:
            buf.add_applied(wire.meta_int(meta, "start"), u)
            self.heard = time.monotonic()

    def _on_truth(self, msg):
        meta, x = wire.parse_series(msg, wire.UM, key=self.key)
        buf = self._mine(meta)
        if buf is not None:
            buf.add_truth(wire.meta_int(meta, "start"), x)

    def _on_done(self, msg):
        v = wire.status_values(msg, key=self.key)
        if self._mine(v) is not None and self.current[3] is None:
            self.current = self.current[:3] + (time.monotonic(),)
            if int(v.get("clipped", 0)):  # the interlock changed the input: the frames are not the test's
                self.errors.append(f"stage_node's interlock clipped {v['clipped']} samples of test "
                                   f"{self.current[0].trial}")

    def _on_stage(self, msg):
        v = wire.status_values(msg, key=self.key)
        self.stage_seen = True  # a stage_node with this run's key
        self.stage_said = msg.message
        if "run" in v:
            self.stage_runs.add(int(v["run"]))
        if self._mine(v) is not None:  # queued, playing: the stage has the test
            self.heard = time.monotonic()
        if v.get("state") == "refused" and self.current is not None and self._mine(v) is not None:
            self.errors.append(f"stage_node refused test {self.current[0].trial}: {msg.message}")

    def _on_recorder(self, msg):
        v = wire.status_values(msg, key=self.key)
        if v.get("boot") != self.recorder_boot:
            self.recorder_boot, self.confirmed = v.get("boot"), set()
        for key in wire.parse_keys(v.get("complete", "")) | wire.parse_keys(v.get("recorded", "")):
            if key.run == self.run:
                self.confirmed.add(key.trial)

    # ---- one test
    def send(self, test: idf.Test):
        u = np.zeros((self.n_stages, self.rates.steps))
        u[:, :len(test.u)] = test.u
        meta = {"run": self.run, "trial": test.trial, "attempt": 1, "t0_ns": 0,
                "rate_hz": self.chain.control_rate_hz, "start": 0, **test.meta()}
        self.current = (test, TrialBuffer(self.n_stages, self.rates), time.monotonic(), None)
        self.heard = self.current[2]
        self.pub_ff.publish(wire.series_msg(meta, u, key=self.key, raw=True))

    def complete(self, wait_s: float) -> bool:
        """The current test is played and its frames are in (or wait_s has passed since it was done)."""
        _test, buf, _sent, done = self.current
        if done is None or not (buf.u_complete and buf.truth_complete):
            return False
        return buf.frames_complete or time.monotonic() - done > wait_s

    def finish(self) -> idf.Record:
        """The current test's record; its ilc/metrics closes the trial in the bag."""
        test, buf, _sent, _done = self.current
        frames = self.chain.test_frames(len(test.u))
        record = idf.Record(test, self.chain.frame_times(frames), buf.frames[0, frames].copy())
        values = {"run": self.run, "trial": test.trial, "attempts": 1, "learning": "identify",
                  **record_counts(buf.frames_received, len(self.rates.truth_steps), self.rates.steps, 0, 0),
                  **test.meta(), "frames_missing": buf.frames_expected - buf.frames_received,
                  **self.tests.as_values(), **self.chain.as_values()}
        self.pub_metrics.publish(wire.status_msg(DRIVER, wire.OK, f"test {test.trial}", values, key=self.key,
                                                 raw=True))
        self.current = None
        return record


class GraphIdentify:
    """The tests through the graph into RUN_DIR/bag: start(), play(), close(); records holds the tests done.

    With attach_key_file the stage is the one running on the domain (started with that key file and
    the experiment's parameters): identify starts only camera_node and trial_recorder. Otherwise it
    starts the simulated stage of the experiment with trials as long as the longest test."""

    STARTUP_TIMEOUT_S = 30.0
    CONFIRM_S = 10.0

    def __init__(self, params: dict, tests: idf.Tests, run_dir: str, attach_key_file: str | None = None,
                 progress=None, domain_id: int | None = None):
        self.attached = attach_key_file is not None
        self.tests, self.run_dir, self.progress = tests, run_dir, progress
        sp = params["stage_node"]
        self.chain = idf.Chain.from_params(sp) if self.attached else idf.core_chain(params, tests)
        shared = {} if self.attached else {"duration_s": self.chain.trial_s, "n_stages": 1}
        self.params = {node: dict(values, **shared) for node, values in params.items()}
        self.n_stages = int(self.params["stage_node"]["n_stages"])
        self.key_file = os.path.abspath(attach_key_file or os.path.join(run_dir, "auth.key"))
        self.domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0")) if domain_id is None else int(domain_id)
        self.ctx = self.executor = self.driver = None
        self.nodes, self.records, self.problems = [], [], []
        self.stop = _StopFlag()
        self._env_before = None

    @property
    def bag_path(self) -> str:
        return os.path.abspath(os.path.join(self.run_dir, "bag"))

    def start(self):
        idf.check_design(self.tests, self.chain)  # a refused design plays nothing
        os.makedirs(self.run_dir, exist_ok=True)
        if not self.attached and not os.path.exists(self.key_file):
            create_key_file(self.key_file)
        key = load_key(self.key_file)
        for node in self.params:
            self.params[node]["auth_key_file"] = self.key_file
        self.params["trial_recorder"].update(record=True, bag_path=self.bag_path)
        param_file = write_param_file(self.params, os.path.join(self.run_dir, "graph_params.yaml"))
        self._env_before = os.environ.get(DISCOVERY_ENV)
        os.environ[DISCOVERY_ENV] = "LOCALHOST"
        self.ctx = Context()
        rclpy.init(context=self.ctx, args=["--ros-args", "--params-file", param_file], domain_id=self.domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.stop.install()
        self._create_nodes()
        self.driver = IdentifyDriver(self.ctx, key, self.chain, self.tests, self.n_stages)
        for n in self.nodes + [self.driver]:
            self.executor.add_node(n)
        self._wait_connected()

    def _create_nodes(self):
        from .camera_node import CameraNode
        from .stage_node import StageNode
        from .trial_recorder import TrialRecorder
        classes = ([] if self.attached else [StageNode]) + [CameraNode, TrialRecorder]  # the recorder last
        for cls in classes:
            self.nodes.append(cls(context=self.ctx))

    def _missing(self) -> list:
        d = self.driver
        need = {"ilc/feedforward": ("subscribers", 2, "stage_node and trial_recorder"),
                "ilc/metrics": ("subscribers", 1, "trial_recorder"),
                "stage/trial_done": ("publishers", 1, "stage_node"),
                "stage/applied_voltage": ("publishers", 1, "stage_node"),
                "camera/measurement": ("publishers", 1, "camera_node"),
                "sim/exposure": ("subscribers", 2, "camera_node and trial_recorder")}
        out = [] if d.stage_seen else [f"no stage/status from a stage_node with this run's key ({d.forged} "
                                       "messages with another key)"]
        for topic, (what, n, who) in need.items():
            have = (d.count_subscribers if what == "subscribers" else d.count_publishers)(topic)
            if have < n:
                out.append(f"{topic} has {have} of {n} {what} ({who})")
        return out

    def _wait_connected(self):
        deadline = time.monotonic() + self.STARTUP_TIMEOUT_S
        while self._missing():
            self._spin()
            if time.monotonic() > deadline:
                hint = " (is the stage running, with this key file?)" if self.attached else ""
                raise idf.IdentifyError(f"graph not connected after {self.STARTUP_TIMEOUT_S:.0f} s: "
                                        + "; ".join(self._missing()) + hint)
        settle = time.monotonic() + 0.3  # the stage's latched status names its last run
        while time.monotonic() < settle:
            self._spin()
        self.driver.run = max(self.driver.stage_runs, default=0) + 1
        if self.attached:
            self._check_attached_stage()

    def _check_attached_stage(self, timeout_s: float = 10.0):
        """The running stage's trial grid, exposure and ceiling are CONFIG's (the fit's chain is CONFIG's)."""
        from rclpy.parameter import parameter_value_to_python
        from rclpy.parameter_client import AsyncParameterClient
        client = AsyncParameterClient(self.driver, "stage_node")
        end = time.monotonic() + timeout_s
        future = None
        while future is None or not future.done():
            if future is None and client.services_are_ready():
                future = client.get_parameters(list(STAGE_CHAIN))
            if time.monotonic() > end:
                raise idf.IdentifyError(f"stage_node did not answer a parameter request within {timeout_s:.0f} s")
            self._spin()
        sp = self.params["stage_node"]
        got = dict(zip(STAGE_CHAIN, (parameter_value_to_python(v) for v in future.result().values)))
        off = [f"{k} {got[k]} (CONFIG: {sp[k]})" for k in STAGE_CHAIN
               if got[k] is None or abs(float(got[k]) - float(sp[k])) > 1e-12 * max(1.0, abs(float(sp[k])))]
        if off:
            raise idf.IdentifyError("the running stage_node differs from CONFIG: " + ", ".join(off)
                                    + " (give identify the stage's parameter file)")

    def _spin(self):
        if self.stop.signum:
            raise GraphInterrupted(self.stop.signum, None)
        self.executor.spin_once(timeout_sec=0.02)

    def play(self) -> list:
        """Every test, in order; IdentifyError says why one could not be played (the records hold the rest)."""
        wait_s = float(self.params["ilc_node"]["wait_timeout_s"])
        for test in idf.schedule(self.tests, self.chain.dt):
            self.driver.send(test)
            silence = 3 * wait_s  # a stage that plays sends its applied voltage every tick
            while not self.driver.complete(wait_s):
                before = time.monotonic()
                self._spin()
                if time.monotonic() - before > 0.5:  # a long callback of an in-process node (the stage's
                    self.driver.heard = time.monotonic()  # first trial, say) is the graph at work, not silence
                if self.driver.errors:
                    raise idf.IdentifyError(self.driver.errors[0])
                if self.driver.current[3] is None and time.monotonic() - self.driver.heard > silence:
                    raise idf.IdentifyError(self._lost(test, silence))
            self.records.append(self.driver.finish())
            if self.progress:
                self.progress(idf.progress_line(self.tests, test))
        self._confirmed(self.CONFIRM_S)
        return self.records

    def _lost(self, test, limit) -> str:
        why = (f"test {test.trial}: no word from stage_node for {limit:.0f} s: stage_node lost or not running "
               f"(its last status: {self.driver.stage_said or 'none'})")
        if self.driver.forged:
            why += f" ({self.driver.forged} messages with another key: is the key file the stage's?)"
        return why

    def _confirmed(self, timeout_s: float) -> bool:
        """Spin until the recorder has every finished test on disk (or timeout_s passes)."""
        end = time.monotonic() + timeout_s
        want = {r.test.trial for r in self.records}
        while not want <= self.driver.confirmed and time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)
        missing = want - self.driver.confirmed
        if missing:
            self.problems.append(f"trial_recorder confirmed {len(want) - len(missing)} of {len(want)} tests")
        return not missing

    def close(self) -> list:
        """The graph down, the recorder last (it closes the bag); the problems found on the way."""
        if self.executor is None:
            return self.problems
        if self.driver is not None and self.records and not self.problems:
            try:
                self._confirmed(2.0)
            except Exception as exc:  # noqa: BLE001 - shut down anyway
                self.problems.append(f"at shut-down: {exc}")
        self.executor.shutdown()
        for n in self.nodes + ([self.driver] if self.driver else []):
            try:
                n.destroy_node()
            except Exception as exc:  # noqa: BLE001 - every node destroyed, every failure reported
                self.problems.append(f"{n.get_name()} failed at shut-down: {exc}")
        rclpy.try_shutdown(context=self.ctx)
        self.executor = None
        if self._env_before is None:
            os.environ.pop(DISCOVERY_ENV, None)
        else:
            os.environ[DISCOVERY_ENV] = self._env_before
        self.stop.restore()
        return self.problems


def identify_graph(params: dict, tests: idf.Tests, run_dir: str, attach_key_file: str | None = None,
                   progress=None) -> tuple:
    """(IdentifiedModel or None, GraphIdentify): the fit of every test played; on an error the run
    (its records, the bag) is kept on the exception as .run."""
    run = GraphIdentify(params, tests, run_dir, attach_key_file, progress)
    try:
        run.start()
        run.play()
    except BaseException as exc:
        run.close()
        exc.run = run
        raise
    problems = run.close()
    if problems:
        err = idf.IdentifyError("; ".join(problems))
        err.run = run
        raise err
    return idf.fit(run.records, tests, run.chain), run


# ---------------------------------------------------------------- the fit from the bag alone
def read_identification_bag(path: str) -> tuple:
    """(tests, chain, records) of the last identification recorded in the bag at path (a rosbag2
    directory): every test whose ilc/metrics is in the bag, with the frames the bag holds of it."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    metrics, frames = {}, {}
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _t, raw in reader.messages():
            if conn.topic == "/ilc/metrics":
                v = wire.status_values(reader.deserialize(raw, conn.msgtype))
                if v.get("learning") == "identify":
                    metrics[(int(v["run"]), int(v["trial"]))] = v
            elif conn.topic == "/camera/measurement":
                meta, _t_ns, x, _score = wire.parse_measurement(reader.deserialize(raw, conn.msgtype))
                run, trial, attempt = wire.trial_key(meta)
                if attempt == 1:
                    frames.setdefault((run, trial), {})[int(meta["frame"])] = float(x[0])
    if not metrics:
        raise idf.IdentifyError(f"{path}: no identification test in the bag (no ilc/metrics of `mems-ilc identify`)")
    run = max(r for r, _ in metrics)
    mine = [metrics[k] for k in sorted(metrics) if k[0] == run]
    tests, chain = idf.Tests.from_values(mine[0]), idf.Chain.from_values(mine[0])
    records = [_record(chain, v, frames.get((run, int(v["trial"])), {})) for v in mine]
    return tests, chain, records


def _record(chain: idf.Chain, v: dict, frames: dict) -> idf.Record:
    n = int(v["test_samples"])
    test = idf.Test(int(v["trial"]), v["test"], np.full(n, np.nan), float(v["offset_v"]), float(v["frequency_hz"]))
    idx = chain.test_frames(n)
    return idf.Record(test, chain.frame_times(idx), np.array([frames.get(int(f), np.nan) for f in idx]))


def identify_from_bag(run_dir: str):
    """(IdentifiedModel, the run's identify_run.json or {}) from RUN_DIR/bag alone."""
    tests, chain, records = read_identification_bag(os.path.join(run_dir, "bag"))
    info_path = os.path.join(run_dir, RUN_INFO)
    info = json.load(open(info_path)) if os.path.exists(info_path) else {}
    return idf.fit(records, tests, chain), info


RUN_INFO = "identify_run.json"  # what ran: the experiment file and whether the device was simulated
