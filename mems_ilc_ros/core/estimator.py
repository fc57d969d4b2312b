"""Intersample estimation (eq. 6-19) and the residual-driven beta search (eq. 20-21).

The model is scalar per stage: x(k+1) = A_d x(k) + B_d v(k) + w(k), y(k) = x(k) + r(k), with
v(k) = g(u(k)) u(k) (eq. 4) and B_d = (1 - A_d) beta (eq. 3). Measurements exist only at the
camera instants (every N-th step) and only where a frame was accepted; the rest are skipped.

The covariance recursion (eq. 11, 12, 14, 16) depends only on Q, R, P0 and the sampling pattern,
so the gains are computed once per pattern and cached. Given the gains, the filter and the RTS
smoother are linear in the data and are evaluated in vectorized form:

* the open-loop prediction p(k) (eq. 10 with no updates) is one IIR filter over v,
* the filter correction d(k) = x(k|k) - p(k) only decays by A_d between frames, so it is a
  recursion over the frames alone,
* the smoother correction x(k|kf) - x(k|k) = S(k) [x(k+1|kf) - x(k+1|k)] (eq. 18-19) is a
  backward recursion over the frames with data-independent products of S(k) in between.

filterpy's rts_smoother ignores B u (its issue #164), which on this driven plant is wrong by
tens of micrometres; the smoother here uses the stored priors x(k+1|k) that include B_d v(k).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import numpy as np

from .model import Model
from .plant import simulate_first_order


class EstimatorError(ValueError):
    """Bad estimator settings or data."""


@dataclass(frozen=True)
class EstimatorParams:
    """estimator_node's parameters (core/params.py: from_schema, which holds the values and their checks)."""

    SCHEMA_NODE: ClassVar[str] = "estimator_node"
    SCHEMA_NAMES: ClassVar[dict] = {}

    control_rate_hz: float
    model: Model                  # eq. 1-2: the pole, g(u) and h(u) (the experiment's model keys or file)
    q_um2: float                  # model noise variance per step (eq. 11)
    r_um2: float                  # measurement noise variance (eq. 12)
    x0_um: float                  # eq. 8: the stage starts at rest
    p0_um2: float                 # eq. 9
    beta_correction: bool
    beta_update: str              # "paper": eq. 21 as printed; "newton": exact step on the affine residual
    beta_alpha: float             # alpha of eq. 21
    beta_tol_um: float            # stop when |mean residual| < tol
    beta_max_passes: int
    beta_min: float
    beta_max: float
    g_min_um_per_v: float         # guard: eq. 21 divides by g(u_avg); skip when it is smaller
    use_first_frame: bool         # the frame at k = 0 is exposed while the first input already acts
    beta_model: str               # "scalar": eq. 21's one factor; "affine": beta(u) = beta + slope (u - pivot)
    beta_pivot_v: float
    beta_forgetting: float        # affine: weight of the earlier trials' residual equations per trial


@dataclass(frozen=True)
class Gains:
    """Data-independent part of the filter and smoother for one sampling pattern."""

    meas: np.ndarray      # indices k of the measurements
    F: np.ndarray         # (K+1,) Kalman gain, eq. 12 (0 where no measurement)
    M: np.ndarray         # (K+1,) prior variance M(k), eq. 11 (M(0) = P0)
    Z: np.ndarray         # (K+1,) posterior variance Z(k), eq. 14 / 16
    S: np.ndarray         # (K,) smoother gain S(k) = Z(k) A_d / M(k+1), eq. 18
    P: np.ndarray         # (K,) prod of S(l) for l = k .. (next measurement after k) - 1
    a_pow: np.ndarray     # (K+1,) A_d^k
    last_le: np.ndarray   # (K+1,) index into meas of the last measurement <= k, -1 if none
    next_gt: np.ndarray   # (K,) index into meas of the first measurement > k, len(meas) if none
    fwd: "FrameRecursion"  # D_i = a_i D_{i-1} + F_i w_i over the frames (filter correction)
    bwd: "FrameRecursion"  # E_i = c_i + G_i E_{i+1} over the frames, backwards (smoother)
    F_meas: np.ndarray     # F at the frames
    gap_pow: np.ndarray    # A_d^(m_i - m_{i-1}) for i >= 1
    corr_idx: np.ndarray   # (K+1,) frame whose correction decays into step k (0 where none)
    corr_pow: np.ndarray   # (K+1,) A_d^(k - m) for that frame, 0 before the first frame
    P_ext: np.ndarray      # (K+1,) P with 0 appended
    next_ext: np.ndarray   # (K+1,) next_gt with len(meas) appended


