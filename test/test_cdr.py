"""cdr.py against rclpy's serializer: the bytes it writes read back through rclpy as the same message,
rclpy's bytes read back through it as the same fields, and bytes that are no message are refused."""
import random
import struct

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header

from mems_ilc_ros import cdr, wire


def _text(rng):
    # lengths 0-12 move every later field through each alignment; one non-ASCII letter (2 bytes in UTF-8)
    return "".join(rng.choice("ab= z09é") for _ in range(rng.randrange(0, 13)))


def _floats(rng, n):
    return np.random.default_rng(rng.randrange(2 ** 32)).standard_normal(n).tobytes()


def _cases(count=400):
    rng = random.Random(7)
    for _ in range(count):
        n = rng.randrange(0, 6)
        yield dict(t_ns=rng.randrange(-2 ** 31 * 10 ** 9, 2 ** 31 * 10 ** 9), frame_id=_text(rng),
                   names=[_text(rng) for _ in range(n)], position=_floats(rng, n),
                   velocity=_floats(rng, rng.choice((0, n))), effort=_floats(rng, rng.randrange(0, 4)),
                   dims=[(_text(rng), rng.randrange(2 ** 32), rng.randrange(2 ** 32)) for _ in range(rng.randrange(4))],
                   data=_floats(rng, rng.randrange(0, 7)), data_offset=rng.randrange(2 ** 32))


def _stamp(t_ns):
    return divmod(t_ns, 1_000_000_000)


def test_written_bytes_read_by_rclpy_and_rclpy_bytes_read_back():
    for c in _cases():
        sec, nsec = _stamp(c["t_ns"])
        # ours -> rclpy
        js = deserialize_message(cdr.joint_state(c["t_ns"], c["frame_id"], c["names"], c["position"], c["velocity"],
                                                 c["effort"]), JointState)
        assert (js.header.stamp.sec, js.header.stamp.nanosec, js.header.frame_id, list(js.name)) == \
            (sec, nsec, c["frame_id"], c["names"])
        assert (js.position.tobytes(), js.velocity.tobytes(), js.effort.tobytes()) == \
            (c["position"], c["velocity"], c["effort"])
        hd = deserialize_message(cdr.header(c["t_ns"], c["frame_id"]), Header)
        assert (hd.stamp.sec, hd.stamp.nanosec, hd.frame_id) == (sec, nsec, c["frame_id"])
        fa = deserialize_message(cdr.float64_multi_array(c["dims"], c["data"], c["data_offset"]), Float64MultiArray)
        assert [(d.label, d.size, d.stride) for d in fa.layout.dim] == c["dims"]
        assert (fa.layout.data_offset, fa.data.tobytes()) == (c["data_offset"], c["data"])
        # rclpy -> ours (its padding is whatever its buffer held, and it may leave spare bytes at the end)
        d = cdr.decode_joint_state(serialize_message(js))
        assert (d.header.stamp.sec, d.header.stamp.nanosec, d.header.frame_id, d.name) == \
            (sec, nsec, c["frame_id"], c["names"])
        assert (d.position.tobytes(), d.velocity.tobytes(), d.effort.tobytes()) == \
            (c["position"], c["velocity"], c["effort"])
        h = cdr.decode_header(serialize_message(hd))
        assert (h.stamp.sec, h.stamp.nanosec, h.frame_id) == (sec, nsec, c["frame_id"])
        f = cdr.decode_float64_multi_array(serialize_message(fa))
        assert [(x.label, x.size, x.stride) for x in f.layout.dim] == c["dims"]
        assert (f.layout.data_offset, f.data.tobytes()) == (c["data_offset"], c["data"])


def test_big_endian_bytes_are_read_too():
    text = b"run=1 frame=2"
    be = b"\x00\x00\x00\x00" + struct.pack(">iII", -3, 7, len(text) + 1) + text + b"\x00"
    h = cdr.decode_header(be)
    assert (h.stamp.sec, h.stamp.nanosec, h.frame_id) == (-3, 7, "run=1 frame=2")
    body = struct.pack(">I", 1) + struct.pack(">I", 2) + b"a\x00" + b"\x00\x00" + struct.pack(">II", 3, 4) + \
        struct.pack(">I", 0) + struct.pack(">I", 2) + b"\x00" * 4 + struct.pack(">dd", 1.5, -2.0)
    f = cdr.decode_float64_multi_array(b"\x00\x00\x00\x00" + body)
    assert [(d.label, d.size, d.stride) for d in f.layout.dim] == [("a", 3, 4)]
    assert f.data.tolist() == [1.5, -2.0] and f.data.dtype == np.dtype(float)


