"""What stock ROS 2 tools read: /diagnostics from every node, the plot streams (on request only),
and a bag whose metadata is what rosbag2 on Jazzy writes (distro, offered QoS, type hashes)."""
import os
import time

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from sensor_msgs.msg import JointState

from conftest import RosHarness, small_params
from mems_ilc_ros import wire
from mems_ilc_ros.core.rates import Rates
from mems_ilc_ros.stage_node import trial_t0_ns

NAMES = ("stage_node", "camera_node", "estimator_node", "ilc_node", "trial_recorder")
PLOTS = ("plot/reference", "plot/ground_truth", "plot/estimate", "plot/measurement")


def _run(tmp_path, plots: bool, record: bool, trials=2):
    """A whole graph in one executor (ilc_node's autostart), with a listener on /diagnostics and plot/*;
    returns what it heard, the publishers' info per topic, and the parameters."""
    from mems_ilc_ros.camera_node import CameraNode
    from mems_ilc_ros.estimator_node import EstimatorNode
    from mems_ilc_ros.ilc_node import IlcNode
    from mems_ilc_ros.stage_node import StageNode
    from mems_ilc_ros.trial_recorder import TrialRecorder
    p = small_params(trials=trials, duration_s=0.5, ilc_node__autostart=True,
                     trial_recorder__bag_path=str(tmp_path / "bag"))
    for node in p:
        p[node]["publish_plot_streams"] = plots
    heard = {"diag": {}, "arrays": 0, **{t: [] for t in PLOTS}}
    infos = {}
    with RosHarness(tmp_path, p) as ros:
        classes = (StageNode, CameraNode, EstimatorNode, IlcNode) + ((TrialRecorder,) if record else ())
        nodes = [ros.add(cls(context=ros.context)) for cls in classes]
        peer = ros.node("listener")

        def on_diag(msg):
            heard["arrays"] += 1
            for name, st in wire.parse_diagnostics(msg).items():  # WireError on a value that is no number
                heard["diag"].setdefault(name, []).append(st)
        peer.create_subscription(DiagnosticArray, "/diagnostics", on_diag, wire.DIAGNOSTICS_QOS)
        for t in PLOTS:
            peer.create_subscription(JointState, t, heard[t].append, wire.PLOT_QOS)
        state = {}
        peer.create_subscription(DiagnosticStatus, "ilc/status",
                                 lambda m: state.update(wire.status_values(m)), wire.STATUS_QOS)
        assert ros.spin_until(lambda: state.get("state") == "done", timeout=60), state
        ros.spin_until(lambda: False, timeout=1.5)  # one more beat of /diagnostics from every node
        if plots:  # a burst the transport could not take at once is repaired by the reliable protocol
            want = _expected_stamps(p)
            recorder = nodes[-1] if record else None

            def arrived():
                return all(len(heard[t]) >= len(want[t]) and (recorder is None or
                           recorder.counts["/" + t] >= len(want[t])) for t in PLOTS)
            ros.spin_until(arrived, timeout=30)
        for topic in wire.TOPICS:
            name = peer.resolve_topic_name(topic)
            infos[name] = peer.get_publishers_info_by_topic(name)
    return heard, infos, p


@pytest.fixture(scope="module")
def with_plots(tmp_path_factory):
    d = tmp_path_factory.mktemp("plots")
    return d, *_run(d, plots=True, record=True)


def test_every_node_publishes_numeric_diagnostics(with_plots):
    _d, heard, _infos, p = with_plots
    diag = heard["diag"]
    assert sorted(diag) == sorted(f"mems_ilc_ros: {n}" for n in NAMES)
    for name, seq in diag.items():
        level, message, hw, values = seq[-1]
        assert hw == "mems_ilc_ros" and level == 0, (name, level, message)  # OK
        assert values and all(isinstance(v, float) for v in values.values())
        if name != "mems_ilc_ros: camera_node":
            assert len(seq) >= 2  # at once on a state change and on the beat
    trials = p["ilc_node"]["trials"]
    ilc = diag["mems_ilc_ros: ilc_node"][-1][3]
    assert ilc["trial"] == trials and ilc["done_trials"] == trials
    assert 0 < ilc["rms_100hz_m"] < 1e-4 and 0 < ilc["rms_10hz_m"] < 1e-4  # metres
    assert 0.5 <= ilc["beta"] <= 2.0
    for name in NAMES[:4]:  # the nodes that refuse messages say how many
        assert diag[f"mems_ilc_ros: {name}"][-1][3]["refused_total"] == 0, name
    frames = len(Rates.from_params(p["ilc_node"]).frame_steps)
    est = diag["mems_ilc_ros: estimator_node"][-1][3]
    assert est["trial"] == trials and est["frames"] == est["frames_expected"] == frames
    assert abs(est["beta_mean"] - ilc["beta"]) < 1e-12
    stage = diag["mems_ilc_ros: stage_node"][-1][3]
    assert stage["refused_total"] == 0 and stage["v_max_v"] == p["stage_node"]["v_max_v"]
    cam = diag["mems_ilc_ros: camera_node"][-1][3]
    assert cam["frames"] == trials * frames and cam["rejected"] == 0
    rec = diag["mems_ilc_ros: trial_recorder"][-1][3]
    assert rec["ilc_metrics"] == trials


