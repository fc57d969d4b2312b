"""rosbags' YAML on libyaml, about 10x faster than its ruamel.yaml.

rosbags makes a new ruamel.yaml ``YAML(typ='safe')`` for every connection a writer adds (the QoS
profiles of a channel, about 2 ms each: a recorder adds 18 inside its first trial) and for the
metadata it writes at close and reads at open. Within :func:`libyaml_in_rosbags` it gets
:class:`LibYAML` instead: PyYAML's libyaml loader and dumper with ruamel's safe defaults (sorted
keys). For what rosbags writes and reads here (ASCII names, integers, booleans, type hashes) that is
ruamel's text and ruamel's documents, and the recorder's bags come out byte for byte the same
(tested). It is not ruamel in general: floats, non-ASCII text and YAML 1.1 words such as ``yes`` are
written or read otherwise, so it stays confined to rosbags' own calls.
"""
from __future__ import annotations

import importlib
import threading
from contextlib import contextmanager

import yaml
from ruamel.yaml.error import YAMLError

LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)

# the rosbags modules that call YAML(typ='safe')
_MODULES = ("rosbags.rosbag2.writer", "rosbags.rosbag2.reader", "rosbags.rosbag2.metadata")


class LibYAML:
    """ruamel.yaml's ``YAML(typ='safe')`` as rosbags uses it: ``load(text)``, ``dump(data, stream)`` and
    ``default_flow_style``; a parse error is ruamel's YAMLError, which rosbags catches."""

    def __init__(self, typ: str = "safe"):
        if typ != "safe":
            raise ValueError(f"LibYAML stands in for YAML(typ='safe') only, not typ={typ!r}")
        self.default_flow_style = None   # ruamel's default for typ='safe'

    def load(self, text):
        try:
            return yaml.load(text, Loader=LOADER)
        except yaml.YAMLError as exc:
            raise YAMLError(str(exc)) from None

    def dump(self, data, stream):
        stream.write(yaml.dump(data, Dumper=DUMPER, sort_keys=True, default_flow_style=self.default_flow_style))


_LOCK = threading.Lock()
_IN_USE = {"depth": 0, "before": None}


@contextmanager
def libyaml_in_rosbags():
    """rosbags' readers and writers use LibYAML while any such block runs (nested, or in several threads:
    ruamel's YAML comes back when the last one ends)."""
    mods = [importlib.import_module(m) for m in _MODULES]
    with _LOCK:
        if _IN_USE["depth"] == 0:
            _IN_USE["before"] = [m.YAML for m in mods]
            for m in mods:
                m.YAML = LibYAML
        _IN_USE["depth"] += 1
    try:
        yield
    finally:
        with _LOCK:
            _IN_USE["depth"] -= 1
            if _IN_USE["depth"] == 0:
                for m, b in zip(mods, _IN_USE["before"]):
                    m.YAML = b
