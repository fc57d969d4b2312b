"""Stage models: the paper's nominal LPV model (eq. 1-4) and a simulated "true" stage.

Units inside the core: micrometres (position), volts (input), seconds (time).
Arrays of stages are handled throughout: inputs have shape (n_stages, K).
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .model import PAPER, Model
from .rng import stream

# the paper's eq. 1-2 (core/model.py: PAPER, the default model of every function here)
GAIN_POLY = np.array(PAPER.gain_poly)
GAIN_POLY_DERIV = np.polyder(GAIN_POLY)
POLE_RAD_S = PAPER.pole_rad_s
V_MAX_DEFAULT = 10.0
# h(u) = g(u) u has a local minimum here; it is increasing on [U_MONOTONIC, 10 V].
U_MONOTONIC = PAPER.branch_start_v


class InputError(ValueError):
    """An input voltage profile that cannot be applied."""


def gain(u, model: Model = PAPER):
    """g(u) of eq. 2 (or the model's), um/V."""
    return model.gain(u)


def static_map(u, model: Model = PAPER):
    """h(u) = g(u) u, the static displacement (eq. 4 with beta = 1), um."""
    return model.static_map(u)


def static_slope(u, model: Model = PAPER):
    """h'(u) = g'(u) u + g(u), um/V."""
    return model.static_slope(u)


def monotonic_limit_v(model: Model = PAPER) -> float:
    """Upper end of the increasing branch of h(u): the first root of h'(u) above the branch start, V.

    Past it the static map folds back (h' < 0), so its inverse and the convergence bound
    0 < gamma h'(u) < 2 are meaningless there: no voltage limit may exceed it.
    """
    return model.monotonic_limit_v()


def inverse_static_map(x_um, v_max=V_MAX_DEFAULT, model: Model = PAPER):
    """u with h(u) = x on the increasing branch [branch start, v_max]; clipped to that branch."""
    return model.inverse_static_map(x_um, v_max)


def discretize(dt, pole_rad_s: float | Model = PAPER, beta=1.0):
    """Exact zero-order-hold discretization of eq. 1 (eq. 3): A_d = e^{-p dt}, B_d = (1 - A_d) beta.

    pole_rad_s: a model (its pole) or a pole in rad/s."""
    if isinstance(pole_rad_s, Model):
        return pole_rad_s.discretize(dt, beta)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive and finite, got {dt!r}")
    a_d = float(np.exp(-pole_rad_s * dt))
    return a_d, (1.0 - a_d) * beta


@dataclass
class ClipReport:
    """What the input interlock changed: counts per stage, never hidden."""

    nonfinite: np.ndarray
    below: np.ndarray
    above: np.ndarray

    @property
    def total(self) -> int:
        return int(self.nonfinite.sum() + self.below.sum() + self.above.sum())

    def as_dict(self):
        return {"nonfinite": int(self.nonfinite.sum()), "below_zero": int(self.below.sum()),
                "above_v_max": int(self.above.sum()), "total": self.total}


def clip_input(u, v_max=V_MAX_DEFAULT):
    """Interlock: map every sample into [0, v_max]; NaN/inf become 0 V. Returns (u_clipped, ClipReport)."""
    u = np.atleast_2d(np.asarray(u, dtype=float))
    nonfinite = ~np.isfinite(u)
    safe = np.where(nonfinite, 0.0, u)
    below = (safe < 0.0)
    above = (safe > v_max)
    out = np.clip(safe, 0.0, v_max)
    return out, ClipReport(nonfinite.sum(axis=1), below.sum(axis=1), above.sum(axis=1))


# up to this many samples (stages x steps) the recursion runs in Python rather than in scipy.signal's
# lfilter: the same numbers, bit for bit, about 0.1 us a sample, and a run of short trials never imports
# scipy.signal (with scipy.stats, 0.5-2.5 s of a cold start); beyond it, or once scipy.signal is
# loaded anyway, lfilter
LOOP_SAMPLES = 100_000
# Many stages of trials up to VECTOR_STEPS steps: one numpy step over all stages at a time (a few us a
# step: 6 ms for 256 stages of a 2-s trial), with the same operations, so still lfilter's numbers
VECTOR_STAGES, VECTOR_STEPS = 8, 20_000


def simulate_first_order(v, a_d, b_d, x0=0.0):
    """x(k+1) = a_d x(k) + b_d v(k) for v of shape (n, K); returns x of shape (n, K+1).

    a_d and b_d may be scalars or per-stage arrays of shape (n,).
    """
    v = np.atleast_2d(v)
    n, k_len = v.shape
    x = np.empty((n, k_len + 1))
    x[:, 0] = x0
    if "scipy.signal" not in sys.modules:
        loop = (_first_order_loop if n * k_len <= LOOP_SAMPLES
                else _first_order_steps if n >= VECTOR_STAGES and k_len <= VECTOR_STEPS else None)
        if loop is not None:
            loop(x, v, np.broadcast_to(np.asarray(a_d, dtype=float), (n,)),
                 np.broadcast_to(np.asarray(b_d, dtype=float), (n,)))
            return x
    from scipy.signal import lfilter

    if _scalar(a_d) and _scalar(b_d):  # one model for every stage: one filter call
        if _scalar(x0) and x0 == 0.0:  # from rest: lfilter's zero state, the same numbers without zi
            x[:, 1:] = lfilter([float(b_d)], [1.0, -float(a_d)], v, axis=1)
        else:
            x[:, 1:], _ = lfilter([float(b_d)], [1.0, -float(a_d)], v, axis=1, zi=(float(a_d) * x[:, :1]))
        return x
    a_d = np.broadcast_to(np.asarray(a_d, dtype=float), (n,))
    b_d = np.broadcast_to(np.asarray(b_d, dtype=float), (n,))
    for i in range(n):
        x[i, 1:], _ = lfilter([b_d[i]], [1.0, -a_d[i]], v[i], zi=[a_d[i] * x[i, 0]])
    return x


def _scalar(z) -> bool:
    """np.ndim(z) == 0, without np.ndim's array conversion for a Python number (1 us a call)."""
    return isinstance(z, (float, int)) or np.ndim(z) == 0


def _first_order_loop(x, v, a, b):
    """x[:, k + 1] = a x[:, k] + b v[:, k] with lfilter's operations (the delay a x, plus b v): its numbers."""
    bv = v * b[:, None]
    for i in range(len(a)):
        ai, y = float(a[i]), float(x[i, 0])
        out = []
        append = out.append
        for c in bv[i].tolist():
            y = ai * y + c
            append(y)
        x[i, 1:] = out


def _first_order_steps(x, v, a, b):
    """As _first_order_loop, one step of every stage at a time (for many stages): the same numbers."""
    bv = (v * b[:, None]).T.copy()  # (K, n): one contiguous row a step
    a = np.ascontiguousarray(a, dtype=float)
    y = x[:, 0].astype(float)
    out = np.empty_like(bv)
    for k in range(bv.shape[0]):
        np.multiply(a, y, out=y)
        np.add(y, bv[k], out=y)
        out[k] = y
    x[:, 1:] = out.T


@dataclass
class NominalModel:
    """The identified model of eq. 1-4 at control step dt, with correction factor beta per stage."""

    dt: float
    model: Model = PAPER

    @property
    def pole_rad_s(self) -> float:
        return self.model.pole_rad_s

    @property
    def a_d(self):
        return self.model.discretize(self.dt)[0]

    @property
    def b_d_unit(self):
        """B_d for beta = 1 (eq. 3)."""
        return self.model.discretize(self.dt)[1]

    def simulate(self, u, beta=1.0, x0=0.0):
        v = self.model.static_map(np.atleast_2d(u))  # eq. 4
        return simulate_first_order(v, self.a_d, self.b_d_unit * np.asarray(beta, dtype=float), x0)


@dataclass
class TrueStageParams:
    """How the simulated device differs from the fit; built from stage_node's parameters
    (core/params.py: from_schema), which hold the values and their checks."""

    SCHEMA_NODE: ClassVar[str] = "stage_node"
    SCHEMA_NAMES: ClassVar[dict] = {"gain": "true_gain", "shape_slope_per_v": "true_shape_slope_per_v",
                                    "shape_pivot_v": "true_shape_pivot_v", "pole_rad_s": "true_pole_rad_s"}

    gain: float                      # hidden uniform gain factor c
    shape_slope_per_v: float         # shape error s: static map c h(u) (1 + s (u - shape_pivot_v))
    shape_pivot_v: float
    pole_rad_s: float                # true pole (the fit says 85 rad/s)
    wear_per_trial: float            # relative gain loss per trial (contact wear)
    contact_spread: float            # relative std of a seeded per-trial contact-resistance factor
    stage_gain_spread: float         # relative std of a per-stage fixed gain (arrays)
    stage_shape_spread_per_v: float  # std of the per-stage shape slope around shape_slope_per_v
    stage_wear_spread: float         # relative std of the per-stage wear rate around wear_per_trial


@dataclass
class TrialTruth:
    """One trial as the true stage ran it."""

    u_applied: np.ndarray  # (n, K) volts after the interlock
    x: np.ndarray          # (n, K+1) um at the control instants
    clip: ClipReport
    static_gain: np.ndarray  # (n,) the trial's gain factor (wear x contact x stage)


@dataclass
class TrueStage:
    """Simulated device: exact ZOH simulation at the control rate with hidden model error."""

    dt: float
    params: TrueStageParams
    n_stages: int = 1
    seed: int = 0
    v_max: float = V_MAX_DEFAULT
    first_index: int = 0   # array index of stage 0: stage i is device first_index + i of the array
    nominal: Model = PAPER  # the device's map before its hidden errors: c h(u) (1 + s (u - pivot))

    def __post_init__(self):
        p = self.params
        # one stream per device, keyed by its array index: a device has the same errors in an array
        # run and in a run of its own (first_index)
        z = np.array([stream(self.seed, "stage-array", i).standard_normal(3) for i in self.indices]).reshape(-1, 3)
        self.stage_gain = 1.0 + p.stage_gain_spread * z[:, 0]
        self.stage_slope = p.shape_slope_per_v + p.stage_shape_spread_per_v * z[:, 1]
        self.stage_wear = p.wear_per_trial * np.maximum(1.0 + p.stage_wear_spread * z[:, 2], 0.0)
        self._gain_cache = (None, None)

    @property
    def indices(self) -> range:
        return range(self.first_index, self.first_index + self.n_stages)

    def _contact(self, trial: int) -> np.ndarray:
        # device 0 keeps the short key (trial,) of a single stage; device i > 0 its own (trial, i)
        return np.array([stream(self.seed, "contact", *((trial,) if i == 0 else (trial, i))).standard_normal()
                         for i in self.indices])

    def trial_gain(self, trial: int) -> np.ndarray:
        """Gain factor of trial j (1-based): wear lowers it, contact resistance scatters it."""
        if self._gain_cache[0] == trial:
            return self._gain_cache[1]
        p = self.params
        contact = 1.0 + p.contact_spread * self._contact(trial) if p.contact_spread else np.ones(self.n_stages)
        wear = (1.0 - self.stage_wear) ** (trial - 1)
        gain = p.gain * self.stage_gain * wear * contact
        self._gain_cache = (trial, gain)
        return gain

    def static_map(self, u, trial: int):
        """True static displacement for input u (n, K)."""
        u = np.atleast_2d(u)
        c = self.trial_gain(trial)[:, None]
        shape = 1.0 + self.stage_slope[:, None] * (u - self.params.shape_pivot_v)
        return c * self.nominal.static_map(u) * shape

    def run(self, u, trial: int, x0=0.0) -> TrialTruth:
        u = np.atleast_2d(np.asarray(u, dtype=float))
        if u.shape[0] != self.n_stages:
            raise InputError(f"input has {u.shape[0]} stages, the stage has {self.n_stages}")
        u_applied, report = clip_input(u, self.v_max)
        a_d, b_d = discretize(self.dt, self.params.pole_rad_s)
        x = simulate_first_order(self.static_map(u_applied, trial), a_d, b_d, x0)
        return TrialTruth(u_applied, x, report, self.trial_gain(trial))

    def position_at(self, truth: TrialTruth, t, trial: int):
        """Exact position at arbitrary times t (s, array) within the trial: the fine-grid position.

        Within a control step the input is held, so x relaxes exponentially towards its static value.
        Returns (n, len(t)).
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        k_len = truth.u_applied.shape[1]
        k = np.clip(np.floor(t / self.dt + 1e-9).astype(int), 0, k_len - 1)
        tau = t - k * self.dt
        x_ss = self.static_map(truth.u_applied[:, k], trial)  # only the steps asked for: cost flat in K
        decay = np.exp(-self.params.pole_rad_s * tau)
        return x_ss + (truth.x[:, k] - x_ss) * decay


def exposure_times(t_trigger: float, exposure_s: float, samples: int) -> np.ndarray:
    """Sub-instants (midpoints) of an exposure that starts at the trigger instant."""
    return t_trigger + (np.arange(samples) + 0.5) * (exposure_s / samples)