class FrameRecursion:
    """A first-order recursion over the frames with data-independent coefficients, solved at once.

    x_i = coef_i x_{i-1} + b_i (forward) is the lower-bidiagonal system L x = b; its inverse is
    cached as a dense matrix (one product per pass) up to DENSE_MAX frames, else solved banded.
    """

    DENSE_MAX = 1024

    def __init__(self, coef: np.ndarray, backward: bool):
        self.n = len(coef)
        self.backward = backward
        self.coef = np.asarray(coef, dtype=float)
        self.inv = None
        if 0 < self.n <= self.DENSE_MAX:
            self.inv = self.inverse(self.coef, backward)

    @staticmethod
    def inverse(coef: np.ndarray, backward: bool) -> np.ndarray:
        """L^-1 of the unit bidiagonal L: forward, column j is 1, c_{j+1}, c_{j+1} c_{j+2}, ... from the
        diagonal down; backward, c_{j-1}, c_{j-1} c_{j-2}, ... up. The products are formed in the order
        substitution forms them, so the matrix is the same, bit for bit, as a triangular solve of L X = I;
        and in the solve's (Fortran) order, which decides how BLAS forms the products with it."""
        n = len(coef)
        inv = np.eye(n, order="F")
        for j in range(n):
            if not backward:
                inv[j + 1:, j] = np.cumprod(coef[j + 1:])
            elif j:
                inv[j - 1::-1, j] = np.cumprod(coef[j - 1::-1])
        return inv

    def solve(self, b: np.ndarray) -> np.ndarray:
        """b: (g, n) -> x: (g, n)."""
        if self.n == 0:
            return b.copy()
        if self.inv is not None:
            return b @ self.inv.T
        from scipy.linalg import solve_banded
        ab = np.zeros((2, self.n))
        ab[0 if self.backward else 1] = 1.0
        if self.backward:
            ab[1, :] = 1.0
            ab[0, 1:] = -self.coef[:-1]
            return solve_banded((0, 1), ab, b.T).T
        ab[0, :] = 1.0
        ab[1, :-1] = -self.coef[1:]
        return solve_banded((1, 0), ab, b.T).T


@lru_cache(maxsize=256)
def _gains_cached(steps: int, mask_bytes: bytes, a_d: float, q: float, r: float, p0: float) -> Gains:
    mask = np.frombuffer(mask_bytes, dtype=bool)
    F = np.zeros(steps + 1)
    M = np.empty(steps + 1)
    Z = np.empty(steps + 1)
    m = p0
    for k in range(steps + 1):
        M[k] = m
        if mask[k]:
            f = m / (m + r)         # eq. 12
            F[k] = f
            z = (1.0 - f) * m       # eq. 14
        else:
            z = m                   # eq. 16
        Z[k] = z
        m = a_d * a_d * z + q       # eq. 11
    S = Z[:-1] * a_d / M[1:]        # eq. 18
    P = np.empty(steps)
    acc = 1.0
    for k in range(steps - 1, -1, -1):
        acc = S[k] * (1.0 if mask[k + 1] else acc)
        P[k] = acc
    meas = np.flatnonzero(mask)
    last_le = np.searchsorted(meas, np.arange(steps + 1), side="right") - 1
    next_gt = np.searchsorted(meas, np.arange(steps), side="right")
    for arr in (F, M, Z, S, P, meas, last_le, next_gt):
        arr.setflags(write=False)
    a_pow = a_d ** np.arange(steps + 1)
    a_pow.setflags(write=False)
    gap = np.diff(meas, prepend=meas[0] if len(meas) else 0)
    fwd = FrameRecursion((1.0 - F[meas]) * a_pow[gap], backward=False)     # eq. 10 + 13 between frames
    g_back = np.array([P[k] if k < steps else 0.0 for k in meas])
    bwd = FrameRecursion(g_back, backward=True)                             # eq. 18-19 between frames
    has = last_le >= 0
    corr_idx = np.where(has, last_le, 0)
    corr_pow = np.where(has, a_pow[np.arange(steps + 1) - meas[corr_idx]] if len(meas) else 0.0, 0.0)
    extra = [F[meas], a_pow[np.diff(meas)], corr_idx, corr_pow, np.append(P, 0.0), np.append(next_gt, len(meas))]
    for arr in extra:
        arr.setflags(write=False)
    return Gains(meas, F, M, Z, S, P, a_pow, last_le, next_gt, fwd, bwd, *extra)


