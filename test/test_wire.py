"""The protocol module: tags, codecs and the topic table that the nodes, the recorder, the graph's
connection check and the README share."""
import os

import numpy as np
import pytest

from mems_ilc_ros import graph, trial_recorder, wire
from mems_ilc_ros.core import auth

KEY = bytes(range(32))


def test_every_codec_round_trips_and_refuses_a_changed_or_missing_tag():
    u = np.linspace(0, 5, 12).reshape(2, 6)
    msgs = {
        "series": (wire.series_msg({"run": 1, "trial": 2}, u, key=KEY), lambda m, k: wire.parse_series(m, key=k)),
        "measurement": (wire.measurement_msg({"run": 1, "frame": 3}, 5, [1.0, 2.0], [0.9, 0.8], key=KEY),
                        lambda m, k: wire.parse_measurement(m, key=k)),
        "status": (wire.status_msg("stage_node", wire.OK, "idle", {"state": "idle"}, key=KEY),
                   lambda m, k: wire.status_values(m, key=k)),
        "trigger": (wire.trigger_msg({"run": 1, "frame": 2}, 7, key=KEY), lambda m, k: wire.parse_trigger(m, key=k)),
    }
    for name, (msg, parse) in msgs.items():
        parse(msg, KEY)  # the right key: accepted
        with pytest.raises(wire.AuthFailure):
            parse(msg, bytes(32))  # another run's key
        parse(msg, None)  # without a key nothing is checked (tags stripped)
    meta, back = wire.parse_series(msgs["series"][0], key=KEY)
    assert meta == {"run": "1", "trial": "2"} and np.array_equal(back, u)
    forged = msgs["series"][0]
    forged.data[3] = 50.0  # one sample changed
    with pytest.raises(wire.AuthFailure, match="wrong tag"):
        wire.parse_series(forged, key=KEY)
    untagged = wire.series_msg({"run": 1, "trial": 2}, u)
    with pytest.raises(wire.AuthFailure, match="no tag"):
        wire.parse_series(untagged, key=KEY)
    st = msgs["status"][0]
    st.values[0].value = "playing"
    with pytest.raises(wire.AuthFailure):
        wire.status_values(st, key=KEY)


def test_a_tag_of_other_characters_is_refused_not_an_error():
    """A peer's 32 characters that are not ASCII (compare_digest would raise TypeError): a wrong tag."""
    u = np.zeros((1, 3))
    msg = wire.series_msg({"run": 1, "trial": 1}, u, key=KEY)
    label = msg.layout.dim[0].label
    msg.layout.dim[0].label = label[:label.index(f"{wire.MAC}=") + len(wire.MAC) + 1] + "\u00e9" * auth.TAG_HEX
    assert not auth.verify(KEY, "\u00e9" * auth.TAG_HEX, "x")
    with pytest.raises(wire.AuthFailure, match="wrong tag"):
        wire.parse_series(msg, key=KEY)


def test_beta_flags_and_metrics_travel_as_values():
    meta, beta, correction, clamped = wire.parse_beta(wire.beta_msg({"run": 1, "trial": 1}, [0.9, 1.1], True,
                                                                    [True, False]))
    assert beta.tolist() == [0.9, 1.1] and correction is True and clamped.tolist() == [True, False]
    summary = {"trial": 3, "attempts": 2, "learning": "on", "interlock_clipped": 0, "rms_10hz_um": 0.25,
               "rms_100hz_um": 0.3, "max_abs_100hz_um": 1.5, "rms_estimator_um": None, "beta": 0.97,
               "refused_forged": 4, "count_resent": 1}
    back = wire.summary_from_metrics(wire.metrics_msg(1, summary, key=KEY), key=KEY)
    assert back == summary
    assert wire.metrics_key(wire.status_values(wire.metrics_msg(2, summary))) == (2, 3, 2)
    assert wire.parse_keys(wire.format_keys([(1, 2, 3), (4, 5, 6)])) == {(1, 2, 3), (4, 5, 6)}
    with pytest.raises(wire.WireError):
        wire.parse_keys("1:2")


