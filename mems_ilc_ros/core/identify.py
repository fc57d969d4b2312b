"""The paper's system identification (section II) with only the 10 Hz camera: swept-sine tests at
several offsets for the pole and the scheduled gain (Fig. 2), N gain-curve ramps for g(u) (Fig. 3),
a polynomial fit of their mean (eq. 2) and the largest error of that fit against any one curve (Fig. 4).

How a 10 Hz camera suffices
---------------------------
* Swept sines u = A + a sin(w t) at frequencies far above the camera's Nyquist rate (5 Hz) are
  undersampled on purpose: the frequency w is known, so each record is fitted by least squares with
  a constant, the fundamental and its second harmonic at the known w, sampled at the frame instants.
  Each frequency folds onto an alias in [0, 5] Hz; the fit is well posed when the aliases of 0, w and
  2w are distinct over the record (checked: the design matrix's condition number, and the smallest
  distance between aliases against the record's resolution 1/T). The frequencies default to ones
  whose aliases stay apart (no multiple of f_c/2 or f_c/3).
* The frame is not an instant: the exposure averages the tip's position over its sub-instants, and
  the actuator's input is held over each control step (zero-order hold). Both are known, so the
  complex response at w is fitted with the exact response of the chain, ZOH first-order stage ->
  exposure average, C(w; p) (chain_response), times a real gain per offset; the pole is the one p
  shared by every offset (Fig. 2: the dynamics stay, the gain changes with the offset).
* A slow ramp is followed with a lag of 1/p (plus half a control step of hold and half the exposure):
  each frame is credited to the voltage applied that long before it, with the identified pole. The
  ramp's gain curve is x / u; the polynomial g is fitted to the mean of the curves by least squares on
  the displacement u g(u), i.e. the gain curve weighted by u, so that the noise of x / u at low
  voltages does not dominate the fit.

Every test is a trial of its own on the device (wear goes on, contact resistance changes per trial):
the ramps first (trials 1..N), then the sines.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from .build import camera_from_params
from .model import Model
from .params import from_schema
from .plant import TrueStage, TrueStageParams, exposure_times
from .rates import Rates
from .stage_sim import StageSim


class IdentifyError(ValueError):
    """Tests that cannot identify the model (a design the camera cannot resolve, voltages out of range)."""


@dataclass(frozen=True)
class Tests:
    """What the identification plays on the device."""

    offsets_v: tuple = (2.0, 4.0, 6.0, 8.0)
    frequencies_hz: tuple = (1.1, 2.3, 4.1, 7.9, 13.7, 21.1, 31.9)
    sine_amplitude_v: float = 0.5        # the paper's u = A + 0.5 sin(w t)
    record_s: float = 4.0                # frames fitted per sine test (after settle_s)
    settle_s: float = 0.5                # the start-up transient, left out of the fit
    n_ramps: int = 15                    # the paper's 15 gain curves
    ramp_s: float = 10.0
    ramp_v: tuple = (0.0, 10.0)          # the ramp's voltages: the model's valid range
    order: int = 6                       # order of g(u) (6: eq. 2)
    gain_from_v: float = 0.5             # gain curves x / u are shown from this voltage up
    max_condition: float = 100.0         # refuse a sine design worse than this

    def as_values(self) -> dict:
        """The design as key values (repr floats, tuples comma-joined): each test's ilc/metrics in the bag."""
        def text(v):
            return ",".join(repr(float(x)) for x in v) if isinstance(v, tuple) else repr(v)
        return {f"design_{f.name}": text(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_values(cls, values: dict):
        out = {}
        for f in fields(cls):
            raw, default = values[f"design_{f.name}"], getattr(cls, f.name)
            out[f.name] = tuple(float(x) for x in raw.split(",") if x) if isinstance(default, tuple) else \
                type(default)(raw)
        return cls(**out)

    def check(self, v_max: float, camera_rate_hz: float, control_rate_hz: float):
        lo, hi = self.ramp_v
        if not 0.0 <= lo < hi <= v_max:
            raise IdentifyError(f"ramp voltages [{lo}, {hi}] must lie inside [0, v_max_v = {v_max}]")
        for a in self.offsets_v:
            if a - self.sine_amplitude_v < 0.0 or a + self.sine_amplitude_v > v_max:
                raise IdentifyError(f"sine offset {a} V +- {self.sine_amplitude_v} V leaves [0, {v_max}] V")
        if not self.offsets_v or not self.frequencies_hz:
            raise IdentifyError("the sine tests need at least one offset and one frequency")
        if self.n_ramps < 1 or self.order < 1:
            raise IdentifyError(f"need n_ramps >= 1 and order >= 1, got {self.n_ramps}, {self.order}")
        for name, t in (("record_s", self.record_s), ("settle_s", self.settle_s), ("ramp_s", self.ramp_s)):
            steps = t * camera_rate_hz
            if t <= 0 or abs(steps - round(steps)) > 1e-9:
                raise IdentifyError(f"{name} = {t} s must be a positive whole number of frame periods")
        for f in self.frequencies_hz:
            if not 0 < f < 0.5 * control_rate_hz:
                raise IdentifyError(f"sine frequency {f} Hz must lie in (0, {0.5 * control_rate_hz:g}) Hz")


@dataclass
class SineFit:
    offset_v: float
    frequency_hz: float
    trial: int
    response: complex        # frame / input at w, um/V (complex)
    condition: float         # of the least-squares design at the frame instants
    frames: int


@dataclass
class Ramp:
    trial: int
    u_v: np.ndarray          # the voltage each frame is credited to
    x_um: np.ndarray         # the frame (NaN: lost or rejected)


@dataclass
class IdentifiedModel:
    """What the identification found, and the records it found it from."""

    model: Model
    tests: Tests
    sines: list
    offset_gain_um_per_v: dict     # offset -> real gain K_A of the fitted chain (Fig. 2's level)
    ramps: list
    mean_u_v: np.ndarray
    mean_x_um: np.ndarray
    fig4_bound_um: float           # max |h_fit(u) - x| over every frame of every ramp
    min_alias_gap_hz: float
    truth: dict = field(default_factory=dict)
    chain: Chain | None = None

    @property
    def pole_rad_s(self) -> float:
        return self.model.pole_rad_s


# ---------------------------------------------------------------- the measurement chain
def chain_response(w, pole_rad_s: float, dt: float, tau) -> np.ndarray:
    """Frame / input at w (rad/s) for a unit-gain first-order stage with a ZOH input at step dt, seen
    by an exposure that averages the position at the instants tau after the trigger (a control step).

    Within step k the input u(k) is held, so x(kdt + r) = e^{-pr} x(k) + (1 - e^{-pr}) u(k), and
    x(k) = G_d u(k) with G_d = (1 - a) / (e^{jw dt} - a), a = e^{-p dt}.
    """
    w = np.atleast_1d(np.asarray(w, dtype=float))[:, None]
    tau = np.asarray(tau, dtype=float)[None, :]
    a = math.exp(-pole_rad_s * dt)
    gd = (1.0 - a) / (np.exp(1j * w * dt) - a)
    q = np.floor(tau / dt + 1e-9)
    r = tau - q * dt
    decay = np.exp(-pole_rad_s * r)
    return (np.exp(1j * w * q * dt) * (decay * gd + 1.0 - decay)).mean(axis=1)


def alias_hz(f, rate_hz: float):
    """Where frequency f lands when sampled at rate_hz, in [0, rate_hz / 2]."""
    f = np.mod(np.asarray(f, dtype=float), rate_hz)
    return np.minimum(f, rate_hz - f)


def sine_design(t, w) -> np.ndarray:
    """Columns 1, cos wt, sin wt, cos 2wt, sin 2wt at the frame instants t."""
    return np.column_stack([np.ones_like(t), np.cos(w * t), np.sin(w * t), np.cos(2 * w * t), np.sin(2 * w * t)])


def fit_sine(t, y, w, amplitude_v):
    """(response at w, condition number): least squares of the known-frequency sinusoid and its
    second harmonic to frames y at instants t; response = Y / U with U = -j a (u = A + a sin wt)."""
    good = np.isfinite(y)
    X = sine_design(t[good], w)
    cond = float(np.linalg.cond(X))
    theta, *_ = np.linalg.lstsq(X, y[good], rcond=None)
    return (theta[2] + 1j * theta[1]) / amplitude_v, cond


def fit_pole(sines: list, dt: float, tau, bounds=(1.0, 1e4)):
    """The pole shared by every offset and a real gain per offset: min sum |H - K_A C(w; p)|^2."""
    offsets = sorted({s.offset_v for s in sines})
    groups = {a: ([2 * np.pi * s.frequency_hz for s in sines if s.offset_v == a],
                  np.array([s.response for s in sines if s.offset_v == a])) for a in offsets}

    def gains_and_cost(logp):
        p = math.exp(logp)
        cost, gains = 0.0, {}
        for a, (w, h) in groups.items():
            c = chain_response(w, p, dt, tau)
            k = float(np.real(np.vdot(c, h)) / np.real(np.vdot(c, c)))
            gains[a] = k
            cost += float(np.sum(np.abs(h - k * c) ** 2))
        return cost, gains

    grid = np.linspace(math.log(bounds[0]), math.log(bounds[1]), 241)
    costs = [gains_and_cost(g)[0] for g in grid]
    i = int(np.argmin(costs))
    from scipy.optimize import minimize_scalar
    around = (grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)])
    res = minimize_scalar(lambda g: gains_and_cost(g)[0], bounds=around, method="bounded", options={"xatol": 1e-10})
    return math.exp(res.x), gains_and_cost(res.x)[1]


