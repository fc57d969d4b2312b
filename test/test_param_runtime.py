"""Parameters at run time: every set takes effect or is refused with the reason; the stage's voltage
ceiling is fixed; experiment files work in any namespace, and two stages in two namespaces keep apart."""
import dataclasses
import os

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticStatus
from rcl_interfaces.srv import DescribeParameters, SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray

from conftest import RosHarness, small_params
from mems_ilc_ros import wire
from mems_ilc_ros.core import auth
from mems_ilc_ros.core.params import NODES, node_schema, read_only, read_only_reason
from mems_ilc_ros.paper import config_dir

DOMAIN = int(os.environ["ROS_DOMAIN_ID"])


# ---------------------------------------------------------------- what each node runs with
def _fields(obj, names=None):
    """A parameter dataclass as {parameter name: value}."""
    names = names if names is not None else getattr(type(obj), "SCHEMA_NAMES", {})
    return {names.get(f.name, f.name): getattr(obj, f.name) for f in dataclasses.fields(obj)}


def _rates(rates):
    return {"control_rate_hz": 1.0 / rates.grid.dt, "duration_s": rates.steps * rates.grid.dt,
            "camera_rate_hz": 1.0 / (rates.grid.dt * rates.n_per_frame),
            "ground_truth_rate_hz": 1.0 / (rates.grid.dt * rates.n_per_truth)}


def stage_effect(node):
    sim = node.sim
    period_ns = node._timer.timer_period_ns
    return {**node.p, **_fields(sim.stage.params), **_rates(sim.rates), "exposure_s": sim.exposure_s,
            "exposure_samples": sim.exposure_samples, "trigger_jitter_s": sim.trigger_jitter_s,
            "interlock_policy": sim.interlock_policy, "seed": sim.stage.seed, "v_max_v": sim.stage.v_max,
            "n_stages": sim.stage.n_stages, "first_stage_index": sim.stage.first_index,
            # the timer runs tick_s of sim time per period; 0.1 ms: as fast as it goes
            "real_time_factor": 0.0 if period_ns == 100_000 else node.p["tick_s"] * 1e9 / period_ns}


def camera_effect(node):
    cam = node.camera
    return {**node.p, **_fields(cam.params), "n_stages": cam.n_stages, "seed": cam.seed}


def estimator_effect(node):
    return {**node.p, **_fields(node.trials.estimator.params), **_rates(node.rates)}


def ilc_effect(node):
    ln = node.cycle.learner
    return {**node.p, **_rates(ln.rates), "gamma": ln.gamma, "mode": ln.mode, "first_input": ln.first,
            "v_max_v": ln.v_max, "min_good_frames": ln.min_good_frames, "divergence_trials": ln.divergence_trials,
            "divergence_factor": ln.divergence_factor, "divergence_floor_um": ln.divergence_floor_um, "ilc_law": ln.law, "q_cutoff_hz": ln.q_cutoff_hz,
            "norm_lambda": ln.norm_lambda, "norm_input_weights": ln.norm_weights, "n_stages": ln.reference.shape[0]}


def recorder_effect(node):
    return {**node.p, "bag_path": node.path}


def _node_classes():
    from mems_ilc_ros.camera_node import CameraNode
    from mems_ilc_ros.estimator_node import EstimatorNode
    from mems_ilc_ros.ilc_node import IlcNode
    from mems_ilc_ros.stage_node import StageNode
    from mems_ilc_ros.trial_recorder import TrialRecorder
    return {"stage_node": (StageNode, stage_effect), "camera_node": (CameraNode, camera_effect),
            "estimator_node": (EstimatorNode, estimator_effect), "ilc_node": (IlcNode, ilc_effect),
            "trial_recorder": (TrialRecorder, recorder_effect)}


STRINGS = {"experiment": "other_experiment", "auth_key_file": "/nonexistent/key", "image_topic": "camera/other",
           "reference_csv": "reference.csv", "state_file": "/nonexistent/state.json", "bag_path": "other_bag",
           "model_file": "/nonexistent/model.yaml", "driver": "other_driver",
           "template_file": "/nonexistent/template.npz"}


def changed(p, current):
    """A valid value other than current."""
    if p.kind is bool:
        return not current
    if p.choices:
        return next(c for c in p.choices if c != current)
    if p.kind is str:
        return STRINGS[p.name]
    if p.kind is list:
        return [v * 1.05 for v in current]
    if p.kind is int:
        return current + 1 if p.max is None or current + 1 <= p.max else current - 1
    new = current * 1.05 if current else 0.05
    if p.max is not None and new > p.max:
        new = current * 0.95 if current else p.max / 2
    return new


