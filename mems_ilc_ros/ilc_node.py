"""ilc_node: holds the experiment and learns the next trial's feedforward (eq. 5).

A thin shell over the ROS-free trial cycle (core/trial_cycle.py): each message, service call and
timer tick becomes an event of the cycle, and the node carries out the actions it returns. It
publishes each trial's feedforward on ilc/feedforward (reliable, transient-local: a late
subscriber still gets it), per-trial metrics on ilc/metrics and its state on ilc/status.
Services (std_srvs/Trigger): ilc/start begins or continues the experiment, ilc/reset ends the run
(the next start is a new run). With the run's key every message it acts on must carry the run's
tag: anything else is counted (refused_* in ilc/status and the metrics) and never used.
"""
from __future__ import annotations

import time

from rclpy.clock import Clock, ClockType
from std_srvs.srv import Trigger

from . import diagnostics, wire
from .core import trial_cycle as tc
from .core.state_file import StateFile
from .node_common import ExperimentNode, run_node
from .process_exit import exit_process


class IlcNode(ExperimentNode):
    schema_name = "ilc_node"

    def __init__(self, **kwargs):
        super().__init__("ilc_node", **kwargs)
        self.cycle = tc.TrialCycle(self.p, warn=self.get_logger().warn)
        self.get_logger().info(self.cycle.learner.bound.text())
        self.state_file = StateFile(self.p["state_file"]) if self.p["state_file"] else None
        self.pub = {name: wire.publisher(self, name) for name in
                    ("ilc/feedforward", "ilc/metrics", "ilc/status", "ilc/reference")}
        self.pub["ilc/status"] = diagnostics.watch(self, self.pub["ilc/status"], extra=lambda: {
            "refused_total": 0, **{f"refused_{k}": v for k, v in self.cycle.counts.items()}})
        self.pub["ilc/metrics"] = diagnostics.watch(self, self.pub["ilc/metrics"], state=False)
        self.plots = diagnostics.PlotStreams(self, "plot/reference")
        self.subs = {}
        self.graph_matched = False  # a tagged start said the whole graph had matched (see _command)
        for name, decode in (("stage/ground_truth", self._truth), ("stage/applied_voltage", self._applied),
                             ("camera/measurement", self._frame), ("estimator/estimate", self._estimate),
                             ("estimator/beta", self._beta), ("stage/trial_done", self._done),
                             ("stage/status", self._stage_status), ("trial_recorder/status", self._recorder),
                             ("camera/status", self._camera_status)):
            self.subs[name] = wire.subscribe(self, name, self._handler(name, decode))
        self.create_service(Trigger, "ilc/start", self._service(tc.Start))
        self.create_service(Trigger, "ilc/reset", self._service(tc.Reset))
        wire.subscribe(self, "ilc/command", self._handler("ilc/command", self._command))
        self.create_timer(0.05, self._tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        if self.state_file is not None and self.state_file.exists():
            self._do(self.cycle.resume(self.state_file.load(), time.monotonic()))
        else:
            self._do([tc.Status(tc.OK, "idle", {"state": "idle", "phase": "idle", "run": 0, "trial": 0,
                                                "trials": self.p["trials"], "done_trials": 0})])

    # ---- parameters: checked by the cycle, applied after they are set
    def validate_params(self, values):
        return self.cycle.check_params(values)

    def params_changed(self):
        self.cycle.apply_params(self.p)

    # ---- messages in: each decoded into one event of the cycle
    def _handler(self, topic, decode):
        def on_message(msg):
            try:
                event = decode(msg, time.monotonic())
            except wire.AuthFailure:
                event = tc.Forged(time.monotonic(), topic, "tag")
            except (wire.WireError, KeyError, ValueError) as exc:
                self.get_logger().debug(f"{topic}: dropped: {exc}")
                event = tc.Forged(time.monotonic(), topic, "malformed")
            if event is not None:
                self._do(self.cycle.handle(event))
        return on_message

    def malformed_status(self, topic):
        """wire.subscribe: bytes on a status topic that are no status, counted as a malformed message is."""
        self._do(self.cycle.handle(tc.Forged(time.monotonic(), topic, "malformed")))

    def _truth(self, msg, now):
        meta, x = wire.parse_series(msg, wire.UM, key=self.key)
        return tc.Truth(now, wire.trial_key(meta), wire.meta_int(meta, "start"), x)

    def _applied(self, msg, now):
        meta, u = wire.parse_series(msg, key=self.key)
        return tc.Applied(now, wire.trial_key(meta), wire.meta_int(meta, "start"), u)

    def _frame(self, msg, now):
        meta, _t, x, score = wire.parse_measurement(msg, key=self.key)
        return tc.Frame(now, wire.trial_key(meta), wire.meta_int(meta, "frame"), x, score)

    def _estimate(self, msg, now):
        meta, x = wire.parse_series(msg, wire.UM, key=self.key)
        return tc.Estimate(now, wire.trial_key(meta), x)

    def _beta(self, msg, now):
        meta, beta, correction, clamped = wire.parse_beta(msg, key=self.key)
        return tc.Beta(now, wire.trial_key(meta), beta, correction, clamped)

    def _done(self, msg, now):
        v = wire.status_values(msg, key=self.key)
        return tc.TrialDone(now, wire.trial_key(v), v.get("boot"), int(v.get("clipped", 0)))

    def _stage_status(self, msg, now):
        v = wire.status_values(msg, key=self.key)
        key = wire.trial_key(v) if "run" in v and "trial" in v else None
        limits = (float(v["v_min_v"]), float(v["v_max_v"])) if "v_max_v" in v else None
        return tc.StageStatus(now, v.get("boot"), v.get("state", ""), key, limits, v.get("refused", ""))

    CAMERA_COUNTS = ("pair_frames_unpaired", "pair_frames_doubled", "pair_triggers_without_frame", "refused_encoding")

    def _camera_status(self, msg, now):
        """The camera's frames it could not pair or decode, cumulative: refused_camera_* of the metrics."""
        v = wire.status_values(msg, key=self.key)
        for name in self.CAMERA_COUNTS:
            if int(v.get(name, 0)):
                self.cycle.counts["camera_" + name.split("_", 1)[1]] = int(v[name])
        return None

    def _recorder(self, msg, now):
        v = wire.status_values(msg, key=self.key)
        if "boot" not in v:
            return None
        recorded = wire.parse_keys(v.get("complete", "")) | wire.parse_keys(v.get("recorded", ""))
        return tc.RecorderStatus(now, v["boot"], recorded, wire.parse_keys(v.get("incomplete", "")))

    def _service(self, event_cls):
        def call(_req, resp):
            if self.p["commands_need_tag"]:  # a mems-ilc run: start and reset come tagged, on ilc/command
                self._do(self.cycle.handle(tc.Forged(time.monotonic(), "service_call", "tag")))
                resp.success, resp.message = False, ("this run takes ilc/start and ilc/reset only as tagged "
                                                     "ilc/command messages (commands_need_tag)")
                return resp
            for action in self._do(self.cycle.handle(event_cls(time.monotonic()))):
                resp.success, resp.message = action.success, action.message
            return resp
        return call

    def _command(self, msg, now):
        """A tagged command of the run's driver: the cycle's answer goes out on ilc/status (reply = seq)."""
        v = wire.status_values(msg, key=self.key)
        if v["command"] == "start":
            # this start's driver saw every endpoint of the graph matched (graph.Driver); a later start says anew
            self.graph_matched = v.get("matched") == "1"
        event = {"start": tc.Start, "reset": tc.Reset}[v["command"]](now)
        for reply in self._do(self.cycle.handle(event)):
            self.pub["ilc/status"].publish(wire.status_msg("ilc_node", wire.OK if reply.success else wire.WARN,
                                                           reply.message, {"reply": v["seq"],
                                                                           "success": int(reply.success)},
                                                           key=self.key, raw=True))
        return None

    def _tick(self):
        self._do(self.cycle.handle(tc.Tick(time.monotonic(), self._connected(),
                                           self.count_publishers("trial_recorder/status") > 0)))

    def _connected(self) -> bool:
        """Its readers of what a trial needs have matched a writer, and its feedforward a reader (matched at
        this end: the graph can show an endpoint before it has matched)."""
        needed = ["camera/measurement", "stage/ground_truth", "stage/trial_done", "stage/applied_voltage"]
        if self.cycle.learner.mode == "estimator":
            needed.append("estimator/estimate")
        return all(self.subs[t].get_publisher_count() > 0 for t in needed) and \
            self.pub["ilc/feedforward"].get_subscription_count() > 0

    # ---- actions out
    def _do(self, actions) -> list:
        """Carry out the cycle's actions in order; returns the service replies among them."""
        replies = []
        for a in actions:
            if isinstance(a, tc.Send):
                meta = {"run": a.key.run, "trial": a.key.trial, "attempt": a.key.attempt, "t0_ns": 0,
                        "rate_hz": self.p["control_rate_hz"], "start": 0}
                if self.graph_matched and (a.key.trial, a.key.attempt) == (1, 1):
                    meta["matched"] = 1  # stage_node need not wait again for the readers of trial 1
                if a.beta_prior is not None:  # the estimator restarts from it after a crash
                    meta["beta_prior"] = ",".join(repr(float(b)) for b in a.beta_prior)
                self.pub["ilc/feedforward"].publish(wire.series_msg(meta, a.u, key=self.key, raw=True))
                self.plots.trial_reference(a.key, self.cycle.learner.reference, self.p)
            elif isinstance(a, tc.PublishMetrics):
                self.pub["ilc/metrics"].publish(wire.metrics_msg(a.run, a.summary, a.used, key=self.key, raw=True))
            elif isinstance(a, tc.PublishReference):
                self._publish_reference(a)
            elif isinstance(a, tc.Status):
                self.pub["ilc/status"].publish(wire.status_msg("ilc_node", a.level, a.text, a.values, key=self.key,
                                                                           raw=True))
            elif isinstance(a, tc.SaveState) and self.state_file is not None:
                self.state_file.save(a.state)
            elif isinstance(a, tc.Log):
                self._log(a)
            elif isinstance(a, tc.Reply):
                replies.append(a)
        return replies

    def _log(self, a: tc.Log):
        # one call site per severity: rclpy's logger refuses a call site whose severity changes
        if a.level >= tc.ERROR:
            self.get_logger().error(a.text)
        elif a.level == tc.WARN:
            self.get_logger().warn(a.text)
        else:
            self.get_logger().info(a.text)

    def _publish_reference(self, a: tc.PublishReference):
        """The run's reference r(k), metres at f_i, with the rates a report needs to rescore the run."""
        meta = {"run": a.run, "rate_hz": self.p["control_rate_hz"], "camera_rate_hz": self.p["camera_rate_hz"],
                "truth_rate_hz": self.p["ground_truth_rate_hz"], "start": 0, "experiment": self.p["experiment"] or "-",
                "mode": self.cycle.learner.mode}
        self.pub["ilc/reference"].publish(wire.series_msg(meta, a.reference, wire.UM, key=self.key, raw=True))


def main(args=None):
    """The node's process (its console script): run_node, then exit_process with its code."""
    exit_process(run_node(IlcNode, args))


if __name__ == "__main__":
    main()
