"""estimator_node: Kalman filter, RTS smoother and beta search over a completed trial.

Collects a trial's applied voltage (stage/applied_voltage) and the camera measurements
(camera/measurement), waits until the stage reports the trial done and every expected frame has
arrived (or trial_timeout_s of wall time has passed; missing frames are skipped), then publishes
the intersample estimate x(k|kf) at the control rate (estimator/estimate), beta (estimator/beta)
and the mean residual of eq. 20 (estimator/mean_residual). beta is carried from trial to trial
and starts at 1 in trial 1 of every run.
"""
from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from . import wire
from .assembly import AssemblyError, TrialBuffer
from .core.experiment import Rates, estimator_from_params, frames_to_samples
from .node_common import ExperimentNode, run_node


class EstimatorNode(ExperimentNode):
    schema_name = "estimator_node"

    def __init__(self, **kwargs):
        super().__init__("estimator_node", **kwargs)
        self.estimator = estimator_from_params(self.p)
        self.rates = Rates.from_params(self.p)
        self.pub_est = self.create_publisher(Float64MultiArray, "estimator/estimate", wire.STREAM_QOS)
        self.pub_beta = self.create_publisher(Float64MultiArray, "estimator/beta", wire.STREAM_QOS)
        self.pub_res = self.create_publisher(Float64MultiArray, "estimator/mean_residual", wire.STREAM_QOS)
        self.pub_status = self.create_publisher(DiagnosticStatus, "estimator/status", wire.STATUS_QOS)
        self.create_subscription(Float64MultiArray, "stage/applied_voltage", self._on_applied, wire.STREAM_QOS)
        self.create_subscription(JointState, "camera/measurement", self._on_measurement, wire.STREAM_QOS)
        self.create_subscription(DiagnosticStatus, "stage/trial_done", self._on_done, wire.STREAM_QOS)
        self.create_subscription(Float64MultiArray, "ilc/feedforward", self._on_feedforward, wire.LATCHED_SUB_QOS)
        self._prior = {}     # (run, trial) -> beta the ILC says trial j-1 ended with (for a restart)
        self._buffers = {}   # (run, trial) -> TrialBuffer
        self._beta = {}      # run -> {trial: beta after it}
        self.create_timer(0.02, self._check, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def params_changed(self):
        self.estimator = estimator_from_params(self.p)

    def _buffer(self, meta) -> tuple:
        key = wire.trial_key(meta)
        if key not in self._buffers:
            self._buffers[key] = TrialBuffer(self.p["n_stages"], self.rates)
        return key, self._buffers[key]

    def _on_applied(self, msg):
        try:
            meta, u = wire.parse_series(msg)
            _, buf = self._buffer(meta)
            buf.add_applied(wire.meta_int(meta, "start"), u)
        except (wire.WireError, AssemblyError) as exc:
            self.get_logger().error(f"applied voltage dropped: {exc}")

    def _on_feedforward(self, msg):
        try:
            meta = wire.decode_meta(msg.layout.dim[0].label) if msg.layout.dim else {}
            if "beta_prior" in meta:
                key = (wire.meta_int(meta, "run"), wire.meta_int(meta, "trial"))
                self._prior[key] = np.array([float(b) for b in meta["beta_prior"].split(",")])
        except (wire.WireError, ValueError) as exc:
            self.get_logger().warn(f"feedforward meta unreadable: {exc}")

    def _on_measurement(self, msg):
        try:
            meta, _, x_um, score = wire.parse_measurement(msg)
            _, buf = self._buffer(meta)
            buf.add_frame(wire.meta_int(meta, "frame"), x_um, score)
        except (wire.WireError, AssemblyError) as exc:
            self.get_logger().error(f"measurement dropped: {exc}")
        self._check()

    def _on_done(self, msg):
        values = wire.status_values(msg)
        try:
            key, buf = self._buffer(values)
        except wire.WireError as exc:
            self.get_logger().error(f"trial_done dropped: {exc}")
            return
        buf.done_at = time.monotonic()
        buf.stage_report = values
        self._check()

    def _check(self):
        now = time.monotonic()
        for key in sorted(self._buffers):
            buf = self._buffers[key]
            if buf.done_at is None:
                continue
            if not buf.frames_complete and now - buf.done_at < self.p["trial_timeout_s"]:
                continue
            if not buf.u_complete:
                if now - buf.done_at < self.p["trial_timeout_s"]:
                    continue
                self._fail(key, "applied voltage of the trial incomplete after the timeout (stage_node)")
                continue
            self._estimate(key, buf)
            del self._buffers[key]

    def _fail(self, key, reason):
        run, trial, _ = key
        self.get_logger().error(f"trial {trial}: {reason}")
        self.pub_status.publish(wire.status_msg("estimator_node", wire.ERROR, reason, {"run": run, "trial": trial}))
        del self._buffers[key]

    def _estimate(self, key, buf: TrialBuffer):
        run, trial, attempt = key
        history = self._beta.setdefault(run, {})
        n = self.p["n_stages"]
        # beta_1 = 1; trial j starts from the beta that trial j-1 ended with
        prev = history.get(trial - 1)  # (beta, slope, acc) after trial j-1
        if prev is None:  # first trial, or after a restart: what the ILC says trial j-1 ended with
            prev = (self._prior.get((run, trial), np.ones(n)) if trial > 1 else np.ones(n), None, None)
        beta_prev, slope_prev, acc_prev = prev
        if buf.frames_received < buf.frames_expected:
            self.get_logger().warn(f"trial {trial}: estimating with {buf.frames_received} of "
                                   f"{buf.frames_expected} frames (missing {buf.missing_frames()})")
        res = self.estimator.run(buf.u, frames_to_samples(buf.frames, self.rates), beta_prev, slope_prev, acc_prev)
        correction = bool(self.p["beta_correction"])
        beta = res.beta if correction else beta_prev
        history[trial] = (beta, res.beta_slope, res.acc) if correction else (beta, None, None)
        base = {"run": run, "trial": trial, "attempt": attempt, "t0_ns": buf.stage_report.get("t0_ns", 0)}
        self.pub_est.publish(wire.series_msg(dict(base, rate_hz=self.p["control_rate_hz"], start=0),
                                             res.x_smooth, wire.UM))
        clamped = ",".join(str(int("clamped" in note)) for note in res.notes)  # per stage
        self.pub_beta.publish(wire.series_msg(dict(base, correction=int(correction), clamped=clamped),
                                              beta[:, None]))
        self.pub_res.publish(wire.series_msg(base, res.mean_residual[:, None], wire.UM))
        notes = "; ".join(f"stage{i}: {t}" for i, t in enumerate(res.notes) if t)
        level = wire.WARN if notes or buf.frames_received < buf.frames_expected else wire.OK
        self.pub_status.publish(wire.status_msg(
            "estimator_node", level, notes or f"trial {trial} estimated",
            {"run": run, "trial": trial, "frames": buf.frames_received, "frames_expected": buf.frames_expected,
             "beta_mean": float(np.mean(beta)), "beta_passes": int(res.passes.max())}))


def main(args=None):
    return run_node(EstimatorNode, args)


if __name__ == "__main__":
    main()
