"""Each node alone, against a small test node that plays its peers (in-process executors)."""
import os
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float64MultiArray, Header
from std_srvs.srv import Trigger

from conftest import RosHarness, small_params, tagged
from mems_ilc_ros import wire
from mems_ilc_ros.core.learner import Learner
from mems_ilc_ros.core.rates import Rates, frames_to_samples
from mems_ilc_ros.core.stage_sim import StageSim
from mems_ilc_ros.core.build import camera_from_params, estimator_from_params
from mems_ilc_ros.core.params import ParamError


def collect(h, topic, msg_type, qos=wire.STREAM_QOS):
    got = []
    h.nodes[-1].create_subscription(msg_type, topic, got.append, qos)
    return got


def ff_msg(p, u, trial=1, run=1, rate=None):
    return tagged(wire.series_msg, {"run": run, "trial": trial, "attempt": 1, "t0_ns": 0,
                            "rate_hz": rate or p["control_rate_hz"], "start": 0}, u)


# ---------------------------------------------------------------- stage_node
def test_stage_plays_a_trial_and_never_applies_unsafe_voltages(ros):
    from mems_ilc_ros.stage_node import StageNode, trial_t0_ns
    stage = ros.add(StageNode(context=ros.context))
    peer = ros.node("peer")
    sp = ros.params["stage_node"]
    rates = Rates.from_params(sp)
    applied = collect(ros, "stage/applied_voltage", Float64MultiArray)
    truth = collect(ros, "stage/ground_truth", Float64MultiArray)
    trig = collect(ros, "stage/camera_trigger", Header)
    done = collect(ros, "stage/trial_done", DiagnosticStatus)
    clock = collect(ros, "/clock", Clock)
    collect(ros, "sim/exposure", Float64MultiArray)  # the stage plays only once every output has a reader
    pub = peer.create_publisher(Float64MultiArray, "ilc/feedforward", wire.LATCHED_QOS)
    u = np.full((1, rates.steps), 4.0)
    u[0, :5] = [-3.0, -1.0, 50.0, 10.5, 4.0]
    pub.publish(ff_msg(sp, u))
    n_truth = len(rates.truth_steps)
    assert ros.spin_until(lambda: len(done) == 1 and len(trig) == len(rates.frame_steps)
                          and sum(m.layout.dim[2].size for m in truth) == n_truth
                          and sum(m.layout.dim[2].size for m in applied) == rates.steps)
    v = wire.status_values(done[0])
    assert (v["trial"], v["clipped"], v["clipped_below"], v["clipped_above"]) == ("1", "4", "2", "2")
    got_u = np.hstack([wire.parse_series(m)[1] for m in applied])
    assert got_u.shape == (1, rates.steps) and got_u.min() >= 0.0 and got_u.max() <= sp["v_max_v"]
    expect = StageSim.from_params(sp).run(u, 1)
    np.testing.assert_array_equal(got_u, expect.u_applied)
    x = np.hstack([wire.parse_series(m, wire.UM)[1] for m in truth])
    np.testing.assert_allclose(x, expect.x[:, rates.truth_steps], atol=1e-12)
    t0 = trial_t0_ns(1, sp["duration_s"])
    stamps = [wire.stamp_ns(h.stamp) for h in trig]
    assert stamps == [t0 + f * 100_000_000 for f in range(len(rates.frame_steps))]
    assert wire.decode_meta(trig[3].frame_id)["frame"] == "3"
    assert clock and wire.stamp_ns(clock[-1].clock) == t0 + rates.steps * 1_000_000
    # the latched copy of the same trial is not played twice; malformed ones are rejected
    status = collect(ros, "stage/status", DiagnosticStatus, wire.STATUS_QOS)
    pub.publish(ff_msg(sp, u[:, :10], trial=2))
    assert ros.spin_until(lambda: any("shape" in s.message for s in status))
    bad = u.copy()
    bad[0, 7] = np.nan
    pub.publish(ff_msg(sp, bad, trial=2))
    assert ros.spin_until(lambda: any("non-finite" in s.message for s in status))
    # policy reject: an out-of-range sample refuses the whole trial
    assert stage.set_parameters([Parameter("interlock_policy", value="reject")])[0].successful
    pub.publish(ff_msg(sp, u, trial=2))
    assert ros.spin_until(lambda: any("interlock_policy reject" in s.message for s in status))
    ros.spin_until(lambda: False, 0.3)
    assert len(done) == 1  # nothing of the rejected trials was played
    # a parameter set while a trial plays applies from the next trial, not never
    stage._trial = {"playing": True}
    assert stage.set_parameters([Parameter("true_gain", value=0.9)])[0].successful
    assert stage.sim.stage.params.gain == sp["true_gain"]
    stage._trial = None
    assert stage._start_trial(1, 2, 1, np.full((1, rates.steps), 4.0))
    assert stage.sim.stage.params.gain == 0.9


