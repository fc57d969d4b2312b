"""/diagnostics and the plot streams: what a stock ROS 2 tool reads from the graph.

Every node publishes a diagnostic_msgs/DiagnosticArray on /diagnostics (absolute, as
diagnostic_updater does) with one DiagnosticStatus named 'mems_ilc_ros: <node>' (<ns>/<node> in a
namespace, whose name is also in hardware_id 'mems_ilc_ros/<ns>'): about once a
second, and on each state change (each status the node already publishes on its own topic): at
once if its level differs from the last one sent or the last went out MIN_GAP_S ago or more; else
the state goes out at the next beat of a MIN_GAP_S timer, as it then is (a run as fast as it goes
changes state tens of times a second), and a node being destroyed sends what it holds back first.
Its key values are numbers (as text, the way DiagnosticStatus carries them): the trial, the figures
of the last trial, beta, frames used, and the refused_* counts the node keeps.

The values sent by the 1 s timer and after the match events of its endpoints (on the EventsExecutor
one message for the events queued together) also hold the node's match report (wire.match_counts):
the readers each of its writers has matched, the writers each reader has; mems-ilc starts a run
once every endpoint of its nodes has matched its counterparts.

The plot streams (plot/*, parameter publish_plot_streams, off by default) carry a series one
sensor_msgs/JointState per sample, stamped with the sample's sim time (wire.plot_samples).
"""
from __future__ import annotations

import time
from collections import Counter, deque

import numpy as np
from rclpy.clock import Clock, ClockType

from . import wire

PERIOD_S = 1.0
MIN_GAP_S = 0.2  # an update of the same level publishes at once unless the last message is younger than this


class Diagnostics:
    """A node's /diagnostics: the latest level, message and values of its status, published on a 1 s
    wall-time timer and on each update. extra() gives values read at each publish (counters)."""

    def __init__(self, node, extra=None, period_s: float = PERIOD_S):
        self.node = node
        self.extra = extra
        self.level, self.message, self.values = wire.OK, "running", {}
        ns = node.get_namespace().strip("/")
        self.hardware_id = "mems_ilc_ros" + (f"/{ns}" if ns else "")
        self.pub = wire.publisher(node, "/diagnostics")
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        node.create_timer(period_s, self.publish_matched, clock=steady)
        node._on_matched = self._matched  # wire.match_events: an endpoint (un)matched a peer
        self._match_due = False  # a match report is to go out once the events queued before it have run
        self._closed = False     # close(): the node is being destroyed
        self._last = -float("inf")  # time.monotonic() of the last message
        self._level_sent = None       # and its level
        self._held = False            # a state change not sent yet
        # free-running, not reset per change: resetting timers often delayed the EventsExecutor's others
        node.create_timer(MIN_GAP_S, self.flush, clock=steady)

    def update(self, level=None, message=None, values=None, publish=True):
        if level is not None:
            self.level = level if isinstance(level, int) else level[0]
        if message is not None:
            self.message = message
        if values:
            self.values.update(values)
        if publish:
            # a change of level (a warning, an error, their end) goes out at once, whatever came just before
            if self.level != self._level_sent or time.monotonic() - self._last >= MIN_GAP_S:
                self.publish()
            else:
                self._held = True        # the state as it is at the timer's next beat

    def flush(self):
        """Publish a state held back, if any (the timer's beat, and before the node is destroyed)."""
        if self._held:
            self.publish()

    def close(self):
        """Before the node is destroyed: what is held back goes out, and a match report still due (its
        task may run after the node is gone) is dropped."""
        self.flush()
        self._closed = True

    def snapshot(self) -> dict:
        values = dict(self.values)
        refused = getattr(self.node, "refused", None)
        if self.extra is not None:
            values.update(self.extra())
        if isinstance(refused, Counter) or self.extra is not None and "refused_total" in values:
            values.update({f"refused_{k}": v for k, v in (refused or {}).items()})
            values["refused_total"] = sum(int(v) for k, v in values.items() if k.startswith("refused_")
                                          and k != "refused_total" and isinstance(v, (int, np.integer)))
        return values

    def publish(self, matched: bool = False):
        """With matched, the values carry the node's match report (wire.match_counts): sent by the 1 s
        timer and after match events (their task, or at once before the node spins)."""
        if not self.node.context.ok():
            return
        # the node's name with its namespace (one /diagnostics for every namespace): 'lab1/stage_node'
        name = self.node.get_fully_qualified_name().lstrip("/")
        values = self.snapshot()
        if matched:
            values.update(wire.match_counts(self.node))
            self._match_due = False
        self._last, self._level_sent, self._held = time.monotonic(), self.level, False
        self.pub.publish(wire.diagnostics_msg(name, self.level, self.message, values,
                                              self.node.get_clock().now().nanoseconds, self.hardware_id))

    def publish_matched(self):
        self.publish(matched=True)

    def _matched(self):
        """A match event: the report goes out as a task of the node's executor. The EventsExecutor runs it
        after the events already queued, so a node's ~20 endpoints matching at its start make one report,
        not 20 (each ~0.2 ms, and the start of a run waited for them); rclpy's SingleThreadedExecutor (a
        node's own process) runs it at its next spin, often between two events. Not spinning yet: at once."""
        if self._match_due or self._closed:
            return
        executor = self.node.executor
        if executor is None:
            return self.publish_matched()
        # cleared by any match report (the task's or the 1 s timer's): a task lost with its executor (shut
        # down, or the node moved to another) holds the next events' report back until that beat at most
        self._match_due = True
        executor.create_task(self._report_due)

    def _report_due(self):
        if self._match_due and not self._closed:
            self.publish_matched()


