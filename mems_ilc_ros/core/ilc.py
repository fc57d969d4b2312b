"""P-type iterative learning control (eq. 5): u_{j+1}(k) = u_j(k) + gamma e_j(k+1).

Two modes, as in the paper's experiments:
* estimator (C, D): e is r - x(k|kf) at the control rate; every sample is learned.
* measurement (A, B): e exists only at the camera instants k = mN; the input at k = mN learns from
  e((m+1)N) and is held (zero-order hold) over the N steps up to the next frame. A missing or
  rejected frame leaves the input of that interval unchanged.
The learned input is kept inside [0, v_max]; how many samples hit a limit is reported.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import PAPER, Model


class ConvergenceError(ValueError):
    """gamma h'(u) leaves (0, 2) over the reference's range: P-ILC would not converge monotonically."""


@dataclass
class ConvergenceReport:
    gamma: float
    u_lo: float
    u_hi: float
    lo: float            # min over the range of gamma h'(u)
    hi: float            # max over the range
    ok: bool

    def text(self):
        verdict = "ok" if self.ok else "VIOLATED"
        return (f"convergence bound 0 < gamma h'(u) < 2 over u in [{self.u_lo:.3f}, {self.u_hi:.3f}] V: "
                f"gamma h' in [{self.lo:.3f}, {self.hi:.3f}] ({verdict})")


def convergence_check(gamma: float, r_um: np.ndarray, v_max: float, skip_first: bool = True,
                      model: Model = PAPER) -> ConvergenceReport:
    """Check the monotonic-convergence bound over the voltages that track the reference's range."""
    r = np.asarray(r_um)[..., 1:] if skip_first else np.asarray(r_um)
    u_lo, u_hi = model.inverse_static_map([max(float(r.min()), 0.0), float(r.max())], v_max)
    u = np.linspace(max(u_lo, model.branch_start_v), u_hi, 512)
    slope = gamma * model.static_slope(u)
    lo, hi = float(slope.min()), float(slope.max())
    return ConvergenceReport(gamma, float(u_lo), float(u_hi), lo, hi, bool(lo > 0 and hi < 2))


def model_inverse_input(r_um: np.ndarray, v_max: float, dt: float, model: Model = PAPER,
                        x0_um: float = 0.0) -> np.ndarray:
    """The input (n, K) under which the model of eq. 1 (discretized as eq. 3) follows r from rest.

    Step by step from x(0) = x0: the static value s(k) = (r(k+1) - A_d x(k)) / B_d that would put the
    model on r at k+1, kept inside [h(0), h(v_max)], u(k) = h^-1(s(k)), and x(k+1) = A_d x(k) + B_d h(u(k))
    from the input actually given: after a step the stage cannot follow at v_max, the input catches
    up from where the model really is instead of asking for the impossible again.
    """
    r = np.atleast_2d(np.asarray(r_um, dtype=float))
    n, kp1 = r.shape
    a_d, b_d = model.discretize(dt)
    h_grid, grid = model.inverse_table(v_max)  # h^-1 as inverse_static_map's, made once
    s_lo, s_hi = max(float(h_grid[0]), 0.0), float(h_grid[-1])
    u = np.empty((n, kp1 - 1))
    x = np.full(n, float(x0_um))
    for k in range(kp1 - 1):
        s = np.clip((r[:, k + 1] - a_d * x) / b_d, s_lo, s_hi)
        u[:, k] = np.interp(s, h_grid, grid)
        x = a_d * x + b_d * s
    return np.clip(u, 0.0, v_max)


def first_input(r_um: np.ndarray, kind: str, v_max: float, mode: str, n_per_frame: int,
                model: Model = PAPER, dt: float | None = None) -> np.ndarray:
    """Trial-1 input (n, K): zero (the paper), the inverse gain curve of the shifted reference
    (inverse; held over each frame in measurement mode), or the model's dynamic inverse of eq. 1 from
    rest (model_inverse; needs dt): at the control rate in both modes, a feedforward to which the
    measurement mode's learning adds its corrections frame by frame."""
    r = np.atleast_2d(r_um)
    n, kp1 = r.shape
    steps = kp1 - 1
    if kind == "zero":
        return np.zeros((n, steps))
    if kind == "model_inverse":
        if dt is None:
            raise ValueError("first_input model_inverse needs the control period dt")
        return model_inverse_input(r, v_max, dt, model)
    if kind != "inverse":
        raise ValueError(f"unknown first_input {kind!r}")
    if mode == "estimator":
        return np.clip(model.inverse_static_map(r[:, 1:], v_max), 0.0, v_max)
    u = np.zeros((n, steps))
    for k0 in range(0, steps, n_per_frame):
        target = r[:, min(k0 + n_per_frame, steps)]
        u[:, k0:k0 + n_per_frame] = model.inverse_static_map(target, v_max)[:, None]
    return np.clip(u, 0.0, v_max)


@dataclass
class Update:
    u_next: np.ndarray   # (n, K)
    clipped: int         # samples held at 0 or v_max


def update_estimator(u: np.ndarray, e_full: np.ndarray, gamma: float, v_max: float) -> Update:
    """eq. 5 at the control rate: e_full (n, K+1) = r - x(k|kf)."""
    raw = u + gamma * e_full[:, 1:]
    out = np.clip(raw, 0.0, v_max)
    return Update(out, int(np.count_nonzero(out != raw)))