# ---------------------------------------------------------------- item 8: no silent sets
@pytest.mark.parametrize("node_name", NODES)
def test_every_parameter_set_at_run_time_takes_effect_or_is_refused_with_the_reason(tmp_path, node_name):
    cls, effect = _node_classes()[node_name]
    params = small_params(trials=3, trial_recorder__bag_path=str(tmp_path / "bag"))
    with RosHarness(tmp_path, params) as ros:
        node = ros.add(cls(context=ros.context))
        live, fixed = [], []
        for p in node_schema(node_name):
            before = effect(node)
            old = node.get_parameter(p.name).value
            new = changed(p, old)
            assert p.check(new) is None, (p.name, new)
            res = node.set_parameters([Parameter(p.name, value=new)])[0]
            assert node.describe_parameters([p.name])[0].read_only == read_only(node_name, p.name), p.name
            if read_only(node_name, p.name):
                fixed.append(p.name)
                assert not res.successful, p.name
                assert res.reason == read_only_reason(node_name, p.name)
                assert node.get_parameter(p.name).value == old and node.p[p.name] == old
                assert effect(node) == before, p.name  # nothing changed anywhere
            else:
                live.append(p.name)
                assert res.successful, (p.name, res.reason)
                got = effect(node)[p.name]
                assert got == (pytest.approx(new) if isinstance(new, float) else new), (p.name, got, new)
                assert node.get_parameter(p.name).value == new
        assert fixed  # every node has some: the trial grid, the seed, the voltage limit
        if node_name != "trial_recorder":
            assert live


def test_the_stages_voltage_limit_is_refused_over_the_parameter_service(tmp_path):
    from mems_ilc_ros.stage_node import StageNode
    with RosHarness(tmp_path) as ros:
        stage = ros.add(StageNode(context=ros.context))
        client_node = ros.node("lab_user")
        setp = client_node.create_client(SetParameters, "/stage_node/set_parameters")
        desc = client_node.create_client(DescribeParameters, "/stage_node/describe_parameters")
        assert ros.spin_until(lambda: setp.service_is_ready() and desc.service_is_ready())

        def call(client, request):
            fut = client.call_async(request)
            assert ros.spin_until(fut.done)
            return fut.result()

        v_max = ros.params["stage_node"]["v_max_v"]
        res = call(setp, SetParameters.Request(parameters=[Parameter("v_max_v", value=60.0).to_parameter_msg()]))
        assert not res.results[0].successful
        assert res.results[0].reason == "v_max_v is read-only while the node runs (the voltage limits are fixed " \
                                        "when the node starts)"
        assert stage.get_parameter("v_max_v").value == v_max and stage.sim.stage.v_max == v_max
        assert call(desc, DescribeParameters.Request(names=["v_max_v"])).descriptors[0].read_only
        # a live parameter over the same service takes effect: the refusal is the ceiling's, not the service's
        def set_rtf(value):
            msg = Parameter("real_time_factor", value=value).to_parameter_msg()
            return call(setp, SetParameters.Request(parameters=[msg])).results[0]

        assert set_rtf(2.0).successful
        assert stage._timer.timer_period_ns == int(round(ros.params["stage_node"]["tick_s"] / 2.0 * 1e9))
        assert set_rtf(0.0).successful and stage._timer.timer_period_ns == 100_000
        # the case: after the refused 60 V, a 50 V feedforward reaches the stage at v_max_v at most
        applied, done = [], []
        for topic, cls, sink in (("stage/applied_voltage", Float64MultiArray, applied), ("stage/ground_truth",
                                 Float64MultiArray, []), ("stage/trial_done", DiagnosticStatus, done),
                                 ("sim/exposure", Float64MultiArray, [])):
            client_node.create_subscription(cls, topic, sink.append, wire.STREAM_QOS)
        steps = stage.sim.rates.steps
        pub = client_node.create_publisher(Float64MultiArray, "ilc/feedforward", wire.LATCHED_QOS)
        pub.publish(wire.series_msg({"run": 1, "trial": 1, "attempt": 1, "t0_ns": 0, "rate_hz": 1000.0, "start": 0},
                                    np.full((1, steps), 50.0), key=auth.load_key(ros.key_file)))
        assert ros.spin_until(lambda: done and sum(m.layout.dim[2].size for m in applied) == steps)
        u = np.hstack([wire.parse_series(m)[1] for m in applied])
        assert u.max() == v_max and wire.status_values(done[0])["clipped_above"] == str(steps)


def test_the_stage_reports_its_limits_on_stage_status(tmp_path):
    from mems_ilc_ros.stage_node import StageNode
    with RosHarness(tmp_path, small_params(stage_node__interlock_policy="reject")) as ros:
        ros.add(StageNode(context=ros.context))
        peer = ros.node("peer")
        got = []
        peer.create_subscription(DiagnosticStatus, "stage/status", got.append, wire.STATUS_QOS)
        assert ros.spin_until(lambda: got)
        v = wire.status_values(got[-1], key=auth.load_key(ros.key_file))  # tagged with the run's key
        assert (float(v["v_min_v"]), float(v["v_max_v"]), v["interlock_policy"]) == (0.0, 10.0, "reject")


