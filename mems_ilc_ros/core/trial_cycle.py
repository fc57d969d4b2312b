"""The ILC's trial cycle as a state machine without I/O: events in, actions out.

ilc_node turns its messages, service calls and timer ticks into the events below and carries out
the actions the cycle returns (publish, save the state file, answer the service, log); run_core
drives the very same cycle with the simulated stage, camera and estimator, so the rules of a trial
(when it is played again, taken back, counted, resumed) live here and nowhere else:

- a trial is learnt from only when the stage reported it done, its frames (or the estimate) are in,
  enough frames are good, and the applied voltage the stage reported equals what was sent;
- otherwise it is played again with the same input as a new attempt, up to max_repeats;
- a learnt trial counts only once the recorder confirms it is on disk (when a recorder is there);
  a lost one is taken back (the learner's step undone) and played again;
- a run starts only when the stage's voltage limits equal the ILC's;
- a feedforward the stage has not reported queued or playing is sent again (a flood of forged
  messages may have pushed it out of the stage's queue);
- every message that did not come from a node of the run is counted, never acted on.

Times are monotonic seconds, given with each event, so tests run in milliseconds.
"""
from __future__ import annotations

import enum
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .assembly import AssemblyError, TrialBuffer
from .learner import Learner, TrialRecord, state_of_snapshot
from .model import PAPER, Model

STATE_VERSION = 4  # 2: the learner's guard state per stage; 3: a pending trial's counts; 4: the phase names
RESUME_SETTLE_S = 1.0  # a resumed ILC waits this long after reconnecting before it sends
RESEND_AFTER_S = 2.0   # a feedforward the stage has not reported queued after this long is sent again
GAIN_BOUND = 2.0       # measurements beyond GAIN_BOUND * h(v_max) are outside what the device reaches
REACH_MARGIN_UM = 5.0  # ... with this margin on either side


class TrialId(NamedTuple):
    """What every message of a trial names: the run (a start after a reset), the 1-based trial and
    its attempt (1 + the times it was played again)."""

    run: int
    trial: int
    attempt: int


class Phase(enum.Enum):
    IDLE = "idle"              # no run, or reset
    STARTING = "starting"      # started, waiting for the stage's limits (or, resumed, for the graph)
    PLAYING = "playing"        # feedforward sent, the stage has not reported the trial done
    COLLECTING = "collecting"  # trial done, waiting for frames and the estimate
    CONFIRMING = "confirming"  # learnt, waiting for the recorder to confirm the trial on disk
    DONE = "done"              # every trial done
    ERROR = "error"            # stopped; ilc/start plays the failed trial again


ACTIVE = (Phase.STARTING, Phase.PLAYING, Phase.COLLECTING, Phase.CONFIRMING)


def run_state(phase: Phase) -> str:
    """The coarse state the driver reads: idle, running, done or error."""
    return "running" if phase in ACTIVE else phase.value


# ---- events
@dataclass
class Start:
    now: float


@dataclass
class Reset:
    now: float


@dataclass
class Tick:
    now: float
    connected: bool = True        # every topic the cycle needs has its peers (a resumed ILC waits for it)
    recorder_present: bool = False


@dataclass
class StageStatus:
    now: float
    boot: str | None
    state: str = ""                      # the stage's state value: idle, playing, refused, ...
    key: TrialId | None = None           # the trial the status names
    limits: tuple | None = None          # (v_min, v_max) the stage enforces
    refused: str = ""                    # why the stage refused the feedforward that `key` names


@dataclass
class TrialDone:
    now: float
    key: TrialId
    boot: str | None
    clipped: int = 0


@dataclass
class Applied:
    now: float
    key: TrialId
    start: int
    values: np.ndarray


@dataclass
class Truth:
    now: float
    key: TrialId
    start: int
    values: np.ndarray


@dataclass
class Frame:
    now: float
    key: TrialId
    index: int
    x_um: np.ndarray
    score: np.ndarray


@dataclass
class Estimate:
    now: float
    key: TrialId
    x_um: np.ndarray


@dataclass
class Beta:
    now: float
    key: TrialId
    beta: np.ndarray
    correction: bool
    clamped: np.ndarray


