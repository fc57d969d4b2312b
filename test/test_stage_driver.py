"""stage_node as a managed (lifecycle) node with its device behind a driver.

Every transition through the standard lifecycle services (ros2cli is not installed: a client node
calls change_state and get_state), the refusals in every state that is not active, 0 V on
deactivate and shutdown in the applied-voltage record (and in a recorded bag), the readers' wait
at activation (a normal run's first feedforward finds the stage ready; a stage that starts with a
feedforward waiting still waits for its readers), and drivers of a package of their own, installed
with `pip install --target` into a temporary directory and found by entry point.
"""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray, Header

from conftest import RosHarness, small_params, tagged
from mems_ilc_ros import stage_driver, wire
from mems_ilc_ros.core.params import ParamError
from mems_ilc_ros.core.plant import clip_input
from mems_ilc_ros.core.rates import Rates

OUTPUTS = ("stage/applied_voltage", "stage/ground_truth", "stage/trial_done", "sim/exposure")


def ff_msg(p, u, trial=1, run=1, attempt=1):
    return tagged(wire.series_msg, {"run": run, "trial": trial, "attempt": attempt, "t0_ns": 0,
                                    "rate_hz": p["control_rate_hz"], "start": 0}, u)


class Bench:
    """A stage under test, an operator node with the lifecycle clients, and readers of every output."""

    def __init__(self, ros, readers=OUTPUTS, **stage_kwargs):
        from mems_ilc_ros.stage_node import StageNode
        self.ros = ros
        self.stage = ros.add(StageNode(context=ros.context, **stage_kwargs))
        self.op = ros.node("operator")
        self.sp = ros.params["stage_node"]
        self.rates = Rates.from_params(self.sp)
        self.change = self.op.create_client(ChangeState, "/stage_node/change_state")
        self.get = self.op.create_client(GetState, "/stage_node/get_state")
        self.got = {t: [] for t in OUTPUTS + ("stage/camera_trigger",)}
        self.readers = []
        self.add_readers(readers)
        self.op.create_subscription(Header, "stage/camera_trigger", self.got["stage/camera_trigger"].append,
                                    wire.STREAM_QOS)
        self.status = []
        self.op.create_subscription(DiagnosticStatus, "stage/status", self.status.append, wire.STATUS_QOS)
        self.pub = self.op.create_publisher(Float64MultiArray, "ilc/feedforward", wire.LATCHED_QOS)
        assert ros.spin_until(lambda: self.change.service_is_ready() and self.get.service_is_ready())

    def add_readers(self, topics):
        for t in topics:
            kind = DiagnosticStatus if t == "stage/trial_done" else Float64MultiArray
            self.readers.append(self.op.create_subscription(kind, t, self.got[t].append, wire.STREAM_QOS))

    def _call(self, client, request):
        future = client.call_async(request)
        assert self.ros.spin_until(future.done, 10)
        return future.result()

    def state(self) -> str:
        return self._call(self.get, GetState.Request()).current_state.label

    def transition(self, tid) -> bool:
        return self._call(self.change, ChangeState.Request(transition=Transition(id=tid))).success

    def values(self) -> dict:
        return wire.status_values(self.status[-1], key=self.ros.key) if self.status else {}

    def refused(self, code) -> int:
        return int(self.values().get(f"refused_{code}", 0))

    def send(self, u, trial, attempt=1):
        self.pub.publish(ff_msg(self.sp, u, trial=trial, attempt=attempt))

    def done(self) -> list:
        return [int(wire.status_values(m)["trial"]) for m in self.got["stage/trial_done"]]

    def safe(self) -> list:
        """The stage's 0 V acts: the stage/applied_voltage messages with meta safe=1."""
        out = []
        for m in self.got["stage/applied_voltage"]:
            meta, u = wire.parse_series(m, key=self.ros.key)
            if meta.get("safe") == "1":
                out.append(u)
        return out

    def applied(self, trial) -> int:
        """Samples applied in trial `trial` (its stage/applied_voltage chunks)."""
        n = 0
        for m in self.got["stage/applied_voltage"]:
            meta, u = wire.parse_series(m)
            n += u.shape[1] if meta.get("safe") != "1" and meta["trial"] == str(trial) else 0
        return n

    def ready(self) -> bool:
        return self.values().get("ready") == "1"


def _lifecycle_path(status) -> list:
    out = []
    for m in status:
        state = wire.status_values(m)["lifecycle"]
        if not out or out[-1] != state:
            out.append(state)
    return out