def test_bytes_that_are_no_message_are_refused_with_cdr_error():
    good = {cdr.decode_joint_state: cdr.joint_state(5, "run=1", ["stage0"], b"\x00" * 8, b"", b"\x00" * 8),
            cdr.decode_header: cdr.header(5, "run=1"),
            cdr.decode_float64_multi_array: cdr.float64_multi_array([("x", 1, 1)], b"\x00" * 8)}
    for decode, data in good.items():
        decode(data)
        for cut in range(len(data)):  # every prefix of a message is refused, never read past its end
            with pytest.raises(cdr.CdrError):
                decode(data[:cut])
        with pytest.raises(cdr.CdrError):
            decode(b"\x01\x00\x00\x00" + data[4:])  # an encapsulation this reader does not know
    with pytest.raises(cdr.CdrError, match="NUL"):
        cdr.decode_header(b"\x00\x01\x00\x00" + struct.pack("<iII", 0, 0, 2) + b"ab")
    with pytest.raises(cdr.CdrError, match="UTF-8"):
        cdr.decode_header(b"\x00\x01\x00\x00" + struct.pack("<iII", 0, 0, 2) + b"\xff\x00")
    with pytest.raises(cdr.CdrError, match="cut short"):  # a count far beyond the bytes there are
        cdr.decode_float64_multi_array(b"\x00\x01\x00\x00" + struct.pack("<II", 0, 0) + struct.pack("<I", 2 ** 32 - 1))
    with pytest.raises(cdr.CdrError, match="fit"):
        cdr.header(2 ** 31 * 10 ** 9, "")


def test_wire_reads_a_message_and_its_bytes_alike():
    key = b"k" * 32
    meta = {"run": 2, "trial": 3, "attempt": 1, "frame": 4}
    values = np.arange(6.0).reshape(2, 3) * 1e-3
    cases = [
        (wire.series_msg(dict(meta, t0_ns=9, rate_hz=10.0, start=0), values, wire.UM, key=key),
         wire.series_msg(dict(meta, t0_ns=9, rate_hz=10.0, start=0), values, wire.UM, key=key, raw=True),
         lambda m: wire.parse_series(m, wire.UM, key=key)),
        (wire.measurement_msg(meta, 123456789012, [1.5, np.nan], [0.9, 0.1], key=key),
         wire.measurement_msg(meta, 123456789012, [1.5, np.nan], [0.9, 0.1], key=key, raw=True),
         lambda m: wire.parse_measurement(m, key=key)),
        (wire.trigger_msg(meta, 123456789012, key=key), wire.trigger_msg(meta, 123456789012, key=key, raw=True),
         lambda m: wire.parse_trigger(m, key=key)),
        (wire.beta_msg(meta, [1.1, 0.9], True, [False, True], key=key),
         wire.beta_msg(meta, [1.1, 0.9], True, [False, True], key=key, raw=True),
         lambda m: wire.parse_beta(m, key=key)),
    ]
    for msg, raw, parse in cases:
        assert isinstance(raw, bytes)
        assert repr(deserialize_message(raw, type(msg))) == repr(msg)  # the same message, field for field (NaN too)
        want = repr(parse(msg))
        assert repr(parse(raw)) == want and repr(parse(serialize_message(msg))) == want
        for at in (raw.index(b"mac=") - 2, len(raw) - 2):  # a byte of the meta text, one near the end
            with pytest.raises(wire.AuthFailure):  # the tag covers the bytes as it covers the message
                parse(raw[:at] + bytes([raw[at] ^ 1]) + raw[at + 1:])
    with pytest.raises(wire.WireError, match="do not decode as std_msgs/msg/Float64MultiArray"):
        wire.parse_series(b"\x00\x01\x00\x00\x05")
    with pytest.raises(wire.WireError, match="do not decode as sensor_msgs/msg/JointState"):
        wire.parse_measurement(cases[1][1][:-3])


def test_what_the_graph_never_sends_is_refused():
    names = ["s"] * (cdr.MAX_NAMES + 1)
    w = cdr._Writer()  # a peer's message with one name too many (the package's writer refuses to make it)
    w.stamp(0, 0)
    w.string("")
    w.u32(len(names))
    for t in names:
        w.string(t)
    w.u32(0), w.u32(0), w.u32(0)
    with pytest.raises(cdr.CdrError, match="more than"):  # a huge message costs its refusal, not its reading
        cdr.decode_joint_state(w.bytes())
    with pytest.raises(cdr.CdrError, match="more than"):
        cdr.joint_state(0, "", names, b"", b"", b"")
    assert len(cdr.decode_joint_state(cdr.joint_state(0, "", names[1:], b"", b"", b"")).name) == cdr.MAX_NAMES
    w = cdr._Writer()
    w.u32(cdr.MAX_DIMS + 1)
    for _ in range(cdr.MAX_DIMS + 1):
        w.string("x"), w.u32(1), w.u32(1)
    w.u32(0), w.u32(0)
    with pytest.raises(cdr.CdrError, match="dimensions"):
        cdr.decode_float64_multi_array(w.bytes())
    with pytest.raises(cdr.CdrError, match="dimensions"):
        cdr.float64_multi_array([("x", 1, 1)] * (cdr.MAX_DIMS + 1), b"")
    # a NUL inside a string: rclpy would read the text cut short there, so neither side writes or reads it
    with pytest.raises(cdr.CdrError, match="NUL"):
        cdr.header(0, "run=1\x00x")
    inner = b"\x00\x01\x00\x00" + struct.pack("<iII", 0, 0, 4) + b"a\x00b\x00"
    with pytest.raises(cdr.CdrError, match="holds a NUL"):
        cdr.decode_header(inner)
    with pytest.raises(wire.WireError, match="NUL"):
        wire.encode_meta({"run": "1\x00"})
    # spare bytes after the last field: tolerated (rclpy tolerates them), refused with strict as rosbags does
    h = cdr.header(5, "run=1")
    for spare in range(6):
        cdr.decode_header(h + bytes(spare))
        if spare <= 3:
            cdr.decode_header(h + bytes(spare), strict=True)
        else:
            with pytest.raises(cdr.CdrError, match="after the message"):
                cdr.decode_header(h + bytes(spare), strict=True)
    with pytest.raises(wire.WireError, match="after the message"):
        wire.decode(Header, h + bytes(4), strict=True)
    # what the writer cannot write
    with pytest.raises(cdr.CdrError, match="float64"):
        cdr.joint_state(0, "", [], b"\x00" * 7, b"", b"")
    with pytest.raises(cdr.CdrError, match="uint32"):
        cdr.float64_multi_array([("x", 2 ** 32, 1)], b"")
    with pytest.raises(cdr.CdrError, match="not bytes"):
        cdr.decode_header("run=1")