def fit_gain_poly(u, x, order: int, scale_v: float) -> tuple:
    """g(u) of the given order (highest power first) from least squares of u g(u) on x."""
    good = np.isfinite(x) & np.isfinite(u)
    s = u[good] / scale_v
    X = np.column_stack([s ** k for k in range(order + 1, 0, -1)])  # u^(n+1) .. u^1: h has no constant
    theta, *_ = np.linalg.lstsq(X, x[good], rcond=None)
    powers = np.arange(order + 1, 0, -1)
    return tuple(float(c) for c in theta / scale_v ** powers)


# ---------------------------------------------------------------- the tests as trials of the stage
RAMP, SINE = "ramp", "sine"


@dataclass(frozen=True)
class Chain:
    """What the fit needs of the stage and its camera: the rates, the exposure, the voltage ceiling and
    the stage's trial length (every test is one trial of trial_s, padded with 0 V after the test)."""

    control_rate_hz: float
    camera_rate_hz: float
    ground_truth_rate_hz: float
    exposure_s: float
    exposure_samples: int
    v_max_v: float
    trial_s: float

    @classmethod
    def from_params(cls, sp: dict, trial_s: float | None = None):
        """The chain of stage_node's parameters; trial_s None: the stage's own duration_s."""
        return cls(float(sp["control_rate_hz"]), float(sp["camera_rate_hz"]), float(sp["ground_truth_rate_hz"]),
                   float(sp["exposure_s"]), int(sp["exposure_samples"]), float(sp["v_max_v"]),
                   float(sp["duration_s"] if trial_s is None else trial_s))

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate_hz

    @property
    def tau(self) -> np.ndarray:
        return exposure_times(0.0, self.exposure_s, self.exposure_samples)

    @property
    def rates(self) -> Rates:
        return Rates.from_params({"control_rate_hz": self.control_rate_hz, "camera_rate_hz": self.camera_rate_hz,
                                  "ground_truth_rate_hz": self.ground_truth_rate_hz, "duration_s": self.trial_s})

    def test_frames(self, n_samples: int) -> np.ndarray:
        """Frame indices of a trial whose exposure ends while a test of n_samples still plays (not the
        frames of the 0 V after it, nor the one at its last sample)."""
        steps = self.rates.frame_steps
        return np.flatnonzero(steps * self.dt + self.tau[-1] < n_samples * self.dt)

    def frame_times(self, frames) -> np.ndarray:
        """Trigger instants (s after the trial's sample 0) of frame indices."""
        return self.rates.frame_steps[np.asarray(frames, dtype=int)] * self.dt

    def as_values(self) -> dict:
        return {f"chain_{k}": v for k, v in self.__dict__.items()}

    @classmethod
    def from_values(cls, values: dict):
        kinds = {f.name: f.type for f in fields(cls)}
        return cls(**{k: (int if kinds[k] in (int, "int") else float)(values[f"chain_{k}"]) for k in kinds})