def test_every_transition_and_the_refusals_of_a_stage_that_is_not_active(tmp_path):
    ros = RosHarness(tmp_path, small_params(stage_node__lifecycle_autostart=False))
    try:
        b = Bench(ros)
        u = np.full((1, b.rates.steps), 4.0)
        assert b.state() == "unconfigured" and b.stage.driver is None
        b.send(u, 1)                                             # unconfigured: refused, counted
        assert ros.spin_until(lambda: b.refused("inactive") == 1)
        assert b.transition(Transition.TRANSITION_CONFIGURE) and b.state() == "inactive"
        assert b.stage.driver is not None                        # the device is open
        b.send(u, 1)                                             # inactive: refused
        assert ros.spin_until(lambda: b.refused("inactive") == 2)
        assert b.transition(Transition.TRANSITION_ACTIVATE) and b.state() == "active"
        assert ros.spin_until(b.ready)
        b.pub.publish(wire.series_msg({"run": 1, "trial": 1, "attempt": 1, "t0_ns": 0, "start": 0,
                                       "rate_hz": b.sp["control_rate_hz"]}, u))  # untagged: still refused
        assert ros.spin_until(lambda: b.refused("tag") == 1)
        b.send(u, 1)                                             # active: played
        assert ros.spin_until(lambda: b.done() == [1])
        assert b.transition(Transition.TRANSITION_DEACTIVATE) and b.state() == "inactive"
        assert ros.spin_until(lambda: len(b.safe()) == 1)
        b.send(u, 2)
        assert ros.spin_until(lambda: b.refused("inactive") == 3)
        assert b.transition(Transition.TRANSITION_ACTIVATE) and b.state() == "active"  # activate again
        assert ros.spin_until(b.ready)
        b.send(u, 2)
        assert ros.spin_until(lambda: b.done() == [1, 2])
        # deactivate mid-trial: the trial is cut short, 0 V goes out, it is never reported done
        assert b.stage.set_parameters([Parameter("real_time_factor", value=0.25)])[0].successful
        b.send(u, 3)
        assert ros.spin_until(lambda: b.applied(3) > 0)
        assert b.transition(Transition.TRANSITION_DEACTIVATE) and b.state() == "inactive"
        assert ros.spin_until(lambda: len(b.safe()) == 2)
        ros.spin_until(lambda: False, 0.3)
        assert b.done() == [1, 2] and 0 < b.applied(3) < b.rates.steps
        assert b.transition(Transition.TRANSITION_CLEANUP) and b.state() == "unconfigured"
        assert b.stage.driver is None                            # the device is closed
        assert not b.transition(Transition.TRANSITION_ACTIVATE)  # not a transition of unconfigured: refused
        assert b.state() == "unconfigured"
        b.send(u, 3, attempt=2)
        assert ros.spin_until(lambda: b.refused("inactive") == 4)
        assert b.transition(Transition.TRANSITION_CONFIGURE) and b.transition(Transition.TRANSITION_ACTIVATE)
        assert b.transition(Transition.TRANSITION_ACTIVE_SHUTDOWN) and b.state() == "finalized"
        assert ros.spin_until(lambda: len(b.safe()) == 3)
        b.send(u, 3, attempt=3)
        assert ros.spin_until(lambda: b.refused("inactive") == 5)
        assert b.done() == [1, 2]
        # 0 V on deactivate, deactivate, shutdown: every channel, in the applied-voltage record
        assert [s.tolist() for s in b.safe()] == [[[0.0]]] * 3
        assert _lifecycle_path(b.status) == ["unconfigured", "inactive", "active", "inactive", "active",
                                             "inactive", "unconfigured", "inactive", "active", "finalized"]
        stage = b.stage
    finally:
        ros.close()
    assert stage.driver is None and len(b.safe()) == 3  # destroying a finalized stage outputs nothing more


def test_autostart_is_active_at_once_and_the_node_exit_is_a_shutdown_with_0_v(tmp_path, monkeypatch):
    from mems_ilc_ros import stage_node
    waits = []
    ros = RosHarness(tmp_path)
    try:
        b = Bench(ros)
        assert b.stage.lifecycle_state == "active" and b.state() == "active"
        assert ros.spin_until(b.ready)
        b.send(np.full((1, b.rates.steps), 4.0), 1)
        assert ros.spin_until(lambda: b.done() == [1])
        monkeypatch.setattr(stage_node, "wait_acked", lambda pubs, timeout_s: waits.append(timeout_s))
        b.stage.safe_stop(ack_timeout_s=0.07)                    # what run_node does at exit
        assert waits == [0.07] and b.stage._zero_ack_s == stage_node.ZERO_ACK_S  # the 0 V's wait as given
        assert b.stage.lifecycle_state == "finalized" and b.stage.driver is None
        assert ros.spin_until(lambda: len(b.safe()) == 1)
        assert ros.spin_until(lambda: b.values()["lifecycle"] == "finalized")
    finally:
        ros.close()


