"""The recorder's ledger (which trials are wholly in the bag) and the take-over of a killed recorder's bag."""
import os

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from mems_ilc_ros import cdr, wire
from mems_ilc_ros.wire import metrics_msg
from mems_ilc_ros.wire import format_keys, parse_keys
from mems_ilc_ros.core.trial_cycle import record_counts
from mems_ilc_ros.recording import TrialLedger, read_unfinished, unfinished_bag


def _summary(trial, attempt=1):
    return {"trial": trial, "attempts": attempt, "learning": "on", "interlock_clipped": 0, "rms_10hz_um": 0.1,
            "rms_100hz_um": 0.2, "max_abs_100hz_um": 0.3, "rms_estimator_um": 0.1, "beta": 1.0}


def _sent(m) -> bytes:
    """m's CDR bytes as a publisher sends them: exactly the message (rclpy's serialize_message leaves
    spare bytes after some types, which no publisher sends and rosbags refuses in a bag)."""
    if isinstance(m, JointState):
        return cdr.joint_state(wire.stamp_ns(m.header.stamp), m.header.frame_id, list(m.name), m.position.tobytes(),
                               m.velocity.tobytes(), m.effort.tobytes())
    if isinstance(m, Float64MultiArray):
        return cdr.float64_multi_array([(d.label, d.size, d.stride) for d in m.layout.dim], m.data.tobytes(),
                                       m.layout.data_offset)
    return serialize_message(m)


def _trial_messages(run, trial, frames=3, truth_chunks=2, attempt=1):
    meta = {"run": run, "trial": trial, "attempt": attempt, "t0_ns": 0, "rate_hz": 100.0}
    out = [("camera/measurement", wire.measurement_msg(dict(meta, frame=f), 0, [1.0], [0.9])) for f in range(frames)]
    out += [("stage/ground_truth", wire.series_msg(dict(meta, start=5 * c), np.zeros((1, 5))))
            for c in range(truth_chunks)]
    out += [("stage/applied_voltage", wire.series_msg(dict(meta, start=0), np.zeros((1, 20))))]
    out += [("estimator/estimate", wire.series_msg(dict(meta, start=0), np.zeros((1, 21)))),
            ("estimator/beta", wire.series_msg(dict(meta, start=0), np.ones((1, 1))))]
    return out


def test_a_trial_is_complete_only_when_everything_its_learning_used_is_written():
    led = TrialLedger()
    msgs = _trial_messages(1, 4)
    used = record_counts(frames=3, truth=10, applied=20, estimates=1, betas=1)
    for topic, m in msgs[:-2]:   # the estimate and beta still on their way
        led.add(topic, m)
    led.add("ilc/metrics", metrics_msg(1, _summary(4), used))
    assert led.ready() == [] and led.waiting() == {(1, 4, 1): {"estimates": 1, "betas": 1}}
    for topic, m in msgs[-2:]:
        led.add(topic, m)
    assert led.ready() == [(1, 4, 1)] and led.complete == [(1, 4, 1)] and led.ready() == []
    # another attempt of the same trial is another key; a copy of a frame does not count twice
    led.add("camera/measurement", msgs[0][1])
    led.add("camera/measurement", msgs[0][1])
    assert led.counts((1, 4, 1))["frames"] == 1
    led.add("ilc/metrics", metrics_msg(1, _summary(4, attempt=2), used))
    assert led.ready() == [] and (1, 4, 2) in led.waiting()
    # malformed messages belong to no trial
    led.add("stage/ground_truth", wire.series_msg({"trial": 1}, np.zeros((1, 3))))


def test_trial_keys_round_trip():
    keys = [(1, 2, 1), (1, 3, 2)]
    assert parse_keys(format_keys(keys)) == set(keys) and parse_keys("") == set()