@dataclass(frozen=True)
class Test:
    """One test as one trial: a ramp or a sine, its voltages u (the test's own length)."""

    trial: int
    kind: str
    u: np.ndarray = field(repr=False, compare=False)
    offset_v: float = 0.0
    frequency_hz: float = 0.0

    def meta(self) -> dict:
        """What the test is, as key values (the feedforward's meta names it in the bag)."""
        return {"test": self.kind, "offset_v": repr(float(self.offset_v)),
                "frequency_hz": repr(float(self.frequency_hz)), "test_samples": len(self.u)}


def schedule(tests: Tests, dt: float) -> list:
    """The tests in the order they play: the ramps (trials 1..N), then the sines, offset by offset."""
    out = []
    lo, hi = tests.ramp_v
    k_ramp = int(round(tests.ramp_s / dt))
    u_ramp = lo + (hi - lo) * np.arange(k_ramp) * dt / tests.ramp_s
    for _ in range(tests.n_ramps):
        out.append(Test(len(out) + 1, RAMP, u_ramp))
    t_u = np.arange(int(round((tests.settle_s + tests.record_s) / dt))) * dt
    for a in tests.offsets_v:
        for f in tests.frequencies_hz:
            out.append(Test(len(out) + 1, SINE, a + tests.sine_amplitude_v * np.sin(2 * np.pi * f * t_u), a, f))
    return out


