"""The run's key: only the run's own nodes can put a message on the graph that another node acts on.

A run has one key, 32 random bytes, in a file only its user can read (mode 0600, owned by the user).
Every message a node of the run publishes carries a tag, HMAC-SHA256 (truncated to 128 bits) over
the message's identity text (its meta) and its payload bytes; a receiver holding the key refuses a
message whose tag is missing or wrong. A peer on the ROS domain that cannot read the file can
neither make a tag nor change a tagged message. A tagged message replayed unchanged names a trial
that has been played already (the stage plays each (run, trial, attempt) once) and a new run has a
new key, so a replay is refused or ignored too.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from functools import lru_cache

KEY_BYTES = 32
TAG_HEX = 32  # characters of the tag: 128 bits


class AuthError(ValueError):
    """A key file that cannot be used, or a message whose tag is missing or wrong."""


def create_key_file(path: str) -> str:
    """A new random key at path, readable by the user alone; an existing file is refused."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(secrets.token_hex(KEY_BYTES) + "\n")
    return path


def load_key(path: str) -> bytes:
    """The key in path; AuthError (with the reason) unless it is a regular file of the user's that
    nobody else can read or write, holding 64 hex digits."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise AuthError(f"key file {path}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise AuthError(f"key file {path} is not a regular file")
    if st.st_uid != os.geteuid():
        raise AuthError(f"key file {path} belongs to uid {st.st_uid}, not to this user ({os.geteuid()})")
    if st.st_mode & 0o077:
        raise AuthError(f"key file {path} has mode {stat.S_IMODE(st.st_mode):o}: others may read it "
                        "(chmod 600 it, or make a new one with `mems-ilc key`)")
    with open(path) as fh:
        text = fh.read().strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise AuthError(f"key file {path} does not hold {2 * KEY_BYTES} hex digits")
    return key


@lru_cache(maxsize=4)
def _pads(key: bytes):
    """SHA-256 states after the key's inner and outer pads (RFC 2104): an HMAC of a message is then two
    copies and the message, a third of the time hmac.new's set-up takes for one (messages are small)."""
    block = key.ljust(64, b"\0") if len(key) <= 64 else hashlib.sha256(key).digest().ljust(64, b"\0")
    return (hashlib.sha256(bytes(b ^ 0x36 for b in block)), hashlib.sha256(bytes(b ^ 0x5C for b in block)))


def _digest(key: bytes, parts) -> str:
    """HMAC-SHA256(key, the parts each after its length) in hex, truncated."""
    inner, outer = _pads(bytes(key))
    h = inner.copy()
    for part in parts:
        if isinstance(part, str):
            part = part.encode()
        h.update(len(part).to_bytes(8, "little"))  # length-prefixed: no two part lists hash alike
        h.update(part)
    o = outer.copy()
    o.update(h.digest())
    return o.hexdigest()[:TAG_HEX]


def tag(key: bytes, *parts) -> str:
    """The tag of a message made of parts (str or bytes-like)."""
    return _digest(key, parts)


def verify(key: bytes, tag_hex: str | None, *parts) -> bool:
    """True when tag_hex is the tag of parts under key (constant-time compare)."""
    if not tag_hex or len(tag_hex) != TAG_HEX or not tag_hex.isascii():  # compare_digest takes ASCII text only
        return False
    return hmac.compare_digest(_digest(key, parts), tag_hex)