def test_the_key_file_must_be_the_users_alone(tmp_path):
    path = auth.create_key_file(str(tmp_path / "k"))
    assert len(auth.load_key(path)) == 32 and oct(os.stat(path).st_mode & 0o777) == "0o600"
    with pytest.raises(FileExistsError):
        auth.create_key_file(path)
    os.chmod(path, 0o644)
    with pytest.raises(auth.AuthError, match="others may read it"):
        auth.load_key(path)
    bad = tmp_path / "bad"
    bad.write_text("not hex\n")
    os.chmod(bad, 0o600)
    with pytest.raises(auth.AuthError, match="hex digits"):
        auth.load_key(str(bad))
    with pytest.raises(auth.AuthError, match="No such file"):
        auth.load_key(str(tmp_path / "none"))


def test_one_topic_table_serves_the_recorder_the_graph_and_the_readme():
    recorded = {t for t, _c, _q in trial_recorder.TOPICS + trial_recorder.PLOTS}
    assert recorded == {n for n, t in wire.TOPICS.items() if t.recorded}
    for topic, (need, who) in graph.CONNECTIONS.items():
        t = wire.TOPICS[topic]
        assert need == len([r for r in t.subscribers if r in graph.GRAPH_NODES]) and t.publisher in graph.GRAPH_NODES
    readme = open(os.path.join(os.path.dirname(__file__), "..", "README.md")).read()
    block = readme.split("<!-- topics: made by wire.topic_table(); test/test_wire.py checks it -->\n")[1]
    assert block.split("\n<!-- /topics -->")[0] == wire.topic_table(), \
        "README's topic table differs from wire.TOPICS: paste wire.topic_table() into it"


def test_a_graph_is_matched_only_when_every_writer_and_reader_has_all_its_counterparts():
    R, W = wire.MATCH_READERS, wire.MATCH_WRITERS
    reports = {"camera_node": {R + "camera/measurement": 2},
               "estimator_node": {W + "camera/measurement": 1, R + "estimator/estimate": 1},
               "ilc_node": {W + "camera/measurement": 1, W + "estimator/estimate": 1}}
    assert wire.unmatched(reports) == []
    reports["camera_node"][R + "camera/measurement"] = 1  # its writer has not seen the ILC's reader yet
    reports["ilc_node"][W + "estimator/estimate"] = 0     # the ILC's reader has not seen the writer yet
    missing = wire.unmatched(reports)
    assert missing == ["camera/measurement: camera_node's writer has matched 1 of 2 readers (estimator_node, ilc_node)",
                       "estimator/estimate: ilc_node's reader has matched 0 of 1 writers (estimator_node)"]
    reports["camera_node"][R + "camera/measurement"] = 3  # a peer outside the graph adds to the count
    reports["ilc_node"][W + "estimator/estimate"] = 1
    assert wire.unmatched(reports) == []


def test_a_tag_is_rfc_2104_hmac_sha256_of_the_length_prefixed_parts():
    """auth's pre-keyed pads give what the standard library's hmac gives over the same bytes."""
    import hashlib
    import hmac as std_hmac
    from array import array

    rng = np.random.default_rng(3)
    for key in (bytes(32), rng.bytes(32), rng.bytes(64), rng.bytes(100)):
        for parts in ((), ("",), ("run=1 trial=2", "3x5", rng.bytes(120)), (array("d", [1.0, 2.5]), b"x", "µ")):
            text = b"".join(len(p.encode() if isinstance(p, str) else p).to_bytes(8, "little")
                            + (p.encode() if isinstance(p, str) else bytes(p)) for p in parts)
            want = std_hmac.new(key, text, hashlib.sha256).hexdigest()[:auth.TAG_HEX]
            assert auth.tag(key, *parts) == want
            assert auth.verify(key, want, *parts) and not auth.verify(rng.bytes(32), want, *parts)


