"""What ilc_node learns with: the reference, the ILC law (eq. 5 or a designed one, chosen once), the
divergence guard, and the scores of a trial."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import ilc as ilc_mod
from . import model as model_mod
from .metrics import trial_metrics
from .rates import Rates
from .references import build

METRIC_KEYS = ("rms_10hz_um", "rms_100hz_um", "max_abs_100hz_um", "rms_estimator_um")


@dataclass
class TrialRecord:
    trial: int
    metrics: list            # per stage dicts of METRIC_KEYS
    beta: np.ndarray | None  # per stage, estimator mode with beta correction
    clipped: int             # samples the learner held at a limit for the next trial
    attempts: int = 1        # 1 + repeats for too few good frames
    learning: str = "on"     # "on", or why learning stopped (the best input so far is replayed)
    interlock_clipped: int = 0  # samples of this trial's input the stage's interlock changed

    def summary(self) -> dict:
        out = {"trial": self.trial, "attempts": self.attempts, "learning": self.learning,
               "interlock_clipped": self.interlock_clipped}
        for key in METRIC_KEYS:
            vals = [m[key] for m in self.metrics]
            out[key] = None if vals[0] is None else float(np.mean(vals))
        out["beta"] = None if self.beta is None else float(np.mean(self.beta))
        if len(self.metrics) > 1:
            out["stages"] = [dict(m, beta=None if self.beta is None else float(self.beta[i]))
                             for i, m in enumerate(self.metrics)]
        return out


def _frozen_copy(values) -> np.ndarray:
    """A read-only float copy: a trial's measured RMS, shared by the learner's snapshots. Its values lie
    over bytes, so no holder can make it writeable again (an array owning its data can)."""
    a = np.asarray(values, dtype=float)
    return np.frombuffer(a.tobytes(), dtype=float).reshape(a.shape)


def state_of_snapshot(snapshot: dict) -> dict:
    """Learner.snapshot() as JSON-able values: lists, None for a best RMS still infinite."""
    return {"best_rms": [None if not np.isfinite(b) else float(b) for b in snapshot["best_rms"]],
            "best_u": None if snapshot["best_u"] is None else snapshot["best_u"].tolist(),
            "measured": [list(map(float, m)) for m in snapshot["measured"]], "frozen": list(snapshot["frozen"])}


@dataclass
class Learner:
    """What ilc_node runs: reference, eq. 5 in the chosen mode, scores, trial bookkeeping."""

    rates: Rates
    reference: np.ndarray       # (n, K+1) um
    gamma: float
    mode: str
    first: str
    v_max: float
    bound: ilc_mod.ConvergenceReport
    min_good_frames: float = 0.5
    divergence_trials: int = 3
    divergence_factor: float = 2.0
    law: str = "p_type"              # eq. 5, or a designed law (beyond the paper)
    q_cutoff_hz: float = 50.0
    norm_lambda: float = 0.01
    norm_weights: str = "column"
    model: model_mod.Model = model_mod.PAPER  # eq. 1-2: inverse map, convergence bound, norm-optimal's T
    divergence_floor_um: float = 1.0  # the guard acts only on a stage whose measured RMS is above this
    # the divergence guard works per stage: a stage that diverges stops learning and replays its
    # best input, the others go on (an array's stages are separate devices)
    frozen_stages: list = field(default_factory=list)   # per stage: why its learning stopped, "" while it goes on
    best_rms: np.ndarray | None = None   # (n,) measured RMS of each stage's best trial so far
    best_u: np.ndarray | None = None     # (n, K) the input of that trial
    measured: list = field(default_factory=list)        # per trial: (n,) measured RMS
    _before: tuple = field(default=(0, None), init=False, repr=False, compare=False)  # _best_before's

    def __post_init__(self):
        n = self.reference.shape[0]
        if not self.frozen_stages:
            self.frozen_stages = [""] * n
        if self.best_rms is None:
            self.best_rms = np.full(n, np.inf)
        self._update = self._law()

    @property
    def frozen(self) -> str:
        """Why learning stopped ("" while every stage learns); stages named in an array."""
        if len(self.frozen_stages) == 1:
            return self.frozen_stages[0]
        return "; ".join(f"stage {i}: {why}" for i, why in enumerate(self.frozen_stages) if why)

    def snapshot(self) -> dict:
        """What the learner has learnt, its arrays copied: quick to take at every step (at 64 devices the
        best input alone is 128 000 numbers), and what restore() and state_of_snapshot() take. The
        trials' measured RMS are read-only arrays, shared: a copy of each, three times a trial, made a
        trial's cost grow with the trials before it (3000 trials: 36 % of the run)."""
        return {"best_rms": np.array(self.best_rms, dtype=float),
                "best_u": None if self.best_u is None else self.best_u.copy(),
                "measured": list(self.measured), "frozen": list(self.frozen_stages)}

    def state(self) -> dict:
        """What the learner has learnt, as JSON-able values (the ILC node's state file)."""
        return state_of_snapshot(self.snapshot())

    def restore(self, state: dict):
        """The inverse of state() and of snapshot(); a state of another shape (number of stages) is refused."""
        n = self.reference.shape[0]
        if len(state["frozen"]) != n or len(state["best_rms"]) != n:
            raise ValueError(f"learner state holds {len(state['frozen'])} stages, the experiment has {n}")
        self.best_rms = np.array([np.inf if b is None else b for b in state["best_rms"]], dtype=float)
        self.best_u = None if state["best_u"] is None else np.array(state["best_u"], dtype=float)
        self.measured = [_frozen_copy(m) for m in state["measured"]]
        self._before = (0, None)
        self.frozen_stages = list(state["frozen"])

    @classmethod
    def from_params(cls, p: dict, warn=print):
        rates = Rates.from_params(p)
        r = build(rates.grid, p["reference_kind"], amplitude_um=p["reference_amplitude_um"],
                  offset_um=p["reference_offset_um"], frequency_hz=p["reference_frequency_hz"],
                  csv_path=p["reference_csv"], n_stages=p["n_stages"],
                  phase_step_rad=p["reference_phase_step_rad"], first_index=p["first_stage_index"])
        model = model_mod.from_params(p)
        bound = ilc_mod.convergence_check(p["gamma"], r, p["v_max_v"], model=model)
        if not bound.ok:
            if p["bound_policy"] == "error":
                raise ilc_mod.ConvergenceError(bound.text() + "; lower gamma or set bound_policy: warn")
            warn("warning: " + bound.text())
        learner = cls(rates, r, p["gamma"], p["mode"], p["first_input"], p["v_max_v"], bound,
                      p["min_good_frames"], p["divergence_trials"], p["divergence_factor"], p["ilc_law"],
                      p["q_cutoff_hz"], p["norm_lambda"], p["norm_input_weights"], model,
                      divergence_floor_um=p["divergence_floor_um"])
        if learner.law == "norm_optimal":
            warn(ilc_mod.norm_optimal_report(*learner._model(), learner.norm_lambda, learner.norm_weights))
        return learner

    def _model(self):
        return self.model.discretize(self.rates.grid.dt)

    def first_input(self) -> np.ndarray:
        return ilc_mod.first_input(self.reference, self.first, self.v_max, self.mode, self.rates.n_per_frame,
                                   self.model, self.rates.grid.dt)

    def _law(self):
        """The update u_{j+1} = L(u_j, e_j), chosen once from mode and law."""
        if self.mode != "estimator":  # eq. 5 at the frames, held over each frame period
            n_frame = self.rates.n_per_frame
            return lambda u, e: ilc_mod.update_measurement(u, e, n_frame, self.gamma, self.v_max)
        if self.law == "norm_optimal":
            a_d, b_d = self._model()
            return lambda u, e: ilc_mod.update_norm_optimal(u, e, a_d, b_d, self.norm_lambda, self.v_max,
                                                            self.norm_weights, self.model)
        if self.law == "q_filtered":
            rate = self.rates.grid.control_rate_hz
            return lambda u, e: ilc_mod.update_q_filtered(u, e, self.gamma, self.v_max, self.q_cutoff_hz, rate)
        return lambda u, e: ilc_mod.update_estimator(u, e, self.gamma, self.v_max)  # eq. 5

    def learn(self, u, y_frames, x_est) -> ilc_mod.Update:
        """Next trial's input from this trial's frames (measurement) or estimate (estimator)."""
        if self.mode == "estimator":
            return self._update(u, self.reference - x_est)
        return self._update(u, self.reference[:, self.rates.frame_steps] - y_frames)

    def good_fraction(self, y_frames) -> float:
        """Smallest fraction, over the stages, of accepted frames after k = 0."""
        return float(np.isfinite(y_frames[:, 1:]).mean(axis=1).min())

    def needs_repeat(self, y_frames) -> bool:
        """Too few good frames to learn from: play the same input again."""
        return self.good_fraction(y_frames) < self.min_good_frames

    def measured_rms(self, y_frames) -> np.ndarray:
        """Per stage, RMS of r - y at the accepted frames (what the controller can see; no ground truth)."""
        e = self.reference[:, self.rates.frame_steps][:, 1:] - y_frames[:, 1:]
        good = np.isfinite(e)
        count = good.sum(axis=1)
        ss = np.where(good, e, 0.0) ** 2
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(count > 0, np.sqrt(ss.sum(axis=1) / np.maximum(count, 1)), np.inf)

    def step(self, u, y_frames, x_est, beta_clamped=False) -> ilc_mod.Update:
        """Learn the next input; a stage whose learning stopped (divergence guard) replays its best input.

        beta_clamped: per stage (or one flag for all), beta left its bounds in this trial.
        """
        rms = self.measured_rms(y_frames)
        better = rms < self.best_rms
        if self.best_u is None:
            self.best_u = u.copy()
        self.best_rms = np.where(better, rms, self.best_rms)
        self.best_u[better] = u[better]
        self.measured.append(_frozen_copy(rms))
        clamped = np.broadcast_to(np.asarray(beta_clamped, dtype=bool), rms.shape)
        n = self.divergence_trials
        for i in range(len(rms)):
            if self.frozen_stages[i]:
                continue
            past = [m[i] for m in self.measured[-(n + 1):]]  # all the guard looks at
            if clamped[i]:
                self.frozen_stages[i] = "beta left its bounds"
            elif rms[i] <= self.divergence_floor_um:
                continue  # at the camera's noise floor: growth there is noise, not divergence
            elif (n and len(past) > n and all(past[-j] > past[-j - 1] for j in range(1, n + 1))
                  and rms[i] > self.divergence_factor * past[-n - 1]):
                self.frozen_stages[i] = (f"measured RMS grew for {n} trials in a row, "
                                         f"{rms[i] / past[-n - 1]:.1f}x over them")
            elif n and len(self.measured) > 2 * n and self._oscillates(i):
                self.frozen_stages[i] = (f"measured RMS swung up and down by more than "
                                         f"{np.sqrt(self.divergence_factor):.2g}x in each of the last {2 * n} trials "
                                         "without improving by 10 % (oscillation)")
        stopped = np.array([bool(w) for w in self.frozen_stages])
        if stopped.all():
            return ilc_mod.Update(self.best_u.copy(), 0)
        upd = self.learn(u, y_frames, x_est)
        if stopped.any():
            upd.u_next[stopped] = self.best_u[stopped]
        return upd

    def _oscillates(self, i: int) -> bool:
        """An oscillation (say period 2, gamma beyond the bound) never grows n trials in a row: over the
        last 2n trials stage i's error went up and down in turn, each step by more than
        sqrt(divergence_factor), and their best improved on the best before them by less than 10 %. A
        converging run improves (an alternating one too); noise at its floor almost never swings that far
        2n - 1 times in a row."""
        n = self.divergence_trials
        w = np.array([m[i] for m in self.measured[-2 * n:]], dtype=float)
        d = np.diff(w)
        lo, hi = np.minimum(w[:-1], w[1:]), np.maximum(w[:-1], w[1:])
        return bool(np.all(d[:-1] * d[1:] < 0) and np.all(hi > np.sqrt(self.divergence_factor) * lo)
                    and w.min() >= 0.9 * self._best_before(len(self.measured) - 2 * n)[i])

    def _best_before(self, count: int) -> np.ndarray:
        """Per stage, the least measured RMS of the first count trials (count > 0), kept from call to call
        as `measured` grows (restore() starts it again): the history is not scanned every trial."""
        done, best = self._before
        if best is None or done > count:
            done, best = 0, np.full(len(self.frozen_stages), np.inf)
        for m in self.measured[done:count]:
            best = np.minimum(best, m)
        self._before = (count, best)
        return best

    def score(self, x_true, y_frames, x_est):
        return trial_metrics(self.reference, x_true, y_frames, self.rates.n_per_frame,
                             self.rates.n_per_truth, x_est)
