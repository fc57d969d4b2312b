"""estimator_node: Kalman filter, RTS smoother and beta search over a completed trial.

Collects a trial's applied voltage (stage/applied_voltage) and the camera measurements
(camera/measurement), waits until the stage reports the trial done and every expected frame has
arrived (or trial_timeout_s of wall time has passed; missing frames are skipped), then publishes
the intersample estimate x(k|kf) at the control rate (estimator/estimate), beta with its flags
(estimator/beta) and the mean residual of eq. 20 (estimator/mean_residual). beta is carried from
trial to trial and starts at 1 in trial 1 of every run (core/estimation.py, shared with run_core).
With the run's key, a message without the run's tag is counted and never used.
"""
from __future__ import annotations

import time
from collections import Counter

import numpy as np
from rclpy.clock import Clock, ClockType

from . import diagnostics, wire
from .core.assembly import AssemblyError, TrialBuffer
from .core.build import estimator_from_params
from .core.estimation import TrialEstimator
from .core.rates import Rates
from .node_common import ExperimentNode, await_readers_once, count_refused, run_node
from .process_exit import exit_process


class EstimatorNode(ExperimentNode):
    schema_name = "estimator_node"

    def __init__(self, **kwargs):
        super().__init__("estimator_node", **kwargs)
        self.rates = Rates.from_params(self.p)
        self.trials = self._trial_estimator()
        self.pub_est = wire.publisher(self, "estimator/estimate")
        self.pub_beta = wire.publisher(self, "estimator/beta")
        self.pub_res = wire.publisher(self, "estimator/mean_residual")
        self.pub_status = diagnostics.watch(self, wire.publisher(self, "estimator/status"))
        self.plots = diagnostics.PlotStreams(self, "plot/estimate")
        for name, handler in (("stage/applied_voltage", self._on_applied), ("camera/measurement", self._on_measurement),
                              ("stage/trial_done", self._on_done), ("ilc/feedforward", self._on_feedforward)):
            wire.subscribe(self, name, self._guarded(name, handler))
        self.refused = Counter()  # messages dropped, by topic
        self._prior = {}     # (run, trial) -> beta the ILC says trial j-1 ended with (for a restart)
        self._buffers = {}   # (run, trial, attempt) -> TrialBuffer
        self.create_timer(0.02, self._check, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _trial_estimator(self, history=None):
        return TrialEstimator(estimator_from_params(self.p), self.rates, self.p["n_stages"], self.p["v_max_v"],
                              bool(self.p["beta_correction"]), history if history is not None else {})

    def params_changed(self):
        self.trials = self._trial_estimator(self.trials.history)

    def _guarded(self, topic, handler):
        def on_message(msg):
            try:
                handler(msg)
            except wire.AuthFailure:
                self.refused[f"tag_{topic}"] += 1
            except (wire.WireError, AssemblyError, ValueError) as exc:
                count_refused(self, f"malformed_{topic}", self.get_logger().error,
                              f"{topic}: dropped: {exc} (later ones are counted only)")
        return on_message

    def _buffer(self, meta) -> TrialBuffer:
        key = wire.trial_key(meta)
        if key not in self._buffers:
            self._buffers[key] = TrialBuffer(self.p["n_stages"], self.rates)
        return self._buffers[key]

    def _on_applied(self, msg):
        meta, u = wire.parse_series(msg, key=self.key)
        self._buffer(meta).add_applied(wire.meta_int(meta, "start"), u)

    def _on_feedforward(self, msg):
        meta, _u = wire.parse_series(msg, key=self.key)
        if "beta_prior" in meta:
            key = (wire.meta_int(meta, "run"), wire.meta_int(meta, "trial"))
            self._prior[key] = np.array([float(b) for b in meta["beta_prior"].split(",")])

    def _on_measurement(self, msg):
        meta, _, x_um, score = wire.parse_measurement(msg, key=self.key)
        self._buffer(meta).add_frame(wire.meta_int(meta, "frame"), x_um, score)
        self._check()

    def _on_done(self, msg):
        values = wire.status_values(msg, key=self.key)
        buf = self._buffer(values)
        buf.done_at = time.monotonic()
        buf.stage_report = values
        self._check()

    def _check(self):
        now = time.monotonic()
        for key in sorted(self._buffers):
            buf = self._buffers[key]
            if buf.done_at is None:
                continue
            waited = now - buf.done_at
            if not (buf.frames_complete and buf.u_complete) and waited < self.p["trial_timeout_s"]:
                continue
            if buf.u_complete:
                self._estimate(key, buf)
            else:
                self._fail(key, "applied voltage of the trial incomplete after the timeout (stage_node)")
            del self._buffers[key]

    def _fail(self, key, reason):
        self.get_logger().error(f"trial {key.trial}: {reason}")
        self.pub_status.publish(wire.status_msg("estimator_node", wire.ERROR, reason,
                                                {"run": key.run, "trial": key.trial}, key=self.key,
                                                raw=True))

    def _estimate(self, key, buf: TrialBuffer):
        if buf.frames_received < buf.frames_expected:
            self.get_logger().warn(f"trial {key.trial}: estimating with {buf.frames_received} of "
                                   f"{buf.frames_expected} frames (missing {buf.missing_frames()})")
        res, beta = self.trials.estimate(key.run, key.trial, buf.u, buf.frames, self._prior.get(key[:2]))
        base = {"run": key.run, "trial": key.trial, "attempt": key.attempt, "t0_ns": buf.stage_report.get("t0_ns", 0)}
        await_readers_once(self, ((self.pub_est, "estimator/estimate"), (self.pub_beta, "estimator/beta")))
        self.pub_est.publish(wire.series_msg(dict(base, rate_hz=self.p["control_rate_hz"], start=0),
                                             res.x_smooth, wire.UM, key=self.key, raw=True))
        self.plots.series("plot/estimate", int(base["t0_ns"]), self.p["control_rate_hz"], res.x_smooth)
        self.pub_beta.publish(wire.beta_msg(base, beta, self.trials.correction, res.clamped, key=self.key, raw=True))
        self.pub_res.publish(wire.series_msg(base, res.mean_residual[:, None], wire.UM, key=self.key, raw=True))
        notes = "; ".join(f"stage{i}: {t}" for i, t in enumerate(res.notes) if t)
        level = wire.WARN if notes or buf.frames_received < buf.frames_expected else wire.OK
        self.pub_status.publish(wire.status_msg(
            "estimator_node", level, notes or f"trial {key.trial} estimated",
            {"run": key.run, "trial": key.trial, "frames": buf.frames_received, "frames_expected": buf.frames_expected,
             "beta_mean": float(np.mean(beta)), "beta_passes": int(res.passes.max()), "clamped": int(res.clamped.any()),
             **{f"refused_{k}": v for k, v in sorted(self.refused.items())}}, key=self.key, raw=True))


def main(args=None):
    """The node's process (its console script): run_node, then exit_process with its code."""
    exit_process(run_node(EstimatorNode, args))


if __name__ == "__main__":
    main()