def test_a_tick_s_exposures_go_as_runs_of_consecutive_frames_of_one_shape():
    """wire.exposure_runs: one message for consecutive frames whose samples have one shape; a gap in the
    frames or another sample count starts another; exposure_frames reads each back."""
    import numpy as np
    a, b, c, d, e = (np.full((2, m), float(v)) for v, m in ((1, 5), (2, 5), (3, 5), (4, 7), (5, 7)))
    runs = wire.exposure_runs([(3, a), (4, b), (6, c), (7, d), (8, e)])
    assert [(f, n, x.shape) for f, n, x in runs] == [(3, 2, (2, 10)), (6, 1, (2, 5)), (7, 2, (2, 14))]
    np.testing.assert_array_equal(runs[0][2], np.concatenate([a, b], axis=1))
    for f, n, x in runs:
        assert wire.exposure_frames({"frame": str(f), "frames": str(n)}, x, frames_per_trial=9) == n
    back = [p for f, n, x in runs for p in wire.split_exposures({"frame": str(f), "frames": str(n)}, x, 9)]
    assert [f for f, _x in back] == [3, 4, 6, 7, 8] and all(x.flags.c_contiguous for _f, x in back)
    for (_f, got), want in zip(back, (a, b, c, d, e)):
        np.testing.assert_array_equal(got, want)
    assert wire.exposure_frames({"frame": "0"}, a) == 1  # a message of one frame, as before
    for meta, x in (({"frame": "0", "frames": "2"}, a), ({"frame": "0", "frames": "0"}, a),
                    ({"frame": "8", "frames": "2"}, runs[0][2]), ({"frame": "-1", "frames": "1"}, a)):
        with pytest.raises(wire.WireError):
            wire.exposure_frames(meta, x, frames_per_trial=9)


def test_the_same_bytes_are_decoded_and_parsed_once_for_every_reader_and_never_trusted_under_another_key(
        monkeypatch):
    """The graph's readers of a topic get the same bytes (the estimator, the ILC and the recorder each a frame's
    measurement): wire keeps the last few decodes and parses of bytes. Each reader gets its own meta and
    arrays nobody can write; a parse under another key, or of bytes one bit apart, is its own."""
    wire._parsed.clear(), wire._decodes.clear()  # another test's parse of the same bytes would count here
    reads = []
    real = wire.RAW_TYPES[wire.JointState]
    monkeypatch.setitem(wire.RAW_TYPES, wire.JointState, lambda data: reads.append(1) or real(data))
    raw = wire.measurement_msg({"run": 1, "trial": 2, "frame": 3}, 5, [1.5], [0.9], key=KEY, raw=True)
    wire._parsed.clear(), wire._own.clear()  # what the writer kept (the test after the next): bytes from a peer
    wire.check_decodes(wire.JointState, bytes(raw))         # the recorder's strict check
    first = wire.parse_measurement(bytes(raw), key=KEY)     # copies of the bytes, as each subscription gets
    second = wire.parse_measurement(bytes(raw), key=KEY)
    assert len(reads) == 1  # decoded once for the check and both parses
    assert first[0] == second[0] == {"run": "1", "trial": "2", "frame": "3"} and first[0] is not second[0]
    first[0]["frame"] = "9"  # a reader changing its meta changes nobody else's
    assert wire.parse_measurement(bytes(raw), key=KEY)[0]["frame"] == "3"
    with pytest.raises(ValueError):
        first[2][0] = 0.0  # the positions are shared: no reader can write them
    assert first[2].tolist() == [1.5]
    # decode() hands out a message of its own (a caller may change it): never the kept one
    mine = wire.decode(wire.JointState, bytes(raw))
    mine.header.frame_id = "run=9"
    assert wire.decode(wire.JointState, bytes(raw)).header.frame_id.startswith("run=1 ") and len(reads) == 3
    with pytest.raises(wire.AuthFailure):
        wire.parse_measurement(bytes(raw), key=bytes(32))  # parsed under the run's key: refused under another
    with pytest.raises(wire.AuthFailure):
        wire.parse_measurement(bytes(raw), key=bytes(32))  # and again: a failure is not kept
    assert wire.parse_measurement(bytes(raw), key=bytearray(KEY))[2].tolist() == [1.5]  # a key of any bytes type
    flipped = bytearray(raw)
    flipped[-8] ^= 0x01  # the lowest bit of the last score (little-endian: its first byte)
    with pytest.raises(wire.AuthFailure, match="wrong tag"):
        wire.parse_measurement(bytes(flipped), key=KEY)
    # the strict check of a decode kept from a lenient one: 4 spare bytes still refused, and a lenient parse
    # after a refused check still reads the message
    spare = bytes(raw) + bytes(4)
    assert wire.parse_measurement(spare, key=KEY)[2].tolist() == [1.5]
    with pytest.raises(wire.WireError, match="4 bytes after"):
        wire.check_decodes(wire.JointState, spare)
    with pytest.raises(wire.WireError, match="5 bytes after"):
        wire.check_decodes(wire.JointState, bytes(raw) + bytes(5))
    assert wire.parse_measurement(bytes(raw) + bytes(5), key=KEY)[2].tolist() == [1.5]
    wire.check_decodes(wire.JointState, bytes(raw) + bytes(3))  # up to 3: padding, as rosbags takes it
    # a series: kept in its own units, each scale applied per reader
    s = bytes(wire.series_msg({"run": 1, "trial": 2}, np.array([[2e-6, 4e-6]]), key=KEY, raw=True))
    assert wire.parse_series(s, wire.UM, key=KEY)[1].tolist() == [[2.0, 4.0]]
    assert wire.parse_series(s, key=KEY)[1].tolist() == [[2e-6, 4e-6]]