class _Watched:
    """A publisher of DiagnosticStatus whose every message also updates the node's /diagnostics."""

    def __init__(self, pub, diag: Diagnostics, state: bool):
        self._pub, self._diag, self._state = pub, diag, state

    def publish(self, msg):
        self._pub.publish(msg)
        msg = wire.status_of(msg)  # bytes (wire.status_msg raw): the decode kept for it, made from what it wrote
        values = wire.status_values(msg)
        if self._state:
            self._diag.update(wire.level_of(msg), msg.message, values)
        else:  # results (ilc/metrics): their values, the state stays
            self._diag.update(values=values)

    def __getattr__(self, name):
        return getattr(self._pub, name)


def of(node, extra=None) -> Diagnostics:
    """node's Diagnostics (made on first use)."""
    diag = getattr(node, "_diagnostics", None)
    if diag is None:
        diag = node._diagnostics = Diagnostics(node, extra)
    elif extra is not None:
        diag.extra = extra
    return diag


def watch(node, pub, state: bool = True, extra=None):
    """pub (a DiagnosticStatus publisher of node), each message of which also goes to /diagnostics:
    its level and message (state=True) and its numeric values."""
    return _Watched(pub, of(node, extra), state)


class PlotStreams:
    """A node's plot/* publishers; each publish is a no-op unless publish_plot_streams is on.

    A trial's series goes out in slices of at most SLICE messages per DRAIN_S of wall time: a burst
    of thousands of messages overflows the DDS transport's queues (Fast DDS's shared-memory port
    holds 512) and the reliable protocol takes seconds to repair it."""

    SLICE = 100
    DRAIN_S = 0.01

    def __init__(self, node, *names):
        self.node = node
        self.pubs = {name: wire.publisher(node, name) for name in names}
        self._trials = set()  # (run, trial) whose reference went out
        self._queue = deque()
        self._timer = node.create_timer(self.DRAIN_S, self._drain, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._timer.cancel()

    @property
    def on(self) -> bool:
        return bool(self.node.p.get("publish_plot_streams", False))

    @property
    def pending(self) -> int:
        return len(self._queue)

    def publish(self, name: str, t_ns, values_um):
        """values_um (n, m) at the sim times t_ns (m,): m messages, positions in metres."""
        if not self.on:
            return 0
        pub = self.pubs[name]
        msgs = wire.plot_samples(t_ns, np.asarray(values_um, dtype=float) * wire.UM)
        self._queue.extend((pub, m) for m in msgs)
        self._drain()
        return len(msgs)

    def _drain(self):
        for _ in range(min(self.SLICE, len(self._queue))):
            pub, msg = self._queue.popleft()
            pub.publish(msg)
        if self._queue:
            if self._timer.is_canceled():
                self._timer.reset()
        elif not self._timer.is_canceled():
            self._timer.cancel()

    def series(self, name: str, t0_ns: int, rate_hz: float, values_um, start: int = 0):
        """A series sampled at rate_hz from sample `start` of a trial whose sample 0 is at t0_ns."""
        if not self.on:
            return 0
        values_um = np.atleast_2d(values_um)
        k = np.arange(start, start + values_um.shape[1])
        return self.publish(name, t0_ns + np.round(k * 1e9 / rate_hz).astype(np.int64), values_um)

    def trial_reference(self, key, reference_um, p: dict):
        """The reference of trial key once per (run, trial), on the stage's sim-time grid of that trial."""
        if not self.on or (key.run, key.trial) in self._trials:
            return 0
        from .stage_node import trial_t0_ns
        self._trials.add((key.run, key.trial))
        return self.series("plot/reference", trial_t0_ns(key.trial, p["duration_s"]), p["control_rate_hz"],
                           reference_um)