def _expected_stamps(p):
    """Each plot stream's sample instants over the run (sim time, ns): one message per sample."""
    ip = p["ilc_node"]
    rates = Rates.from_params(ip)
    dt_ns = round(1e9 / ip["control_rate_hz"])
    t0 = [trial_t0_ns(j, ip["duration_s"]) for j in range(1, ip["trials"] + 1)]
    return {"plot/reference": [t + k * dt_ns for t in t0 for k in range(rates.steps + 1)],
                "plot/estimate": [t + k * dt_ns for t in t0 for k in range(rates.steps + 1)],
                "plot/ground_truth": [t + int(k) * dt_ns for t in t0 for k in rates.truth_steps],
                "plot/measurement": [t + int(k) * dt_ns for t in t0 for k in rates.frame_steps]}


def test_plot_streams_carry_one_stamped_message_per_sample(with_plots):
    _d, heard, _infos, p = with_plots
    ip = p["ilc_node"]
    rates = Rates.from_params(ip)
    for topic, stamps in _expected_stamps(p).items():
        got = sorted(heard[topic], key=lambda m: wire.stamp_ns(m.header.stamp))  # repaired ones come late
        assert [wire.stamp_ns(m.header.stamp) for m in got] == stamps, topic
        assert all(list(m.name) == ["stage0"] and len(m.position) == 1 for m in got)
        x = np.array([m.position[0] for m in got])
        assert np.all(np.isfinite(x)) and 0 < np.max(np.abs(x)) < 1e-4, topic  # metres
    # the reference is r(k): its samples equal the run's reference in metres
    from mems_ilc_ros.core.learner import Learner
    ref = Learner.from_params(ip, warn=lambda _t: None).reference
    first = sorted(heard["plot/reference"], key=lambda m: wire.stamp_ns(m.header.stamp))[:rates.steps + 1]
    got = np.array([m.position[0] for m in first])
    assert np.allclose(got, ref[0] * wire.UM, rtol=0, atol=1e-15)


def test_plot_streams_are_off_by_default(tmp_path):
    heard, _infos, _p = _run(tmp_path, plots=False, record=False, trials=1)
    assert all(heard[t] == [] for t in PLOTS)
    assert heard["arrays"] > 0  # the graph ran and was heard


