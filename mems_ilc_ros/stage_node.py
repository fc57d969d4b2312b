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
from collections import Counter

import numpy as np
from rclpy.clock import Clock, ClockType
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64MultiArray

from . import diagnostics, wire
from .core.params import ParamError
from .core.stage_sim import StageSim, refusal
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
        if self.key is None and not self.p["allow_unauthenticated"]:
            raise ParamError("stage_node: auth_key_file is empty: without the run's key any process on the ROS "
                             "domain could get a feedforward played (make one with `mems-ilc key PATH` and give it "
                             "to every node, or set allow_unauthenticated: true on a bench of your own)")
        self.refused = Counter()    # feedforwards refused, by reason code
        self._refusal_reported = 0.0
        self.pub_clock = wire.publisher(self, "/clock")
        self.pub_applied = wire.publisher(self, "stage/applied_voltage")
        self.pub_truth = wire.publisher(self, "stage/ground_truth")
        self.pub_trigger = wire.publisher(self, "stage/camera_trigger")
        self.pub_exposure = wire.publisher(self, "sim/exposure")
        self.pub_done = wire.publisher(self, "stage/trial_done")
        self.pub_status = diagnostics.watch(self, wire.publisher(self, "stage/status"))
        self.plots = diagnostics.PlotStreams(self, "plot/ground_truth")
        wire.subscribe(self, "ilc/feedforward", self._on_feedforward)
        self._pending = None        # (meta, u) waiting to be played
        self._played = set()        # (run, trial, attempt) already played
        self._trial = None          # the trial being played
        self._last = None           # (run, trial, attempt) last played
        self._sim_stale = False     # parameters changed during a trial: rebuild before the next one
        self._ready = False         # readers matched since start-up
        self._seen_readers = None
        self._timer = self.create_timer(self.tick_period_s(), self._tick,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._status(wire.OK, "idle", "idle", {})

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

    def _status(self, level, message, state, values):
        """stage/status: the state as a value, the limits the stage enforces, what it refused, and `boot`,
        which tells one start of this node from the next (the ILC re-runs a trial a restart cut short)."""
        values = dict(values, state=state, boot=self._boot, v_min_v=0.0, v_max_v=float(self.p["v_max_v"]),
                      interlock_policy=self.p["interlock_policy"],
                      **{f"refused_{k}": v for k, v in sorted(self.refused.items())})
        self.pub_status.publish(wire.status_msg("stage_node", level, message, values, key=self.key))

    def _reject(self, code: str, reason: str, meta: dict | None):
        """Refuse a feedforward: counted by code; meta names the trial only for a message of this run."""
        self.refused[code] += 1
        now = time.monotonic()
        if meta is None:  # not from this run: counted, reported at most twice a second (a flood stays cheap)
            if now - self._refusal_reported < 0.5:
                return
            self._refusal_reported = now
            self.get_logger().warn(f"feedforward refused: {reason} ({sum(self.refused.values())} refused so far)")
            return self._status(wire.WARN, f"feedforward refused: {reason}", "idle" if self._trial is None
                                else "playing", {"refused": code})
        self.get_logger().error(f"feedforward rejected: {reason}")
        self._status(wire.ERROR, f"feedforward rejected: {reason}", "refused",
                     {"refused": code, "run": meta.get("run", "?"), "trial": meta.get("trial", "?"),
                      "attempt": meta.get("attempt", "?")})

    def _on_feedforward(self, msg: Float64MultiArray):
        try:
            meta, u = wire.parse_series(msg, key=self.key)
        except wire.AuthFailure as exc:
            return self._reject("tag", str(exc), None)
        except wire.WireError as exc:
            return self._reject("malformed", str(exc), None)
        try:
            run, trial, attempt = wire.trial_key(meta)
            rate = wire.meta_float(meta, "rate_hz")
        except wire.WireError as exc:
            return self._reject("malformed", str(exc), meta)
        rates = self.sim.rates
        if abs(rate - self.p["control_rate_hz"]) > 1e-9:
            return self._reject("rate", f"rate {rate} Hz, the stage runs at {self.p['control_rate_hz']} Hz", meta)
        if u.shape != (self.p["n_stages"], rates.steps):
            return self._reject("shape", f"shape {u.shape}, expected {(self.p['n_stages'], rates.steps)}", meta)
        if trial < 1:
            return self._reject("sequence", f"trial index {trial} < 1", meta)
        reason = refusal(u, self.p["v_max_v"], self.p["interlock_policy"])
        if reason:  # before it can take the place of a good feedforward waiting to be played
            return self._reject("interlock", reason, meta)
        if (run, trial, attempt) in self._played:
            return  # a latched copy of what was already played
        reason = self._out_of_sequence(run, trial, attempt)
        if reason:
            return self._reject("sequence", reason, meta)
        self._pending = (run, trial, attempt, u)
        self._timer.reset()  # wake the player
        self._status(wire.OK, "queued", "queued", {"run": run, "trial": trial, "attempt": attempt})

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
            self._reject("interlock", str(exc), {"run": run, "trial": trial, "attempt": attempt})
            return False
        if truth.clip.total:
            rep = truth.clip.as_dict()
            self.get_logger().error(f"interlock: trial {trial}: {rep['total']} samples out of [0, "
                                    f"{self.p['v_max_v']}] V clipped ({rep})")
            self._status(wire.WARN, "interlock clipped the feedforward", "playing", dict(rep, run=run, trial=trial))
        t0 = trial_t0_ns(trial, self.p["duration_s"])
        self._trial = {"run": run, "trial": trial, "attempt": attempt, "truth": truth, "t0": t0, "k": 0}
        self._played.add((run, trial, attempt))
        self._last = (run, trial, attempt)
        self._status(wire.OK, "playing", "playing", {"run": run, "trial": trial, "attempt": attempt})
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
            dict(base, rate_hz=self.p["control_rate_hz"], start=k0), truth.u_applied[:, k0:k1], key=self.key))
        # ground truth and camera triggers at their instants in [k0, k1), plus k = K at the end
        hi = k1 + 1 if final else k1
        ts = rates.truth_steps
        sel = ts[(ts >= k0) & (ts < hi)]
        if len(sel):
            self.pub_truth.publish(wire.series_msg(
                dict(base, rate_hz=self.p["ground_truth_rate_hz"], start=int(sel[0] // rates.n_per_truth)),
                truth.x[:, sel], wire.UM, key=self.key))
            self.plots.publish("plot/ground_truth", tr["t0"] + sel * dt_ns, truth.x[:, sel])
        for f, k in enumerate(rates.frame_steps):
            if k0 <= k < hi:
                meta = {"run": tr["run"], "trial": tr["trial"], "attempt": tr["attempt"], "frame": f}
                t = tr["t0"] + int(k) * dt_ns
                self.pub_exposure.publish(wire.series_msg(
                    dict(meta, t0_ns=tr["t0"], rate_hz=self.p["camera_rate_hz"], start=f),
                    self.sim.exposure(truth, tr["trial"], f, tr["attempt"]), wire.UM, key=self.key))
                self.pub_trigger.publish(wire.trigger_msg(meta, t, key=self.key))
        tr["k"] = k1
        if final:
            rep = truth.clip.as_dict()
            values = dict(run=tr["run"], trial=tr["trial"], attempt=tr["attempt"], boot=self._boot, t0_ns=tr["t0"], samples=steps,
                          frames=len(rates.frame_steps), clipped=rep["total"], clipped_nonfinite=rep["nonfinite"],
                          clipped_below=rep["below_zero"], clipped_above=rep["above_v_max"])
            self.pub_done.publish(wire.status_msg("stage_node", wire.OK, f"trial {tr['trial']} done", values,
                                                  key=self.key))
            self._status(wire.OK, "idle", "idle", {"run": tr["run"], "last_trial": tr["trial"]})
            self._trial = None

    def safe_stop(self):
        """The stage's last act, on shutdown or when the node that started it dies: output 0 V."""
        self._trial, self._pending = None, None
        self._timer.cancel()
        self.pub_applied.publish(wire.series_msg({"run": 0, "trial": 0, "attempt": 0, "t0_ns": 0, "safe": 1,
                                                  "rate_hz": self.p["control_rate_hz"], "start": 0},
                                                 [[0.0]] * self.p["n_stages"], key=self.key))
        self._status(wire.OK, "output 0 V", "safe", {})


def main(args=None):
    return run_node(StageNode, args)


if __name__ == "__main__":
    main()
