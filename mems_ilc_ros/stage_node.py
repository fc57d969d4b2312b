"""stage_node: the stage and its DAQ, a managed (lifecycle) node with the device behind a driver.

Takes a trial's feedforward (ilc/feedforward), applies the interlock (never a voltage outside
[0, v_max_v]), hands it to the driver (stage_driver.py; `driver` sim: the true-stage model) and,
tick by tick of sim time, publishes /clock, the applied voltage, the camera triggers (stamped at
the trigger instant, like the DAQ counter that triggers the camera), for a driver that has them the
100 Hz ground truth and the tip's exposure positions for the camera renderer, and finally
stage/trial_done.

Lifecycle: configure opens the device; activate arms it and starts the readers' wait (every
reader of the outputs there and their counts steady for READERS_STEADY_S) after which the stage is
ready; only an active stage plays (a feedforward in any other state is refused and counted as
refused_inactive); deactivate, shutdown, an error and the node's exit cut a trial short and output
0 V (a stage/applied_voltage message with meta safe=1). lifecycle_autostart: configure and activate
at start-up.
"""
from __future__ import annotations

import os
import time
import traceback
from collections import Counter

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import TransitionCallbackReturn
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64MultiArray

from . import diagnostics, stage_driver, wire
from .core.params import ParamError
from .core.plant import InputError, clip_input
from .core.rates import Rates, tick_steps
from .core.stage_sim import refusal
from .node_common import ManagedExperimentNode, run_node, wait_acked
from .process_exit import exit_process

IMAGES_READ_AGE_S = 0.1  # _images_read asks the graph at most this often (wall s)

REST_NS = 1_000_000_000  # sim time between trials (the stage rests at 0 V)


def trial_t0_ns(trial: int, duration_s: float) -> int:
    """Sim time of sample k = 0 of trial j: trials follow each other with REST_NS between them."""
    period = int(round(duration_s * 1e9)) + REST_NS
    return REST_NS + (trial - 1) * period


READERS_STEADY_S = 0.3   # an activated stage plays once its readers' counts stayed the same this long
READERS_WATCH_S = 0.02   # how often it looks at them meanwhile
ZERO_ACK_S = 0.5         # at most this long the last 0 V waits for its readers' acknowledgement
OK_RET, FAILURE_RET, ERROR_RET = (TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE,
                                  TransitionCallbackReturn.ERROR)