def test_names_read_and_written_again_are_the_same_only_for_the_same_bytes():
    """A sequence of strings is kept from message to message (a measurement's names repeat every frame):
    the same count with other names, or the same names at another offset, still reads as written."""
    for frame_id in ("", "a", "ab", "abc", "abcd"):
        for names in (["stage0", "stage1"], ["stage0", "stage2"], ["x", "stage1"], ["stage0", "stage1"]):
            d = cdr.decode_joint_state(cdr.joint_state(1, frame_id, names, b"", b"", b""))
            assert (d.header.frame_id, d.name) == (frame_id, names)
            d.name.append("changed")  # the caller's list: the next reading is not touched
    assert cdr.decode_joint_state(cdr.joint_state(1, "", ["stage0", "stage1"], b"", b"", b"")).name == \
        ["stage0", "stage1"]


def test_a_status_written_and_read_as_rclpy_writes_and_reads_it():
    """diagnostic_msgs/DiagnosticStatus: ours read by rclpy as the same fields, rclpy's (padding as its buffer
    held) read by ours the same, of the same length; every prefix, a NUL and bad UTF-8 in a value refused."""
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
    rng = random.Random(11)
    for _ in range(600):
        level = rng.randrange(256)
        name, message, hw = _text(rng), _text(rng), _text(rng)
        kvs = [(_text(rng), _text(rng)) for _ in range(rng.randrange(0, 9))]
        ours = cdr.diagnostic_status(level, name, message, hw, kvs)
        back = deserialize_message(ours, DiagnosticStatus)
        assert (back.level, back.name, back.message, back.hardware_id) == (bytes([level]), name, message, hw)
        assert [(kv.key, kv.value) for kv in back.values] == kvs
        theirs = bytes(serialize_message(back))
        assert len(theirs) == len(ours)
        for data in (ours, theirs):
            d = cdr.decode_diagnostic_status(data, strict=True)
            assert (d.level, d.name, d.message, d.hardware_id) == (bytes([level]), name, message, hw)
            assert [(kv.key, kv.value) for kv in d.values] == kvs
    data = cdr.diagnostic_status(1, "stage_node", "idle", "mems_ilc_ros", [("trial", "34"), ("mac", "ab")])
    for cut in range(len(data)):
        with pytest.raises(cdr.CdrError):
            cdr.decode_diagnostic_status(data[:cut])
    i = data.index(b"34\x00")
    assert cdr.decode_diagnostic_status(data[:i] + b"5" + data[i + 1:]).values[0].value == "54"
    for bad, what in ((b"\x00", "NUL"), (b"\xff", "UTF-8")):  # in place of the value's "3"
        with pytest.raises(cdr.CdrError, match=what):
            cdr.decode_diagnostic_status(data[:i] + bad + data[i + 1:])
    count_at = data.index(b"\x06\x00\x00\x00trial") - 4  # the values' count, before the first key
    assert data[count_at:count_at + 4] == struct.pack("<I", 2)
    with pytest.raises(cdr.CdrError, match="cut short"):  # a count of values far beyond the bytes there are
        cdr.decode_diagnostic_status(data[:count_at] + struct.pack("<I", 2 ** 16) + data[count_at + 4:])
    with pytest.raises(cdr.CdrError, match="more than"):
        cdr.decode_diagnostic_status(data[:count_at] + struct.pack("<I", 2 ** 32 - 1) + data[count_at + 4:])
    with pytest.raises(cdr.CdrError, match="NUL"):
        cdr.diagnostic_status(0, "a\x00b", "", "", [])
    with pytest.raises(cdr.CdrError, match="spare|bytes after"):
        cdr.decode_diagnostic_status(data + bytes(4), strict=True)
    with pytest.raises(TypeError):  # what every reader shares cannot be changed by one of them
        cdr.decode_diagnostic_status(data).values[0] = cdr.KeyValue("trial", "4")
