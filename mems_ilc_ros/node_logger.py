"""NodeLogger: rclpy's logger of a node with the caller read from the frame.

This module holds the logger alone: rclpy passes over its file when it looks for a caller (its list of
internal files), so that a filtered call, which takes rclpy's path, names the same caller as an
unfiltered one; no other function may live here, or rclpy would name its callers instead.
"""
from __future__ import annotations

import os
import sys

from rclpy.impl import rcutils_logger
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.impl.logging_severity import LoggingSeverity

_internal: dict[str, bool] = {}   # code file -> is it one rclpy passes over (for _internal_callers' length)
_internal_for = [0]


def _is_internal(filename: str) -> bool:
    """rclpy's test in _find_caller (any of its internal files in the real path), cached per file."""
    callers = rcutils_logger._internal_callers
    if rcutils_logger._populate_internal_callers:  # as rclpy fills the list at its first lookup
        import rclpy.logging
        callers.extend([os.path.realpath(rcutils_logger.__file__), os.path.realpath(rclpy.logging.__file__)])
        rcutils_logger._populate_internal_callers = False
    if _internal_for[0] != len(callers):  # a file added since (a third party's): look again
        _internal.clear()
        _internal_for[0] = len(callers)
    hit = _internal.get(filename)
    if hit is None:
        path = os.path.realpath(filename)
        hit = _internal[filename] = any(f in path for f in callers)
    return hit


class NodeLogger(rcutils_logger.RcutilsLogger):
    """rclpy's logger of a node, the same lines to the same places (console, /rosout, log file), with
    the caller read from the frame. rclpy finds its caller through inspect.getframeinfo, whose module
    lookup takes the real path of every module loaded since its last call: 33 ms for a node's first
    line (0.03-0.3 s for the `stopping` line of a node whose parent was killed), 0.4 ms each after.
    A call with rclpy's filters (throttle_duration_sec, once, skip_first) goes through rclpy's own."""

    def log(self, message, severity, **kwargs):
        if kwargs:
            return super().log(message, severity, **kwargs)
        severity = LoggingSeverity(severity)
        if not self.is_enabled_for(severity):
            return False
        frame = sys._getframe(1)
        while _is_internal(frame.f_code.co_filename):  # info() -> log(): the caller of info(), as rclpy's
            frame = frame.f_back
        _rclpy.rclpy_logging_rcutils_log(severity, self.name, message, frame.f_code.co_name,
                                         os.path.abspath(frame.f_code.co_filename), frame.f_lineno)
        return True

    def get_child(self, name):
        """rclpy's child logger (its /rosout sublogger included), logging as this one does."""
        child = super().get_child(name)
        child.__class__ = NodeLogger  # no state of its own: the same object under this class
        return child


# rclpy's own lookup (the filtered calls) passes over this file as over its own (the list it keeps for that)
rcutils_logger._internal_callers.append(os.path.realpath(__file__))
