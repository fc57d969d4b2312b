"""The CDR bytes of the graph's most frequent message types, written and read without rclpy.

std_msgs/Header, sensor_msgs/JointState, std_msgs/Float64MultiArray and diagnostic_msgs/DiagnosticStatus
as ROS 2 serializes them
(rmw_fastrtps: plain CDR, an encapsulation header, then the fields aligned to their size from its
end). A publisher given these bytes sends them as they are (`Publisher.publish(bytes)`), and a raw
subscription hands them over undecoded: the message objects rclpy would build and convert field by
field on every publish and take are never made. The bytes written are those rclpy writes, except
that the padding is zero (rclpy leaves it as it finds it) and no spare bytes follow the last field;
every reader decodes both the same (tested against rclpy's serializer).

The decoded messages are small objects with the ROS field names (`header.stamp.sec`, `position`,
`layout.dim[0].label`, ...), float64 sequences as numpy arrays (over the bytes where they are
little-endian bytes); wire.py's parse functions read them as they read rclpy's messages. Bytes that
are no message of the type raise CdrError, and so do messages beyond the graph's own: a string
with a NUL inside (rclpy would read it cut short there), more than MAX_NAMES names or MAX_DIMS
dimensions (a peer's huge message costs no more than it takes to refuse), and with strict, more
than 3 bytes after the last field (what rosbags refuses in a bag).
"""
from __future__ import annotations

import functools
import struct
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

_LE, _BE = b"\x00\x01", b"\x00\x00"  # the encapsulation kinds CDR_LE, CDR_BE (then two option bytes)
_HEADER = _LE + b"\x00\x00"
_U32 = {"<": struct.Struct("<I"), ">": struct.Struct(">I")}
_STAMP = {"<": struct.Struct("<iI"), ">": struct.Struct(">iI")}
_PAD_U32 = tuple(b"\x00" * pad for pad in range(4))  # the zero bytes before a uint32 at each offset mod 4
_SIZE_STRIDE = {"<": struct.Struct("<II"), ">": struct.Struct(">II")}
_F64 = {"<": np.dtype("<f8"), ">": np.dtype(">f8")}
MAX_NAMES = 4096  # names of a JointState: one per stage (n_stages is at most 256)
MAX_DIMS = 16     # dimensions of a Float64MultiArray layout (a series has 3)
MAX_VALUES = 1 << 16  # key values of a DiagnosticStatus (a 256-stage trial's metrics have about 1800)


class CdrError(ValueError):
    """Bytes that are not the CDR of a message of the type asked for."""


# the decoded messages: dataclasses with slots, whose generated __init__ sets each field in turn (a
# generic loop over the names cost a few us a message); eq=False: compared and hashed as objects, as
# rclpy's messages are not
_fields = dataclass(slots=True, eq=False)


@_fields
class Time:
    sec: int
    nanosec: int


@_fields
class Header:
    stamp: Time
    frame_id: str


@_fields
class JointState:
    header: Header
    name: list
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


@_fields
class MultiArrayDimension:
    label: str
    size: int
    stride: int


@_fields
class MultiArrayLayout:
    dim: list
    data_offset: int


@_fields
class Float64MultiArray:
    layout: MultiArrayLayout
    data: np.ndarray


# ---- writing
# a status is read by every node that takes it, from one decode in the process: tuples, nothing of it can
# change (and a tuple is made faster than a frozen dataclass)
class KeyValue(NamedTuple):
    key: str
    value: str


class DiagnosticStatus(NamedTuple):
    level: bytes      # one byte, as rclpy gives a byte field
    name: str
    message: str
    hardware_id: str
    values: tuple     # of KeyValue