def gains(mask: np.ndarray, a_d: float, q: float, r: float, p0: float) -> Gains:
    mask = np.ascontiguousarray(mask, dtype=bool)
    return _gains_cached(len(mask) - 1, mask.tobytes(), float(a_d), float(q), float(r), float(p0))


def _float_2d(a) -> np.ndarray:
    """np.atleast_2d(np.asarray(a, dtype=float)), at once for what it returns unchanged."""
    if type(a) is np.ndarray and a.ndim == 2 and a.dtype == np.float64:
        return a
    return np.atleast_2d(np.asarray(a, dtype=float))


def _mean_rows(a: np.ndarray) -> np.ndarray:
    """a.mean(axis=1), the same numbers (the same pairwise sum, divided by the count) without
    np.mean's set-up, which on a trial's 20 frames took longer than the sum."""
    return np.add.reduce(a, axis=1) / a.shape[1]


@dataclass
class FilterPass:
    """One forward pass: posteriors x(k|k) and the residuals of eq. 20 (the priors x(k|k-1) are
    x(k|k) but at the frames; nothing reads them, so they are not formed)."""

    x_filt: np.ndarray      # (g, K+1)
    residual: np.ndarray    # (g, n_meas) y(k) - x(k|k-1) at the measurements
    correction: np.ndarray  # (g, n_meas) D_i = x(m_i|m_i) - p(m_i)


def _frame_recursion(G: Gains, y_meas, p_meas):
    """D_i = A^{m_i - m_{i-1}} D_{i-1} + F (y - p - A^{..} D_{i-1}); returns residuals (eq. 20) and D."""
    return _innovations(G, y_meas - p_meas)


def _innovations(G: Gains, w):
    """_frame_recursion for w = y - p at the frames (overwritten with the residuals)."""
    D = G.fwd.solve(w * G.F_meas)
    res = w
    if w.shape[1] > 1:
        res[:, 1:] -= D[:, :-1] * G.gap_pow
    return res, D


def forward(G: Gains, p: np.ndarray, y: np.ndarray) -> FilterPass:
    """Kalman filter (eq. 10-16) for open-loop prediction p (g, K+1) and measurements y (g, K+1), of
    which only the frames' columns (G.meas) are read."""
    meas = G.meas
    res, D = _frame_recursion(G, y[:, meas], p[:, meas])
    x_filt = p + D[:, G.corr_idx] * G.corr_pow if len(meas) else p + np.zeros_like(p)
    return FilterPass(x_filt, res, D)


def smooth(G: Gains, fp: FilterPass) -> np.ndarray:
    """RTS smoother (eq. 18-19) with the stored priors: x(k|kf), shape (g, K+1)."""
    x_filt = fp.x_filt
    n = len(G.meas)
    c = fp.residual * G.F_meas                     # x(m|m) - x(m|m-1) at each frame
    E = np.zeros((x_filt.shape[0], n + 1))         # E_i = x(m_i|kf) - x(m_i|m_i - 1); E_n = 0
    E[:, :n] = G.bwd.solve(c)
    # e(k) = x(k|kf) - x(k|k-1): P(k) E_next between frames (0 after the last), E_i at frame i
    e = G.P_ext * E[:, G.next_ext]
    e[:, G.meas] = E[:, :n]
    out = np.empty_like(x_filt)
    np.add(x_filt[:, :-1], G.S * e[:, 1:], out=out[:, :-1])   # eq. 19
    out[:, -1] = x_filt[:, -1] + 0.0                          # the last step has no successor: + 0
    return out