def update_measurement(u: np.ndarray, e_frames: np.ndarray, n_per_frame: int, gamma: float, v_max: float) -> Update:
    """eq. 5 at the camera rate with ZOH: e_frames (n, F) = r - y at k = 0, N, 2N, ..., NaN if no frame."""
    out = u.copy()
    steps = u.shape[1]
    for m, k0 in enumerate(range(0, steps, n_per_frame)):
        if m + 1 >= e_frames.shape[1]:
            break
        e = e_frames[:, m + 1]
        ok = np.isfinite(e)
        out[ok, k0:k0 + n_per_frame] = u[ok, k0:k0 + n_per_frame] + gamma * e[ok, None]
    clipped = np.clip(out, 0.0, v_max)
    return Update(clipped, int(np.count_nonzero(clipped != out)))


def _lower_toeplitz_ops(a_d: float, b_d: float):
    """x(k+1) = a x(k) + b v(k): T v (the response at k = 1..K) and its transpose, both O(K)."""
    from scipy.signal import lfilter

    def t(v):
        return lfilter([b_d], [1.0, -a_d], v)

    def tt(w):
        return lfilter([b_d], [1.0, -a_d], w[::-1])[::-1]
    return t, tt


def column_weights(k_len: int, a_d: float) -> np.ndarray:
    """Energy of each column of T (the response of x(1..K) to input k) over that of the first.

    Input k acts on K - k output samples only: the last inputs reach few of them, so a uniform
    penalty lam ||dv||^2 leaves the error at the end of the trial to converge at a crawl
    (1 - b^2 / (b^2 + lam) per trial for the last sample). Weighting each input's penalty by its
    column energy gives every input the same contraction; e_{j+1} = (I + T W^-1 T^T / lam)^-1 e_j
    stays monotonic for any positive weights.
    """
    remaining = np.arange(k_len, 0, -1)
    return (1.0 - a_d ** (2 * remaining)) / (1.0 - a_d ** (2 * k_len))


def norm_optimal_step(e_shift: np.ndarray, a_d: float, b_d: float, lam: float, iters: int = 400,
                      weights: np.ndarray | None = None) -> np.ndarray:
    """dv = argmin ||e - T dv||^2 + lam sum_k w_k dv_k^2 (lifted, norm-optimal ILC), by conjugate gradients.

    weights: w_k > 0 per input sample (None: all 1)."""
    t, tt = _lower_toeplitz_ops(a_d, b_d)
    lam_w = lam if weights is None else lam * np.asarray(weights, dtype=float)
    rhs = tt(e_shift)
    x = np.zeros_like(rhs)
    r = rhs.copy()
    p = r.copy()
    rr = r @ r
    stop = 1e-20 * max(rhs @ rhs, 1e-300)
    for _ in range(iters):
        if rr <= stop:
            break
        ap = tt(t(p)) + lam_w * p
        alpha = rr / (p @ ap)
        x += alpha * p
        r -= alpha * ap
        rr_new = r @ r
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def update_norm_optimal(u: np.ndarray, e_full: np.ndarray, a_d: float, b_d: float, lam: float,
                        v_max: float, weighting: str = "column", model: Model = PAPER) -> Update:
    """Lifted norm-optimal ILC on the model's linear part: v = h(u) is the model input, so
    v_{j+1} = h(u_j) + argmin ||e_j - T dv||^2 + lam sum w_k dv_k^2, and u_{j+1} = h^-1(v_{j+1}).

    weighting: "column" (w = column_weights) or "uniform" (w = 1)."""
    out = np.empty_like(u)
    clipped = 0
    lo, hi = model.static_map(model.branch_start_v), model.static_map(v_max)  # the increasing branch of h
    w = column_weights(u.shape[1], a_d) if weighting == "column" else None
    for i in range(u.shape[0]):
        v = model.static_map(u[i]) + norm_optimal_step(e_full[i, 1:], a_d, b_d, lam, weights=w)
        clipped += int(np.count_nonzero((v < lo) | (v > hi)))
        out[i] = model.inverse_static_map(np.clip(v, lo, hi), v_max)
        out[i][v <= lo] = 0.0  # below the increasing branch: the actuator is off
    return Update(out, clipped)


def update_q_filtered(u: np.ndarray, e_full: np.ndarray, gamma: float, v_max: float, cutoff_hz: float,
                      rate_hz: float) -> Update:
    """Q-filtered P-type: u_{j+1} = Q (u_j + gamma e_j(k+1)), Q a zero-phase 2nd-order low-pass."""
    from scipy.signal import butter, filtfilt
    b, a = butter(2, cutoff_hz / (0.5 * rate_hz))
    raw = filtfilt(b, a, u + gamma * e_full[:, 1:], axis=1)
    out = np.clip(raw, 0.0, v_max)
    return Update(out, int(np.count_nonzero(out != raw)))


def norm_optimal_report(a_d: float, b_d: float, lam: float, weighting: str = "column") -> str:
    """Per-frequency contraction of the error for the model: lam / (|T(w)|^2 + lam), always < 1,
    and that of the trial's last sample, which only the last input reaches."""
    w = np.linspace(0, np.pi, 512)
    t2 = np.abs(b_d / (np.exp(1j * w) - a_d)) ** 2
    c = lam / (t2 + lam)
    lam_end = lam * ((1 - a_d ** 2) if weighting == "column" else 1.0)  # w of the last input
    end = lam_end / (b_d ** 2 + lam_end)
    return (f"norm-optimal ILC (lambda {lam:g}, {weighting} input weights): monotonic for the model; error "
            f"contraction per trial from {c.min():.3f} (low frequencies) to {c.max():.3f} (Nyquist), "
            f"{end:.3f} at the last sample")
