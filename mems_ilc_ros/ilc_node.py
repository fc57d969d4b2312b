"""ilc_node: holds the experiment and learns the next trial's feedforward (eq. 5).

Publishes each trial's feedforward on ilc/feedforward (reliable, transient-local: a late
subscriber still gets it), waits for the trial's data (frames, ground truth and, in estimator
mode, the estimate and beta), scores it, learns, and publishes the next one. Services
(std_srvs/Trigger): ilc/start begins or continues the experiment, ilc/reset starts over.
Per-trial metrics go to ilc/metrics, the node's state to ilc/status.
"""
from __future__ import annotations

import json
import os
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from . import wire
from .assembly import AssemblyError, TrialBuffer
from .core.experiment import METRIC_KEYS, Learner, TrialRecord
from .core.ilc import ConvergenceError
from .node_common import ExperimentNode, run_node
from .recording import parse_keys, record_counts


def metrics_msg(run: int, summary: dict, record: dict | None = None) -> DiagnosticStatus:
    """A trial's summary (um) as SI key/values: <metric>_m, beta, and s<i>/<metric>_m per stage.

    record: what the trial's learning used (recording.record_counts), for the recorder's ledger."""
    values = {"run": run, "trial": summary["trial"], "attempts": summary["attempts"], "learning": summary["learning"],
              "interlock_clipped": summary["interlock_clipped"], **(record or {})}

    def put(prefix, d):
        for key in METRIC_KEYS:
            v = d[key]
            values[prefix + key[:-3] + "_m"] = "none" if v is None else float(v) * wire.UM
        values[prefix + "beta"] = "none" if d["beta"] is None else float(d["beta"])

    put("", summary)
    for i, st in enumerate(summary.get("stages", [])):
        put(f"s{i}/", st)
    return wire.status_msg("ilc_node", wire.OK, f"trial {summary['trial']}", values)


def summary_from_metrics(msg: DiagnosticStatus) -> dict:
    """The inverse of metrics_msg: a trial summary in um, as summary.json holds it."""
    v = wire.status_values(msg)

    def get(prefix):
        out = {}
        for key in METRIC_KEYS:
            raw = v[prefix + key[:-3] + "_m"]
            out[key] = None if raw == "none" else float(raw) / wire.UM
        out["beta"] = None if v[prefix + "beta"] == "none" else float(v[prefix + "beta"])
        return out

    out = {"trial": int(v["trial"]), "attempts": int(v["attempts"]), "learning": v["learning"],
           "interlock_clipped": int(v["interlock_clipped"])}
    out.update(get(""))
    stages = []
    while f"s{len(stages)}/beta" in v:
        stages.append(get(f"s{len(stages)}/"))
    if stages:
        out["stages"] = stages
    return out


STATE_VERSION = 3  # 2: the learner's guard state per stage; 3: what a pending trial's learning used