class _Writer:
    def __init__(self):
        self.parts = [_HEADER]
        self.n = 0  # bytes after the encapsulation header (alignment counts from there)

    def _align(self, a):
        pad = -self.n % a
        if pad:
            self.parts.append(b"\x00" * pad)
            self.n += pad

    def u32(self, v):
        if not 0 <= v < 2 ** 32:
            raise CdrError(f"{v} does not fit a uint32")
        pad = -self.n % 4   # _align(4) in line: the writer's most frequent step
        self.parts.append(_PAD_U32[pad] + _U32["<"].pack(v))
        self.n += pad + 4

    def stamp(self, sec, nanosec):
        self._align(4)
        self.parts.append(_STAMP["<"].pack(sec, nanosec))
        self.n += 8

    def string(self, text: str):
        b = text.encode()
        if b"\x00" in b:
            raise CdrError(f"string {text!r} holds a NUL")
        self.u32(len(b) + 1)
        self.parts.append(b + b"\x00")
        self.n += len(b) + 1

    def strings(self, texts):
        """A string sequence: its bytes made once for each list of names (a measurement's are the same
        every frame); a sequence starts 4-aligned, so its bytes do not depend on where it starts."""
        if len(texts) > MAX_NAMES:
            raise CdrError(f"{len(texts)} strings: more than {MAX_NAMES} (no reader takes them)")
        self._align(4)
        block = _strings_block(tuple(texts))
        self.parts.append(block)
        self.n += len(block)

    def f64s(self, data: bytes):
        """A float64 sequence from its bytes (little-endian, as numpy's on this machine)."""
        if len(data) % 8:
            raise CdrError(f"{len(data)} bytes are no float64 sequence")
        self.u32(len(data) // 8)
        if data:
            self._align(8)
            self.parts.append(data)
            self.n += len(data)

    def bytes(self) -> bytes:
        return b"".join(self.parts)


@functools.lru_cache(maxsize=32)
def _strings_block(texts: tuple) -> bytes:
    w = _Writer()
    w.u32(len(texts))
    for t in texts:
        w.string(t)
    return w.bytes()[len(_HEADER):]


def _stamp_of(t_ns: int):
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    if not -2 ** 31 <= sec < 2 ** 31:
        raise CdrError(f"stamp {t_ns} ns does not fit builtin_interfaces/Time")
    return sec, nanosec


def header(t_ns: int, frame_id: str) -> bytes:
    w = _Writer()
    w.stamp(*_stamp_of(t_ns))
    w.string(frame_id)
    return w.bytes()


def joint_state(t_ns: int, frame_id: str, names, position: bytes, velocity: bytes, effort: bytes) -> bytes:
    """position, velocity, effort: the float64 sequences' bytes (numpy's tobytes())."""
    w = _Writer()
    w.stamp(*_stamp_of(t_ns))
    w.string(frame_id)
    w.strings(names)
    w.f64s(position)
    w.f64s(velocity)
    w.f64s(effort)
    return w.bytes()


def float64_multi_array(dims, data: bytes, data_offset: int = 0) -> bytes:
    """dims: [(label, size, stride)]; data: the float64 values' bytes."""
    if len(dims) > MAX_DIMS:
        raise CdrError(f"{len(dims)} dimensions: more than {MAX_DIMS} (no reader takes them)")
    w = _Writer()
    w.u32(len(dims))
    for label, size, stride in dims:
        w.string(label)
        w.u32(size)
        w.u32(stride)
    w.u32(data_offset)
    w.f64s(data)
    return w.bytes()


def diagnostic_status(level: int, name: str, message: str, hardware_id: str, values) -> bytes:
    """values: [(key, value)] of strings. The strings in one loop (a status has about 45), as _Writer.string
    writes each."""
    if len(values) > MAX_VALUES:
        raise CdrError(f"{len(values)} key values: more than {MAX_VALUES} (no reader takes them)")
    texts = [name, message, hardware_id]
    texts += [t for kv in values for t in kv]
    parts, n = [_HEADER, bytes([level])], 1
    pack = _U32["<"].pack
    for i, text in enumerate(texts):
        if i == 3:  # the values' count, between hardware_id and the first key
            pad = -n % 4
            parts.append(_PAD_U32[pad] + pack(len(values)))
            n += pad + 4
        b = text.encode()
        if b"\x00" in b:
            raise CdrError(f"string {text!r} holds a NUL")
        pad = -n % 4
        parts.append(_PAD_U32[pad] + pack(len(b) + 1) + b + b"\x00")
        n += pad + 5 + len(b)
    if len(texts) == 3:
        pad = -n % 4
        parts.append(_PAD_U32[pad] + pack(0))
    return b"".join(parts)


# ---- reading
class _Reader:
    __slots__ = ("buf", "off", "end", "e")

    def __init__(self, data):
        if not isinstance(data, bytes):
            try:
                data = bytes(data)
            except TypeError:
                raise CdrError(f"{type(data).__name__} is not bytes") from None
        kind = data[:2]
        if len(data) < 4 or kind not in (_LE, _BE):
            raise CdrError("no CDR encapsulation header")
        self.buf, self.off, self.end = data, 4, len(data)
        self.e = "<" if kind == _LE else ">"

    def _align(self, a):
        self.off += -(self.off - 4) % a

    def _need(self, n, what):
        if n < 0 or self.off + n > self.end:
            raise CdrError(f"message cut short in {what}")

    def u32(self, what="a count"):
        off = self.off
        off += -(off - 4) % 4   # _align(4) and _need(4) in line: the reader's most frequent step
        if off + 4 > self.end:
            raise CdrError(f"message cut short in {what}")
        self.off = off + 4
        return _U32[self.e].unpack_from(self.buf, off)[0]

    def stamp(self):
        self._align(4)
        self._need(8, "the stamp")
        sec, nanosec = _STAMP[self.e].unpack_from(self.buf, self.off)
        self.off += 8
        return Time(sec, nanosec)

    def string(self, what="a string"):
        n = self.u32(what)
        off, buf = self.off, self.buf
        if off + n > self.end:
            raise CdrError(f"message cut short in {what}")
        if n == 0 or buf[off + n - 1] != 0:
            raise CdrError(f"{what} is not NUL-terminated")
        raw = buf[off:off + n - 1]
        if b"\x00" in raw:
            raise CdrError(f"{what} holds a NUL")
        try:
            text = raw.decode()
        except UnicodeDecodeError:
            raise CdrError(f"{what} is not UTF-8") from None
        self.off = off + n
        return text

    def strings(self, what):
        self._align(4)
        start = self.off
        n = self.u32(what)
        if n > MAX_NAMES:
            raise CdrError(f"{n} in {what}: more than {MAX_NAMES}")
        known = _READ_BLOCKS.get(n)  # the bytes of the last such sequence read, and its strings
        if known is not None and self.buf[start:start + len(known[0])] == known[0]:
            self.off = start + len(known[0])
            return list(known[1])
        self._need(5 * n, what)  # each at least a length and its NUL
        out = [self.string(what) for _ in range(n)]
        if n <= 256 and self.off - start <= 1 << 16:  # a measurement's names; a peer's long ones are not kept
            if len(_READ_BLOCKS) >= 16:
                _READ_BLOCKS.clear()
            _READ_BLOCKS[n] = (self.buf[start:self.off], tuple(out))
        return out

    def f64s(self, what):
        n = self.u32(what)
        if n:
            self._align(8)
            self._need(8 * n, what)
        a = np.frombuffer(self.buf, _F64[self.e], n, self.off)
        self.off += 8 * n
        if self.e == "<":
            return a  # over the bytes: not writeable
        a = a.astype(float)
        a.flags.writeable = False  # as the little-endian array: a decoded message is read, not changed
        return a

    def done(self, msg):
        """(msg, the bytes after its last field)."""
        return msg, self.end - self.off


def checked(decoded, strict: bool):
    """The message of a (message, spare bytes) pair; with strict, CdrError for more than 3 spare bytes."""
    msg, spare = decoded
    if strict and spare > 3:  # up to 3 bytes pad a message to 4 (what rosbags allows)
        raise CdrError(f"{spare} bytes after the message's last field")
    return msg


# per count of strings, the last sequence read (bytes, strings): a measurement's names are the same every
# frame, and the same bytes read as the same strings
_READ_BLOCKS = {}


def header_spare(data):
    """(Header, bytes after its last field): decode_header without the strict check."""
    r = _Reader(data)
    return r.done(Header(r.stamp(), r.string("frame_id")))


def joint_state_spare(data):
    r = _Reader(data)
    head = Header(r.stamp(), r.string("frame_id"))
    return r.done(JointState(head, r.strings("name"), r.f64s("position"), r.f64s("velocity"), r.f64s("effort")))


def float64_multi_array_spare(data):
    r = _Reader(data)
    n = r.u32("layout.dim")
    if n > MAX_DIMS:
        raise CdrError(f"{n} dimensions: more than {MAX_DIMS}")
    r._need(13 * n, "layout.dim")  # each at least a label's length and NUL, then size and stride
    dims = []
    for _ in range(n):
        label = r.string("a dimension's label")
        r._align(4)
        r._need(8, "a dimension")
        size, stride = _SIZE_STRIDE[r.e].unpack_from(r.buf, r.off)
        r.off += 8
        dims.append(MultiArrayDimension(label, size, stride))
    offset = r.u32("layout.data_offset")
    return r.done(Float64MultiArray(MultiArrayLayout(dims, offset), r.f64s("data")))


def diagnostic_status_spare(data):
    """(DiagnosticStatus, bytes after its last field); its strings read in one loop, as _Reader.string reads each."""
    r = _Reader(data)
    r._need(1, "the level")
    buf, end, e = r.buf, r.end, r.e
    level = buf[r.off:r.off + 1]
    r.off += 1
    head = [r.string("name"), r.string("message"), r.string("hardware_id")]
    n = r.u32("values")
    if n > MAX_VALUES:
        raise CdrError(f"{n} key values: more than {MAX_VALUES}")
    r._need(10 * n, "values")  # each at least two lengths and two NULs
    off, unpack, texts = r.off, _U32[e].unpack_from, []
    for _ in range(2 * n):
        off += -(off - 4) % 4
        if off + 4 > end:
            raise CdrError("message cut short in a key value")
        size = unpack(buf, off)[0]
        off += 4
        if off + size > end:
            raise CdrError("message cut short in a key value")
        if size == 0 or buf[off + size - 1] != 0:
            raise CdrError("a key value is not NUL-terminated")
        raw = buf[off:off + size - 1]
        if b"\x00" in raw:
            raise CdrError("a key value holds a NUL")
        try:
            texts.append(raw.decode())
        except UnicodeDecodeError:
            raise CdrError("a key value is not UTF-8") from None
        off += size
    r.off = off
    it = iter(texts)
    return r.done(DiagnosticStatus(level, *head, tuple(map(KeyValue, it, it))))


def decode_header(data, strict: bool = False) -> Header:
    return checked(header_spare(data), strict)


def decode_joint_state(data, strict: bool = False) -> JointState:
    return checked(joint_state_spare(data), strict)


def decode_float64_multi_array(data, strict: bool = False) -> Float64MultiArray:
    return checked(float64_multi_array_spare(data), strict)


def decode_diagnostic_status(data, strict: bool = False) -> DiagnosticStatus:
    return checked(diagnostic_status_spare(data), strict)