@dataclass
class RecorderStatus:
    now: float
    boot: str
    recorded: set
    incomplete: set


@dataclass
class Forged:
    """A message without the run's tag (or with a wrong one), or malformed: counted, never used."""

    now: float
    topic: str
    reason: str = "tag"


# ---- actions
@dataclass
class Send:
    key: TrialId
    u: np.ndarray
    beta_prior: np.ndarray | None = None


@dataclass
class PublishReference:
    run: int
    reference: np.ndarray


@dataclass
class PublishMetrics:
    run: int
    summary: dict
    used: dict


@dataclass
class Status:
    level: int            # 0 OK, 1 WARN, 2 ERROR (diagnostic_msgs levels)
    text: str
    values: dict


@dataclass
class SaveState:
    """The cycle's state after a step, for a state file: snapshot holds copies of its arrays, or read-only
    ones (the trials' measured RMS) shared with the learner (quick to take); state, its JSON-able form,
    is made when it is asked for (only a node with a state file does)."""
    snapshot: dict

    @property
    def state(self) -> dict:
        return state_file_of_snapshot(self.snapshot)


@dataclass
class Log:
    level: int
    text: str


@dataclass
class Reply:
    success: bool
    message: str


OK, WARN, ERROR = 0, 1, 2
EVENTS = ("repeats", "resent")  # counts of what the cycle did; every other count is of something refused


def count_values(counts) -> dict:
    """The cycle's counts as the key values of ilc/status and ilc/metrics: count_<what it did> and
    refused_<what it refused> (forged, malformed, applied_mismatch, frames_implausible, ...)."""
    return {(f"count_{k}" if k in EVENTS else f"refused_{k}"): v for k, v in sorted(counts.items())}
USED_KEYS = ("frames", "truth", "applied", "estimates", "betas")


def record_counts(frames: int, truth: int, applied: int, estimates: int, betas: int) -> dict:
    """What a trial's learning used (record_* values of ilc/metrics), for the recorder's ledger."""
    return {f"record_{k}": v for k, v in zip(USED_KEYS, (frames, truth, applied, estimates, betas))}


def reachable_range_um(v_max: float, model: Model = PAPER) -> tuple[float, float]:
    """Where the device can be: [-margin, GAIN_BOUND h(v_max) + margin] (eq. 4 with beta <= GAIN_BOUND)."""
    return -REACH_MARGIN_UM, GAIN_BOUND * float(model.static_map(v_max)) + REACH_MARGIN_UM


def screen_frames(frames: np.ndarray, v_max: float, model: Model | float, frame_dt_s: float) -> np.ndarray:
    """Frames (n, F) with implausible positions set to NaN (like an occluded frame): outside the
    reachable range, or a step from the last accepted frame faster than the device can move
    (|x'| = p |beta h(u) - x| <= p (hi - lo), eq. 1). model: the model (or, for the paper's map,
    only its pole in rad/s)."""
    if not isinstance(model, Model):
        model = Model(PAPER.gain_poly, model, PAPER.v_valid, PAPER.branch_start_v)
    lo, hi = reachable_range_um(v_max, model)
    out = np.where((frames >= lo) & (frames <= hi), frames, np.nan)
    max_step = model.pole_rad_s * (hi - lo) * frame_dt_s
    for row in out:
        last, vals = None, row.tolist()  # Python floats: the same IEEE operations, without numpy's per-item cost
        for f, v in enumerate(vals):
            if not math.isfinite(v):
                continue
            if last is not None and abs(v - vals[last]) > max_step * (f - last):
                row[f] = np.nan
                continue
            last = f
    return out


@dataclass
class _Awaiting:
    key: TrialId
    rec: TrialRecord
    u_next: np.ndarray
    before: dict
    summary: dict
    used: dict
    since: float
    boot: str | None