def _mean_residual_terms(G: Gains, y, s, free):
    """(a, b) of the mean residual (eq. 20), which is affine in beta: ybar(beta) = a - b beta, per stage.

    One recursion for both: the rows y - free give a, the rows s give b. Its input w = y - p of the
    rows [y; 0] - [free; -s] is built in place (0 - (-s) is s + 0 exactly: IEEE negation and addition)
    in the layout the stacked rows had, column-major for more than one stage (s[:, meas] of several
    rows comes out so), which decides the order of the row sums (numpy sums a contiguous row pairwise,
    a column-major one element by element): the stacked rows' numbers, bit for bit (tested).
    """
    meas, g = G.meas, len(y)
    w = np.empty((2 * g, len(meas)), order="F" if g > 1 else "C")
    np.subtract(y[:, meas], free[meas], out=w[:g])
    np.add(s[:, meas], 0.0, out=w[g:])
    res, _ = _innovations(G, w)
    ab = _mean_rows(res)
    return ab[:g], ab[g:]


@dataclass
class EstimateResult:
    """What the estimator hands to the ILC for one trial."""

    x_smooth: np.ndarray       # (n, K+1) um, x(k|kf)
    x_filt: np.ndarray         # (n, K+1) um, x(k|k)
    beta: np.ndarray           # (n,) correction factor used for the estimate
    mean_residual: np.ndarray  # (n,) um, mean of eq. 20 at the final beta
    passes: np.ndarray         # (n,) beta search passes
    notes: list                # per stage: why the search stopped ("" when it converged)
    clamped: np.ndarray = None  # (n,) bool: beta left [beta_min, beta_max] and was held at the bound
    beta_slope: np.ndarray | None = None  # (n,) 1/V, beta_model affine
    acc: tuple | None = None   # affine: accumulated residual normal equations (N (n,2,2), q (n,2))


def _clamped_note(p: EstimatorParams, beta) -> str:
    return f"beta {beta:.4g} left [{p.beta_min}, {p.beta_max}]: clamped, search stopped"


def _skipped_note(p: EstimatorParams, g_avg) -> str:
    return f"beta search skipped: |g(u_avg)| = {abs(g_avg):.3g} < {p.g_min_um_per_v} um/V"


def _passes_note(p: EstimatorParams, ybar) -> str:
    return f"beta search hit {p.beta_max_passes} passes, |mean residual| = {abs(ybar):.4g} um"