def test_the_distro_line_replaced_in_place_is_the_yaml_round_trips_text(tmp_path, monkeypatch):
    """The texts rosbags hands the recorder's writer at a bag's close (metadata.yaml and the MCAP's
    copy, every topic with its QoS) come out of _with_distro's one-line replacement as out of its
    YAML round trip, byte for byte, and the bag holds that text."""
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.typesys import Stores, get_typestore
    from mems_ilc_ros import trial_recorder
    from mems_ilc_ros.trial_recorder import _DISTRO_LINE, _with_distro, _with_distro_yaml, bag_qos
    seen = []
    monkeypatch.setattr(trial_recorder, "_with_distro", lambda text: seen.append(text) or _with_distro(text))
    store = get_typestore(Stores.ROS2_JAZZY)
    w = trial_recorder.JazzyWriter(tmp_path / "bag", version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    for i, (name, topic) in enumerate(sorted(wire.TOPICS.items())):
        msgtype = topic.type.__module__.split(".")[0] + "/msg/" + topic.type.__name__
        conn = w.add_connection("/" + name, msgtype, typestore=store, offered_qos_profiles=[bag_qos(topic.qos)])
        w.write(conn, 1_000_000_000 + i, bytes([i]) * 16)
    w.close()
    assert len(seen) == 2 and all("type_description_hash" in t for t in seen)  # the MCAP's copy, the file
    for text in seen:
        assert len(_DISTRO_LINE.findall(text)) == 1  # rosbags' line: the one-line path is the one taken
        assert _with_distro(text) == _with_distro_yaml(text)
    assert (tmp_path / "bag" / "metadata.yaml").read_text() == _with_distro_yaml(seen[1])
    other = seen[1].replace("ros_distro: rosbags", "ros_distro: 'rosbags'")  # not rosbags' line: the round trip
    assert _with_distro(other) == _with_distro_yaml(other)


def test_bag_metadata_is_what_rosbag2_on_jazzy_writes(with_plots):
    from mcap.reader import make_reader
    d, _heard, infos, _p = with_plots
    bag = d / "bag"
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["ros_distro"] == "jazzy"
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in meta["topics_with_message_count"]}
    want = _expected_stamps(_p)
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    for t in PLOTS:  # recorded when they are published, every message
        assert counts["/" + t] == len(want[t]), t
    rihs = {}
    for name, tm in topics.items():
        pubs = infos[name]
        assert pubs, name
        rihs[name] = f"RIHS01_{bytes(pubs[0].topic_type_hash.value).hex()}"
        assert tm["type_description_hash"] == rihs[name], name
        # the publishers' offered QoS (as discovered: history unknown, depth 0), not the recorder's own
        offered = tm["offered_qos_profiles"]
        assert len(offered) == len(pubs)
        for q, info in zip(offered, pubs):
            qp = info.qos_profile
            for field in ("reliability", "durability", "history", "liveliness"):
                assert q[field] == getattr(qp, field).name.lower(), (name, field)
            assert q["depth"] == qp.depth
            assert q["deadline"] == {"sec": 9223372036, "nsec": 854775807}  # infinite, as rosbag2 writes it
    assert topics["/ilc/feedforward"]["offered_qos_profiles"][0]["durability"] == "transient_local"
    assert topics["/ilc/feedforward"]["offered_qos_profiles"][0]["history"] == "unknown"  # as discovered
    assert topics["/stage/ground_truth"]["offered_qos_profiles"][0]["reliability"] == "reliable"
    with open(next(bag.glob("*.mcap")), "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        channels = {c.topic: c.metadata for c in summary.channels.values()}
        record = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
    assert set(channels) == set(topics)
    for name, md in channels.items():
        assert md["topic_type_hash"] == rihs[name], name
        assert yaml.safe_load(md["offered_qos_profiles"]) == topics[name]["offered_qos_profiles"]
    assert yaml.safe_load(record[0].metadata["serialized_metadata"])["ros_distro"] == "jazzy"


def test_a_node_in_a_namespace_says_so_on_the_one_diagnostics_topic(tmp_path):
    from mems_ilc_ros.camera_node import CameraNode
    with RosHarness(tmp_path, small_params()) as ros:
        ros.add(CameraNode(context=ros.context, namespace="lab1"))
        peer = ros.node("listener")
        heard = {}
        peer.create_subscription(DiagnosticArray, "/diagnostics",
                                 lambda m: heard.update(wire.parse_diagnostics(m)), wire.DIAGNOSTICS_QOS)
        assert ros.spin_until(lambda: heard, timeout=5)
    assert list(heard) == ["mems_ilc_ros: lab1/camera_node"]
    level, _message, hw, values = heard["mems_ilc_ros: lab1/camera_node"]
    assert hw == "mems_ilc_ros/lab1" and values["frames"] == 0 and values["refused_total"] == 0


def test_diagnostics_of_quick_state_changes_go_out_at_most_every_min_gap_the_latest_last(tmp_path):
    """A burst of state changes of one level: the first at once, the rest held back, and the latest of
    them goes out at the next beat of the MIN_GAP_S timer. A change of level goes out at once, and a node being destroyed sends
    what it holds back: nothing is lost, and a fast run does not publish one /diagnostics per status."""
    import time

    from mems_ilc_ros import diagnostics
    from mems_ilc_ros.estimator_node import EstimatorNode
    heard = []
    with RosHarness(tmp_path) as ros:
        node = ros.add(EstimatorNode(context=ros.context))
        peer = ros.node("diag_listener")
        peer.create_subscription(DiagnosticArray, "/diagnostics", lambda m: heard.append(
            (time.monotonic(), m.status[0].level[0], m.status[0].message,
             {kv.key: kv.value for kv in m.status[0].values})), wire.DIAGNOSTICS_QOS)
        diag = diagnostics.of(node)
        assert ros.spin_until(lambda: diag.pub.get_subscription_count() > 0, timeout=10)
        ros.spin_until(lambda: False, timeout=0.3)
        heard.clear()
        t0 = time.monotonic()
        for i in range(20):
            diag.update(wire.OK, f"state {i}", {"step": i})
        ros.spin_until(lambda: len(heard) >= 2, timeout=5)
        ros.spin_until(lambda: False, timeout=2 * diagnostics.MIN_GAP_S)
        # the once-a-second beat (it carries the match report) may come in between: not a state change's
        burst = [h for h in heard if h[2].startswith("state") and wire.MATCH_REPORT not in h[3]]
        assert [h[2] for h in burst] == ["state 0", "state 19"], heard
        assert burst[1][3]["step"] == "19" and burst[1][0] - t0 < 2 * diagnostics.MIN_GAP_S
        heard.clear()
        diag.update(wire.OK, "calm")
        t1 = time.monotonic()
        diag.update(wire.ERROR, "broken")                   # another level: at once, within the gap

        def change(text):  # the state change's own array, not the beat's
            return [h for h in heard if h[2] == text and wire.MATCH_REPORT not in h[3]]
        assert ros.spin_until(lambda: change("broken"), timeout=5)
        assert change("broken")[0][0] - t1 < diagnostics.MIN_GAP_S / 2
        diag.update(wire.ERROR, "still broken")             # held back ...
        ros.nodes.remove(node)
        ros.executor.remove_node(node)
        node.destroy_node()                                 # ... and sent as the node goes
        assert ros.spin_until(lambda: any(h[2] == "still broken" for h in heard), timeout=5), heard
    levels = {h[2]: h[1] for h in heard}
    assert levels["broken"] == levels["still broken"] == wire.ERROR[0]


@pytest.mark.parametrize("kind", ["events", "single"])
def test_match_events_queued_together_make_one_match_report(tmp_path, kind):
    """A node's endpoints matching at its start (~20 events at once) send one match report, as a task
    the EventsExecutor runs after the events queued before it (rclpy's SingleThreadedExecutor may run
    the task between the events: at most one report per event, as before); the last report holds the
    counts after the last event. Before a node spins (no executor) an event sends its report at once."""
    import rclpy
    from rclpy.context import Context
    from std_msgs.msg import Header

    from mems_ilc_ros import diagnostics
    from mems_ilc_ros.node_common import make_executor
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    try:
        executor = make_executor(ctx, kind)
        node = rclpy.create_node("coalesce_probe", context=ctx)
        # no beat of the 1 s timer within the test (it sends a match report of its own)
        diag = node._diagnostics = diagnostics.Diagnostics(node, period_s=3600.0)
        sent = []
        publish = diag.pub.publish
        diag.pub.publish = lambda msg: (sent.append({kv.key: kv.value for kv in msg.status[0].values}),
                                        publish(msg))
        node._on_matched()                       # not spinning yet: at once
        assert len(sent) == 1 and wire.MATCH_REPORT in sent[0]
        executor.add_node(node)
        peer = rclpy.create_node("coalesce_peer", context=ctx)
        executor.add_node(peer)
        subs = [wire.subscribe(node, "stage/camera_trigger", lambda m: None) for _ in range(5)]
        pub = wire.publisher(peer, "stage/camera_trigger")
        end = time.monotonic() + 10
        while time.monotonic() < end and (pub.get_subscription_count() < 5 or
                                          any(s.get_publisher_count() < 1 for s in subs)):
            time.sleep(0.01)
        assert pub.get_subscription_count() == 5
        sent.clear()
        for _ in range(40):
            executor.spin_once(timeout_sec=0.01)
        reports = [s for s in sent if wire.MATCH_REPORT in s]
        key = wire.MATCH_WRITERS + "stage/camera_trigger"
        assert reports and int(float(reports[-1][key])) == 5
        assert len(reports) == 1 if kind == "events" else 1 <= len(reports) <= 6, reports
        executor.shutdown()
        for n in (node, peer):
            n.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)