def test_a_stage_that_starts_with_a_feedforward_waiting_plays_it_only_once_its_readers_are_there(tmp_path):
    """A stage restarted mid-run finds the ILC's latched feedforward at once: it holds it (counted)
    until every reader of its outputs is there and their counts stayed the same for a while."""
    ros = RosHarness(tmp_path)
    try:
        sp = ros.params["stage_node"]
        u = np.full((1, Rates.from_params(sp).steps), 4.0)
        ilc = ros.node("ilc_standin")
        pub = ilc.create_publisher(Float64MultiArray, "ilc/feedforward", wire.LATCHED_QOS)
        pub.publish(ff_msg(sp, u, trial=4, attempt=2))           # a resumed run's re-sent trial
        b = Bench(ros, readers=())                               # the stage (re)starts: nobody reads yet
        assert ros.spin_until(lambda: b.values().get("held_for_readers") == "1")
        ros.spin_until(lambda: False, 0.6)
        assert b.values()["ready"] == "0" and b.stage._trial is None and b.got["stage/camera_trigger"] == []
        b.add_readers(OUTPUTS)                                   # the readers come back
        assert ros.spin_until(lambda: b.done() == [4])
        states = [(wire.status_values(m)["state"], wire.status_values(m)["ready"]) for m in b.status]
        first_ready = states.index(("queued", "1"))
        assert ("playing", "0") not in states and states.index(("playing", "1")) > first_ready
    finally:
        ros.close()


def test_a_normal_run_finds_the_stage_ready_before_its_first_feedforward(tmp_path):
    from mems_ilc_ros.graph import GraphRun
    run = GraphRun(small_params(trials=2), run_dir=str(tmp_path / "run"), record=False)
    summary = run.run()
    v = run.driver.stage_state[1]
    assert len(summary["trials"]) == 2
    # GraphRun starts the run once every endpoint has matched: no feedforward of the run waited for readers
    assert v["held_for_readers"] == "0" and v["driver"] == "sim" and v["ready"] == "1"


@pytest.mark.parametrize("matched", [False, True], ids=["unsaid", "matched"])
def test_trial_1_plays_at_once_only_when_its_feedforward_says_the_graph_has_matched(tmp_path, matched):
    """The first feedforward since start-up waits READERS_STEADY_S again for the readers (the graph's
    other writers and readers may not have matched yet), unless it says (tagged meta matched=1) that
    the run's driver saw every endpoint matched."""
    ros = RosHarness(tmp_path)
    try:
        b = Bench(ros)
        assert ros.spin_until(b.ready)
        u = np.full((1, b.rates.steps), 4.0)
        meta = {"run": 1, "trial": 1, "attempt": 1, "t0_ns": 0, "rate_hz": b.sp["control_rate_hz"], "start": 0}
        b.pub.publish(tagged(wire.series_msg, dict(meta, **({"matched": 1} if matched else {})), u))
        assert ros.spin_until(lambda: b.done() == [1])
        states = [(wire.status_values(m)["state"], wire.status_values(m)["ready"]) for m in b.status]
        queued = [ready for state, ready in states if state == "queued"]
        assert queued[0] == ("1" if matched else "0")  # taken at once, or held for the readers' wait
        assert ("playing", "1") in states and ("playing", "0") not in states
    finally:
        ros.close()


