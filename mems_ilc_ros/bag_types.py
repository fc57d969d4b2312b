"""The graph's message types for rosbags, parsed from the installed definitions.

rosbags' ROS2_JAZZY typestore imports a module per ROS distribution back to Dashing, each building
hundreds of dataclasses: about 0.1 s, once in the recorder's start (before trial 1) and once more
when the run reads its bag back. The recorder needs only the types it records: parsed from the
``share/<package>/msg/<Type>.msg`` files that came with the message packages (the definitions the
publishers use), with the types they nest, they give the same message definitions and RIHS01 hashes
as the ROS2_JAZZY store (tested), in a few ms a type. Where a definition file is not found or does
not parse, the ROS2_JAZZY store is used.
"""
from __future__ import annotations

import os
import sys
from functools import lru_cache

from rosbags.typesys import Stores, get_typestore, get_types_from_msg
from rosbags.typesys.store import Typestore


def _prefixes() -> list:
    """Where the message packages are installed: AMENT_PREFIX_PATH (a sourced ROS), else this Python's prefix."""
    return [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p] + [sys.prefix]


def _definition(msgtype: str) -> str | None:
    pkg, kind, name = msgtype.split("/")
    for prefix in _prefixes():
        path = os.path.join(prefix, "share", pkg, kind, name + ".msg")
        if os.path.isfile(path):
            with open(path, encoding="utf-8") as fh:
                return fh.read()
    return None


def _nested(fielddef) -> list:
    """The message type names a field of a parsed definition refers to (arrays and sequences too)."""
    nodetype, desc = fielddef
    if nodetype.name == "NAME":
        return [desc]
    if nodetype.name in ("ARRAY", "SEQUENCE"):
        return _nested(desc[0])
    return []


@lru_cache(maxsize=8)
def store_of(msgtypes: tuple) -> Typestore:
    """A typestore holding msgtypes ('pkg/msg/Name') and every type they nest; the ROS2_JAZZY store when
    a definition file is missing or does not parse. One per process and tuple of types: a Typestore is
    only read here."""
    store = get_typestore(Stores.EMPTY)
    todo = list(msgtypes)
    while todo:
        name = todo.pop()
        if name in store.fielddefs:
            continue
        text = _definition(name)
        try:
            store.register(get_types_from_msg(text, name))
        except Exception:  # noqa: BLE001 - no file (text None) or one rosbags cannot parse: its own store
            return get_typestore(Stores.ROS2_JAZZY)
        todo += [t for _field, fd in store.fielddefs[name][1] for t in _nested(fd) if t not in store.fielddefs]
    return store