def test_the_complete_chunks_of_a_cut_bag_are_read_back(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    path = tmp_path / "bag"
    w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    conn = w.add_connection("/stage/ground_truth", "std_msgs/msg/Float64MultiArray",
                            typestore=get_typestore(Stores.ROS2_JAZZY))
    raw = wire.series_msg({"run": 1, "trial": 1, "start": 0}, np.arange(4.0)[None], raw=True)
    for t in range(5):
        w.write(conn, t, raw)
    w.storage.close_chunk()          # what the recorder does when a trial is complete
    w.storage.bio.flush()
    for t in range(5, 8):            # still in memory when the process dies
        w.write(conn, t, raw)
    mcap = path / "bag.mcap"
    size = mcap.stat().st_size
    assert unfinished_bag(str(path))
    msgs, note = read_unfinished(str(path))
    assert [m[1] for m in msgs] == [0, 1, 2, 3, 4] and all(m[0] == "/stage/ground_truth" and m[2] == raw for m in msgs)
    # a chunk cut in the middle of its write: the chunks before it are read, the cut one is not
    w.storage.close_chunk()
    w.storage.bio.flush()
    with open(mcap, "r+b") as fh:
        fh.truncate(size + 40)
    msgs, note = read_unfinished(str(path))
    assert len(msgs) == 5 and "then" in note
    w.storage.bio.close()
    assert not unfinished_bag(str(tmp_path / "nothing"))


@pytest.mark.parametrize("finished", [True, False])
def test_the_recorder_never_overwrites_a_finished_bag_and_takes_over_an_unfinished_one(tmp_path, finished):
    import rclpy
    from rclpy.context import Context

    from conftest import small_params
    from mems_ilc_ros.trial_recorder import TrialRecorder
    from mems_ilc_ros.graph import write_param_file

    bag = tmp_path / "bag"
    p = small_params()
    p["trial_recorder"]["bag_path"] = str(bag)
    pfile = write_param_file(p, str(tmp_path / "p.yaml"))

    def start():
        ctx = Context()
        rclpy.init(context=ctx, args=["--ros-args", "--params-file", pfile], domain_id=int(os.environ["ROS_DOMAIN_ID"]))
        return ctx, TrialRecorder(context=ctx)

    ctx, rec = start()
    if finished:
        rec.destroy_node()
    else:  # as SIGKILL leaves it: the chunk with the first messages on disk, no metadata.yaml
        for topic, m in _trial_messages(1, 1):
            name = rec.resolve_topic_name(topic)
            conn, rel, cls = rec._conns[name]
            rec._file(conn, name, rel, cls, _sent(m), 7)
        rec._flush()
        rec._writer.storage.bio.close()
        rec._writer = None
        rec.destroy_node()
    rclpy.try_shutdown(context=ctx)
    if finished:
        with pytest.raises(ValueError, match="never overwrites"):
            start()
        assert (bag / "metadata.yaml").exists()
        return
    assert unfinished_bag(str(bag))
    ctx, rec = start()
    try:
        assert rec.counts[rec.resolve_topic_name("camera/measurement")] == 3  # taken over
        assert not os.path.exists(str(bag) + ".killed")
    finally:
        rec.destroy_node()
        rclpy.try_shutdown(context=ctx)
    from rosbags.highlevel import AnyReader
    from pathlib import Path
    with AnyReader([Path(bag)]) as r:
        topics = [c.topic for c, _t, _raw in r.messages()]
    assert topics.count("/camera/measurement") == 3 and topics.count("/estimator/estimate") == 1


def test_the_recorder_reports_a_trial_whose_messages_never_all_arrived(tmp_path):
    import time

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from conftest import small_params
    from mems_ilc_ros.graph import write_param_file
    from mems_ilc_ros.trial_recorder import TrialRecorder
    from diagnostic_msgs.msg import DiagnosticStatus

    p = small_params()
    p["trial_recorder"]["bag_path"] = str(tmp_path / "bag")
    pfile = write_param_file(p, str(tmp_path / "p.yaml"))
    ctx = Context()
    rclpy.init(context=ctx, args=["--ros-args", "--params-file", pfile], domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    rec = TrialRecorder(context=ctx)
    got = []
    rec.create_subscription(DiagnosticStatus, "trial_recorder/status", got.append, wire.STATUS_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(rec)
    try:
        used = record_counts(frames=3, truth=10, applied=20, estimates=1, betas=1)
        msgs = _trial_messages(1, 2)[1:]  # frame 0 never reached the recorder
        msgs.append(("ilc/metrics", metrics_msg(1, _summary(2), used)))
        for topic, m in msgs:
            name = rec.resolve_topic_name(topic)
            conn, rel, cls = rec._conns[name]
            rec._file(conn, name, rel, cls, _sent(m), 5)
        rec._announced = True
        end = time.monotonic() + 5
        while time.monotonic() < end and not any(g.message == "incomplete" for g in got):
            ex.spin_once(timeout_sec=0.05)
        inc = [wire.status_values(g) for g in got if g.message == "incomplete"]
        assert inc and parse_keys(inc[0]["incomplete"]) == {(1, 2, 1)}
        assert rec.ledger.waiting() == {(1, 2, 1): {"frames": 1}}
    finally:
        ex.shutdown()
        rec.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _recorder_bench(tmp_path, monkeypatch):
    """A recorder that announces itself only at the run's word (no clock), a reader of its status, and its
    raw writer of ilc/feedforward."""
    from diagnostic_msgs.msg import DiagnosticStatus

    from conftest import RosHarness, small_params
    from mems_ilc_ros import trial_recorder

    monkeypatch.setattr(trial_recorder, "ANNOUNCE_WAIT_S", 60.0)
    monkeypatch.setattr(trial_recorder, "ANNOUNCE_LATEST_S", 60.0)
    p = small_params()
    p["trial_recorder"]["bag_path"] = str(tmp_path / "bag")
    ros = RosHarness(tmp_path, p)
    rec = ros.add(trial_recorder.TrialRecorder(context=ros.context))
    got = []
    ros.node("watch").create_subscription(DiagnosticStatus, "trial_recorder/status", got.append, wire.STATUS_QOS)
    name = rec.resolve_topic_name("ilc/feedforward")
    _conn, rel, cls = rec._conns[name]
    return ros, rec, got, name, rec._writer_for(None, name, rel, cls)


def _writers_of_a_trials_data(ros):
    from mems_ilc_ros import trial_recorder
    peer = ros.node("peer")
    return [wire.publisher(peer, t) for t in trial_recorder.ANNOUNCE_AFTER]


def _ff(ros, matched=None, key=None):
    meta = {"run": 1, "trial": 1, "attempt": 1, "t0_ns": 0, "rate_hz": 1000.0, "start": 0}
    if matched:
        meta["matched"] = 1
    return wire.series_msg(meta, np.full((1, 10), 4.0), key=key or ros.key, raw=True)


def test_a_feedforward_that_says_the_graph_is_matched_starts_the_recording_at_once(tmp_path, monkeypatch):
    """The recorder announces itself (trial_recorder/status 'recording', which ilc_node needs before it
    commits a trial) at a tagged feedforward with matched=1, the driver's word that every writer and reader
    of the graph has matched; not at one without it, nor at one whose tag is forged."""
    ros, rec, got, name, feed = _recorder_bench(tmp_path, monkeypatch)
    try:
        _writers_of_a_trials_data(ros)
        assert ros.spin_until(rec._readers_matched, 5.0)
        for data in (_ff(ros), _ff(ros, matched=True, key=b"x" * len(ros.key))):   # says nothing; forged
            feed(data)
            ros.spin_until(lambda: False, 0.3)
            assert not rec._announced and not any(g.message == "recording" for g in got)
        feed(_ff(ros, matched=True))
        assert rec._announced   # at once, in the same callback
        assert ros.spin_until(lambda: any(g.message == "recording" for g in got), 5.0)
        assert rec.counts[name] == 3   # and every one of them is in the bag
    finally:
        ros.close()


def test_the_run_s_word_waits_for_the_recorder_s_own_readers(tmp_path, monkeypatch):
    """A recorder restarted mid-run gets trial 1's latched feedforward, whose matched=1 was about its
    predecessor: it announces once its own readers of a trial's data have matched their writers."""
    ros, rec, got, _name, feed = _recorder_bench(tmp_path, monkeypatch)
    try:
        feed(_ff(ros, matched=True))
        ros.spin_until(lambda: False, 0.3)
        assert not rec._announced
        _writers_of_a_trials_data(ros)
        assert ros.spin_until(lambda: any(g.message == "recording" for g in got), 5.0)
    finally:
        ros.close()


def test_a_message_that_does_not_decode_is_counted_not_written_and_the_recorder_goes_on(tmp_path, monkeypatch):
    """Raw bytes from any peer: garbage on a topic the ledger decodes is refused (counted, in the status),
    where it would have ended the recorder."""
    ros, rec, got, _name, feed = _recorder_bench(tmp_path, monkeypatch)
    try:
        name = rec.resolve_topic_name("camera/measurement")
        conn, rel, cls = rec._conns[name]
        write = rec._writer_for(conn, name, rel, cls)
        good = wire.measurement_msg({"run": 1, "trial": 1, "frame": 0}, 5, [1.0], [0.9], raw=True)
        # the last: 4 bytes after the message, which rosbags refuses in a bag (every reader of it would fail)
        for junk in (b"", b"\x00\x01\x00\x00garbage", bytes(7), good + bytes(4)):
            write(junk)
        assert rec.refused["malformed_camera/measurement"] == 4 and rec.counts[name] == 0
        write(good + bytes(3))  # up to 3: a message's padding to 4 bytes, as readers allow
        assert rec.counts[name] == 1
        # a type cdr.py does not read: the bag readers' own check, rosbags', refuses the spare bytes too
        sname = rec.resolve_topic_name("stage/status")
        sconn, srel, scls = rec._conns[sname]
        swrite = rec._writer_for(sconn, sname, srel, scls)
        status = serialize_message(wire.status_msg("stage_node", wire.OK, "idle", {"state": "idle"}))
        swrite(status + bytes(4))
        assert rec.refused["malformed_stage/status"] == 1 and rec.counts[sname] == 0
        swrite(status)
        assert rec.counts[sname] == 1
        _writers_of_a_trials_data(ros)
        assert ros.spin_until(rec._readers_matched, 5.0)
        feed(_ff(ros, matched=True))   # the recorder still works
        assert ros.spin_until(lambda: any(g.message == "recording" for g in got), 5.0)
        v = wire.status_values([g for g in got if g.message == "recording"][0])
        assert v["refused_malformed_camera/measurement"] == "4" and v["refused_malformed_stage/status"] == "1"
    finally:
        ros.close()


def test_the_recorder_s_types_parsed_from_their_definitions_are_rosbags_jazzy_types(monkeypatch):
    """bag_types: each recorded type's message definition and RIHS01 hash as rosbags' ROS2_JAZZY store has
    them (what the bag's channels carry), and that store where a definition file is not found."""
    from rosbags.typesys import Stores, get_typestore

    from mems_ilc_ros import bag_types
    from mems_ilc_ros.trial_recorder import bag_typestore

    small, full = bag_typestore(), get_typestore(Stores.ROS2_JAZZY)
    recorded = {"sensor_msgs/msg/JointState", "std_msgs/msg/Float64MultiArray", "sensor_msgs/msg/Image",
                "diagnostic_msgs/msg/DiagnosticStatus", "rosgraph_msgs/msg/Clock"}
    assert recorded <= set(small.fielddefs)
    assert len(small.fielddefs) < 30 < len(full.fielddefs)  # the few types, not the distribution's hundreds
    for t in sorted(small.fielddefs):
        assert small.generate_msgdef(t, ros_version=2) == full.generate_msgdef(t, ros_version=2), t
        assert small.hash_rihs01(t) == full.hash_rihs01(t), t
    monkeypatch.setattr(bag_types, "_prefixes", lambda: [])   # no definition files
    fallback = bag_types.store_of.__wrapped__(("sensor_msgs/msg/JointState",))
    assert len(fallback.fielddefs) > 100
    monkeypatch.setattr(bag_types, "_definition", lambda _t: "uint8[ broken\n")   # one that does not parse
    fallback = bag_types.store_of.__wrapped__(("sensor_msgs/msg/JointState",))
    assert len(fallback.fielddefs) > 100


def test_the_bag_s_topics_are_made_before_the_trials_for_the_publishers_there(tmp_path, monkeypatch):
    """Once its readers of a trial's data have matched, the recorder makes the bag's connection of every
    topic that has publishers (with their offered QoS), before any message: trial 1 does not pay for them.
    A topic without publishers then gets its connection at its first message, as before."""
    from rosbags.rosbag2 import Reader

    from mems_ilc_ros import trial_recorder

    ros, rec, _got, _name, _feed = _recorder_bench(tmp_path, monkeypatch)
    try:
        _writers_of_a_trials_data(ros)
        assert ros.spin_until(lambda: rec._connections_made, 5.0)
        made = {c.topic: c for c in rec._writer.connections}
        want = {rec.resolve_topic_name(t) for t in trial_recorder.ANNOUNCE_AFTER}
        assert set(made) == want  # the peer's topics, and only those (the harness has no other writers)
        assert all(len(made[t].ext.offered_qos_profiles) == 1 for t in want)
        assert sum(rec.counts.values()) == 0
        name = rec.resolve_topic_name("ilc/reference")
        conn, rel, cls = rec._conns[name]
        assert rec._file(conn, name, rel, cls, wire.series_msg({"run": 1}, np.zeros((1, 3)), raw=True), 7)
        assert name in {c.topic for c in rec._writer.connections}
    finally:
        ros.close()
    with Reader(tmp_path / "bag") as r:
        counts = {c.topic: c.msgcount for c in r.connections}
    assert counts == {**{t: 0 for t in want}, name: 1}