class IlcNode(ExperimentNode):
    schema_name = "ilc_node"

    def __init__(self, **kwargs):
        super().__init__("ilc_node", **kwargs)
        self.learner = Learner.from_params(self.p, warn=self.get_logger().warn)
        self.get_logger().info(self.learner.bound.text())
        self.pub_ff = self.create_publisher(Float64MultiArray, "ilc/feedforward", wire.LATCHED_QOS)
        self.pub_metrics = self.create_publisher(DiagnosticStatus, "ilc/metrics", wire.RESULTS_QOS)
        self.pub_status = self.create_publisher(DiagnosticStatus, "ilc/status", wire.STATUS_QOS)
        self.pub_ref = self.create_publisher(Float64MultiArray, "ilc/reference", wire.LATCHED_QOS)
        self.create_subscription(Float64MultiArray, "stage/ground_truth", self._on_truth, wire.STREAM_QOS)
        self.create_subscription(JointState, "camera/measurement", self._on_measurement, wire.STREAM_QOS)
        self.create_subscription(Float64MultiArray, "estimator/estimate", self._on_estimate, wire.STREAM_QOS)
        self.create_subscription(Float64MultiArray, "estimator/beta", self._on_beta, wire.STREAM_QOS)
        self.create_subscription(DiagnosticStatus, "stage/trial_done", self._on_done, wire.STREAM_QOS)
        self.create_subscription(DiagnosticStatus, "stage/status", self._on_stage_status, wire.STATUS_QOS)
        self.create_subscription(DiagnosticStatus, "trial_recorder/status", self._on_recorder, wire.STATUS_QOS)
        self.create_service(Trigger, "ilc/start", self._srv_start)
        self.create_service(Trigger, "ilc/reset", self._srv_reset)
        self.create_timer(0.05, self._check, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.run = 0
        self.state = "idle"
        self.stage_boot = None
        self.beta_last = None
        self._resume_pending = None
        # the trial recorder, once seen: its start (boot), the trials it has confirmed, and the
        # learnt trial that waits for its confirmation before it counts
        self.recorder_boot = None
        self.recorded = set()
        self.awaiting = None
        self._clear()
        if self.p["state_file"] and os.path.exists(self.p["state_file"]):
            self._resume()
        else:
            self._status(wire.OK, "idle")

    # ---- state kept across a crash
    def _save_state(self, pending_metrics=None, pending_record=None):
        path = self.p["state_file"]
        if not path:
            return
        state = {"version": STATE_VERSION, "run": self.run, "state": self.state, "trial": self.trial,
                 "attempt": self.attempt, "u": None if self.u is None else self.u.tolist(), "records": len(self.records),
                 "pending_metrics": pending_metrics, "pending_record": pending_record,
                 "beta_last": None if self.beta_last is None else self.beta_last.tolist(),
                 "learner": self.learner.state()}
        tmp = f"{path}.tmp"
        with open(tmp, "w") as fh:
            json.dump(state, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)  # atomic: a crash leaves the old state or the new one, never half of one

    def _resume(self):
        with open(self.p["state_file"]) as fh:
            st = json.load(fh)
        if st.get("version") != STATE_VERSION:
            raise ValueError(f"state file {self.p['state_file']} has version {st.get('version')}, this ilc_node "
                             f"reads version {STATE_VERSION}: move it away to start afresh")
        self.run = st["run"]
        self.learner.restore(st["learner"])
        self.records = [None] * st["records"]
        self.beta_last = None if st["beta_last"] is None else np.array(st["beta_last"])
        u = None if st["u"] is None else np.array(st["u"])
        if st["pending_metrics"] is not None:  # published or not before the crash: publish (again)
            self.pub_metrics.publish(metrics_msg(self.run, st["pending_metrics"], st.get("pending_record")))
        self._publish_reference()
        if st["state"] == "done":
            self.state, self.trial, self.u = "done", st["trial"], u
            self._status(wire.OK, f"resumed: done: {len(self.records)} trials")
            return
        self.state = "running"
        self.get_logger().warn(f"resumed run {self.run}: trial {st['trial']} attempt {st['attempt']} was under way; "
                               f"it is re-run as attempt {st['attempt'] + 1}")
        self.pub_status.publish(wire.status_msg("ilc_node", wire.WARN, f"resumed: trial {st['trial']} attempt "
                                                f"{st['attempt']} interrupted, re-run", {
                                                    "run": self.run, "trial": st["trial"], "attempt": st["attempt"]}))
        # send once this new process is connected again (messages sent before discovery are lost)
        self._resume_pending = (st["trial"], u, st["attempt"] + 1)
        self._started_at = time.monotonic()

    def _connected(self) -> bool:
        needed = ["camera/measurement", "stage/ground_truth", "stage/trial_done"]
        if self.learner.mode == "estimator":
            needed.append("estimator/estimate")
        return all(self.count_publishers(t) > 0 for t in needed) and self.count_subscribers("ilc/feedforward") > 0

    # ---- parameters
    def validate_params(self, values):
        if self.state != "idle" and values["n_stages"] != self.p["n_stages"]:
            return "n_stages cannot change during a run (call ilc/reset first)"
        try:
            Learner.from_params(values, warn=lambda _msg: None)
        except (ConvergenceError, ValueError) as exc:
            return str(exc)
        return None

    def params_changed(self):
        # gamma, trials, ... take effect from the next update; the reference only after a reset, and
        # what the run has learnt (best input, measured errors, a stop of learning) is kept
        old = self.learner
        self.learner = Learner.from_params(self.p, warn=self.get_logger().warn)
        if self.state != "idle":
            self.learner.reference = old.reference
            self.learner.restore(old.state())

    # ---- state
    def _clear(self):
        self.awaiting = None
        self.trial = 0
        self.attempt = 1
        self.play_boot = None
        self.sent_boot = None
        self.u = None
        self.records = []
        self.buf = None
        self.est = None
        self.beta = None
        self.sent_at = None

    def _status(self, level, message):
        total = self.p["trials"]
        self.pub_status.publish(wire.status_msg("ilc_node", level, message, {
            "state": self.state, "run": self.run, "trial": self.trial, "trials": total,
            "done_trials": len(self.records)}))

    def _error(self, message):
        self.state = "error"
        self.get_logger().error(message)
        self._status(wire.ERROR, message)

    def _srv_start(self, _req, resp):
        if self.state == "running":
            resp.success, resp.message = True, f"already running trial {self.trial}"
        elif self.state == "error" and self.u is not None:
            self.state = "running"
            self._send(self.trial, self.u, self.attempt + 1)  # the failed trial again, same input
            resp.success, resp.message = True, f"repeating trial {self.trial} (attempt {self.attempt})"
        elif self.state == "done" and len(self.records) < self.p["trials"]:
            self.state = "running"
            self._send(self.trial + 1, self.u)
            resp.success, resp.message = True, f"continuing with trial {self.trial}"
        elif self.state == "done":
            resp.success, resp.message = False, "experiment complete: call ilc/reset to start over"
        else:
            self.run += 1
            self._clear()
            self.state = "running"
            self._publish_reference()
            self._send(1, self.learner.first_input())
            resp.success, resp.message = True, f"run {self.run} started"
        return resp

    def _srv_reset(self, _req, resp):
        self.run += 1  # data of the old run is ignored from now on
        self._clear()
        self.learner = Learner.from_params(self.p, warn=self.get_logger().warn)
        self.state = "idle"
        self._status(wire.OK, "idle")
        resp.success, resp.message = True, f"reset; next start is run {self.run + 1}"
        return resp

    def _publish_reference(self):
        """The run's reference r(k), metres at f_i, with the rates a report needs to rescore the run."""
        meta = {"run": self.run, "rate_hz": self.p["control_rate_hz"], "camera_rate_hz": self.p["camera_rate_hz"],
                "truth_rate_hz": self.p["ground_truth_rate_hz"], "start": 0, "experiment": self.p["experiment"] or "-",
                "mode": self.learner.mode}
        self.pub_ref.publish(wire.series_msg(meta, self.learner.reference, wire.UM))

    def _send(self, trial, u, attempt=1):
        n, steps = self.p["n_stages"], self.learner.rates.steps
        if (u.shape != (n, steps) or not np.all(np.isfinite(u)) or u.min() < 0 or u.max() > self.p["v_max_v"]):
            # never publish what the stage would refuse; the last good feedforward stays
            return self._error(f"trial {trial}: computed feedforward is invalid (shape {u.shape}, "
                               f"finite {bool(np.all(np.isfinite(u)))}); kept the last good one")
        self.trial = trial
        self.attempt = attempt
        self.u = u
        self.buf = TrialBuffer(self.p["n_stages"], self.learner.rates)
        self.est = None
        self.beta = None
        self.sent_at = time.monotonic()
        self.play_boot = None  # the stage start (boot) that began playing this attempt
        self.sent_boot = self.recorder_boot  # the recorder start that records it from its first message
        meta = {"run": self.run, "trial": trial, "attempt": attempt, "t0_ns": 0, "rate_hz": self.p["control_rate_hz"],
                "start": 0}
        if self.beta_last is not None:  # the estimator restarts from it after a crash
            meta["beta_prior"] = ",".join(repr(float(b)) for b in self.beta_last)
        self._save_state()
        self.pub_ff.publish(wire.series_msg(meta, u))
        self._status(wire.OK, f"running trial {trial}")

    # ---- data of the current trial
    def _mine(self, meta) -> bool:
        return self.state == "running" and wire.trial_key(meta) == (self.run, self.trial, self.attempt)

    def _guard(self, what, fn):
        try:
            fn()
        except (wire.WireError, AssemblyError) as exc:
            self.get_logger().error(f"{what} dropped: {exc}")

    def _on_truth(self, msg):
        def do():
            meta, x = wire.parse_series(msg, wire.UM)
            if self._mine(meta):
                self.buf.add_truth(wire.meta_int(meta, "start"), x)
        self._guard("ground truth", do)

    def _on_measurement(self, msg):
        def do():
            meta, _, x, score = wire.parse_measurement(msg)
            if self._mine(meta):
                self.buf.add_frame(wire.meta_int(meta, "frame"), x, score)

        self._guard("measurement", do)
        self._check()

    def _on_estimate(self, msg):
        def do():
            meta, x = wire.parse_series(msg, wire.UM)
            if self._mine(meta):
                self.est = x
        self._guard("estimate", do)
        self._check()

    def _on_beta(self, msg):
        def do():
            meta, b = wire.parse_series(msg)
            if self._mine(meta):
                clamped = np.array([c == "1" for c in str(meta.get("clamped", "0")).split(",")])
                self.beta = (b[:, 0].copy(), meta.get("correction") == "1", clamped)
        self._guard("beta", do)
        self._check()

    def _on_stage_status(self, msg):
        values = wire.status_values(msg)
        boot = values.get("boot")
        if msg.message == "playing" and self.buf is not None and self.play_boot is None:
            try:
                if self._mine(values):
                    self.play_boot = boot
            except (wire.WireError, ValueError):
                pass
        if boot is not None:
            restarted = self.stage_boot is not None and boot != self.stage_boot
            self.stage_boot = boot
            if restarted and self.state == "running" and self.buf is not None and self.buf.done_at is None:
                return self._repeat("stage_node restarted during the trial")
        if wire.level_of(msg) < 2:
            return
        try:
            mine = self._mine(values)
        except (wire.WireError, ValueError):
            mine = False
        if mine and self.buf is not None and self.buf.done_at is None:
            # the stage refused a feedforward with this trial's id (ours never leaves [0, v_max] and is
            # checked before it is sent, so it was someone else's): send ours again as a new attempt
            self._repeat(f"stage_node refused a feedforward with this id: {msg.message}")

    def _on_done(self, msg):
        values = wire.status_values(msg)
        try:
            if self._mine(values):
                if self.play_boot is not None and values.get("boot") not in (None, self.play_boot):
                    # begun by one start of stage_node, finished by the next: never merge the halves
                    return self._repeat("stage_node restarted during the trial")
                self.buf.done_at = time.monotonic()
                self.buf.stage_report = values
        except wire.WireError as exc:
            self.get_logger().error(f"trial_done dropped: {exc}")
        self._check()

    def _check(self):
        if self._resume_pending is not None:
            if not self._connected() or time.monotonic() - self._started_at < 1.0:
                return
            trial, u, attempt = self._resume_pending
            self._resume_pending = None
            self._send(trial, u, attempt)
            return
        if self.awaiting is not None:
            return self._check_recorded()
        if self.state != "running" or self.buf is None:
            return
        now = time.monotonic()
        wait = self.p["wait_timeout_s"]
        buf = self.buf
        if buf.done_at is None:
            limit = wait + self.p["duration_s"]  # the stage plays at real time at the slowest
            if now - self.sent_at > limit:
                self._error(f"trial {self.trial}: stage_node did not report the trial done within "
                            f"{limit:.1f} s (is stage_node running?)")
            return
        waited = now - buf.done_at
        if not buf.frames_complete and waited < wait:
            return
        estimator = self.learner.mode == "estimator"
        if buf.frames_received == 0:
            return self._repeat("no camera frames arrived (is camera_node running?)")
        if not buf.truth_complete:
            return self._error(f"trial {self.trial}: ground truth incomplete (stage_node)")
        if self.learner.needs_repeat(buf.frames):
            return self._repeat(f"{self.learner.good_fraction(buf.frames):.0%} good frames, "
                                f"fewer than min_good_frames {self.p['min_good_frames']:.0%}")
        if estimator and (self.est is None or self.beta is None):
            if waited < 2 * wait:
                return
            return self._repeat("no estimate arrived (is estimator_node running?)")
        if buf.frames_received < buf.frames_expected:
            self.get_logger().warn(f"trial {self.trial}: {buf.frames_expected - buf.frames_received} frames "
                                   f"missing {buf.missing_frames()}; learning from the rest")
        self._learn()

    def _repeat(self, why):
        """Play the same input again as a new attempt of the same trial, up to max_repeats."""
        if self.attempt > self.p["max_repeats"]:
            return self._error(f"trial {self.trial}: {why}; gave up after {self.attempt} attempts")
        self.get_logger().warn(f"trial {self.trial} attempt {self.attempt}: {why}: repeating with the same input")
        self.pub_status.publish(wire.status_msg("ilc_node", wire.WARN, f"repeating trial {self.trial}: {why}", {
            "run": self.run, "trial": self.trial, "attempt": self.attempt}))
        self._send(self.trial, self.u, self.attempt + 1)

    def _learn(self):
        x_est = self.est if self.learner.mode == "estimator" else None
        beta = None
        clamped = False
        if x_est is not None and self.beta is not None:
            clamped = self.beta[2]
            if self.beta[1]:
                beta = self.beta[0]
        before = self.learner.state()  # to take the step back if the recorder loses this trial
        upd = self.learner.step(self.u, self.buf.frames, x_est, clamped)
        rec = TrialRecord(self.trial, self.learner.score(self.buf.truth, self.buf.frames, x_est), beta, upd.clipped,
                          self.attempt, self.learner.frozen or "on", int(self.buf.stage_report.get("clipped", 0)))
        estimator = self.learner.mode == "estimator"
        used = record_counts(self.buf.frames_received, len(self.learner.rates.truth_steps), self.learner.rates.steps,
                             int(estimator), int(estimator and self.beta is not None))
        summary = rec.summary()
        self.pub_metrics.publish(metrics_msg(self.run, summary, used))
        self.awaiting = {"key": (self.run, self.trial, self.attempt), "rec": rec, "upd": upd, "before": before,
                         "summary": summary, "used": used, "since": time.monotonic(), "boot": self.sent_boot}
        self._check_recorded()

    # ---- the recorder's confirmation
    def _recorder_expected(self) -> bool:
        return self.recorder_boot is not None or self.count_publishers("trial_recorder/status") > 0

    def _on_recorder(self, msg):
        v = wire.status_values(msg)
        boot = v.get("boot")
        if boot is None:
            return
        try:
            keys = parse_keys(v.get("complete", "")) | parse_keys(v.get("recorded", ""))
            incomplete = parse_keys(v.get("incomplete", ""))
        except ValueError:
            return self.get_logger().error(f"trial_recorder/status with unreadable trial keys: {v}")
        if boot != self.recorder_boot:
            if self.recorder_boot is not None:
                self.get_logger().warn(f"trial_recorder restarted (boot {boot}); its bag holds {len(keys)} trials")
            self.recorder_boot = boot
            self.recorded = set(keys)
        else:
            self.recorded |= keys
        if self.awaiting is not None and self.awaiting["key"] in incomplete and self.awaiting["key"] not in keys:
            return self._take_back("trial_recorder did not get all of this trial's messages", repeat=True)
        self._check()

    def _check_recorded(self):
        aw = self.awaiting
        if aw is None:
            return
        key = aw["key"]
        if key in self.recorded or not self._recorder_expected():
            return self._commit()
        if aw["boot"] is not None and self.recorder_boot != aw["boot"]:
            # the recorder that recorded this trial from its start died; its successor's bag does not hold it
            return self._take_back("trial_recorder restarted and its bag lost this trial", repeat=True)
        if aw["boot"] is None and self.recorder_boot is not None:
            aw["boot"] = self.recorder_boot
        if time.monotonic() - aw["since"] > self.p["wait_timeout_s"]:
            self._take_back(f"trial_recorder did not confirm the trial within {self.p['wait_timeout_s']:.1f} s "
                            "(is it running?); call ilc/start to play it again", repeat=False)

    def _take_back(self, why, repeat: bool):
        """The learnt step is undone; the trial is played again with the same input (or on ilc/start)."""
        aw, self.awaiting = self.awaiting, None
        self.learner.restore(aw["before"])
        if repeat:
            return self._repeat(why)
        self._error(f"trial {self.trial} attempt {self.attempt}: {why}")

    def _commit(self):
        aw, self.awaiting = self.awaiting, None
        rec, upd, summary = aw["rec"], aw["upd"], aw["summary"]
        if self.learner.frozen_stages != aw["before"]["frozen"]:
            self.get_logger().error(f"trial {self.trial}: learning stopped: {self.learner.frozen}; "
                                    "the best feedforward so far is replayed")
            self._status(wire.WARN, f"learning stopped: {self.learner.frozen}")
        self.records.append(rec)
        if self.beta is not None:
            self.beta_last = self.beta[0]
        self.u = upd.u_next  # the state file says: trial done, its metrics due, the next input
        self.state = "running" if len(self.records) < self.p["trials"] else "done"
        self._save_state(pending_metrics=summary, pending_record=aw["used"])
        if upd.clipped:
            self.get_logger().debug(f"trial {self.trial}: {upd.clipped} samples of the next input held at a limit")
        if len(self.records) < self.p["trials"]:
            self._send(self.trial + 1, upd.u_next)
        else:
            self.buf = None
            self._save_state()
            self._status(wire.OK, f"done: {len(self.records)} trials")


def main(args=None):
    return run_node(IlcNode, args)


if __name__ == "__main__":
    main()