def longest_s(tests: Tests) -> float:
    """The longest test: the stage's trial length when identify starts the stage itself."""
    return max(tests.ramp_s, tests.settle_s + tests.record_s)


@dataclass
class Record:
    """What the camera saw of one test: the trigger instants of its frames and the frames (NaN: lost
    or rejected)."""

    test: Test
    t_s: np.ndarray
    y_um: np.ndarray


def check_design(tests: Tests, chain: Chain):
    """Refuse (IdentifyError) a design the stage cannot play or the camera cannot resolve, before any
    test plays."""
    tests.check(chain.v_max_v, chain.camera_rate_hz, chain.control_rate_hz)
    gap = _alias_gap(tests.frequencies_hz, chain.camera_rate_hz)
    if gap * tests.record_s < 1.0:
        raise IdentifyError(f"the aliases of the sine frequencies (and their 2nd harmonics) come within {gap:.3g} Hz "
                            f"of each other or of 0: a {tests.record_s} s record cannot tell them apart "
                            f"(needs gap x record >= 1)")
    if longest_s(tests) > chain.trial_s + 1e-9:
        raise IdentifyError(f"a test of {longest_s(tests):g} s does not fit the stage's trials of "
                            f"duration_s = {chain.trial_s:g} s")
    n_sine = int(round((tests.settle_s + tests.record_s) / chain.dt))
    t = chain.frame_times(chain.test_frames(n_sine))
    for a in tests.offsets_v:  # the frame instants of every sine test are the same; the frequencies differ
        for f in tests.frequencies_hz:
            _sine_condition(tests, Test(0, SINE, np.zeros(0), a, f), t[t >= tests.settle_s - 1e-9])


def _sine_condition(tests: Tests, test: Test, t) -> float:
    cond = float(np.linalg.cond(sine_design(t, 2 * np.pi * test.frequency_hz)))
    if cond > tests.max_condition:
        raise IdentifyError(f"sine {test.frequency_hz} Hz at {test.offset_v} V: the frames cannot separate it from "
                            f"its harmonic or the offset (condition {cond:.3g} > {tests.max_condition:g}); choose "
                            f"another frequency")
    return cond