# ---------------------------------------------------------------- drivers of a package of their own
LAB_SETUP = '''
from setuptools import setup
setup(name="labstage", version="0.1", py_modules=["labstage"],
      entry_points={"mems_ilc_ros.stage_drivers": ["loopback = labstage:LoopbackStage",
                                                   "counter_daq = labstage:CounterDaq",
                                                   "broken_daq = labstage:BrokenDaq"]})
'''
LAB_MODULE = '''
"""A lab's own stage drivers, in a package of their own."""
import json
import os

import numpy as np

from mems_ilc_ros.core.rates import Rates
from mems_ilc_ros.sim_driver import SimDriver
from mems_ilc_ros.stage_driver import DriverError, Readback, StageDriver


def note(call, **kw):
    path = os.environ.get("LABSTAGE_LOG")
    if path:
        with open(path, "a") as fh:
            fh.write(json.dumps(dict(kw, call=call, pid=os.getpid())) + "\\n")


class LoopbackStage(SimDriver):
    """The simulated stage with every call to the device written down."""

    def on_configure(self):
        note("on_configure")
        super().on_configure()

    def on_activate(self):
        note("on_activate")

    def write(self, trial, attempt, u):
        note("write", trial=trial, attempt=attempt, lo=float(u.min()), hi=float(u.max()))
        super().write(trial, attempt, u)

    def output_zero(self):
        note("output_zero")
        return super().output_zero()

    def on_shutdown(self):
        note("on_shutdown")
        super().on_shutdown()


class CounterDaq(StageDriver):
    """A DAQ without ground truth or exposure: the samples go out as written, a counter triggers the
    camera at the frame instants."""

    def on_configure(self):
        self.rates, self.u = Rates.from_params(self.p), None

    def write(self, trial, attempt, u):
        self.u = np.array(u)

    def read(self, k0, k1):
        return Readback(self.u[:, k0:k1], [(f, int(k)) for f, k in enumerate(self.rates.frame_steps)
                                           if k0 <= k < k1])

    def output_zero(self):
        self.u = None
        return np.zeros(self.p["n_stages"])


class BrokenDaq(StageDriver):
    def on_configure(self):
        raise DriverError("no DAQ card at /dev/comedi0")
'''


@pytest.fixture(scope="module")
def lab_site(tmp_path_factory):
    """labstage, pip-installed with --target into a directory of its own (nothing goes into the venv)."""
    root = tmp_path_factory.mktemp("labstage")
    src, site = root / "src", root / "site"
    src.mkdir()
    (src / "setup.py").write_text(textwrap.dedent(LAB_SETUP))
    (src / "labstage.py").write_text(textwrap.dedent(LAB_MODULE))
    res = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index",
                          "--no-build-isolation", "--target", str(site), str(src)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return site


@pytest.fixture
def lab(lab_site, monkeypatch):
    monkeypatch.syspath_prepend(str(lab_site))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(lab_site), os.environ.get("PYTHONPATH")])))
    return lab_site


def test_drivers_of_another_package_are_found_by_entry_point_and_an_unknown_one_is_named(lab, tmp_path):
    found = stage_driver.available()
    assert {"sim", "loopback", "counter_daq", "broken_daq"} <= set(found)
    assert found["loopback"].value == "labstage:LoopbackStage"
    assert stage_driver.load("loopback").__module__ == "labstage"
    with RosHarness(tmp_path, small_params(stage_node__driver="no_such_daq")) as ros:
        from mems_ilc_ros.stage_node import StageNode
        with pytest.raises(ParamError, match=r"unknown driver 'no_such_daq' \(drivers found in entry-point group "
                                             r"mems_ilc_ros.stage_drivers: broken_daq, counter_daq, loopback, sim"):
            StageNode(context=ros.context)


def test_a_driver_that_cannot_open_its_device_fails_configure_and_stays_unconfigured(lab, tmp_path):
    from mems_ilc_ros.stage_node import StageNode
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with RosHarness(tmp_path / "a", small_params(stage_node__driver="broken_daq")) as ros:
        with pytest.raises(stage_driver.DriverError, match="configure failed: no DAQ card at /dev/comedi0"):
            StageNode(context=ros.context)
    with RosHarness(tmp_path / "b", small_params(stage_node__driver="broken_daq",
                                                 stage_node__lifecycle_autostart=False)) as ros:
        b = Bench(ros)
        assert not b.transition(Transition.TRANSITION_CONFIGURE) and b.state() == "unconfigured"
        assert ros.spin_until(lambda: any("no DAQ card" in m.message for m in b.status))


def test_a_driver_without_truth_or_exposure_plays_with_the_outputs_it_has(lab, tmp_path):
    with RosHarness(tmp_path, small_params(stage_node__driver="counter_daq")) as ros:
        b = Bench(ros, readers=("stage/applied_voltage", "stage/trial_done"))  # it waits for these only
        assert b.op.count_publishers("stage/ground_truth") == 0 and b.op.count_publishers("sim/exposure") == 0
        u = np.linspace(-1.0, 12.0, b.rates.steps)[None, :]
        b.send(u, 1)
        assert ros.spin_until(lambda: b.done() == [1] and len(b.got["stage/camera_trigger"]) ==
                              len(b.rates.frame_steps))
        got = np.hstack([wire.parse_series(m)[1] for m in b.got["stage/applied_voltage"]])
        np.testing.assert_array_equal(got, clip_input(u, b.sp["v_max_v"])[0])  # the interlock is the node's
        assert wire.status_values(b.got["stage/trial_done"][0])["clipped"] == str(int(np.sum((u < 0) | (u > b.sp["v_max_v"]))))