@dataclass
class TrialCycle:
    """ilc_node's logic: p is ilc_node's parameter block (core/params.py)."""

    p: dict
    warn: object = print
    learner: Learner = None
    phase: Phase = Phase.IDLE
    run: int = 0
    counts: Counter = field(default_factory=Counter)   # what was refused or repeated, by kind

    def __post_init__(self):
        if self.learner is None:
            self.learner = Learner.from_params(self.p, warn=self.warn)
        self.stage_boot = None
        self.stage_limits = None
        self.recorder_boot = None
        self.recorded = set()
        self.beta_last = None
        self._resume = None
        self._out = []
        self._recorder_present = False  # a recorder publishes on the graph (a property of the graph, not of a run)
        self._clear()

    # ---- bookkeeping
    def _clear(self):
        self.awaiting = None
        self.trial, self.attempt = 0, 1
        self.u = None
        self.records = []
        self.buf = None
        self.est = None
        self.beta = None
        self.sent_at = self.last_send_at = None
        self.stage_has_it = False
        self.play_boot = None
        self.sent_boot = None
        self.started_at = None

    @property
    def key(self) -> TrialId:
        return TrialId(self.run, self.trial, self.attempt)

    def _emit(self, *actions):
        self._out.extend(actions)

    def _status(self, level, text, **extra):
        values = {"state": run_state(self.phase), "phase": self.phase.value, "run": self.run,
                  "trial": self.trial, "attempt": self.attempt, "trials": self.p["trials"],
                  "done_trials": len(self.records)}
        values.update(count_values(self.counts))
        values.update(extra)
        self._emit(Status(level, text, values))

    def _error(self, text):
        self.phase = Phase.ERROR
        self._emit(Log(ERROR, text))
        self._status(ERROR, text)

    def _mine(self, key) -> bool:
        return self.phase in (Phase.PLAYING, Phase.COLLECTING) and key == self.key

    # ---- the one entry point
    def handle(self, event) -> list:
        """Feed one event; returns the actions to carry out, in order."""
        self._out = []
        getattr(self, "_on_" + type(event).__name__.lower())(event)
        out, self._out = self._out, []
        return out

    # ---- services
    def _on_start(self, ev: Start):
        if self.phase in ACTIVE:
            self._emit(Reply(True, f"already running trial {self.trial}"))
        elif self.phase is Phase.ERROR and self.u is not None:
            self._emit(Reply(True, f"repeating trial {self.trial} (attempt {self.attempt + 1})"))
            self._send(ev.now, self.trial, self.u, self.attempt + 1)
        elif self.phase is Phase.DONE and len(self.records) < self.p["trials"]:
            self._emit(Reply(True, f"continuing with trial {self.trial + 1}"))
            self._send(ev.now, self.trial + 1, self.u)
        elif self.phase is Phase.DONE:
            self._emit(Reply(False, "experiment complete: call ilc/reset to start over"))
        else:
            self.run += 1
            self._clear()
            self.phase = Phase.STARTING
            self.started_at = ev.now
            self._emit(Reply(True, f"run {self.run} started"), PublishReference(self.run, self.learner.reference))
            self._begin(ev.now)

    def _begin(self, now):
        """Trial 1 of a started run, once the stage's voltage limits are known and equal the ILC's."""
        if self.phase is not Phase.STARTING or self._resume is not None:
            return
        if self.stage_limits is None:
            if now - self.started_at > self.p["wait_timeout_s"]:
                self._error(f"stage_node's voltage limits not seen within {self.p['wait_timeout_s']:.1f} s "
                            "(is stage_node running, with this run's key?)")
            return
        mine = (0.0, float(self.p["v_max_v"]))
        if tuple(map(float, self.stage_limits)) != mine:
            return self._error(f"voltage limits disagree: stage_node [{self.stage_limits[0]:g}, "
                               f"{self.stage_limits[1]:g}] V, ilc_node [{mine[0]:g}, {mine[1]:g}] V: "
                               "the run does not start")
        self._send(now, 1, self.learner.first_input())

    def _on_reset(self, ev: Reset):
        """A reset ends the run: its data are ignored from now on, the next start is a new run."""
        self.run += 1
        self._clear()
        self._resume = None
        self.learner = Learner.from_params(self.p, warn=self.warn)
        self.phase = Phase.IDLE
        self._status(OK, "idle")
        self._emit(Reply(True, f"reset; next start is run {self.run + 1}"))

    # ---- parameters
    def check_params(self, values: dict) -> str | None:
        """Why a candidate parameter set cannot apply now, or None."""
        if self.phase is not Phase.IDLE and values["n_stages"] != self.p["n_stages"]:
            return "n_stages cannot change during a run (call ilc/reset first)"
        # a trial under way (sent, or learnt and waiting for the recorder) counts: it would end the run
        # past the new number
        begun = self.trial if self.phase in (Phase.PLAYING, Phase.COLLECTING, Phase.CONFIRMING) else 0
        if values["trials"] < max(len(self.records), begun):
            return (f"trials {values['trials']} is below the {max(len(self.records), begun)} trials already "
                    f"done or under way")
        try:
            Learner.from_params(values, warn=lambda _msg: None)
        except ValueError as exc:
            return str(exc)
        return None

    def apply_params(self, values: dict):
        """gamma, trials, ... take effect from the next update; the reference only after a reset, and
        what the run has learnt (best input, measured errors, a stop of learning) is kept."""
        old = self.learner
        self.p = dict(values)
        self.learner = Learner.from_params(self.p, warn=self.warn)
        if self.phase is not Phase.IDLE:
            self.learner.reference = old.reference
            self.learner.restore(old.snapshot())

    # ---- sending
    def _send(self, now, trial, u, attempt=1):
        n, steps = self.p["n_stages"], self.learner.rates.steps
        u = np.asarray(u, dtype=float)
        if u.shape != (n, steps) or not np.all(np.isfinite(u)) or u.min() < 0 or u.max() > self.p["v_max_v"]:
            # never send what the stage would refuse; the last good feedforward stays
            return self._error(f"trial {trial}: computed feedforward is invalid (shape {u.shape}, "
                               f"finite {bool(np.all(np.isfinite(u)))}); kept the last good one")
        self.trial, self.attempt, self.u = trial, attempt, u
        self.buf = TrialBuffer(n, self.learner.rates)
        self.est = self.beta = None
        self.sent_at = self.last_send_at = now
        self.stage_has_it = False
        self.play_boot = None
        self.sent_boot = self.recorder_boot
        self.phase = Phase.PLAYING
        self._emit(SaveState(self.snapshot()), Send(self.key, u, self.beta_last))
        self._status(OK, f"running trial {trial}")

    # ---- the stage
    def _on_stagestatus(self, ev: StageStatus):
        if ev.limits is not None:
            self.stage_limits = tuple(ev.limits)
        if ev.state in ("queued", "playing") and self._mine(ev.key):
            self.stage_has_it = True  # the stage holds this trial's feedforward: no need to send it again
        if ev.state == "playing" and self.play_boot is None and self._mine(ev.key):
            self.play_boot = ev.boot
        restarted = ev.boot is not None and self.stage_boot is not None and ev.boot != self.stage_boot
        if ev.boot is not None:
            self.stage_boot = ev.boot
        if restarted and self.phase is Phase.PLAYING:
            return self._repeat(ev.now, "stage_node restarted during the trial")
        if ev.refused and self._mine(ev.key) and self.phase is Phase.PLAYING:
            # only a tagged feedforward of this run names the trial in a refusal the cycle sees
            return self._error(f"trial {self.trial}: stage_node refused this run's feedforward: {ev.refused}")
        if self.phase is Phase.STARTING:
            self._begin(ev.now)

    def _on_trialdone(self, ev: TrialDone):
        if not self._mine(ev.key) or self.phase is not Phase.PLAYING:
            return
        if self.play_boot is not None and ev.boot not in (None, self.play_boot):
            # begun by one start of stage_node, finished by the next: never merge the halves
            return self._repeat(ev.now, "stage_node restarted during the trial")
        self.buf.done_at = ev.now
        self.buf.stage_report = {"clipped": ev.clipped}
        self.phase = Phase.COLLECTING
        self._check(ev.now)

    # ---- the trial's data
    def _add(self, ev, add):
        if not self._mine(ev.key):
            return
        try:
            add()
        except AssemblyError as exc:
            self.counts["malformed"] += 1
            self._emit(Log(WARN, f"{type(ev).__name__.lower()} dropped: {exc}"))
            return
        self._check(ev.now)

    def _on_applied(self, ev: Applied):
        self._add(ev, lambda: self.buf.add_applied(ev.start, ev.values))

    def _on_truth(self, ev: Truth):
        self._add(ev, lambda: self.buf.add_truth(ev.start, ev.values))

    def _on_frame(self, ev: Frame):
        self._add(ev, lambda: self.buf.add_frame(ev.index, ev.x_um, ev.score))

    def _on_estimate(self, ev: Estimate):
        def put():
            if ev.x_um.shape != self.learner.reference.shape:
                raise AssemblyError(f"estimate of shape {ev.x_um.shape}, expected {self.learner.reference.shape}")
            self.est = ev.x_um
        self._add(ev, put)

    def _on_beta(self, ev: Beta):
        def put():
            if ev.beta.shape != (self.p["n_stages"],):
                raise AssemblyError(f"beta for {ev.beta.shape[0]} stages, expected {self.p['n_stages']}")
            self.beta = (ev.beta.copy(), bool(ev.correction), np.asarray(ev.clamped, dtype=bool))
        self._add(ev, put)

    def _on_forged(self, ev: Forged):
        self.counts[f"{ev.reason}_{ev.topic.replace('/', '_')}"] += 1
        self.counts["forged" if ev.reason == "tag" else "malformed_total"] += 1

    # ---- time
    def _on_tick(self, ev: Tick):
        if self._resume is not None:
            if not ev.connected or ev.now - self.started_at < RESUME_SETTLE_S:
                return
            trial, u, attempt = self._resume
            self._resume = None
            return self._send(ev.now, trial, u, attempt)
        if self.p["autostart"] and self.phase is Phase.IDLE and self.run == 0 and ev.connected:
            return self._on_start(Start(ev.now))  # once, at start-up; after a reset ilc/start starts
        if self.phase is Phase.STARTING:
            return self._begin(ev.now)
        if self.phase is Phase.CONFIRMING:
            return self._check_recorded(ev.now, ev.recorder_present)
        if self.phase is Phase.PLAYING and not self.stage_has_it and ev.now - self.last_send_at >= RESEND_AFTER_S:
            self.counts["resent"] += 1
            self.last_send_at = ev.now
            self._emit(Log(WARN, f"trial {self.trial}: stage_node has not queued it after {RESEND_AFTER_S:.0f} s: "
                                 "sent again"),
                       Send(self.key, self.u, self.beta_last))
        self._recorder_present = ev.recorder_present
        self._check(ev.now)

    def _check(self, now):
        if self.phase is Phase.PLAYING:
            limit = self.p["wait_timeout_s"] + self.p["duration_s"]  # the stage plays at real time at the slowest
            if now - self.sent_at > limit:
                self._error(f"trial {self.trial}: stage_node did not report the trial done within {limit:.1f} s "
                            "(is stage_node running?)")
            return
        if self.phase is not Phase.COLLECTING:
            return
        buf, wait = self.buf, self.p["wait_timeout_s"]
        waited = now - buf.done_at
        if not (buf.frames_complete and buf.u_complete) and waited < wait:
            return
        if buf.frames_received == 0:
            return self._repeat(now, "no camera frames arrived (is camera_node running?)", missing="camera_node")
        if not buf.truth_complete:
            return self._error(f"trial {self.trial}: ground truth incomplete (stage_node)")
        if not buf.u_complete:
            return self._repeat(now, "the applied voltage did not all arrive (stage_node)", missing="stage_node")
        if not np.array_equal(buf.u, self.u):
            self.counts["applied_mismatch"] += 1
            return self._repeat(now, "stage_node applied an input the ILC did not send: not learnt from")
        estimator = self.learner.mode == "estimator"
        frames = self._screened(buf.frames)
        if self.learner.needs_repeat(frames):
            return self._repeat(now, f"{self.learner.good_fraction(frames):.0%} good frames, fewer than "
                                     f"min_good_frames {self.p['min_good_frames']:.0%}",
                                missing="camera_node" if buf.frames_received < buf.frames_expected else None)
        if estimator and (self.est is None or self.beta is None):
            if waited < 2 * wait:
                return
            return self._repeat(now, "no estimate arrived (is estimator_node running?)", missing="estimator_node")
        if buf.frames_received < buf.frames_expected:
            self._emit(Log(WARN, f"trial {self.trial}: {buf.frames_expected - buf.frames_received} frames "
                                 f"missing {buf.missing_frames()}; learning from the rest"))
        self._learn(now, frames)

    def _screened(self, frames):
        rates = self.learner.rates
        out = screen_frames(frames, self.p["v_max_v"], self.learner.model, rates.n_per_frame * rates.grid.dt)
        bad = int(np.count_nonzero(np.isfinite(frames) & ~np.isfinite(out)))
        if bad:
            self.counts["frames_implausible"] += bad
            self._emit(Log(WARN, f"trial {self.trial}: {bad} measurements outside what the device can reach: "
                                 "rejected like occluded frames"))
        return out

    def _repeat(self, now, why, missing=None):
        """Play the same input again as a new attempt of the same trial, up to max_repeats; `missing`
        (a value of the status) names the node whose data did not come."""
        if self.attempt > self.p["max_repeats"]:
            return self._error(f"trial {self.trial}: {why}; gave up after {self.attempt} attempts")
        self.counts["repeats"] += 1
        self._emit(Log(WARN, f"trial {self.trial} attempt {self.attempt}: {why}: repeating with the same input"))
        self._status(WARN, f"repeating trial {self.trial}: {why}", **({"missing": missing} if missing else {}))
        self._send(now, self.trial, self.u, self.attempt + 1)

    def _learn(self, now, frames):
        estimator = self.learner.mode == "estimator"
        x_est = self.est if estimator else None
        beta, clamped = None, False
        if x_est is not None and self.beta is not None:
            clamped = self.beta[2]
            if self.beta[1]:
                beta = self.beta[0]
        before = self.learner.snapshot()  # to take the step back if the recorder loses this trial
        upd = self.learner.step(self.u, frames, x_est, clamped)
        rec = TrialRecord(self.trial, self.learner.score(self.buf.truth, frames, x_est), beta, upd.clipped,
                          self.attempt, self.learner.frozen or "on", int(self.buf.stage_report.get("clipped", 0)))
        rates = self.learner.rates
        used = record_counts(self.buf.frames_received, len(rates.truth_steps), rates.steps, int(estimator),
                             int(estimator and self.beta is not None))
        summary = dict(rec.summary(), **count_values(self.counts))
        self._emit(PublishMetrics(self.run, summary, used))
        self.awaiting = _Awaiting(self.key, rec, upd.u_next, before, summary, used, now, self.sent_boot)
        self.phase = Phase.CONFIRMING
        self._check_recorded(now, self._recorder_present)

    # ---- the recorder's confirmation
    def _on_recorderstatus(self, ev: RecorderStatus):
        if ev.boot != self.recorder_boot:
            if self.recorder_boot is not None:
                self._emit(Log(WARN, f"trial_recorder restarted (boot {ev.boot}); its bag holds "
                                     f"{len(ev.recorded)} trials"))
            self.recorder_boot = ev.boot
            self.recorded = set(ev.recorded)
        else:
            self.recorded |= set(ev.recorded)
        aw = self.awaiting
        if aw is not None and aw.key in ev.incomplete and aw.key not in self.recorded:
            return self._take_back(ev.now, "trial_recorder did not get all of this trial's messages", repeat=True)
        if self.phase is Phase.CONFIRMING:
            self._check_recorded(ev.now, True)

    def _check_recorded(self, now, recorder_present):
        aw = self.awaiting
        if aw is None:
            return
        if aw.key in self.recorded or not (recorder_present or self.recorder_boot is not None):
            return self._commit(now)
        if aw.boot is not None and self.recorder_boot != aw.boot:
            # the recorder that recorded this trial from its start died; its successor's bag does not hold it
            return self._take_back(now, "trial_recorder restarted and its bag lost this trial", repeat=True)
        if aw.boot is None and self.recorder_boot is not None:
            aw.boot = self.recorder_boot
        if now - aw.since > self.p["wait_timeout_s"]:
            self._take_back(now, f"trial_recorder did not confirm the trial within {self.p['wait_timeout_s']:.1f} s "
                                 "(is it running?); call ilc/start to play it again", repeat=False)

    def _take_back(self, now, why, repeat: bool):
        """The learnt step is undone; the trial is played again with the same input (or on ilc/start)."""
        aw, self.awaiting = self.awaiting, None
        self.learner.restore(aw.before)
        self.phase = Phase.COLLECTING  # the trial's data are in; what follows decides
        if repeat:
            return self._repeat(now, why)
        self._error(f"trial {self.trial} attempt {self.attempt}: {why}")

    def _commit(self, now):
        aw, self.awaiting = self.awaiting, None
        if self.learner.frozen_stages != aw.before["frozen"]:
            self._emit(Log(ERROR, f"trial {self.trial}: learning stopped: {self.learner.frozen}; "
                                  "the best feedforward so far is replayed"))
            self._status(WARN, f"learning stopped: {self.learner.frozen}", learning="stopped")
        self.records.append(aw.rec)
        if self.beta is not None:
            self.beta_last = self.beta[0]
        self.u = aw.u_next  # the state file says: trial done, its metrics due, the next input
        more = len(self.records) < self.p["trials"]
        self.phase = Phase.PLAYING if more else Phase.DONE
        self._emit(SaveState(self.snapshot(pending_metrics=aw.summary, pending_record=aw.used)))
        if more:
            self._send(now, self.trial + 1, aw.u_next)
        else:
            self.buf = None
            self._emit(SaveState(self.snapshot()))
            self._status(OK, f"done: {len(self.records)} trials")

    # ---- state kept across a crash
    def snapshot(self, pending_metrics=None, pending_record=None) -> dict:
        """state()'s values with the arrays copied (the learner's read-only ones shared), not yet lists
        (SaveState)."""
        return {"version": STATE_VERSION, "kind": STATE_KIND, "run": self.run, "phase": self.phase.value,
                "trial": self.trial, "attempt": self.attempt, "u": None if self.u is None else self.u.copy(),
                "records": len(self.records), "pending_metrics": pending_metrics, "pending_record": pending_record,
                "beta_last": None if self.beta_last is None else np.array(self.beta_last, dtype=float),
                "learner": self.learner.snapshot()}

    def state(self, pending_metrics=None, pending_record=None) -> dict:
        return state_file_of_snapshot(self.snapshot(pending_metrics, pending_record))

    def resume(self, st: dict, now: float) -> list:
        """Carry on from a state file: the trial under way is played again as its next attempt, once
        the graph is connected again (messages sent before discovery are lost)."""
        self._out = []
        self.run = st["run"]
        self.learner.restore(st["learner"])
        self.records = [None] * st["records"]
        self.beta_last = None if st["beta_last"] is None else np.array(st["beta_last"])
        u = None if st["u"] is None else np.array(st["u"])
        if st["pending_metrics"] is not None:  # published or not before the crash: publish (again)
            self._emit(PublishMetrics(self.run, st["pending_metrics"], st.get("pending_record") or {}))
        self._emit(PublishReference(self.run, self.learner.reference))
        self.trial, self.attempt, self.u = st["trial"], st["attempt"], u
        if st["phase"] == Phase.DONE.value:
            self.phase = Phase.DONE
            self._status(OK, f"resumed: done: {len(self.records)} trials")
        else:
            self.phase = Phase.STARTING
            self.started_at = now
            self._resume = (st["trial"], u, st["attempt"] + 1)
            text = f"resumed: trial {st['trial']} attempt {st['attempt']} interrupted, re-run"
            self._emit(Log(WARN, f"resumed run {self.run}: trial {st['trial']} attempt {st['attempt']} was under "
                                 f"way; it is re-run as attempt {st['attempt'] + 1}"))
            self._status(WARN, text)
        out, self._out = self._out, []
        return out


STATE_KIND = "mems_ilc_ros.ilc_state"


def state_file_of_snapshot(snapshot: dict) -> dict:
    """TrialCycle.snapshot() as the JSON-able values of a state file."""
    out = dict(snapshot, learner=state_of_snapshot(snapshot["learner"]))
    for k in ("u", "beta_last"):
        if out[k] is not None:
            out[k] = out[k].tolist()
    return out