# ---------------------------------------------------------------- the simulated device, through the camera
class _Device:
    """The simulated stage of an experiment watched by its camera: one test is one trial of chain.trial_s,
    the test padded with 0 V, as stage_node plays it."""

    def __init__(self, params: dict, chain: Chain):
        sp, cp = params["stage_node"], params["camera_node"]
        self.chain = chain
        self.sim = StageSim.from_params(dict(sp, n_stages=1, duration_s=chain.trial_s))
        self.cam = camera_from_params(dict(cp, n_stages=1, duration_s=chain.trial_s))

    def record(self, test: Test) -> Record:
        steps = self.sim.rates.steps
        u = np.zeros(steps)
        u[:len(test.u)] = test.u
        truth = self.sim.run(u[None, :], test.trial)
        frames = self.chain.test_frames(len(test.u))
        y = np.full(len(frames), np.nan)
        for i, f in enumerate(frames):
            _, m = self.cam.measure(self.sim.exposure(truth, test.trial, int(f)), test.trial, int(f), full_frame=False)
            if m is not None and m.accepted[0]:
                y[i] = m.x_um[0]
        return Record(test, self.chain.frame_times(frames), y)


def core_chain(params: dict, tests: Tests) -> Chain:
    """The chain of the experiment's stage with trials as long as the longest test (what identify's
    own stage plays, on either backend)."""
    return Chain.from_params(params["stage_node"], longest_s(tests))


def identify(params: dict, tests: Tests = Tests(), progress=None) -> IdentifiedModel:
    """Run the tests on the experiment's simulated device through its camera and fit the model."""
    chain = core_chain(params, tests)
    check_design(tests, chain)
    dev = _Device(params, chain)
    records = []
    for test in schedule(tests, chain.dt):
        records.append(dev.record(test))
        if progress:
            progress(progress_line(tests, test))
    return fit(records, tests, chain)


def progress_line(tests: Tests, test: Test) -> str:
    if test.kind == RAMP:
        return f"ramp {test.trial}/{tests.n_ramps}"
    return f"sine {test.frequency_hz:g} Hz at {test.offset_v:g} V (test {test.trial})"


def fit(records: list, tests: Tests, chain: Chain) -> IdentifiedModel:
    """The model from the records of every test (any backend, or a bag): pole, g(u), Fig. 4's bound."""
    sines = [_fit_sine_record(tests, r) for r in records if r.test.kind == SINE]
    raw = [r for r in records if r.test.kind == RAMP]
    if not sines or not raw:
        raise IdentifyError(f"the records hold {len(raw)} ramps and {len(sines)} sine tests: need at least one of each")
    pole, gains = fit_pole(sines, chain.dt, chain.tau)
    # each ramp frame is credited to the voltage applied 1/p + dt/2 (hold) before the exposure's middle
    lag = 1.0 / pole + 0.5 * chain.dt - float(np.mean(chain.tau))
    lo, hi = tests.ramp_v
    ramps = []
    for r in raw:
        u_eff = lo + (hi - lo) * (r.t_s - lag) / tests.ramp_s
        use = (u_eff > lo) & (u_eff <= hi)
        ramps.append(Ramp(r.test.trial, u_eff[use], r.y_um[use]))
    mean_u = ramps[0].u_v
    stack = np.vstack([r.x_um for r in ramps])
    with np.errstate(invalid="ignore"):
        mean_x = np.nanmean(stack, axis=0) if np.isfinite(stack).any(axis=0).all() else None
    if mean_x is None:
        raise IdentifyError("some ramp voltages have no accepted frame in any ramp: the gain curve has holes")
    poly = fit_gain_poly(mean_u, mean_x, tests.order, hi)
    model = Model(poly, pole, (lo, hi))
    h_fit = model.static_map(mean_u)
    bound = float(np.nanmax(np.abs(stack - h_fit[None, :])))
    gap = _alias_gap(tests.frequencies_hz, chain.camera_rate_hz)
    return IdentifiedModel(model, tests, sines, gains, ramps, mean_u, mean_x, bound, gap, chain=chain)


def _fit_sine_record(tests: Tests, r: Record) -> SineFit:
    keep = r.t_s >= tests.settle_s - 1e-9
    w = 2 * np.pi * r.test.frequency_hz
    h, cond = fit_sine(r.t_s[keep], r.y_um[keep], w, tests.sine_amplitude_v)
    if cond > tests.max_condition:
        _sine_condition(tests, r.test, r.t_s[keep][np.isfinite(r.y_um[keep])])
    return SineFit(r.test.offset_v, r.test.frequency_hz, r.test.trial, complex(h), cond,
                   int(np.isfinite(r.y_um[keep]).sum()))