class Estimator:
    """Kalman filter + RTS smoother + beta search for n stages at the control rate."""

    def __init__(self, params: EstimatorParams):
        self.params = params
        self.dt = 1.0 / params.control_rate_hz
        self.model = params.model
        self.a_d, self.b_unit = self.model.discretize(self.dt)
        self._free = None   # (steps, x0, the free decay over them): _free_decay

    def gains_for(self, mask):
        p = self.params
        return gains(mask, self.a_d, p.q_um2, p.r_um2, p.p0_um2)

    def open_loop_unit(self, u):
        """s(k): model response to v = h(u) from rest with beta = 1, (n, K+1)."""
        return simulate_first_order(self.model.static_map(u), self.a_d, self.b_unit, 0.0)

    def run(self, u, y, beta_prev, slope_prev=None, acc=None) -> EstimateResult:
        """u: (n, K) applied volts; y: (n, K+1) measured um, NaN where there is no frame.

        beta_model affine also takes and returns the slope and the accumulated equations (acc).
        """
        p = self.params
        u, y = _float_2d(u), _float_2d(y)
        n, steps = u.shape
        if y.shape != (n, steps + 1):
            raise EstimatorError(f"measurements have shape {y.shape}, expected {(n, steps + 1)}")
        if not np.isfinite(u).all():
            raise EstimatorError("applied input has non-finite values")
        beta = np.empty(n)
        beta[:] = beta_prev   # a scalar or one per stage
        s = self.open_loop_unit(u)
        affine = p.beta_model == "affine"
        if affine:
            slope = np.zeros(n) if slope_prev is None else np.array(slope_prev, dtype=float)
            acc_n = np.zeros((n, 2, 2)) if acc is None else np.array(acc[0], dtype=float)
            acc_q = np.zeros((n, 2)) if acc is None else np.array(acc[1], dtype=float)
            s1 = simulate_first_order(self.model.static_map(u) * (u - p.beta_pivot_v), self.a_d, self.b_unit, 0.0)
        masks = np.isfinite(y)
        if not p.use_first_frame:
            masks[:, 0] = False  # x(0) comes from eq. 8-9 (the stage starts at rest)
        if n == 1 or (masks == masks[0]).all():
            groups = [slice(None)]  # one sampling pattern for every stage
            xs = xf = None          # the group's own arrays are the result
        else:
            rows = {}
            for i in range(n):
                rows.setdefault(masks[i].tobytes(), []).append(i)
            groups = [np.array(idx) for idx in rows.values()]
            xs = np.empty((n, steps + 1))
            xf = np.empty((n, steps + 1))
        mean_res = np.zeros(n)
        passes = np.zeros(n, int)
        notes = [""] * n
        clamped = np.zeros(n, bool)
        for idx in groups:
            stages = range(n) if isinstance(idx, slice) else idx  # the stage numbers of the group
            G = self.gains_for(masks[idx][0])
            free = self._free_decay(G)
            yy = y[idx]  # NaN off the frames: only the frames' columns (G.meas) are read
            if p.beta_correction and affine:
                beta[idx], slope[idx], acc_n[idx], acc_q[idx], g_notes, clamped[idx] = self._beta_affine(
                    G, yy, s[idx], s1[idx], free, beta[idx], slope[idx], acc_n[idx], acc_q[idx])
            elif p.beta_correction:
                beta[idx], passes[idx], g_notes, clamped[idx] = self._beta_search(G, u[idx], yy, s[idx], free,
                                                                                  beta[idx])
            else:
                g_notes = None
            for j, note in zip(stages, g_notes or ()):
                notes[j] = note
            p_open = beta[idx, None] * s[idx]
            np.add(free, p_open, out=p_open)   # free + beta s, in the product's array
            if affine:
                p_open = p_open + slope[idx, None] * s1[idx]
            fp = forward(G, p_open, yy)
            if xs is None:
                xf, xs = fp.x_filt, smooth(G, fp)
            else:
                xf[idx] = fp.x_filt
                xs[idx] = smooth(G, fp)
            mean_res[idx] = _mean_rows(fp.residual) if len(G.meas) else np.nan
            if len(G.meas) == 0:
                for j in stages:
                    notes[j] = "no measurements: open-loop estimate"
        if affine:
            return EstimateResult(xs, xf, beta, mean_res, passes, notes, clamped, slope, (acc_n, acc_q))
        return EstimateResult(xs, xf, beta, mean_res, passes, notes, clamped)

    def _free_decay(self, G: Gains) -> np.ndarray:
        """eq. 8: the initial estimate's free decay x0 A_d^k over G's steps. Every pattern's gains have the
        same A_d^k for a number of steps (this estimator's A_d), so the last one is kept for the steps and x0
        (read-only): stages of several patterns share it, as one trial's groups did."""
        x0, steps, kept = self.params.x0_um, len(G.a_pow), self._free
        if kept is None or kept[0] != steps or kept[1] != x0:
            free = x0 * G.a_pow
            free.setflags(write=False)
            kept = self._free = (steps, x0, free)
        return kept[2]

    def _beta_affine(self, G: Gains, y, s0, s1, free, beta, slope, acc_n, acc_q):
        """beta(u) = beta + slope (u - pivot), fitted to the residuals (eq. 20) of this and earlier trials.

        The residuals are affine in (beta, slope): res = a - beta r0 - slope r1, so each trial adds
        the normal equations of min ||res||^2; earlier trials count with beta_forgetting per trial,
        and a light pull towards the previous values keeps the fit defined.
        """
        p = self.params
        g = len(beta)
        notes = [""] * g
        meas = G.meas
        if len(meas) < 3:
            return beta, slope, acc_n, acc_q, ["too few frames: beta(u) kept"] * g, np.zeros(g, bool)
        y_m = y[:, meas]
        zero = np.zeros_like(y_m)
        res, _ = _frame_recursion(G, np.vstack([y_m, zero, zero]),
                                  np.vstack([np.broadcast_to(free[meas], y_m.shape), -s0[:, meas], -s1[:, meas]]))
        a, r0, r1 = res[:g], res[g:2 * g], res[2 * g:]
        R = np.stack([r0, r1], axis=1)                                   # (g, 2, n)
        acc_n = p.beta_forgetting * acc_n + R @ R.transpose(0, 2, 1)
        acc_q = p.beta_forgetting * acc_q + (R @ a[:, :, None])[:, :, 0]
        prev = np.stack([beta, slope], axis=1)
        lam = 1e-6 * np.trace(acc_n, axis1=1, axis2=2)[:, None, None] * np.eye(2) + 1e-12 * np.eye(2)
        theta = np.linalg.solve(acc_n + lam, (acc_q + (lam @ prev[:, :, None])[:, :, 0])[:, :, None])[:, :, 0]
        beta_new, slope_new = theta[:, 0], theta[:, 1]
        out = (beta_new < p.beta_min) | (beta_new > p.beta_max)
        for i in np.flatnonzero(out):
            notes[i] = f"beta {beta_new[i]:.4g} left [{p.beta_min}, {p.beta_max}]: clamped"
        return np.clip(beta_new, p.beta_min, p.beta_max), slope_new, acc_n, acc_q, notes, out

    def _beta_search(self, G: Gains, u, y, s, free, beta):
        """eq. 21 iterated: beta_{n+1} = beta_n + alpha ybar_n / g(u_avg), per stage."""
        p = self.params
        g_cnt = len(beta)
        notes = [""] * g_cnt
        if len(G.meas) == 0:
            return beta, np.zeros(g_cnt, int), ["no measurements: beta kept"] * g_cnt, np.zeros(g_cnt, bool)
        a, b = _mean_residual_terms(G, y, s, free)
        paper = p.beta_update == "paper"
        # eq. 21 divides by g(u_avg); "newton" divides by the exact slope b of the mean residual
        if g_cnt == 1:
            # one stage: _mean_rows of its row, np.polyval's Horner steps (gain_at) and the passes on
            # Python floats, the same IEEE operations in the same order, a tenth of the time
            g_one = self.model.gain_at(float(np.add.reduce(u[0]) / u.shape[1]))
            b_one = float(b[0])
            denom = g_one if paper else (b_one if b_one != 0 else np.inf)
            active = abs(g_one) >= p.g_min_um_per_v   # False for a NaN gain too, as the arrays' test
            if not active:
                notes[0] = _skipped_note(p, g_one)
            if denom != 0:
                return self._passes_one(float(a[0]), b_one, denom, float(beta[0]), active, notes)
            g_avg = np.array([g_one])
        else:
            g_avg = self.model.gain(_mean_rows(u))
        active = np.abs(g_avg) >= p.g_min_um_per_v
        for i in np.flatnonzero(~active):
            notes[i] = _skipped_note(p, g_avg[i])
        return self._passes(a, b, g_avg if paper else np.where(b != 0, b, np.inf), beta, active, notes)

    def _passes(self, a, b, denom, beta, active, notes):
        """eq. 21's passes for every stage at once: ybar = a - b beta, beta += alpha ybar / denom."""
        p = self.params
        passes = np.zeros(len(beta), int)
        clamped = np.zeros(len(beta), bool)
        for _ in range(p.beta_max_passes):
            ybar = a - b * beta
            active &= np.abs(ybar) >= p.beta_tol_um
            if not active.any():
                break
            beta = beta + active * (p.beta_alpha * ybar / denom)       # eq. 21
            passes += active
            out = (beta < p.beta_min) | (beta > p.beta_max)
            if out.any():
                clamped |= out & active
                for i in np.flatnonzero(out & active):
                    notes[i] = _clamped_note(p, beta[i])
                beta = np.clip(beta, p.beta_min, p.beta_max)
                active &= ~out
        else:
            ybar = a - b * beta
            for i in np.flatnonzero(np.abs(ybar) >= p.beta_tol_um):
                if not notes[i]:
                    notes[i] = _passes_note(p, ybar[i])
        return beta, passes, notes, clamped

    def _passes_one(self, a, b, denom, beta, active, notes):
        """_passes for one stage, in Python floats: the same IEEE operations in the same order, so the same
        beta, bit for bit (tested against _passes)."""
        p = self.params
        passes, clamped = 0, False
        for _ in range(p.beta_max_passes):
            ybar = a - b * beta
            active = active and abs(ybar) >= p.beta_tol_um
            if not active:
                break
            beta = beta + p.beta_alpha * ybar / denom       # eq. 21
            passes += 1
            if beta < p.beta_min or beta > p.beta_max:
                clamped = True
                notes[0] = _clamped_note(p, beta)
                beta = min(max(beta, p.beta_min), p.beta_max)
                break
        else:
            ybar = a - b * beta
            if abs(ybar) >= p.beta_tol_um and not notes[0]:
                notes[0] = _passes_note(p, ybar)
        return np.array([beta]), np.array([passes]), notes, np.array([clamped])