def test_bytes_beyond_the_kept_size_are_parsed_each_time_and_never_held(monkeypatch):
    """A long trial's series of many stages (1.2 GB for 256 stages over 600 s at 1 kHz) is not held after its
    readers are done: only messages up to wire.KEPT_BYTES are kept."""
    monkeypatch.setattr(wire, "KEPT_BYTES", 200)
    wire._parsed.clear(), wire._decodes.clear()
    reads = []
    real = wire.RAW_TYPES[wire.Float64MultiArray]
    monkeypatch.setitem(wire.RAW_TYPES, wire.Float64MultiArray, lambda data: reads.append(len(data)) or real(data))
    small = bytes(wire.series_msg({"run": 1}, np.ones((1, 2)), key=KEY, raw=True))
    big = bytes(wire.series_msg({"run": 1}, np.ones((1, 40)), key=KEY, raw=True))
    assert len(small) <= 200 < len(big)
    wire._parsed.clear(), wire._own.clear()  # the writer's own parse of small, kept (the next test)
    for _ in range(3):
        wire.parse_series(small, key=KEY)
        assert wire.parse_series(big, key=KEY)[1].shape == (1, 40)
    assert reads.count(len(small)) == 1 and reads.count(len(big)) == 3
    assert not any(big in k for memo in (wire._parsed, wire._decodes) for k in memo)