def test_stage_plays_only_feedforwards_with_the_runs_tag_and_counts_the_rest(ros):
    from mems_ilc_ros.stage_node import StageNode
    stage = ros.add(StageNode(context=ros.context))
    peer = ros.node("peer")
    sp = ros.params["stage_node"]
    rates = Rates.from_params(sp)
    for topic in ("stage/applied_voltage", "stage/ground_truth", "sim/exposure"):
        collect(ros, topic, Float64MultiArray)
    done = collect(ros, "stage/trial_done", DiagnosticStatus)
    status = collect(ros, "stage/status", DiagnosticStatus, wire.STATUS_QOS)
    pub = peer.create_publisher(Float64MultiArray, "ilc/feedforward", wire.LATCHED_QOS)
    u = np.full((1, rates.steps), 4.0)
    meta = {"run": 1, "trial": 1, "attempt": 1, "t0_ns": 0, "rate_hz": sp["control_rate_hz"], "start": 0}
    forged = [wire.series_msg(meta, u * 5),                      # no tag: a peer without the key
              wire.series_msg(meta, u * 5, key=bytes(32))]       # another key's tag
    copied = ff_msg(sp, u)
    copied.data[0] = 50.0                                        # the run's tag, the data changed
    for msg in forged + [copied]:
        pub.publish(msg)
    assert ros.spin_until(lambda: sum(stage.refused.values()) == 3, 5)
    ros.spin_until(lambda: False, 0.3)
    assert done == [] and stage._trial is None and stage._pending is None  # nothing of them played
    assert stage.refused == {"tag": 3}
    pub.publish(ff_msg(sp, u))                                   # the run's own: played
    assert ros.spin_until(lambda: len(done) == 1)
    last = wire.status_values(status[-1], key=ros.key)          # every status carries the counts
    assert last["refused_tag"] == "3" and last["v_max_v"] == repr(float(sp["v_max_v"]))