# ---------------------------------------------------------------- namespaces
def _init(args):
    ctx = Context()
    rclpy.init(context=ctx, args=args, domain_id=DOMAIN)
    return ctx


def test_a_node_started_in_a_namespace_gets_its_block_and_accepts_rclpys_own_parameters(tmp_path):
    from mems_ilc_ros.stage_node import StageNode
    base = open(os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")).read()
    f = tmp_path / "p.yaml"
    key_file = auth.create_key_file(str(tmp_path / "auth.key"))
    f.write_text(base + "    use_sim_time: false\n    start_type_description_service: true\n"
                 "    qos_overrides:\n      /parameter_events:\n        publisher:\n          depth: 100\n"
                 f"/lab1/stage_node:\n  ros__parameters:\n    auth_key_file: {key_file}\n")
    ctx = _init(["--ros-args", "-r", "__ns:=/lab1", "--params-file", str(f)])
    try:
        stage = StageNode(context=ctx)
        assert stage.get_fully_qualified_name() == "/lab1/stage_node"
        assert stage.p["wear_per_trial"] == 0.0002 and stage.p["contact_spread"] == 0.001  # the file's
        assert stage.sim.stage.params.wear_per_trial == 0.0002
        stage.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_two_stages_in_two_namespaces_on_one_domain_keep_apart(tmp_path):
    from mems_ilc_ros.stage_node import StageNode
    key_file = auth.create_key_file(str(tmp_path / "auth.key"))
    key = auth.load_key(key_file)
    f = tmp_path / "p.yaml"
    f.write_text(open(os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")).read() +
                 f"/**/stage_node:\n  ros__parameters:\n    auth_key_file: {key_file}\n"
                 "/lab1/stage_node:\n  ros__parameters:\n    duration_s: 0.5\n"
                 "/lab2/stage_node:\n  ros__parameters:\n    duration_s: 1.0\n")
    ctx = _init(["--ros-args", "--params-file", str(f)])
    ex = SingleThreadedExecutor(context=ctx)
    nodes = []
    try:
        stages = {ns: StageNode(context=ctx, namespace=ns) for ns in ("/lab1", "/lab2")}
        peer = rclpy.create_node("peer", context=ctx)
        nodes = [*stages.values(), peer]
        for n in nodes:
            ex.add_node(n)
        got = {ns: {t: [] for t in ("stage/applied_voltage", "stage/trial_done", "clock")} for ns in stages}
        pubs = {}
        for ns in stages:
            for topic, cls in (("stage/applied_voltage", Float64MultiArray), ("stage/ground_truth", Float64MultiArray),
                               ("stage/trial_done", DiagnosticStatus), ("sim/exposure", Float64MultiArray),
                               ("clock", Clock)):
                sink = got[ns].get(topic, [])  # the stage plays once every output has a reader
                peer.create_subscription(cls, f"{ns}/{topic}", sink.append, wire.STREAM_QOS)
            pubs[ns] = peer.create_publisher(Float64MultiArray, f"{ns}/ilc/feedforward", wire.LATCHED_QOS)
        volts = {"/lab1": 3.0, "/lab2": 5.0}
        steps = {ns: stages[ns].sim.rates.steps for ns in stages}
        assert steps == {"/lab1": 500, "/lab2": 1000}  # each its own block
        for ns in stages:
            pubs[ns].publish(wire.series_msg({"run": 1, "trial": 1, "attempt": 1, "t0_ns": 0, "rate_hz": 1000.0,
                                              "start": 0}, np.full((1, steps[ns]), volts[ns]), key=key))

        def done():
            return all(len(got[ns]["stage/trial_done"]) == 1 and
                       sum(m.layout.dim[2].size for m in got[ns]["stage/applied_voltage"]) == steps[ns]
                       for ns in stages)
        for _ in range(2000):
            if done():
                break
            ex.spin_once(timeout_sec=0.01)
        assert done()
        for _ in range(30):  # anything more that would arrive
            ex.spin_once(timeout_sec=0.01)
        for ns in stages:
            u = np.hstack([wire.parse_series(m)[1] for m in got[ns]["stage/applied_voltage"]])
            np.testing.assert_array_equal(u, np.full((1, steps[ns]), volts[ns]))  # its own feedforward only
            assert len(got[ns]["stage/trial_done"]) == 1
            # its own sim time: the clock of its namespace ends at its own trial's end
            assert got[ns]["clock"], f"no sim time on {ns}/clock"
            last = max(wire.stamp_ns(c.clock) for c in got[ns]["clock"])
            assert last == 1_000_000_000 + steps[ns] * 1_000_000
    finally:
        ex.shutdown()
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)
