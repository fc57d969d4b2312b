"""stage_node: the simulated stage and its DAQ.

Takes a trial's feedforward (ilc/feedforward), applies the interlock (never a voltage outside
[0, v_max_v]), plays it at the control rate through the true-stage model and, tick by tick of
sim time, publishes /clock, the applied voltage, the 100 Hz ground truth, the camera triggers
(stamped at the trigger instant, like the DAQ counter that triggers the camera) with the tip's
exposure positions for the camera renderer, and finally stage/trial_done.
"""
from __future__ import annotations

import os
import time

import numpy as np
from rclpy.clock import Clock, ClockType
from rosgraph_msgs.msg import Clock as ClockMsg
from diagnostic_msgs.msg import DiagnosticStatus
from std_msgs.msg import Float64MultiArray, Header

from . import wire
from .core.experiment import StageSim, refusal
from .core.plant import InputError
from .node_common import ExperimentNode, run_node

REST_NS = 1_000_000_000  # sim time between trials (the stage rests at 0 V)


def trial_t0_ns(trial: int, duration_s: float) -> int:
    """Sim time of sample k = 0 of trial j: trials follow each other with REST_NS between them."""
    period = int(round(duration_s * 1e9)) + REST_NS
    return REST_NS + (trial - 1) * period


class StageNode(ExperimentNode):
    schema_name = "stage_node"

    def __init__(self, **kwargs):
        super().__init__("stage_node", **kwargs)
        self.sim = StageSim.from_params(self.p)
        self._boot = f"{os.getpid()}-{time.time_ns()}"
        self.pub_clock = self.create_publisher(ClockMsg, "/clock", wire.STREAM_QOS)
        self.pub_applied = self.create_publisher(Float64MultiArray, "stage/applied_voltage", wire.STREAM_QOS)
        self.pub_truth = self.create_publisher(Float64MultiArray, "stage/ground_truth", wire.STREAM_QOS)
        self.pub_trigger = self.create_publisher(Header, "stage/camera_trigger", wire.STREAM_QOS)
        self.pub_exposure = self.create_publisher(Float64MultiArray, "sim/exposure", wire.STREAM_QOS)
        self.pub_done = self.create_publisher(DiagnosticStatus, "stage/trial_done", wire.STREAM_QOS)
        self.pub_status = self.create_publisher(DiagnosticStatus, "stage/status", wire.STATUS_QOS)
        self.create_subscription(Float64MultiArray, "ilc/feedforward", self._on_feedforward, wire.LATCHED_SUB_QOS)
        self._pending = None        # (meta, u) waiting to be played
        self._played = set()        # (run, trial, attempt) already played
        self._trial = None          # the trial being played
        self._last = None           # (run, trial, attempt) last played
        self._sim_stale = False     # parameters changed during a trial: rebuild before the next one
        self._ready = False         # readers matched since start-up
        self._seen_readers = None
        self._timer = self.create_timer(self.tick_period_s(), self._tick,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))
        # the hardware ceiling: [0, v_max_v] and the policy, fixed at start (params.LIVE leaves v_max_v out)
        self.limits = {"v_min_v": 0.0, "v_max_v": self.p["v_max_v"]}
        self._status(wire.OK, "idle", {})

    def tick_period_s(self) -> float:
        """Wall time between ticks: tick_s of sim time at real_time_factor, or as fast as it goes (0)."""
        rtf = self.p["real_time_factor"]
        return self.p["tick_s"] / rtf if rtf > 0 else 1e-4

    def params_changed(self):
        # a trial under way keeps the model it started with; the change applies from the next trial
        self._sim_stale = self._trial is not None
        if not self._sim_stale:
            self.sim = StageSim.from_params(self.p)
        # real_time_factor and tick_s: the timer runs at the new period from its next tick
        period_ns = int(round(self.tick_period_s() * 1e9))
        if self._timer.timer_period_ns != period_ns:
            self._timer.timer_period_ns = period_ns

    def _status(self, level, message, values):
        # `boot` tells one start of this node from the next (the ILC re-runs a trial a restart cut short);
        # the limits travel on every status, so the ILC can compare them with its own when it connects
        self.pub_status.publish(wire.status_msg("stage_node", level, message, dict(
            values, boot=self._boot, interlock_policy=self.p["interlock_policy"], **self.limits), key=self.key))

    def _reject(self, reason: str, meta: dict):
        self.get_logger().error(f"feedforward rejected: {reason}")
        self._status(wire.ERROR, f"feedforward rejected: {reason}",
                     {"run": meta.get("run", "?"), "trial": meta.get("trial", "?"), "attempt": meta.get("attempt", "?")})

    def _on_feedforward(self, msg: Float64MultiArray):
        try:
            meta, u = wire.parse_series(msg)
            run, trial, attempt = wire.trial_key(meta)
            rate = wire.meta_float(meta, "rate_hz")
        except wire.WireError as exc:
            self._reject(str(exc), {})
            return
        rates = self.sim.rates
        if abs(rate - self.p["control_rate_hz"]) > 1e-9:
            return self._reject(f"rate {rate} Hz, the stage runs at {self.p['control_rate_hz']} Hz", meta)
        if u.shape != (self.p["n_stages"], rates.steps):
            return self._reject(f"shape {u.shape}, expected {(self.p['n_stages'], rates.steps)}", meta)
        if trial < 1:
            return self._reject(f"trial index {trial} < 1", meta)
        reason = refusal(u, self.p["v_max_v"], self.p["interlock_policy"])
        if reason:  # before it can take the place of a good feedforward waiting to be played
            return self._reject(reason, meta)
        if (run, trial, attempt) in self._played:
            return  # a latched copy of what was already played
        reason = self._out_of_sequence(run, trial, attempt)
        if reason:
            return self._reject(reason, meta)
        self._pending = (run, trial, attempt, u)
        self._timer.reset()  # wake the player

    def _out_of_sequence(self, run, trial, attempt):
        """Trials come in order: the next trial, a new attempt of the last one, or trial 1 of a new run."""
        if self._last is None:
            return None  # first feedforward since start-up (the ILC may be resuming a run)
        last_run, last_trial, last_attempt = self._last
        if run != last_run:
            return None if trial == 1 else f"trial {trial} of a new run {run} (a run starts at trial 1)"
        if trial == last_trial + 1 or (trial == last_trial and attempt > last_attempt):
            return None
        return (f"trial {trial} attempt {attempt} out of sequence (last played: trial {last_trial} "
                f"attempt {last_attempt})")

    def _start_trial(self, run: int, trial: int, attempt: int, u: np.ndarray):
        if self._sim_stale:
            self.sim, self._sim_stale = StageSim.from_params(self.p), False
        try:
            truth = self.sim.run(u, trial)
        except InputError as exc:  # nothing reaches the stage; the last good trial stays the last played
            self._reject(str(exc), {"run": run, "trial": trial, "attempt": attempt})
            return False
        if truth.clip.total:
            rep = truth.clip.as_dict()
            self.get_logger().error(f"interlock: trial {trial}: {rep['total']} samples out of [0, "
                                    f"{self.p['v_max_v']}] V clipped ({rep})")
            self._status(wire.WARN, "interlock clipped the feedforward", dict(rep, run=run, trial=trial))
        t0 = trial_t0_ns(trial, self.p["duration_s"])
        self._trial = {"run": run, "trial": trial, "attempt": attempt, "truth": truth, "t0": t0, "k": 0}
        self._played.add((run, trial, attempt))
        self._last = (run, trial, attempt)
        self._status(wire.OK, "playing", {"run": run, "trial": trial, "attempt": attempt})
        return True

    def _connected(self) -> bool:
        """Readers of every output are there: a (re)started stage must not play into the void."""
        if self._ready:
            return True
        topics = ("stage/applied_voltage", "stage/ground_truth", "stage/trial_done", "sim/exposure")
        counts = tuple(self.count_subscribers(t) for t in topics)
        if min(counts) > 0:
            # every reader there and none more coming: the counts stayed the same for 0.3 s
            if self._seen_readers is None or self._seen_readers[0] != counts:
                self._seen_readers = (counts, time.monotonic())
            self._ready = time.monotonic() - self._seen_readers[1] > 0.3
        return self._ready

    def _tick(self):
        if self._trial is None:
            if self._pending is None:
                self._timer.cancel()  # idle: sleep until the next feedforward arrives
                return
            if not self._connected():
                return
            run, trial, attempt, u = self._pending
            self._pending = None
            if not self._start_trial(run, trial, attempt, u):
                return
        tr = self._trial
        rates = self.sim.rates
        dt_ns = int(round(1e9 / self.p["control_rate_hz"]))
        steps = rates.steps
        k0 = tr["k"]
        k1 = min(steps, k0 + max(1, int(round(self.p["tick_s"] * self.p["control_rate_hz"]))))
        final = k1 >= steps
        base = {"run": tr["run"], "trial": tr["trial"], "attempt": tr["attempt"], "t0_ns": tr["t0"]}
        truth = tr["truth"]
        # /clock first: everything below happened at or before this instant
        clock = ClockMsg()
        wire.set_stamp(clock.clock, tr["t0"] + k1 * dt_ns)
        self.pub_clock.publish(clock)
        # applied voltage u(k) for k in [k0, k1)
        self.pub_applied.publish(wire.series_msg(
            dict(base, rate_hz=self.p["control_rate_hz"], start=k0), truth.u_applied[:, k0:k1]))
        # ground truth and camera triggers at their instants in [k0, k1), plus k = K at the end
        hi = k1 + 1 if final else k1
        ts = rates.truth_steps
        sel = ts[(ts >= k0) & (ts < hi)]
        if len(sel):
            self.pub_truth.publish(wire.series_msg(
                dict(base, rate_hz=self.p["ground_truth_rate_hz"], start=int(sel[0] // rates.n_per_truth)),
                truth.x[:, sel], wire.UM))
        for f, k in enumerate(rates.frame_steps):
            if k0 <= k < hi:
                meta = {"run": tr["run"], "trial": tr["trial"], "attempt": tr["attempt"], "frame": f}
                t = tr["t0"] + int(k) * dt_ns
                self.pub_exposure.publish(wire.series_msg(
                    dict(meta, t0_ns=tr["t0"], rate_hz=self.p["camera_rate_hz"], start=f),
                    self.sim.exposure(truth, tr["trial"], f, tr["attempt"]), wire.UM))
                hdr = Header(frame_id=wire.encode_meta(meta))
                wire.set_stamp(hdr.stamp, t)
                self.pub_trigger.publish(hdr)
        tr["k"] = k1
        if final:
            rep = truth.clip.as_dict()
            values = dict(run=tr["run"], trial=tr["trial"], attempt=tr["attempt"], boot=self._boot, t0_ns=tr["t0"], samples=steps,
                          frames=len(rates.frame_steps), clipped=rep["total"], clipped_nonfinite=rep["nonfinite"],
                          clipped_below=rep["below_zero"], clipped_above=rep["above_v_max"])
            self.pub_done.publish(wire.status_msg("stage_node", wire.OK, f"trial {tr['trial']} done", values))
            self._status(wire.OK, "idle", {"run": tr["run"], "last_trial": tr["trial"]})
            self._trial = None


def main(args=None):
    return run_node(StageNode, args)


if __name__ == "__main__":
    main()