def test_the_stage_ticks_tick_s_while_any_image_topic_has_a_reader_and_refuses_unbounded_ticks(ros):
    """As fast as it goes the stage's ticks are fast_tick_s long, but tick_s while frames may travel as
    images: a reader of an image topic of any name (a camera_node's image_topic remapped, a viewer).
    A tick longer than an hour is refused (a huge one overflowed the step count)."""
    from mems_ilc_ros.core.rates import tick_steps
    from mems_ilc_ros.stage_node import StageNode
    stage = ros.add(StageNode(context=ros.context))
    p = dict(stage.p, real_time_factor=0.0)
    ros.spin_until(lambda: False, timeout=0.2)
    assert not stage._images_read()
    assert tick_steps(p, stage.rates, stage._images_read) == max(
        int(round(p["tick_s"] * p["control_rate_hz"])),
        min(int(round(p["fast_tick_s"] * p["control_rate_hz"])), -(-stage.rates.steps // 2)))
    ros.node("viewer").create_subscription(Image, "/lab_camera/image", lambda _m: None, wire.SENSOR_QOS)
    assert ros.spin_until(stage._images_read, timeout=5)
    assert tick_steps(p, stage.rates, stage._images_read) == int(round(p["tick_s"] * p["control_rate_hz"]))
    asked, ask = [], stage.get_topic_names_and_types
    stage.get_topic_names_and_types = lambda: asked.append(1) or ask()
    stage._images_read_at, calls, t0 = None, 0, time.monotonic()
    while time.monotonic() - t0 < 0.05:   # ticks of a fast trial: the graph is asked every 0.1 s at most
        assert stage._images_read()
        calls += 1
    assert len(asked) == 1 and calls > 10
    time.sleep(0.11)
    assert stage._images_read() and len(asked) == 2
    assert stage._start_trial(1, 1, 1, np.zeros((1, stage.rates.steps)))  # a trial's first tick asks afresh
    assert stage._images_read() and len(asked) == 3
    for name in ("fast_tick_s", "tick_s"):
        result = stage.set_parameters([Parameter(name, value=1e306)])[0]
        assert not result.successful and "3600" in result.reason, result.reason
        assert stage.p[name] == p[name]   # the old value stays


def test_a_stage_without_a_key_refuses_to_start_unless_told_to(tmp_path):
    from mems_ilc_ros.core.params import ParamError
    from mems_ilc_ros.stage_node import StageNode
    p = small_params()
    import rclpy
    from rclpy.context import Context
    from mems_ilc_ros.graph import write_param_file
    for allow, ok in ((False, False), (True, True)):
        p["stage_node"]["allow_unauthenticated"] = allow
        f = write_param_file({n: dict(v, auth_key_file="") for n, v in p.items()}, str(tmp_path / f"p{allow}.yaml"))
        ctx = Context()
        rclpy.init(context=ctx, args=["--ros-args", "--params-file", f], domain_id=int(os.environ["ROS_DOMAIN_ID"]))
        try:
            if ok:
                StageNode(context=ctx).destroy_node()
            else:
                with pytest.raises(ParamError, match="auth_key_file is empty"):
                    StageNode(context=ctx)
        finally:
            rclpy.try_shutdown(context=ctx)


# ---------------------------------------------------------------- camera_node
def test_camera_renders_matches_and_stamps_with_the_trigger(ros):
    from mems_ilc_ros.camera_node import CameraNode
    ros.add(CameraNode(context=ros.context))
    peer = ros.node("peer")
    meas = collect(ros, "camera/measurement", JointState)
    images = collect(ros, "camera/image_raw", Image, wire.SENSOR_QOS)
    pub = peer.create_publisher(Float64MultiArray, "sim/exposure", wire.STREAM_QOS)
    meta = {"run": 1, "trial": 2, "attempt": 1, "frame": 3, "t0_ns": 5_000_000_000, "rate_hz": 10.0, "start": 3}
    ros.spin_until(lambda: pub.get_subscription_count() > 0, 5)
    pub.publish(tagged(wire.series_msg, meta, np.full((1, 5), 20.0), wire.UM))
    pub.publish(tagged(wire.series_msg, dict(meta, frame=4, start=4), np.full((1, 5), 500.0), wire.UM))  # out of view
    assert ros.spin_until(lambda: len(meas) == 2)
    m0, t0, x0, s0 = wire.parse_measurement(meas[0])
    assert t0 == 5_000_000_000 + 300_000_000 and m0["frame"] == "3" and m0["trial"] == "2"
    cp = ros.params["camera_node"]
    expect = camera_from_params(cp).measure(np.full((1, 5), 20.0), 2, 3)[1]
    np.testing.assert_allclose(x0, expect.x_um, atol=1e-9)
    assert abs(x0[0] - 20.0) < 1.0 and s0[0] > 0.9
    _, _, x1, s1 = wire.parse_measurement(meas[1])
    assert np.isnan(x1[0])  # rejected: published as rejected, never as a position
    assert ros.spin_until(lambda: len(images) >= 1, 3)
    assert images[0].encoding == "mono8" and (images[0].height, images[0].width) == (cp["height_px"], cp["width_px"])


def test_camera_measures_each_frame_of_a_tick_s_exposure_message(ros):
    """sim/exposure holds a stage tick's frames one after another (meta frames): one measurement each, in
    order, stamped at its own trigger and the same as the frame sent alone; a count that does not divide
    the samples, or frames past the trial's last, are refused as malformed, and nothing of them measured."""
    from mems_ilc_ros.camera_node import CameraNode
    cam = ros.add(CameraNode(context=ros.context))
    peer = ros.node("peer")
    meas = collect(ros, "camera/measurement", JointState)
    pub = peer.create_publisher(Float64MultiArray, "sim/exposure", wire.STREAM_QOS)
    meta = {"run": 1, "trial": 2, "attempt": 1, "frame": 3, "t0_ns": 5_000_000_000, "rate_hz": 10.0, "start": 3}
    x = np.concatenate([np.full((1, 5), 20.0), np.linspace(30.0, 31.0, 5)[None], np.full((1, 5), 40.0)], axis=1)
    ros.spin_until(lambda: pub.get_subscription_count() > 0, 5)
    pub.publish(tagged(wire.series_msg, dict(meta, frames=2), x, wire.UM))      # 15 samples are not 2 frames
    last = len(Rates.from_params(ros.params["camera_node"]).frame_steps) - 1  # the trial's last frame
    pub.publish(tagged(wire.series_msg, dict(meta, frame=last - 1, start=last - 1, frames=3), x, wire.UM))  # past it
    pub.publish(tagged(wire.series_msg, dict(meta, frames=3), x, wire.UM))
    assert ros.spin_until(lambda: len(meas) == 3)
    assert ros.spin_until(lambda: cam.refused.get("malformed_sim/exposure") == 2, 2)
    cp = ros.params["camera_node"]
    alone = camera_from_params(cp)
    for j, m in enumerate(meas):
        mm, t, xm, _s = wire.parse_measurement(m)
        assert (mm["frame"], t) == (str(3 + j), 5_000_000_000 + (3 + j) * 100_000_000)
        np.testing.assert_array_equal(xm, alone.measure(x[:, 5 * j:5 * j + 5], 2, 3 + j)[1].x_um)


def test_camera_matches_frames_from_another_driver(tmp_path):
    from mems_ilc_ros.camera_node import CameraNode
    from mems_ilc_ros.wire import image_msg
    p = small_params(camera_node__frame_source="topic", camera_node__image_topic="driver/image")
    with RosHarness(tmp_path, p) as h:
        h.add(CameraNode(context=h.context))
        peer = h.node("peer")
        meas = collect(h, "camera/measurement", JointState)
        trig = peer.create_publisher(Header, "stage/camera_trigger", wire.STREAM_QOS)
        img = peer.create_publisher(Image, "driver/image", wire.SENSOR_QOS)
        h.spin_until(lambda: img.get_subscription_count() > 0 and trig.get_subscription_count() > 0, 5)
        hdr = tagged(wire.trigger_msg, {"run": 1, "trial": 1, "attempt": 1, "frame": 2}, 1_200_000_000)
        trig.publish(hdr)
        h.spin_until(lambda: False, 0.2)
        frame = camera_from_params(p["camera_node"]).frame(np.full((1, 1), 33.0), 1, 2)
        img.publish(image_msg(frame, 1_200_000_000))
        img.publish(image_msg(frame, 9_999))  # no trigger at that instant: dropped
        assert h.spin_until(lambda: len(meas) == 1)
        h.spin_until(lambda: False, 0.3)
        assert len(meas) == 1
        m, t, x, _ = wire.parse_measurement(meas[0])
        assert m["frame"] == "2" and t == 1_200_000_000 and abs(x[0] - 33.0) < 1.0


# ---------------------------------------------------------------- estimator_node
def test_estimator_node_equals_the_core_estimator(ros):
    from mems_ilc_ros.estimator_node import EstimatorNode
    ros.add(EstimatorNode(context=ros.context))
    peer = ros.node("peer")
    ep = ros.params["estimator_node"]
    rates = Rates.from_params(ep)
    est_out = collect(ros, "estimator/estimate", Float64MultiArray)
    beta_out = collect(ros, "estimator/beta", Float64MultiArray)
    pa = peer.create_publisher(Float64MultiArray, "stage/applied_voltage", wire.STREAM_QOS)
    pm = peer.create_publisher(JointState, "camera/measurement", wire.STREAM_QOS)
    pd = peer.create_publisher(DiagnosticStatus, "stage/trial_done", wire.STREAM_QOS)
    ros.spin_until(lambda: pd.get_subscription_count() > 0, 5)
    rng = np.random.default_rng(0)
    u = rng.uniform(3.5, 5.5, (1, rates.steps))
    sim = StageSim.from_params(ros.params["stage_node"])
    x = sim.run(u, 1).x
    y = x[:, rates.frame_steps] + 0.2 * rng.standard_normal((1, len(rates.frame_steps)))
    y[0, 2] = np.nan  # a rejected frame
    base = {"run": 7, "trial": 1, "attempt": 1, "t0_ns": 0}
    for k0 in range(0, rates.steps, 100):
        pa.publish(tagged(wire.series_msg, dict(base, rate_hz=1000.0, start=k0), u[:, k0:k0 + 100]))
    for f in reversed(range(len(rates.frame_steps))):  # any order
        pm.publish(tagged(wire.measurement_msg, dict(base, frame=f), f * 100_000_000, y[:, f], [0.99]))
    pd.publish(tagged(wire.status_msg, "stage_node", wire.OK, "done", dict(base)))
    assert ros.spin_until(lambda: est_out and beta_out)
    core = estimator_from_params(ep).run(u, frames_to_samples(y, rates), np.ones(1))
    np.testing.assert_allclose(wire.parse_series(est_out[0], wire.UM)[1], core.x_smooth, atol=1e-9)
    meta, b = wire.parse_series(beta_out[0])
    assert meta["correction"] == "1" and b[0, 0] == pytest.approx(core.beta[0], abs=1e-12)


def test_estimator_waits_for_missing_frames_then_runs_with_what_it_has(tmp_path):
    from mems_ilc_ros.estimator_node import EstimatorNode
    p = small_params(estimator_node__trial_timeout_s=0.5)
    with RosHarness(tmp_path, p) as h:
        h.add(EstimatorNode(context=h.context))
        peer = h.node("peer")
        rates = Rates.from_params(p["estimator_node"])
        out = collect(h, "estimator/estimate", Float64MultiArray)
        pa = peer.create_publisher(Float64MultiArray, "stage/applied_voltage", wire.STREAM_QOS)
        pm = peer.create_publisher(JointState, "camera/measurement", wire.STREAM_QOS)
        pd = peer.create_publisher(DiagnosticStatus, "stage/trial_done", wire.STREAM_QOS)
        h.spin_until(lambda: pd.get_subscription_count() > 0, 5)
        base = {"run": 1, "trial": 1, "attempt": 1, "t0_ns": 0}
        pa.publish(tagged(wire.series_msg, dict(base, rate_hz=1000.0, start=0), np.full((1, rates.steps), 4.0)))
        pm.publish(tagged(wire.measurement_msg, dict(base, frame=1), 0, [20.0], [0.9]))
        pd.publish(tagged(wire.status_msg, "stage_node", wire.OK, "done", dict(base)))
        assert not h.spin_until(lambda: out, 0.3)  # still waiting for the other frames
        assert h.spin_until(lambda: out, 3.0)


# ---------------------------------------------------------------- ilc_node
def test_ilc_node_runs_a_trial_cycle_like_the_core(ros):
    from mems_ilc_ros.ilc_node import IlcNode
    from mems_ilc_ros.wire import summary_from_metrics
    ilc = ros.add(IlcNode(context=ros.context))
    peer = ros.node("peer")
    ip = ros.params["ilc_node"]
    rates = Rates.from_params(ip)
    ff = collect(ros, "ilc/feedforward", Float64MultiArray, wire.LATCHED_QOS)
    metrics = collect(ros, "ilc/metrics", DiagnosticStatus)
    pubs = _peer_publishers(ros, peer)
    start = peer.create_client(Trigger, "ilc/start")
    assert ros.spin_until(start.service_is_ready, 5)
    fut = start.call_async(Trigger.Request())
    assert ros.spin_until(lambda: fut.done() and ff)
    meta, u1 = wire.parse_series(ff[0])
    assert meta["trial"] == "1" and not u1.any()  # the paper's zero first input
    run = int(meta["run"])
    # play the peers: truth, frames, estimate, beta, trial done
    sim = StageSim.from_params(ros.params["stage_node"])
    truth = sim.run(u1, 1)
    y = truth.x[:, rates.frame_steps] + 0.1
    x_est = truth.x + 0.05
    base = {"run": run, "trial": 1, "attempt": 1, "t0_ns": 0}
    pubs["stage/applied_voltage"].publish(tagged(wire.series_msg, dict(base, rate_hz=1000.0, start=0), truth.u_applied))
    pubs["stage/ground_truth"].publish(tagged(wire.series_msg, dict(base, rate_hz=100.0, start=0),
                                              truth.x[:, rates.truth_steps], wire.UM))
    for f in range(len(rates.frame_steps)):
        pubs["camera/measurement"].publish(tagged(wire.measurement_msg, dict(base, frame=f), 0, y[:, f], [0.9]))
    pubs["estimator/estimate"].publish(tagged(wire.series_msg, dict(base, rate_hz=1000.0, start=0), x_est, wire.UM))
    pubs["estimator/beta"].publish(tagged(wire.beta_msg, base, [0.97], True, [False]))
    pubs["stage/trial_done"].publish(tagged(wire.status_msg, "stage_node", wire.OK, "done", dict(base)))
    assert ros.spin_until(lambda: len(ff) >= 2 and metrics)
    learner = Learner.from_params(ip)
    expect = learner.learn(u1, y, x_est)
    np.testing.assert_allclose(wire.parse_series(ff[-1])[1], expect.u_next, atol=1e-12)
    s = summary_from_metrics(metrics[0])
    core = learner.score(truth.x, y, x_est)[0]
    assert s["beta"] == 0.97
    for k, v in core.items():
        assert s[k] == pytest.approx(v, abs=1e-9)
    # a bad gamma is refused and the old value stays
    setp = peer.create_client(SetParameters, "ilc_node/set_parameters")
    assert ros.spin_until(setp.service_is_ready, 5)
    for bad in (-0.1, 0.5):
        req = SetParameters.Request(parameters=[Parameter("gamma", value=bad).to_parameter_msg()])
        f2 = setp.call_async(req)
        assert ros.spin_until(f2.done)
        assert not f2.result().results[0].successful and f2.result().results[0].reason
        assert ilc.get_parameter("gamma").value == ip["gamma"]
    # an accepted change keeps what the run has learnt
    ilc.cycle.learner.frozen_stages = ["test"]
    assert ilc.set_parameters([Parameter("gamma", value=0.05)])[0].successful
    assert ilc.cycle.learner.gamma == 0.05 and ilc.cycle.learner.frozen == "test" and len(ilc.cycle.learner.measured) == 1
    assert not ilc.set_parameters([Parameter("n_stages", value=2)])[0].successful  # not during a run
    # reset: a new run starts from the first input again
    reset = peer.create_client(Trigger, "ilc/reset")
    assert ros.spin_until(reset.service_is_ready, 5)
    fr = reset.call_async(Trigger.Request())
    assert ros.spin_until(fr.done) and fr.result().success
    fs = start.call_async(Trigger.Request())
    assert ros.spin_until(lambda: fs.done() and wire.parse_series(ff[-1])[0]["run"] != str(run))
    assert not wire.parse_series(ff[-1])[1].any()


STAGE_IDLE = {"state": "idle", "boot": "stage-1", "v_min_v": 0.0, "v_max_v": 10.0, "interlock_policy": "clip"}


def _peer_publishers(ros, peer):
    """The peers' publishers; the stage's status (its limits, equal to the ILC's) goes out first."""
    pubs = {name: wire.publisher(peer, name) for name in (
        "stage/ground_truth", "stage/applied_voltage", "camera/measurement", "estimator/estimate",
        "estimator/beta", "stage/trial_done", "stage/status")}
    ros.spin_until(lambda: all(p.get_subscription_count() for p in pubs.values()), 5)
    pubs["stage/status"].publish(tagged(wire.status_msg, "stage_node", wire.OK, "idle", STAGE_IDLE))
    return pubs


def _play(pubs, sim, rates, ff_msg_, noise=0.1):
    """Answer a feedforward as the stage, camera and estimator would."""
    meta, u = wire.parse_series(ff_msg_)
    base = {k: meta[k] for k in ("run", "trial", "attempt")}
    base["t0_ns"] = 0
    truth = sim.run(u, int(meta["trial"]))
    y = truth.x[:, rates.frame_steps] + noise
    pubs["stage/applied_voltage"].publish(tagged(wire.series_msg, dict(base, rate_hz=1000.0, start=0), truth.u_applied))
    pubs["stage/ground_truth"].publish(tagged(wire.series_msg, dict(base, rate_hz=100.0, start=0),
                                                       truth.x[:, rates.truth_steps], wire.UM))
    for f in range(len(rates.frame_steps)):
        pubs["camera/measurement"].publish(tagged(wire.measurement_msg, dict(base, frame=f), 0, y[:, f], [0.9]))
    pubs["estimator/estimate"].publish(tagged(wire.series_msg, dict(base, rate_hz=1000.0, start=0), truth.x + 0.05, wire.UM))
    pubs["estimator/beta"].publish(tagged(wire.beta_msg, base, [0.97], True, [False]))
    pubs["stage/trial_done"].publish(tagged(wire.status_msg, "stage_node", wire.OK, "done", dict(base)))
    return meta, u


def test_ilc_counts_a_trial_only_once_the_recorder_has_it_on_disk(tmp_path):
    """No next trial before the recorder confirms; a restarted recorder without the trial, or none at all,
    takes the learnt step back and the same input is played again."""
    from mems_ilc_ros.ilc_node import IlcNode
    with RosHarness(tmp_path, small_params(trials=3, ilc_node__wait_timeout_s=1.0)) as ros:
        ilc = ros.add(IlcNode(context=ros.context))
        peer = ros.node("peer")
        rates = Rates.from_params(ros.params["ilc_node"])
        sim = StageSim.from_params(ros.params["stage_node"])
        ff = collect(ros, "ilc/feedforward", Float64MultiArray, wire.LATCHED_QOS)
        metrics = collect(ros, "ilc/metrics", DiagnosticStatus, wire.RESULTS_QOS)
        status = collect(ros, "ilc/status", DiagnosticStatus, wire.STATUS_QOS)
        rec = peer.create_publisher(DiagnosticStatus, "trial_recorder/status", wire.STATUS_QOS)

        def recorder(message, boot, **keys):
            rec.publish(tagged(wire.status_msg, "trial_recorder", wire.OK, message, dict(boot=boot, **keys)))
        pubs = _peer_publishers(ros, peer)
        recorder("recording", "A", complete="")
        assert ros.spin_until(lambda: ilc.cycle.recorder_boot == "A", 5)
        start = peer.create_client(Trigger, "ilc/start")
        assert ros.spin_until(start.service_is_ready, 5)
        fut = start.call_async(Trigger.Request())
        assert ros.spin_until(lambda: fut.done() and ff)
        meta, _u = _play(pubs, sim, rates, ff[-1])
        run = int(meta["run"])
        assert ros.spin_until(lambda: metrics, 5)
        # learnt, but not counted: no trial 2 until the recorder confirms trial 1
        assert not ros.spin_until(lambda: len(ff) > 1, 0.3) and ilc.cycle.records == []
        recorder("recorded", "A", recorded=f"{run}:1:1")
        assert ros.spin_until(lambda: len(ff) == 2, 5) and len(ilc.cycle.records) == 1
        meta2, u2 = _play(pubs, sim, rates, ff[-1])
        assert ros.spin_until(lambda: len(metrics) == 2, 5) and len(ilc.cycle.learner.measured) == 2
        # the recorder restarts and its bag holds trial 1 only: trial 2 again, same input, step undone
        recorder("recording", "B", complete=f"{run}:1:1")
        assert ros.spin_until(lambda: len(ff) == 3, 5)
        meta3, u3 = wire.parse_series(ff[-1])
        assert (meta3["trial"], meta3["attempt"]) == ("2", "2") and np.array_equal(u3, u2)
        assert len(ilc.cycle.learner.measured) == 1 and len(ilc.cycle.records) == 1
        # nobody confirms within wait_timeout_s: an error naming the recorder, the step undone
        _play(pubs, sim, rates, ff[-1])
        assert ros.spin_until(lambda: status and "trial_recorder did not confirm" in status[-1].message, 5)
        assert ilc.cycle.phase.value == "error" and len(ilc.cycle.learner.measured) == 1
        # ilc/start plays it again with the same input; this time it is confirmed and counted
        fut = start.call_async(Trigger.Request())
        assert ros.spin_until(lambda: fut.done() and len(ff) == 4, 5)
        meta4, u4 = wire.parse_series(ff[-1])
        assert (meta4["trial"], meta4["attempt"]) == ("2", "3") and np.array_equal(u4, u2)
        _play(pubs, sim, rates, ff[-1])
        assert ros.spin_until(lambda: len(metrics) == 4, 5)
        recorder("recorded", "B", recorded=f"{run}:2:3")
        assert ros.spin_until(lambda: len(ff) == 5 and len(ilc.cycle.records) == 2, 5)
        assert [r.attempts for r in ilc.cycle.records] == [1, 3]
        # the recorder says trial 3 reached it incomplete: played again at once, the step undone
        _play(pubs, sim, rates, ff[-1])
        assert ros.spin_until(lambda: len(metrics) == 5, 5) and len(ilc.cycle.learner.measured) == 3
        recorder("incomplete", "B", incomplete=f"{run}:3:1")
        assert ros.spin_until(lambda: len(ff) == 6, 5)
        assert wire.parse_series(ff[-1])[0]["attempt"] == "2" and len(ilc.cycle.learner.measured) == 2
        assert wire.status_values(metrics[-1])["record_frames"] == str(len(rates.frame_steps))


def test_ilc_reports_a_missing_stage_instead_of_hanging(tmp_path):
    from mems_ilc_ros.ilc_node import IlcNode
    p = small_params(ilc_node__wait_timeout_s=0.3)
    with RosHarness(tmp_path, p) as h:
        h.add(IlcNode(context=h.context))
        peer = h.node("peer")
        status = collect(h, "ilc/status", DiagnosticStatus, wire.STATUS_QOS)
        start = peer.create_client(Trigger, "ilc/start")
        assert h.spin_until(start.service_is_ready, 5)
        start.call_async(Trigger.Request())
        assert h.spin_until(lambda: any(wire.level_of(s) == 2 for s in status), 5)
        err = [s.message for s in status if wire.level_of(s) == 2][0]
        assert "stage_node" in err


# ---------------------------------------------------------------- parameters
def test_unknown_parameter_in_the_file_fails_at_start_naming_it(tmp_path):
    from mems_ilc_ros.estimator_node import EstimatorNode
    f = tmp_path / "p.yaml"
    f.write_text("estimator_node:\n  ros__parameters:\n    q_um2: 0.001\n    r_um_2: 0.1\n")
    import os
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(context=ctx, args=["--ros-args", "--params-file", str(f)], domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    try:
        with pytest.raises(ParamError, match="'r_um_2'"):
            EstimatorNode(context=ctx)
    finally:
        rclpy.try_shutdown(context=ctx)


def test_rates_are_read_only_and_bad_values_keep_the_old_one(ros):
    from mems_ilc_ros.stage_node import StageNode
    stage = ros.add(StageNode(context=ros.context))
    res = stage.set_parameters([Parameter("control_rate_hz", value=777.0)])
    assert not res[0].successful
    res = stage.set_parameters([Parameter("wear_per_trial", value=-1.0)])
    assert not res[0].successful and "wear_per_trial" in res[0].reason
    assert stage.get_parameter("wear_per_trial").value == ros.params["stage_node"]["wear_per_trial"]
    res = stage.set_parameters([Parameter("wear_per_trial", value=0.01)])
    assert res[0].successful and stage.p["wear_per_trial"] == 0.01


def test_ilc_refuses_a_state_file_it_cannot_read_instead_of_guessing(tmp_path):
    import json

    from mems_ilc_ros.ilc_node import IlcNode
    state = tmp_path / "state.json"
    state.write_text(json.dumps({"version": 1, "run": 1, "state": "running"}))
    with RosHarness(tmp_path, small_params(ilc_node__state_file=str(state))) as ros:
        with pytest.raises(ValueError, match="version 1.*move it away"):
            IlcNode(context=ros.context)
    assert json.loads(state.read_text())["version"] == 1  # left as it was


def test_ilc_node_takes_the_graph_is_matched_from_each_start_anew(ros):
    """matched=1 on trial 1's feedforward is the word of the start that began the run: a later start that
    does not say it (a run begun by another driver, or after a reset) does not inherit it."""
    from mems_ilc_ros.ilc_node import IlcNode
    ilc = ros.add(IlcNode(context=ros.context))
    said = []
    for seq, values in enumerate(({"command": "start", "matched": 1}, {"command": "reset"}, {"command": "start"}), 1):
        msg = wire.status_msg("mems_ilc_driver", wire.OK, values["command"], dict(values, seq=seq), key=ros.key)
        ilc._command(msg, 0.0)
        said.append(ilc.graph_matched)
    assert said == [True, True, False]


def test_a_nodes_logger_writes_what_rclpys_writes_with_the_same_caller(tmp_path):
    """node_logger.NodeLogger (every experiment node's) against rclpy's RcutilsLogger in a process that
    never loads node_logger: the same line for the same call, severity, name, function, file and line
    number included; filtered calls and levels below the logger's as rclpy has them; a child logger; a
    helper in another file that logs for its caller, with and without a filter (rclpy must name the
    helper on both paths: node_logger adds its own file, and only it, to rclpy's internal files)."""
    import subprocess
    import sys

    from mems_ilc_ros import node_common
    (tmp_path / "helper_mod.py").write_text("def relay(log, text):\n    log(text)\n")
    code = (
        "import functools, sys\n"
        "import rclpy.logging\n"
        "from helper_mod import relay\n"
        "if sys.argv[1] == 'rclpy':\n"
        "    from rclpy.impl.rcutils_logger import RcutilsLogger as Logger\n"
        "else:\n"
        "    from mems_ilc_ros.node_logger import NodeLogger as Logger\n"
        "def say(lg):\n"
        "    lg.info('a line'); lg.warning('a warning'); lg.warn('warn'); lg.error('an error'); lg.debug('no')\n"
        "    lg.log('by log', rclpy.logging.LoggingSeverity.INFO)\n"
        "    for _ in range(2): lg.info('only once', once=True)\n"
        "    relay(lg.warning, 'relayed'); relay(functools.partial(lg.warning, once=True), 'relayed once')\n"
        "lg = Logger('mems_ilc_test')\n"
        "say(lg); say(lg.get_child('child'))\n"
        "print(type(lg.get_child('c')).__name__, 'mems_ilc_ros.node_logger' in sys.modules)\n"
        "if sys.argv[1] == 'ours':  # a helper of node_common (beside which NodeLogger once lived) on both paths\n"
        "    import collections\n"
        "    from mems_ilc_ros import node_common\n"
        "    node = type('N', (), {'refused': collections.Counter()})()\n"
        "    node_common.count_refused(node, 'a', lg.warning, 'refused')\n"
        "    node_common.count_refused(node, 'b', functools.partial(lg.warning, once=True), 'refused once')\n")
    env = dict(os.environ, RCUTILS_CONSOLE_OUTPUT_FORMAT="[{severity}] [{name}] {function_name} {file_name}:"
               "{line_number}: {message}", RCUTILS_COLORIZED_OUTPUT="0",
               PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    out = {}
    for kind in ("rclpy", "ours"):
        res = subprocess.run([sys.executable, "-c", code, kind], capture_output=True, text=True, env=env, timeout=60)
        assert res.returncode == 0, res.stderr
        out[kind] = ([ln for ln in res.stderr.splitlines() if ln.startswith("[")], res.stdout.split())
    (rclpys, said_r), (ours, said_o) = out["rclpy"], out["ours"]
    assert said_r == ["RcutilsLogger", "False"] and said_o == ["NodeLogger", "True"]
    assert len(ours) == 18, ours
    refused = ours[16:]
    ours = ours[:16]
    assert ours == rclpys
    line = next(i for i, ln in enumerate(open(node_common.__file__), 1) if ln.strip() == "log(text)")
    assert refused == [f"[WARN] [mems_ilc_test] count_refused {node_common.__file__}:{line}: refused",
                       f"[WARN] [mems_ilc_test] count_refused {node_common.__file__}:{line}: refused once"]
    assert rclpys[0] == f"[INFO] [mems_ilc_test] say {os.path.abspath('<string>')}:9: a line"
    helper = str(tmp_path / "helper_mod.py")
    assert rclpys[6:8] == [f"[WARN] [mems_ilc_test] relay {helper}:2: relayed",
                           f"[WARN] [mems_ilc_test] relay {helper}:2: relayed once"]
    assert [ln.split(": ", 1)[1] for ln in ours[:8]] == ["a line", "a warning", "warn", "an error", "by log",
                                                         "only once", "relayed", "relayed once"]
    assert all(ln.split("] ")[1] == "[mems_ilc_test.child" for ln in ours[8:])


def test_the_experiment_nodes_log_through_node_logger(ros):
    from mems_ilc_ros.estimator_node import EstimatorNode
    from mems_ilc_ros.node_logger import NodeLogger
    from mems_ilc_ros.stage_node import StageNode
    for cls in (EstimatorNode, StageNode):
        assert isinstance(ros.add(cls(context=ros.context)).get_logger(), NodeLogger)