class StageNode(ManagedExperimentNode):
    schema_name = "stage_node"
    _zero_ack_s = ZERO_ACK_S  # the last 0 V's wait for acknowledgement (safe_stop may shorten it)

    def __init__(self, **kwargs):
        super().__init__("stage_node", **kwargs)
        self.driver = None          # the open device (configured, inactive or active)
        try:
            self._start()
        except BaseException:  # a stage that cannot start leaves no node (and no open device) behind
            if self.driver is not None:
                self.destroy_node()
            else:
                super().destroy_node()
            raise

    def _start(self):
        self.rates = Rates.from_params(self.p)
        self.driver_cls = stage_driver.load(self.p["driver"])
        self._boot = f"{os.getpid()}-{time.time_ns()}"
        if self.key is None and not self.p["allow_unauthenticated"]:
            raise ParamError("stage_node: auth_key_file is empty: without the run's key any process on the ROS "
                             "domain could get a feedforward played (make one with `mems-ilc key PATH` and give it "
                             "to every node, or set allow_unauthenticated: true on a bench of your own)")
        self.refused = Counter()    # feedforwards refused, by reason code
        self.held_for_readers = 0   # feedforwards that waited for the readers (a stage restarted mid-run)
        self._refusal_reported = 0.0
        self._make_publishers()
        wire.subscribe(self, "ilc/feedforward", self._on_feedforward)
        self._pending = None        # (run, trial, attempt, u) waiting to be played
        self._played = set()        # (run, trial, attempt) already played
        self._trial = None          # the trial being played
        self._last = None           # (run, trial, attempt) last played
        self._params_stale = False  # parameters changed during a trial: give them to the driver before the next
        self._lifecycle = "unconfigured"
        self._fault = ""            # why the last transition failed
        self._ready = False         # active, and the readers' wait is over
        self._seen_readers = None
        self._images_read_at = None  # (time.monotonic(), whether an image topic had a reader then)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = self.create_timer(self.tick_period_s(), self._tick, clock=steady)
        self._timer.cancel()
        self._watch = self.create_timer(READERS_WATCH_S, self._watch_readers, clock=steady)
        self._watch.cancel()
        self._status(wire.OK, "unconfigured", "idle", {})
        if self.p["lifecycle_autostart"]:
            for step in (self.trigger_configure, self.trigger_activate):
                if step() != OK_RET:
                    raise stage_driver.DriverError(f"stage_node: {self._fault or 'lifecycle_autostart failed'}")

    def _make_publishers(self):
        self.pub_clock = wire.publisher(self, "/clock")
        self.pub_applied = wire.publisher(self, "stage/applied_voltage")
        self.pub_trigger = wire.publisher(self, "stage/camera_trigger")
        self.pub_done = wire.publisher(self, "stage/trial_done")
        caps = self.driver_cls.capabilities
        self.pub_truth = wire.publisher(self, "stage/ground_truth") if stage_driver.TRUTH in caps else None
        self.pub_exposure = wire.publisher(self, "sim/exposure") if stage_driver.EXPOSURE in caps else None
        self.pub_status = diagnostics.watch(self, wire.publisher(self, "stage/status"))
        self.plots = diagnostics.PlotStreams(self, "plot/ground_truth")

    @property
    def sim(self):
        """The sim driver's StageSim (None for another driver or when no device is open)."""
        return getattr(self.driver, "sim", None)

    # ---- lifecycle
    def _transition(self, name: str, body) -> TransitionCallbackReturn:
        """Run a transition's body: a DriverError fails it (the state stays), anything else is an error
        (on_error follows); either way the reason is logged and kept for the status."""
        try:
            body()
        except stage_driver.DriverError as exc:
            self._fault = f"{name} failed: {exc}"
            self.get_logger().error(self._fault)
            self._status(wire.ERROR, self._fault, "idle", {})
            return FAILURE_RET
        except Exception as exc:  # noqa: BLE001 - rclpy would swallow it without a word
            self._fault = f"{name} raised {type(exc).__name__}: {exc}"
            self.get_logger().error(self._fault + "\n" + traceback.format_exc())
            return ERROR_RET
        return OK_RET

    def on_configure(self, state):
        def body():
            driver = self.driver_cls(self.p)
            driver.on_configure()
            self.driver, self._params_stale = driver, False
            self._enter("inactive", "configured: device open")
        return self._transition("configure", body)

    def on_activate(self, state):
        def body():
            self.driver.on_activate()
            self._ready, self._seen_readers = False, None
            self._enter("active", "active: waiting for the readers")
            self._watch.reset()
        return self._transition("activate", body)

    def on_deactivate(self, state):
        def body():
            self._output_zero("inactive")
            self.driver.on_deactivate()
        return self._transition("deactivate", body)

    def on_cleanup(self, state):
        def body():
            self.driver.on_cleanup()
            self.driver = None
            self._enter("unconfigured", "cleaned up: device closed")
        return self._transition("cleanup", body)

    def on_shutdown(self, state):
        def body():
            self._close_device("finalized")
            self._enter("finalized", "shut down")
        return self._transition("shutdown", body)

    def on_error(self, state):
        """After a transition raised: 0 V and the device closed, back to unconfigured; if even that
        fails, finalized."""
        def body():
            self._close_device("unconfigured")
            self._lifecycle = "unconfigured"
            self._status(wire.ERROR, self._fault or "error", "idle", {})
        return OK_RET if self._transition("error", body) == OK_RET else FAILURE_RET

    def _close_device(self, lifecycle: str):
        """0 V (if a device is open), the device closed, and the 0 V acknowledged by its readers (at
        most ZERO_ACK_S in all, or what safe_stop was given) so that a recorder still up holds it
        even when this process ends next."""
        if self.driver is None:
            return
        self._output_zero(lifecycle)
        self.driver.on_shutdown()
        self.driver = None
        wait_acked((self.pub_applied, self.pub_status._pub), self._zero_ack_s)

    def _enter(self, lifecycle: str, message: str):
        self._lifecycle = lifecycle
        self._status(wire.OK, message, "idle", {})

    def _output_zero(self, lifecycle: str):
        """Cut a trial short, forget a waiting feedforward, put 0 V out and say so (meta safe=1)."""
        self._trial, self._pending, self._ready = None, None, False
        self._timer.cancel()
        self._watch.cancel()
        volts = np.asarray(self.driver.output_zero(), dtype=float).reshape(-1, 1)
        self.pub_applied.publish(wire.series_msg({"run": 0, "trial": 0, "attempt": 0, "t0_ns": 0, "safe": 1,
                                                  "rate_hz": self.p["control_rate_hz"], "start": 0},
                                                 volts, key=self.key, raw=True))
        self._lifecycle = lifecycle
        self._status(wire.OK, "output 0 V", "safe", {})

    def safe_stop(self, ack_timeout_s: float = ZERO_ACK_S):
        """The stage's last act, on shutdown or when the node that started it dies: the shutdown
        transition (0 V, device closed); 0 V directly if the state machine cannot take it. The 0 V
        waits at most ack_timeout_s for its readers' acknowledgement."""
        self._zero_ack_s = ack_timeout_s
        try:
            if self.lifecycle_state in ("unconfigured", "inactive", "active"):
                self.trigger_shutdown()
        finally:
            try:
                self._close_device("finalized")
            finally:
                self._zero_ack_s = ZERO_ACK_S

    def destroy_node(self):
        """Whoever ends the node (run_node, an in-process graph, a test) ends it through shutdown: 0 V."""
        if self.context.ok():
            try:
                self.safe_stop()
            except Exception:  # noqa: BLE001 - the node is destroyed all the same; the traceback goes to its log
                self.get_logger().error("safe stop failed:\n" + traceback.format_exc())
        super().destroy_node()

    def tick_period_s(self) -> float:
        """Wall time between ticks: tick_s of sim time at real_time_factor, or as fast as it goes (0)."""
        rtf = self.p["real_time_factor"]
        return self.p["tick_s"] / rtf if rtf > 0 else 1e-4

    def params_changed(self):
        # a trial under way keeps the model it started with; the change applies from the next trial
        self._params_stale = self._trial is not None
        if not self._params_stale and self.driver is not None:
            self.driver.params_changed(self.p)
        # real_time_factor and tick_s: the timer runs at the new period from its next tick
        period_ns = int(round(self.tick_period_s() * 1e9))
        if self._timer.timer_period_ns != period_ns:
            self._timer.timer_period_ns = period_ns

    def _status(self, level, message, state, values):
        """stage/status: the state as a value, the limits the stage enforces, what it refused, and `boot`,
        which tells one start of this node from the next (the ILC re-runs a trial a restart cut short)."""
        values = dict(values, state=state, lifecycle=self._lifecycle, ready=int(self._ready), boot=self._boot,
                      driver=self.p["driver"], held_for_readers=self.held_for_readers, v_min_v=0.0,
                      v_max_v=float(self.p["v_max_v"]), interlock_policy=self.p["interlock_policy"],
                      **{f"refused_{k}": v for k, v in sorted(self.refused.items())})
        self.pub_status.publish(wire.status_msg("stage_node", level, message, values, key=self.key, raw=True))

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
        if self._lifecycle != "active":
            return self._reject("inactive", f"the stage is {self._lifecycle}: it plays only when active", meta)
        rates = self.rates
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
        if self._last is None and meta.get("matched") == "1":
            # trial 1 of a mems-ilc run, whose driver saw every writer and reader of the graph matched
            # (this node's included) before it started the run (tagged: only the run's nodes can say so)
            self._ready = True
            self._watch.cancel()
            self._timer.reset()
        elif self._ready and self._last is None:
            # the first feedforward since start-up plays once the readers' counts stayed steady for
            # READERS_STEADY_S from now too: the counts seen at activation are the readers this node
            # knows, not that the other nodes' writers and readers have matched each other (without this
            # wait, trial 1 of a --processes run lost its camera frames in 2 of 7 runs)
            self._ready, self._seen_readers = False, None
            self._watch.reset()
        elif self._ready:
            self._timer.reset()  # wake the player
        else:
            self.held_for_readers += 1  # the readers' watch wakes the player once they are all there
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
        """The interlock (with the parameters of now), then the safe samples to the driver."""
        if self._params_stale:
            self.driver.params_changed(self.p)
            self._params_stale = False
        key = {"run": run, "trial": trial, "attempt": attempt}
        reason = refusal(u, self.p["v_max_v"], self.p["interlock_policy"])
        if reason:  # nothing reaches the stage; the last good trial stays the last played
            self._reject("interlock", reason, key)
            return False
        u_safe, clip = clip_input(u, self.p["v_max_v"])
        try:
            self.driver.write(trial, attempt, u_safe)
        except (InputError, stage_driver.DriverError) as exc:
            self._reject("driver", f"the driver did not take trial {trial}: {exc}", key)
            return False
        if clip.total:
            rep = clip.as_dict()
            self.get_logger().error(f"interlock: trial {trial}: {rep['total']} samples out of [0, "
                                    f"{self.p['v_max_v']}] V clipped ({rep})")
            self._status(wire.WARN, "interlock clipped the feedforward", "playing", dict(rep, run=run, trial=trial))
        t0 = trial_t0_ns(trial, self.p["duration_s"])
        self._trial = dict(key, clip=clip, t0=t0, k=0)
        self._images_read_at = None  # a trial's first tick asks the graph afresh (a viewer attached between trials)
        self._played.add((run, trial, attempt))
        self._last = (run, trial, attempt)
        self._status(wire.OK, "playing", "playing", key)
        return True

    def _reader_outputs(self) -> tuple:
        """(topic, publisher) of the outputs whose readers an activated stage waits for: a (re)started
        stage must not play into the void."""
        outs = (("stage/applied_voltage", self.pub_applied), ("stage/trial_done", self.pub_done),
                ("stage/ground_truth", self.pub_truth), ("sim/exposure", self.pub_exposure))
        return tuple((t, pub) for t, pub in outs if pub is not None)

    def _watch_readers(self):
        """While active and not yet ready: every reader there and none more coming (the counts stayed the
        same for READERS_STEADY_S) makes the stage ready, and wakes the player if a trial waits."""
        if self._ready or self._lifecycle != "active":
            return self._watch.cancel()
        # every reader the graph shows, and this node's writer matched with each of them
        outs = self._reader_outputs()
        counts = tuple(self.count_subscribers(t) for t, _pub in outs)
        now = time.monotonic()
        if min(counts) == 0 or any(pub.get_subscription_count() < n for (_t, pub), n in zip(outs, counts)):
            self._seen_readers = None
        elif self._seen_readers is None or self._seen_readers[0] != counts:
            self._seen_readers = (counts, now)
        elif now - self._seen_readers[1] > READERS_STEADY_S:
            self._ready = True
            self._watch.cancel()
            if self._pending is None:
                return self._status(wire.OK, "ready", "idle", {})
            run, trial, attempt, _u = self._pending
            self._status(wire.OK, "ready", "queued", {"run": run, "trial": trial, "attempt": attempt})
            self._timer.reset()

    def _tick(self):
        if self._trial is None:
            if self._pending is None or not self._ready:
                self._timer.cancel()  # idle (or waiting for the readers): sleep until woken
                return
            run, trial, attempt, u = self._pending
            self._pending = None
            if not self._start_trial(run, trial, attempt, u):
                return
        tr = self._trial
        rates = self.rates
        dt_ns = int(round(1e9 / self.p["control_rate_hz"]))
        steps = rates.steps
        k0 = tr["k"]
        k1 = min(steps, k0 + tick_steps(self.p, rates, images_read=self._images_read))
        final = k1 >= steps
        hi = k1 + 1 if final else k1  # the instants [k0, k1), plus k = K at the end
        base = {"run": tr["run"], "trial": tr["trial"], "attempt": tr["attempt"], "t0_ns": tr["t0"]}
        got = self.driver.read(k0, hi)
        # /clock first: everything below happened at or before this instant
        clock = ClockMsg()
        wire.set_stamp(clock.clock, tr["t0"] + k1 * dt_ns)
        self.pub_clock.publish(clock)
        # applied voltage u(k) for k in [k0, k1)
        self.pub_applied.publish(wire.series_msg(
            dict(base, rate_hz=self.p["control_rate_hz"], start=k0), got.applied, key=self.key, raw=True))
        if self.pub_truth is not None:
            self._publish_truth(tr, base, k0, hi, dt_ns)
        if got.triggers and self.pub_exposure is not None:  # the tick's frames in one message (wire.exposure_runs)
            for f0, count, x in wire.exposure_runs([(f, self.driver.exposure(f)) for f, _k in got.triggers]):
                self.pub_exposure.publish(wire.series_msg(
                    {"run": tr["run"], "trial": tr["trial"], "attempt": tr["attempt"], "frame": f0, "frames": count,
                     "t0_ns": tr["t0"], "rate_hz": self.p["camera_rate_hz"], "start": f0},
                    x, wire.UM, key=self.key, raw=True))
        for f, k in got.triggers:
            meta = {"run": tr["run"], "trial": tr["trial"], "attempt": tr["attempt"], "frame": f}
            self.pub_trigger.publish(wire.trigger_msg(meta, tr["t0"] + int(k) * dt_ns, key=self.key, raw=True))
        tr["k"] = k1
        if final:
            self._finish(tr, steps)

    def _images_read(self) -> bool:
        """Whether frames may travel on an image topic: any sensor_msgs/Image topic of the graph has a
        reader (camera/image_raw, camera_node's image_topic under any name or remap, and any other:
        then the stage ticks tick_s, which costs time only). The graph is asked at most every
        IMAGES_READ_AGE_S of wall time within a trial (a fast trial ticks every few ms) and afresh at
        each trial's first tick: a reader that appears counts from the tick after that."""
        now = time.monotonic()
        if self._images_read_at is None or now - self._images_read_at[0] >= IMAGES_READ_AGE_S:
            read = any(wire.IMAGE_TYPE in types and self.count_subscribers(name) > 0
                       for name, types in self.get_topic_names_and_types())
            self._images_read_at = (now, read)
        return self._images_read_at[1]

    def _publish_truth(self, tr, base, k0, hi, dt_ns):
        """The ground truth at its instants in [k0, hi) (a driver with TRUTH)."""
        rates = self.rates
        ts = rates.truth_steps  # sorted: the instants in [k0, hi) without a scan of the trial
        sel = ts[np.searchsorted(ts, k0):np.searchsorted(ts, hi)]
        if len(sel):
            x = self.driver.truth(sel)
            self.pub_truth.publish(wire.series_msg(
                dict(base, rate_hz=self.p["ground_truth_rate_hz"], start=int(sel[0] // rates.n_per_truth)),
                x, wire.UM, key=self.key, raw=True))
            self.plots.publish("plot/ground_truth", tr["t0"] + sel * dt_ns, x)

    def _finish(self, tr, steps):
        rep = tr["clip"].as_dict()
        values = dict(run=tr["run"], trial=tr["trial"], attempt=tr["attempt"], boot=self._boot, t0_ns=tr["t0"],
                      samples=steps, frames=len(self.rates.frame_steps), clipped=rep["total"],
                      clipped_nonfinite=rep["nonfinite"], clipped_below=rep["below_zero"],
                      clipped_above=rep["above_v_max"])
        self.pub_done.publish(wire.status_msg("stage_node", wire.OK, f"trial {tr['trial']} done", values,
                                              key=self.key, raw=True))
        self._trial = None
        self._status(wire.OK, "idle", "idle", {"run": tr["run"], "last_trial": tr["trial"]})


def main(args=None):
    """The node's process (its console script): run_node, then exit_process with its code."""
    exit_process(run_node(StageNode, args))


if __name__ == "__main__":
    main()