def _calls(log: Path) -> list:
    return [json.loads(line) for line in log.read_text().splitlines()]


def test_a_run_through_a_driver_of_another_package_equals_the_sim_drivers(lab, tmp_path, monkeypatch):
    from mems_ilc_ros.graph import GraphRun
    log = tmp_path / "labstage.jsonl"
    monkeypatch.setenv("LABSTAGE_LOG", str(log))
    lab_run = GraphRun(small_params(trials=2, stage_node__driver="loopback"), run_dir=str(tmp_path / "lab"),
                       record=False).run()
    sim_run = GraphRun(small_params(trials=2), run_dir=str(tmp_path / "sim"), record=False).run()
    assert lab_run["trials"] == sim_run["trials"]                # the same device behind another package's class
    writes = [(c["trial"], c["attempt"]) for c in _calls(log) if c["call"] == "write"]
    assert writes == [(1, 1), (2, 1)]
    v_max = small_params()["stage_node"]["v_max_v"]
    assert all(0.0 <= c["lo"] <= c["hi"] <= v_max for c in _calls(log) if c["call"] == "write")


def test_a_run_through_a_driver_of_another_package_in_its_own_process(lab, tmp_path, monkeypatch):
    """--processes: stage_node finds the lab's driver by entry point in its own process, and the bag
    holds the stage's 0 V at its exit."""
    from mems_ilc_ros.graph import GraphRun
    log = tmp_path / "labstage.jsonl"
    monkeypatch.setenv("LABSTAGE_LOG", str(log))
    lab_run = GraphRun(small_params(trials=2, stage_node__driver="loopback"), processes=True,
                       run_dir=str(tmp_path / "lab"), record=True).run()
    assert [t["trial"] for t in lab_run["trials"]] == [1, 2]
    calls = _calls(log)
    names = [c["call"] for c in calls]
    # a trial may be played again (the recorder missed some of its messages under load): writes in order
    assert names[:2] == ["on_configure", "on_activate"] and names[-2:] == ["output_zero", "on_shutdown"]
    writes = [(c["trial"], c["attempt"]) for c in calls if c["call"] == "write"]
    assert set(names[2:-2]) == {"write"} and writes == sorted(writes) and {w[0] for w in writes} == {1, 2}
    assert {c["pid"] for c in calls} != {os.getpid()}        # the stage's own process
    safe, lifecycle = _bag_safe_stops(tmp_path / "lab" / "bag")
    assert safe == [[0.0]] and lifecycle[-1] == "finalized"


def _bag_safe_stops(bag: Path):
    """The 0 V acts (meta safe=1) on /stage/applied_voltage and the lifecycle states on /stage/status."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    safe, lifecycle = [], []
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections if c.topic in ("/stage/applied_voltage", "/stage/status")]
        for conn, _t, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/stage/status":
                lifecycle.append(wire.status_values(m)["lifecycle"])
                continue
            meta, u = wire.parse_series(m)
            if meta.get("safe") == "1":
                safe.extend(u.tolist())
    return safe, lifecycle


def test_a_peer_that_deactivates_the_stage_mid_run_ends_the_run_with_the_refusal_named(tmp_path):
    from mems_ilc_ros.graph import GraphError, GraphRun
    run = GraphRun(small_params(trials=3), run_dir=str(tmp_path / "run"), record=True)
    deactivated = []

    def peer(handle):
        stage = run.nodes[0]
        if len(handle.driver.records) >= 1 and not deactivated:
            deactivated.append(stage.trigger_deactivate())   # what change_state from any peer does
    run.on_spin = peer
    with pytest.raises(GraphError, match="stage_node refused this run's feedforward: inactive"):
        run.run()
    assert len(deactivated) == 1 and run.nodes[0].refused["inactive"] >= 1
    safe, lifecycle = _bag_safe_stops(tmp_path / "run" / "bag")  # the deactivation's 0 V, in the bag
    assert safe[:1] == [[0.0]] and "inactive" in lifecycle