def test_a_writers_own_bytes_are_kept_with_the_parse_they_give_bit_for_bit():
    """measurement_msg and series_msg (raw, tagged) keep for their readers in the process what the parse of
    their bytes gives, made from what they wrote: the same meta, stamp and arrays, bit for bit, as a
    fresh parse (positions NaN, -0.0, tiny and huge, 0 to 64 stages, any meta, both scales)."""
    rng = np.random.default_rng(7)
    specials = np.array([np.nan, -0.0, 0.0, 5e-324, 1.7e308, -1.5, 1e-300])
    for case in range(300):
        n = int(rng.choice([0, 1, 2, 4, 64]))
        x = rng.choice(specials, n) if case % 3 == 0 else rng.normal(0, 30, n)
        score = rng.uniform(-1, 1, n)
        meta = {} if case % 7 == 0 else {"run": int(rng.integers(1, 9)), "trial": case, "frame": int(rng.integers(21)),
                                         "mac": "x" if case % 11 == 0 else "y", "k": "a=b"}
        t_ns = int(rng.integers(-2 ** 40, 2 ** 40))
        t_ns = (t_ns, float(t_ns) + 0.75, np.int64(t_ns), t_ns)[case % 4]  # the stamp the parse gives is an int
        k = int(rng.integers(0, 50))
        u = rng.normal(0, 3, (max(n, 1), k))
        for make, parse in (
                (lambda: wire.measurement_msg(meta, t_ns, x, score, key=KEY, raw=True),
                 lambda b: wire.parse_measurement(b, key=KEY)),
                (lambda: wire.series_msg(meta, u, wire.UM if case % 2 else 1.0, key=KEY, raw=True),
                 lambda b: wire.parse_series(b, wire.UM if case % 2 else 1.0, key=KEY)),
                (lambda: wire.trigger_msg(meta, t_ns, key=KEY, raw=True), lambda b: wire.parse_trigger(b, key=KEY))):
            wire._parsed.clear(), wire._decodes.clear()
            data = make()
            assert wire._parsed, "nothing kept"
            kept = parse(bytes(data))
            assert not wire._decodes, "the kept parse was not used"
            wire._parsed.clear()
            fresh = parse(bytes(data))
            assert len(kept) == len(fresh) and kept[0] == fresh[0]
            for a, b in zip(kept[1:], fresh[1:]):
                if isinstance(a, np.ndarray):
                    assert a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()
                    assert a.flags.writeable == b.flags.writeable  # a scaled series: each reader's own array
                    if a.size and not a.flags.writeable:  # (an empty one has nothing to write)
                        with pytest.raises(ValueError):
                            a.flags.writeable = True  # nor can a reader make it so: the next reader's array
                else:
                    assert a == b and type(a) is type(b)
    # the recorder's strict check of a writer's own bytes decodes nothing; of the same bytes as another type
    # (a peer's raw bytes on another topic) it decodes them, and refuses them
    reads = []
    real = wire.RAW_TYPES[wire.Header]
    wire._decodes.clear()
    data = wire.trigger_msg({"run": 1, "frame": 2}, 7, key=KEY, raw=True)
    meas = wire.measurement_msg({"run": 1, "frame": 2}, 7, [1.0, 2.0], [0.5, 0.5], key=KEY, raw=True)
    try:
        wire.RAW_TYPES[wire.Header] = lambda b: reads.append(1) or real(b)
        wire.check_decodes(wire.Header, bytes(data))
        assert wire.parse_trigger(bytes(data), key=KEY) == ({"run": "1", "frame": "2"}, 7) and not reads
        with pytest.raises(wire.WireError, match="after the message's last field"):
            wire.check_decodes(wire.Header, bytes(meas))
        assert reads
    finally:
        wire.RAW_TYPES[wire.Header] = real
    # nothing kept without a key, for a measurement or a meta the parse refuses, or past the kept size; a meta
    # that encodes but does not parse (a tab in a value) still makes bytes, which every reader refuses
    wire._parsed.clear()
    tab = wire.trigger_msg({"t": "a\tb"}, 5, key=KEY, raw=True)
    with pytest.raises(wire.WireError):
        wire.parse_trigger(tab, key=KEY)
    wire.measurement_msg({"run": 1}, 5, [1.0], [0.9], raw=True)
    wire.series_msg({"run": 1}, np.ones((1, 3)), raw=True)
    bad = wire.measurement_msg({"run": 1}, 5, [1.0, 2.0], [0.9], key=KEY, raw=True)
    with pytest.raises(wire.WireError, match="one score per stage"):
        wire.parse_measurement(bad, key=KEY)
    wire.series_msg({"run": 1}, np.ones((1, wire.KEPT_BYTES // 8)), key=KEY, raw=True)
    assert not wire._parsed


def test_a_process_of_one_node_keeps_no_writers_parse_and_its_readers_parse_the_same(monkeypatch):
    """keep_own_parses(False) (run_node, one node a process): a writer keeps nothing, and the parse of its
    bytes is the kept parse's, bit for bit; on again, the writers keep theirs."""
    monkeypatch.setattr(wire, "_seeding", [True])
    x, score = [1.5, -0.0, np.nan], [0.9, 0.8, 0.7]
    wire._parsed.clear(), wire._own.clear()
    kept = wire.measurement_msg({"run": 1, "frame": 3}, 5, x, score, key=KEY, raw=True)
    assert wire._parsed and wire._own
    seeded = wire.parse_measurement(bytes(kept), key=KEY)
    wire.keep_own_parses(False)
    assert not wire._parsed and not wire._own  # what the writers kept is dropped with it
    data = wire.measurement_msg({"run": 1, "frame": 3}, 5, x, score, key=KEY, raw=True)
    wire.series_msg({"run": 1}, np.ones((1, 3)), key=KEY, raw=True)
    wire.trigger_msg({"run": 1}, 7, key=KEY, raw=True)
    assert data == kept and not wire._parsed and not wire._own
    got = wire.parse_measurement(bytes(data), key=KEY)
    assert got[0] == seeded[0] and got[1] == seeded[1]
    assert all(a.tobytes() == b.tobytes() for a, b in zip(got[2:], seeded[2:]))
    wire.keep_own_parses(True)
    wire._parsed.clear()
    wire.trigger_msg({"run": 1}, 7, key=KEY, raw=True)
    assert wire._parsed


def test_run_node_turns_the_writers_parse_off_in_its_process(tmp_path):
    """run_node (what `ros2 run` of each node calls) holds one node: its writers keep no parse."""
    import subprocess
    import sys
    out = tmp_path / "seeding.txt"
    code = f"""
import os, signal
from rclpy.node import Node
from mems_ilc_ros import node_common, wire
class Probe(Node):
    def __init__(self):
        super().__init__("probe_seeding")
        wire.trigger_msg({{"run": 1}}, 7, key=bytes(32), raw=True)
        open({str(out)!r}, "w").write(f"{{wire._seeding[0]}} {{len(wire._parsed)}}")
        os.kill(os.getpid(), signal.SIGINT)  # run_node's own handler: a clean stop, exit code 0
raise SystemExit(node_common.run_node(Probe))
"""
    assert wire._seeding[0] is True  # this process (the tests', a graph's) keeps them
    r = subprocess.run([sys.executable, "-c", code], timeout=60, capture_output=True, text=True,
                       env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert out.read_text() == "False 0"


def test_a_status_as_bytes_reads_as_the_message_does_and_its_kept_decode_is_a_fresh_ones():
    """status_msg(raw=True): the CDR of rclpy's status, field for field; its values, level and message read the
    same from the bytes, the message and rclpy's bytes; the tag covers the bytes; the decode kept for the
    process's readers is the fresh decode's; a status that fails to encode says so in one line."""
    from rclpy.serialization import deserialize_message, serialize_message
    values = {"state": "playing", "trial": 3, "beta": 0.97125, "x": np.float64(1e-7), "path": "a b=c"}
    msg = wire.status_msg("stage_node", wire.WARN, "playing trial 3", values, key=KEY)
    wire._decodes.clear()
    raw = wire.status_msg("stage_node", wire.WARN, "playing trial 3", values, key=KEY, raw=True)
    assert isinstance(raw, bytes) and len(wire._decodes) == 1
    kept = wire.status_of(raw)
    assert repr(deserialize_message(raw, wire.DiagnosticStatus)) == repr(msg)
    want = wire.status_values(msg, key=KEY)
    for m in (raw, kept, serialize_message(msg), msg):
        assert wire.status_values(m, key=KEY) == want
        assert wire.level_of(wire.status_of(m)) == wire.WARN[0] and wire.status_of(m).message == "playing trial 3"
    wire._decodes.clear()
    fresh = wire.status_of(bytes(raw))
    assert fresh is not kept and fresh == kept and type(fresh.values[0]) is type(kept.values[0])
    for at in (raw.index(b"playing"), raw.index(b"0.97125"), len(raw) - 3):  # message, a value, the tag
        with pytest.raises(wire.AuthFailure):
            wire.status_values(raw[:at] + bytes([raw[at] ^ 1]) + raw[at + 1:], key=KEY)
    with pytest.raises(wire.WireError, match="do not decode as diagnostic_msgs/msg/DiagnosticStatus"):
        wire.status_values(raw[:-9])
    # a NUL in a string: rclpy's message sends the string up to it, and so do the bytes, under their tag
    nul = wire.status_msg("stage_node", wire.OK, "a\x00b", {"k\x00x": "v\x00y"}, key=KEY, raw=True)
    assert wire.status_of(nul).message == "a" and wire.status_values(nul, key=KEY) == {"k": "v"}
    obj = wire.status_msg("stage_node", wire.OK, "a\x00b", {"k\x00x": "v\x00y"}, key=KEY)
    assert deserialize_message(serialize_message(obj), wire.DiagnosticStatus).message == "a"


def test_a_status_topics_reader_is_handed_the_status_and_drops_bytes_that_are_none():
    """wire.subscribe of a status topic: the callback gets the status (fields as rclpy's); bytes that are no
    status are dropped, counted in the node's refused (malformed_<topic>) and logged once."""
    from collections import Counter

    class FakeNode:
        def __init__(self):
            self.refused, self.logged, self.subs = Counter(), [], []

        def create_subscription(self, cls, topic, callback, qos, event_callbacks=None, raw=False):
            self.subs.append((cls, topic, raw))
            self.callback = callback

        def get_logger(self):
            return type("L", (), {"warn": lambda _s, text: self.logged.append(text)})()

    node, got = FakeNode(), []
    wire.subscribe(node, "stage/status", got.append)
    assert node.subs == [(wire.DiagnosticStatus, "stage/status", True)]
    raw = wire.status_msg("stage_node", wire.OK, "idle", {"state": "idle"}, key=KEY, raw=True)
    node.callback(raw)
    assert len(got) == 1 and got[0].name == "stage_node" and wire.status_values(got[0], key=KEY) == {"state": "idle"}
    for _ in range(3):
        node.callback(raw[:-7])
    assert len(got) == 1 and node.refused["malformed_stage/status"] == 3 and len(node.logged) == 1
    assert "stage/status" in node.logged[0] and "\n" not in node.logged[0]
    for refused in (0, None):  # a node that counts otherwise (the live view's int) or not at all: logged once
        other = FakeNode()
        other.refused = refused
        wire.subscribe(other, "ilc/status", got.append)
        for _ in range(3):
            other.callback(b"\x00\x01\x00\x00\x07")
        assert other.refused == refused and len(other.logged) == 1 and len(got) == 1
    told = FakeNode()  # a node that counts them its own way (the ILC's cycle, the driver) is told instead
    told.malformed_status = lambda topic: told.logged.append(("told", topic))
    wire.subscribe(told, "ilc/command", got.append)
    told.callback(b"\x00\x01\x00\x00\x07")
    told.callback(b"\x00\x01\x00\x00\x07")
    assert told.logged.count(("told", "ilc/command")) == 2 and not told.refused and len(got) == 1


def test_a_peers_big_status_is_decoded_each_time_and_not_kept_the_recorders_check_decodes_once(monkeypatch):
    """A status's decode (its strings, ten times its bytes for short ones) is kept up to STATUS_KEPT_BYTES: a
    peer's larger ones are decoded for each reader and never held; the recorder's checked decode of a status
    decodes it once, none for the process's own."""
    import collections
    from mems_ilc_ros import cdr
    calls = collections.Counter()
    real = cdr.diagnostic_status_spare

    def counting(data):
        calls[len(data)] += 1
        return real(data)
    monkeypatch.setattr(cdr, "diagnostic_status_spare", counting)
    monkeypatch.setitem(wire.RAW_TYPES, wire.DiagnosticStatus, counting)
    wire._decodes.clear(), wire._own.clear()
    small = cdr.diagnostic_status(0, "peer", "x", "hw", [("k", "v")] * 10)
    big = cdr.diagnostic_status(0, "peer", "x", "hw", [("k", "v")] * 2000)
    assert len(small) < wire.STATUS_KEPT_BYTES < len(big) < wire.KEPT_BYTES
    for data in (small, big):
        for _ in range(3):
            wire.status_values(data)
    assert calls[len(small)] == 1 and calls[len(big)] == 3
    assert not any(big in k for k in wire._decodes)
    calls.clear()
    m = wire.decode_checked(wire.DiagnosticStatus, big)
    assert calls[len(big)] == 1 and len(m.values) == 2000
    with pytest.raises(wire.WireError, match="after the message's last field"):
        wire.decode_checked(wire.DiagnosticStatus, small + bytes(4))
    own = wire.status_msg("stage_node", wire.OK, "idle", {"state": "idle"}, raw=True)
    calls.clear()
    assert wire.decode_checked(wire.DiagnosticStatus, own).values[0].value == "idle" and not calls