def _alias_gap(freqs, rate_hz: float) -> float:
    """Smallest distance, within one test, between the aliases of 0, f and 2f."""
    gaps = []
    for f in freqs:
        al = alias_hz([0.0, f, 2 * f], rate_hz)
        gaps += [abs(al[1] - al[0]), abs(al[2] - al[0]), abs(al[2] - al[1])]
    return float(min(gaps))


# ---------------------------------------------------------------- against the simulated truth
def true_static_map(stage_params: dict, u) -> np.ndarray:
    """The simulated device's static map at trial 1 with its contact factor at its mean (1):
    c h(u) (1 + s (u - pivot)) of the stage's true_* parameters."""
    tp = from_schema(TrueStageParams, dict(stage_params, n_stages=1), contact_spread=0.0)
    st = TrueStage(1.0 / stage_params["control_rate_hz"], tp, 1, stage_params["seed"], stage_params["v_max_v"],
                   stage_params["first_stage_index"])
    return st.static_map(np.atleast_2d(u), 1)[0]


def compare(ident: IdentifiedModel, params: dict, points: int = 2001) -> dict:
    """Identified against true: pole, static-map error over the valid range (% of the range), Fig. 4."""
    sp = params["stage_node"]
    lo, hi = ident.model.v_valid
    u = np.linspace(lo, hi, points)
    h_true = true_static_map(sp, u)
    h_id = ident.model.static_map(u)
    span = float(h_true.max() - h_true.min())
    tp = from_schema(TrueStageParams, dict(sp, n_stages=1))
    st = TrueStage(1.0 / sp["control_rate_hz"], tp, 1, sp["seed"], sp["v_max_v"], sp["first_stage_index"])
    # Fig. 4 without the camera's noise: the fit against each ramp's own (true) curve
    true_bound = max(float(np.max(np.abs(st.static_map(u[None, :], r.trial)[0] - h_id))) for r in ident.ramps)
    pole_true = sp["true_pole_rad_s"]
    ident.truth = {
        "pole_true_rad_s": pole_true, "pole_identified_rad_s": ident.pole_rad_s,
        "pole_error_pct": 100.0 * (ident.pole_rad_s - pole_true) / pole_true,
        "map_error_max_um": float(np.max(np.abs(h_id - h_true))),
        "map_error_pct_of_range": 100.0 * float(np.max(np.abs(h_id - h_true))) / span,
        "map_range_um": span,
        "fig4_bound_measured_um": ident.fig4_bound_um, "fig4_bound_true_um": true_bound,
    }
    return ident.truth


def report_table(ident: IdentifiedModel) -> str:
    """The identification table (markdown): identified against true where the truth is known."""
    t = ident.truth
    rows = ["| quantity | true | identified |", "|---|---|---|"]
    if t:
        rows += [f"| pole (rad/s) | {t['pole_true_rad_s']:.2f} | {t['pole_identified_rad_s']:.2f} "
                 f"({t['pole_error_pct']:+.2f} %) |",
                 f"| static map error over [{ident.model.v_valid[0]:g}, {ident.model.v_valid[1]:g}] V | 0 | "
                 f"{t['map_error_max_um']:.3f} um = {t['map_error_pct_of_range']:.3f} % of "
                 f"{t['map_range_um']:.1f} um |",
                 f"| Fig. 4 bound: fit vs any one curve (um) | {t['fig4_bound_true_um']:.3f} (curves without "
                 f"camera noise) | {t['fig4_bound_measured_um']:.3f} (frames) |"]
    else:
        rows += [f"| pole (rad/s) | - | {ident.pole_rad_s:.2f} |",
                 f"| Fig. 4 bound (um) | - | {ident.fig4_bound_um:.3f} |"]
    rows.append(f"| g(u) order {ident.tests.order}, highest power first (um/V) | | "
                f"{', '.join(f'{c:.4g}' for c in ident.model.gain_poly)} |")
    return "\n".join(rows)


