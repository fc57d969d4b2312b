"""Experiments: the pieces each node runs, built from its parameters, and the in-process core runner.

The node graph builds the very same objects from the very same parameter blocks (params.py), so
the core runner and the graph compute the same numbers for a given seed.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import ilc as ilc_mod
from .estimator import Estimator, EstimatorParams
from .metrics import trial_metrics
from .params import load_experiment
from .plant import InputError, TrialTruth, TrueStage, TrueStageParams, exposure_times
from .rng import stream
from .references import TimeGrid, build
from .vision import Camera, CameraParams

METRIC_KEYS = ("rms_10hz_um", "rms_100hz_um", "max_abs_100hz_um", "rms_estimator_um")


class TrialError(RuntimeError):
    """A trial that could not be completed (too few good frames after every repeat)."""


@dataclass
class Rates:
    """The control grid and how the camera and ground truth sample it."""

    grid: TimeGrid
    n_per_frame: int   # N = f_i / f_c
    n_per_truth: int   # f_i / f_g

    @classmethod
    def from_params(cls, p: dict):
        grid = TimeGrid(p["control_rate_hz"], p["duration_s"])
        return cls(grid, int(round(p["control_rate_hz"] / p["camera_rate_hz"])),
                   int(round(p["control_rate_hz"] / p["ground_truth_rate_hz"])))

    @property
    def steps(self) -> int:
        return self.grid.steps

    @property
    def frame_steps(self) -> np.ndarray:
        """Control steps k of the camera triggers: 0, N, 2N, ..., K."""
        return np.arange(0, self.steps + 1, self.n_per_frame)

    @property
    def truth_steps(self) -> np.ndarray:
        return np.arange(0, self.steps + 1, self.n_per_truth)


def refusal(u: np.ndarray, v_max: float, interlock_policy: str) -> str | None:
    """Why the interlock refuses the whole input u, or None: non-finite samples always, samples outside
    [0, v_max] with policy reject (policy clip clips them instead)."""
    bad = int(np.count_nonzero(~np.isfinite(u)))
    if bad:
        return f"{bad} non-finite samples: trial refused"
    if interlock_policy == "reject":
        out = int(np.count_nonzero((u < 0) | (u > v_max)))
        if out:
            return f"{out} samples outside [0, {v_max}] V: trial refused (interlock_policy reject)"
    return None


@dataclass
class StageSim:
    """What stage_node runs: the true stage, the trigger instants and the exposure positions."""

    rates: Rates
    stage: TrueStage
    exposure_s: float
    exposure_samples: int
    trigger_jitter_s: float = 0.0
    seed: int = 0
    interlock_policy: str = "clip"

    @classmethod
    def from_params(cls, p: dict):
        rates = Rates.from_params(p)
        tp = TrueStageParams(gain=p["true_gain"], shape_slope_per_v=p["true_shape_slope_per_v"],
                             shape_pivot_v=p["true_shape_pivot_v"], pole_rad_s=p["true_pole_rad_s"],
                             wear_per_trial=p["wear_per_trial"], contact_spread=p["contact_spread"],
                             stage_gain_spread=p["stage_gain_spread"],
                             stage_shape_spread_per_v=p["stage_shape_spread_per_v"],
                             stage_wear_spread=p["stage_wear_spread"])
        stage = TrueStage(rates.grid.dt, tp, p["n_stages"], p["seed"], p["v_max_v"], p["first_stage_index"])
        return cls(rates, stage, p["exposure_s"], p["exposure_samples"], p["trigger_jitter_s"], p["seed"],
                   p["interlock_policy"])

    def run(self, u, trial: int) -> TrialTruth:
        """The interlock first: with policy reject, any sample outside [0, v_max] refuses the trial."""
        u = np.atleast_2d(np.asarray(u, dtype=float))
        reason = refusal(u, self.stage.v_max, self.interlock_policy)
        if reason:
            raise InputError(reason)
        return self.stage.run(u, trial)

    def exposure(self, truth: TrialTruth, trial: int, frame: int, attempt: int = 1) -> np.ndarray:
        """(n, M) positions over the exposure of frame `frame` (um); the exposure may start late (jitter)."""
        t = self.rates.frame_steps[frame] * self.rates.grid.dt
        if self.trigger_jitter_s > 0:
            key = (trial, frame) if attempt == 1 else (trial, frame, attempt)
            t += abs(stream(self.seed, "trigger-jitter", *key).standard_normal()) * self.trigger_jitter_s
        return self.stage.position_at(truth, exposure_times(t, self.exposure_s, self.exposure_samples), trial)


def camera_from_params(p: dict) -> Camera:
    cp = CameraParams(um_per_px=p["um_per_px"], width_px=p["width_px"], height_px=p["height_px"],
                      blur_sigma_px=p["blur_sigma_px"], background_dn=p["background_dn"],
                      pattern_dn=p["pattern_dn"], shot_noise_gain=p["shot_noise_gain"],
                      read_noise_dn=p["read_noise_dn"], jitter_um=p["jitter_um"],
                      score_threshold=p["score_threshold"], travel_min_um=p["travel_min_um"],
                      travel_max_um=p["travel_max_um"], search_margin_um=p["search_margin_um"],
                      drop_rate=p["drop_rate"], occlusion_rate=p["occlusion_rate"])
    return Camera(cp, p["n_stages"], p["seed"])


def estimator_from_params(p: dict) -> Estimator:
    keys = EstimatorParams.__dataclass_fields__
    return Estimator(EstimatorParams(**{k: p[k] for k in keys if k in p}))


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
    # the divergence guard works per stage: a stage that diverges stops learning and replays its
    # best input, the others go on (an array's stages are separate devices)
    frozen_stages: list = field(default_factory=list)   # per stage: why its learning stopped, "" while it goes on
    best_rms: np.ndarray | None = None   # (n,) measured RMS of each stage's best trial so far
    best_u: np.ndarray | None = None     # (n, K) the input of that trial
    measured: list = field(default_factory=list)        # per trial: (n,) measured RMS

    def __post_init__(self):
        n = self.reference.shape[0]
        if not self.frozen_stages:
            self.frozen_stages = [""] * n
        if self.best_rms is None:
            self.best_rms = np.full(n, np.inf)

    @property
    def frozen(self) -> str:
        """Why learning stopped ("" while every stage learns); stages named in an array."""
        if len(self.frozen_stages) == 1:
            return self.frozen_stages[0]
        return "; ".join(f"stage {i}: {why}" for i, why in enumerate(self.frozen_stages) if why)

    def state(self) -> dict:
        """What the learner has learnt, as JSON-able values (the ILC node's state file)."""
        return {"best_rms": [None if not np.isfinite(b) else float(b) for b in self.best_rms],
                "best_u": None if self.best_u is None else self.best_u.tolist(),
                "measured": [list(map(float, m)) for m in self.measured], "frozen": list(self.frozen_stages)}

    def restore(self, state: dict):
        """The inverse of state(); a state of another shape (number of stages) is refused."""
        n = self.reference.shape[0]
        if len(state["frozen"]) != n or len(state["best_rms"]) != n:
            raise ValueError(f"learner state holds {len(state['frozen'])} stages, the experiment has {n}")
        self.best_rms = np.array([np.inf if b is None else b for b in state["best_rms"]], dtype=float)
        self.best_u = None if state["best_u"] is None else np.array(state["best_u"], dtype=float)
        self.measured = [np.array(m, dtype=float) for m in state["measured"]]
        self.frozen_stages = list(state["frozen"])

    @classmethod
    def from_params(cls, p: dict, warn=print):
        rates = Rates.from_params(p)
        r = build(rates.grid, p["reference_kind"], amplitude_um=p["reference_amplitude_um"],
                  offset_um=p["reference_offset_um"], frequency_hz=p["reference_frequency_hz"],
                  csv_path=p["reference_csv"], n_stages=p["n_stages"],
                  phase_step_rad=p["reference_phase_step_rad"], first_index=p["first_stage_index"])
        bound = ilc_mod.convergence_check(p["gamma"], r, p["v_max_v"])
        if not bound.ok:
            if p["bound_policy"] == "error":
                raise ilc_mod.ConvergenceError(bound.text() + "; lower gamma or set bound_policy: warn")
            warn("warning: " + bound.text())
        learner = cls(rates, r, p["gamma"], p["mode"], p["first_input"], p["v_max_v"], bound,
                      p["min_good_frames"], p["divergence_trials"], p["divergence_factor"], p["ilc_law"],
                      p["q_cutoff_hz"], p["norm_lambda"], p["norm_input_weights"])
        if learner.law == "norm_optimal":
            warn(ilc_mod.norm_optimal_report(*learner._model(), learner.norm_lambda, learner.norm_weights))
        return learner

    def _model(self):
        from .plant import discretize
        return discretize(self.rates.grid.dt)

    def first_input(self) -> np.ndarray:
        return ilc_mod.first_input(self.reference, self.first, self.v_max, self.mode, self.rates.n_per_frame)

    def learn(self, u, y_frames, x_est) -> ilc_mod.Update:
        """Next trial's input from this trial's frames (measurement) or estimate (estimator)."""
        if self.mode == "estimator":
            e = self.reference - x_est
            if self.law == "norm_optimal":
                return ilc_mod.update_norm_optimal(u, e, *self._model(), self.norm_lambda, self.v_max,
                                                   self.norm_weights)
            if self.law == "q_filtered":
                return ilc_mod.update_q_filtered(u, e, self.gamma, self.v_max, self.q_cutoff_hz,
                                                 self.rates.grid.control_rate_hz)
            return ilc_mod.update_estimator(u, e, self.gamma, self.v_max)
        e = self.reference[:, self.rates.frame_steps] - y_frames
        return ilc_mod.update_measurement(u, e, self.rates.n_per_frame, self.gamma, self.v_max)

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
        self.measured.append(rms)
        clamped = np.broadcast_to(np.asarray(beta_clamped, dtype=bool), rms.shape)
        n = self.divergence_trials
        for i in range(len(rms)):
            if self.frozen_stages[i]:
                continue
            past = [m[i] for m in self.measured[-(n + 1):]]  # all the guard looks at
            if clamped[i]:
                self.frozen_stages[i] = "beta left its bounds"
            elif (n and len(past) > n and all(past[-j] > past[-j - 1] for j in range(1, n + 1))
                  and rms[i] > self.divergence_factor * past[-n - 1]):
                self.frozen_stages[i] = (f"measured RMS grew for {n} trials in a row, "
                                         f"{rms[i] / past[-n - 1]:.1f}x over them")
        stopped = np.array([bool(w) for w in self.frozen_stages])
        if stopped.all():
            return ilc_mod.Update(self.best_u.copy(), 0)
        upd = self.learn(u, y_frames, x_est)
        if stopped.any():
            upd.u_next[stopped] = self.best_u[stopped]
        return upd

    def score(self, x_true, y_frames, x_est):
        return trial_metrics(self.reference, x_true, y_frames, self.rates.n_per_frame,
                             self.rates.n_per_truth, x_est)


def frames_to_samples(y_frames: np.ndarray, rates: Rates) -> np.ndarray:
    """Measurements on the control grid (n, K+1): values at the frame steps, NaN elsewhere."""
    y = np.full((y_frames.shape[0], rates.steps + 1), np.nan)
    y[:, rates.frame_steps] = y_frames
    return y


def summary_dict(experiment: str, seed: int, backend: str, records: list) -> dict:
    trials = [r.summary() for r in records]
    return {"experiment": experiment, "seed": seed, "backend": backend, "trials": trials,
            "final": dict(trials[-1]) if trials else None}


def run_core(params: dict, progress=None, on_trial=None) -> dict:
    """Run every trial of an experiment in-process, without ROS. Returns the summary dict.

    on_trial(summary of one trial) is called as each trial completes (a record of a run cut short)."""
    sp, cp, ep, ip = (params[n] for n in ("stage_node", "camera_node", "estimator_node", "ilc_node"))
    sim = StageSim.from_params(sp)
    cam = camera_from_params(cp)
    est = estimator_from_params(ep) if ip["mode"] == "estimator" else None
    learner = Learner.from_params(ip, warn=progress or print)
    rates = learner.rates
    n = ip["n_stages"]
    beta = np.ones(n)
    slope, acc = None, None  # beta_model affine
    u = learner.first_input()
    records = []
    trial, attempt = 1, 1
    while trial <= ip["trials"]:
        t0 = time.perf_counter()
        truth = sim.run(u, trial)
        y_frames = np.full((n, len(rates.frame_steps)), np.nan)
        for f in range(len(rates.frame_steps)):
            _, m = cam.measure(sim.exposure(truth, trial, f, attempt), trial, f, attempt)
            if m is not None:
                y_frames[:, f] = np.where(m.accepted, m.x_um, np.nan)
        if learner.needs_repeat(y_frames):
            if attempt > ip["max_repeats"]:
                raise TrialError(f"trial {trial}: too few good frames in {attempt} attempts")
            if progress:
                progress(f"trial {trial:3d}: {learner.good_fraction(y_frames):.0%} good frames: repeating")
            attempt += 1
            continue
        x_est = None
        beta_out = None
        clamped = False
        if est is not None:
            er = est.run(truth.u_applied, frames_to_samples(y_frames, rates), beta, slope, acc)
            x_est = er.x_smooth
            if ep["beta_correction"] and er.acc is not None:
                slope, acc = er.beta_slope, er.acc
            clamped = np.array(["clamped" in note for note in er.notes])
            if ep["beta_correction"]:
                beta = er.beta
                beta_out = beta.copy()
        upd = learner.step(u, y_frames, x_est, clamped)
        rec = TrialRecord(trial, learner.score(truth.x, y_frames, x_est), beta_out, upd.clipped, attempt,
                          learner.frozen or "on", truth.clip.total)
        records.append(rec)
        if on_trial:
            on_trial(rec.summary())
        if progress:
            progress(progress_line(rec, ip["trials"], time.perf_counter() - t0))
        u = upd.u_next
        trial, attempt = trial + 1, 1
    return summary_dict(ip["experiment"], ip["seed"], "core", records)


def progress_line(rec: TrialRecord, total: int, seconds: float) -> str:
    s = rec.summary()
    parts = [f"trial {rec.trial:3d}/{total}", f"rms10 {s['rms_10hz_um']:.3f} um",
             f"rms100 {s['rms_100hz_um']:.3f} um", f"max {s['max_abs_100hz_um']:.2f} um"]
    if s["rms_estimator_um"] is not None:
        parts.append(f"est {s['rms_estimator_um']:.3f} um")
    if s["beta"] is not None:
        parts.append(f"beta {s['beta']:.4f}")
    if rec.attempts > 1:
        parts.append(f"attempts {rec.attempts}")
    if rec.learning != "on":
        parts.append(f"learning stopped: {rec.learning}")
    parts.append(f"{seconds * 1e3:.0f} ms")
    return "  ".join(parts)


def run_file(path: str, seed: int | None = None, progress=None) -> dict:
    overrides = {"seed": seed} if seed is not None else None
    return run_core(load_experiment(path, overrides), progress)