def summary(ident: IdentifiedModel) -> dict:
    """What identify found, as JSON-able values."""
    return {"model": ident.model.as_params(), "truth": ident.truth, "fig4_bound_um": ident.fig4_bound_um,
            "min_alias_gap_hz": ident.min_alias_gap_hz,
            "offset_gain_um_per_v": {str(k): v for k, v in ident.offset_gain_um_per_v.items()},
            "sines": [{"offset_v": s.offset_v, "frequency_hz": s.frequency_hz, "trial": s.trial,
                       "re_um_per_v": s.response.real, "im_um_per_v": s.response.imag, "condition": s.condition,
                       "frames": s.frames} for s in ident.sines],
            "ramps": [{"trial": r.trial, "frames": int(np.isfinite(r.x_um).sum())} for r in ident.ramps]}


# ---------------------------------------------------------------- Figs. 2-4
def figures(ident: IdentifiedModel, out_dir: str, dt: float, tau) -> list:
    """Fig. 2 (Bode magnitude per offset), Fig. 3 (gain curves and the fit), Fig. 4 (the fit's error)."""
    import os

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for name, draw in (("fig2_bode.png", lambda ax: _fig2(ax, ident, dt, tau)),
                       ("fig3_gain_curves.png", lambda ax: _fig3(ax, ident)),
                       ("fig4_fit_error.png", lambda ax: _fig4(ax, ident))):
        fig, ax = plt.subplots(figsize=(6, 4))
        draw(ax)
        paths.append(os.path.join(out_dir, name))
        fig.tight_layout()
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


def _fig2(ax, ident: IdentifiedModel, dt: float, tau):
    w_line = np.logspace(np.log10(2 * np.pi * min(ident.tests.frequencies_hz)) - 0.2,
                         np.log10(2 * np.pi * max(ident.tests.frequencies_hz)) + 0.2, 200)
    c_line = np.abs(chain_response(w_line, ident.pole_rad_s, dt, tau))
    for a, k in sorted(ident.offset_gain_um_per_v.items()):
        pts = [s for s in ident.sines if s.offset_v == a]
        line, = ax.semilogx([2 * np.pi * s.frequency_hz for s in pts],
                            [20 * np.log10(abs(s.response)) for s in pts], "o", label=f"A = {a:g} V")
        ax.semilogx(w_line, 20 * np.log10(k * c_line), "-", color=line.get_color())
    ax.axvline(ident.pole_rad_s, color="grey", ls=":", label=f"pole {ident.pole_rad_s:.1f} rad/s")
    ax.set_xlabel("frequency (rad/s)")
    ax.set_ylabel("magnitude (dB of um/V)")
    ax.set_title("Fig. 2: frequency response per offset (10 Hz frames)")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)


def _fig3(ax, ident: IdentifiedModel):
    g_from = ident.tests.gain_from_v
    for r in ident.ramps:
        m = r.u_v >= g_from
        ax.plot(r.u_v[m], r.x_um[m] / r.u_v[m], lw=0.6, alpha=0.6)
    u = np.linspace(max(g_from, ident.model.v_valid[0]), ident.model.v_valid[1], 400)
    ax.plot(u, ident.model.gain(u), "k-", lw=2, label=f"order-{ident.tests.order} fit of the mean")
    ax.set_xlabel("input (V)")
    ax.set_ylabel("gain x / u (um/V)")
    ax.set_title(f"Fig. 3: {len(ident.ramps)} gain curves and the fit")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)


def _fig4(ax, ident: IdentifiedModel):
    h_fit = ident.model.static_map(ident.mean_u_v)
    err = np.vstack([r.x_um for r in ident.ramps]) - h_fit[None, :]
    worst = np.nanmax(np.abs(err), axis=0)
    ax.plot(ident.mean_u_v, worst, "r-", label=f"max over curves (bound {ident.fig4_bound_um:.2f} um)")
    ax.plot(ident.mean_u_v, ident.mean_x_um - h_fit, "k-", lw=0.8, label="mean curve - fit")
    ax.set_xlabel("input (V)")
    ax.set_ylabel("displacement error (um)")
    ax.set_title("Fig. 4: error of the fit against any one curve")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
