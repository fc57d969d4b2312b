import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from mems_ilc_ros.core.estimator import Estimator, EstimatorError, EstimatorParams
from mems_ilc_ros.core.params import ParamError, from_schema
from mems_ilc_ros.core.plant import TrueStage, TrueStageParams, static_map


def _data(seed, steps=300, every=10, drop=()):
    rng = np.random.default_rng(seed)
    u = rng.uniform(2, 6, (1, steps))
    y = np.full((1, steps + 1), np.nan)
    y[0, ::every] = rng.normal(20, 3, len(y[0, ::every]))
    for k in drop:
        y[0, k] = np.nan
    return u, y


def _params(**kw):
    base = dict(control_rate_hz=1000.0, q_um2=0.01, r_um2=0.05, p0_um2=0.3, x0_um=1.0, use_first_frame=True)
    base.update(kw)
    return from_schema(EstimatorParams, **base)


@pytest.mark.parametrize("drop", [(), (50, 120, 130)])
def test_filter_equals_filterpy(drop):
    u, y = _data(1, drop=drop)
    est = Estimator(_params())
    beta = 1.3
    res = est.run(u, y, beta)
    kf = KalmanFilter(dim_x=1, dim_z=1, dim_u=1)
    kf.x = np.array([[1.0]]); kf.P = np.array([[0.3]]); kf.F = np.array([[est.a_d]])
    kf.B = np.array([[est.b_unit * beta]]); kf.H = np.array([[1.0]])
    kf.Q = np.array([[0.01]]); kf.R = np.array([[0.05]])
    v = static_map(u)
    out = []
    for k in range(y.shape[1]):
        if k:
            kf.predict(u=np.array([[v[0, k - 1]]]))
        kf.update(None if np.isnan(y[0, k]) else np.array([[y[0, k]]]))
        out.append(kf.x[0, 0])
    np.testing.assert_allclose(res.x_filt[0], out, atol=1e-9, rtol=0)


def _map(est, u, y, beta, p):
    """Dense batch least-squares (MAP) solution of the same linear-Gaussian model."""
    a, b = est.a_d, est.b_unit * beta
    v = static_map(u)[0]
    n = y.shape[1]
    H = np.zeros((n, n)); g = np.zeros(n)
    H[0, 0] += 1 / p.p0_um2; g[0] += p.x0_um / p.p0_um2
    for k in range(n - 1):
        row = np.zeros(n); row[k + 1] = 1; row[k] = -a
        H += np.outer(row, row) / p.q_um2; g += row * b * v[k] / p.q_um2
    for k in range(n):
        if np.isfinite(y[0, k]):
            H[k, k] += 1 / p.r_um2; g[k] += y[0, k] / p.r_um2
    return np.linalg.solve(H, g)


@pytest.mark.parametrize("seed,drop", [(2, ()), (3, (0, 40, 50, 60)), (4, (290, 300))])
def test_smoother_equals_batch_map(seed, drop):
    u, y = _data(seed, drop=drop)
    p = _params()
    est = Estimator(p)
    res = est.run(u, y, 0.9)
    np.testing.assert_allclose(res.x_smooth[0], _map(est, u, y, 0.9, p), atol=1e-8, rtol=0)


def test_stages_with_different_frame_patterns():
    u1, y1 = _data(5)
    u2, y2 = _data(6, drop=(30, 70))
    p = _params()
    est = Estimator(p)
    res = est.run(np.vstack([u1, u2]), np.vstack([y1, y2]), [1.0, 1.1])
    np.testing.assert_allclose(res.x_smooth[1], _map(est, u2, y2, 1.1, p), atol=1e-8)
    np.testing.assert_allclose(res.x_smooth[0], est.run(u1, y1, 1.0).x_smooth[0], atol=1e-12)


def _truth_data(gain, seed=0, noise=0.1):
    st = TrueStage(1e-3, from_schema(TrueStageParams, gain=gain, shape_slope_per_v=0.0), seed=seed)
    t = np.arange(2000) * 1e-3
    u = (4.5 + 0.6 * np.sin(2 * np.pi * 4 * t))[None, :]
    tr = st.run(u, 1)
    y = np.full((1, 2001), np.nan)
    y[0, ::100] = tr.x[0, ::100] + noise * np.random.default_rng(seed).standard_normal(21)
    return u, y, tr


@pytest.mark.parametrize("update", ["paper", "newton"])
def test_beta_search_finds_a_uniform_gain_error(update):
    u, y, tr = _truth_data(0.95)
    alpha = 0.2 if update == "paper" else 1.0
    est = Estimator(from_schema(EstimatorParams, beta_correction=True, beta_update=update, r_um2=0.01,
                                beta_alpha=alpha))
    res = est.run(u, y, 1.0)
    assert res.beta[0] == pytest.approx(0.95, abs=0.005)
    assert abs(res.mean_residual[0]) < 0.005
    assert res.notes == [""]
    no = Estimator(from_schema(EstimatorParams, r_um2=0.01)).run(u, y, 1.0)
    err = lambda r: np.sqrt(np.mean((r.x_smooth[0, ::10] - tr.x[0, ::10]) ** 2))  # noqa: E731
    assert err(res) < 0.3 * err(no)


def test_beta_search_guard_for_small_inputs():
    u = np.full((1, 2000), 0.3)  # g(0.3 V) < 0: eq. 21 would blow up
    y = np.full((1, 2001), np.nan)
    y[0, ::100] = 0.5
    res = Estimator(from_schema(EstimatorParams, beta_correction=True)).run(u, y, 1.0)
    assert res.beta[0] == 1.0 and "skipped" in res.notes[0]


def test_beta_bounds_and_pass_limit_are_reported():
    u, y, _ = _truth_data(0.95)
    res = Estimator(from_schema(EstimatorParams, beta_correction=True, beta_max_passes=1, r_um2=0.01)).run(
        u, y, 1.0)
    assert "passes" in res.notes[0]
    y2 = y * 3.0
    res2 = Estimator(from_schema(EstimatorParams, beta_correction=True, beta_update="newton",
                                 beta_alpha=1.0)).run(u, y2, 1.0)
    assert res2.beta[0] == 2.0 and "clamped" in res2.notes[0]


def test_no_measurements_gives_open_loop_estimate():
    u, y, _ = _truth_data(1.0)
    y[:] = np.nan
    res = Estimator(from_schema(EstimatorParams, beta_correction=True)).run(u, y, 1.0)
    assert np.all(np.isfinite(res.x_smooth)) and "no measurements" in res.notes[0]


def test_bad_input_is_a_clear_error():
    est = Estimator(from_schema(EstimatorParams))
    with pytest.raises(EstimatorError, match="shape"):
        est.run(np.zeros((1, 10)), np.zeros((1, 10)), 1.0)
    with pytest.raises(EstimatorError, match="non-finite"):
        est.run(np.full((1, 10), np.nan), np.zeros((1, 11)), 1.0)
    with pytest.raises(ParamError, match="q_um2 must be > 0"):  # the schema's check, not one of its own
        from_schema(EstimatorParams, q_um2=0)
    with pytest.raises(ParamError, match="beta_min < 1 < beta_max"):
        from_schema(EstimatorParams, beta_min=1.0)


def test_affine_beta_recovers_a_voltage_dependent_gain_error():
    """beta(u) = beta + slope (u - 4.5): a true stage c h(u) (1 + s (u - 4.5)) is fitted exactly."""
    st = TrueStage(1e-3, from_schema(TrueStageParams, gain=0.97, shape_slope_per_v=0.03), seed=0)
    t = np.arange(2000) * 1e-3
    u = (4.5 + 0.8 * np.sin(2 * np.pi * 4 * t))[None, :]
    tr = st.run(u, 1)
    y = np.full((1, 2001), np.nan)
    y[0, ::100] = tr.x[0, ::100] + 0.02 * np.random.default_rng(1).standard_normal(21)
    p = from_schema(EstimatorParams, beta_correction=True, beta_model="affine", r_um2=0.01)
    res = Estimator(p).run(u, y, 1.0)
    assert res.beta[0] == pytest.approx(0.97, abs=0.01)
    assert res.beta_slope[0] == pytest.approx(0.97 * 0.03, abs=0.01)
    scalar = Estimator(from_schema(EstimatorParams, beta_correction=True, r_um2=0.01)).run(u, y, 1.0)
    err = lambda r: np.sqrt(np.mean((r.x_smooth[0, 10::10] - tr.x[0, 10::10]) ** 2))  # noqa: E731
    assert err(res) < 0.5 * err(scalar)
    again = Estimator(p).run(u, y, res.beta, res.beta_slope, res.acc)  # carried to the next trial
    assert again.acc[0][0, 0, 0] > res.acc[0][0, 0, 0]


@pytest.mark.parametrize("n", [1, 2, 21, 300, 1024])
def test_the_frame_recursions_inverse_is_a_triangular_solves_bit_for_bit(n):
    """FrameRecursion.inverse forms the products as substitution does: LAPACK's solve of L X = I, exactly."""
    from scipy.linalg import solve_triangular
    from mems_ilc_ros.core.estimator import FrameRecursion
    rng = np.random.default_rng(n)
    for backward in (False, True):
        for c in (rng.uniform(0.05, 0.999, n), rng.uniform(-1.2, 1.2, n)):
            L = np.eye(n)
            if backward:
                L[np.arange(n - 1), np.arange(1, n)] = -c[:-1]
            else:
                L[np.arange(1, n), np.arange(n - 1)] = -c[1:]
            expect = solve_triangular(L, np.eye(n), lower=not backward)
            got = FrameRecursion.inverse(c, backward)
            assert np.array_equal(got, expect) and got.flags["F_CONTIGUOUS"] == expect.flags["F_CONTIGUOUS"]


@pytest.mark.parametrize("update", ["paper", "newton"])
def test_one_stage_s_beta_passes_on_floats_are_the_array_passes_bit_for_bit(update):
    """One stage's passes of eq. 21 on Python floats: the same beta, passes, clamp and note, bit for bit, as
    the array passes; converged, clamped, out of passes, and skipped (g below its guard)."""
    rng = np.random.default_rng(5)
    seen = set()
    for case in range(400):
        kw = dict(beta_correction=True, beta_update=update, beta_alpha=float(rng.uniform(0.1, 1.5)),
                  beta_max_passes=int(rng.integers(1, 30)), beta_tol_um=float(10 ** rng.uniform(-9, -1)),
                  beta_min=float(rng.uniform(0.5, 1.0)), beta_max=float(rng.uniform(1.0, 2.0)))
        est = Estimator(_params(**kw))
        a, b, beta = rng.normal(0, 3), rng.normal(2, 1), float(rng.uniform(0.8, 1.2))
        denom = float(rng.normal(2, 1))
        active = bool(rng.random() > 0.05)
        one = est._passes_one(a, b, denom, beta, active, [""])
        arr = est._passes(np.array([a]), np.array([b]), np.array([denom]), np.array([beta]), np.array([active]), [""])
        for x, y in zip(one[:2] + one[3:], arr[:2] + arr[3:]):
            assert x.dtype == y.dtype and np.array_equal(x, y), case
        assert one[2] == arr[2]
        seen.add("clamped" if one[3][0] else "passes" if "passes" in one[2][0] else
                 "skipped" if not one[1][0] else "converged")
    assert seen == {"clamped", "passes", "converged", "skipped"}


def test_row_means_are_np_means_numbers_bit_for_bit():
    """_mean_rows is a.mean(axis=1) without its set-up: the same pairwise sum and division, so the same
    bits, for the lengths a trial's frames and inputs have (odd, even, past numpy's 8-wide blocks)."""
    from mems_ilc_ros.core.estimator import _mean_rows
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 7, 8, 9, 21, 128, 129, 2000, 6001):
        a = rng.standard_normal((3, n)) * 10.0 ** rng.integers(-6, 6, size=(3, 1))
        assert np.array_equal(_mean_rows(a).view(np.uint64), a.mean(axis=1).view(np.uint64)), n


@pytest.mark.parametrize("stages", [1, 2, 4, 16])
def test_the_beta_searchs_rows_built_in_place_are_the_stacked_rows_bit_for_bit(stages):
    """_mean_residual_terms builds the rows [y; 0] - [free; -s] in place: the same a and b, bit for bit, as
    the two stacked arrays subtracted (np.vstack), whose layout (column-major for more than one stage)
    decides the order of the row sums; frames at 10 Hz, some missing."""
    from mems_ilc_ros.core.estimator import _frame_recursion, _mean_residual_terms, _mean_rows
    rng = np.random.default_rng(stages)
    est = Estimator(_params(use_first_frame=False))
    t = np.arange(2000) * 1e-3
    for case in range(20):
        u = 4.4 + 0.6 * np.sin(2 * np.pi * 4 * t)[None, :] + rng.normal(0, 0.2, (stages, 1))
        s = est.open_loop_unit(u)
        mask = np.zeros(2001, bool)
        mask[100::100] = rng.random(20) > 0.1
        y = np.where(mask, s * rng.uniform(0.8, 1.2, (stages, 1)) + rng.normal(0, 0.3, s.shape), 0.0)
        G = est.gains_for(mask)
        free = est.params.x0_um * G.a_pow
        y_m = y[:, G.meas]
        res, _ = _frame_recursion(G, np.vstack([y_m, np.zeros_like(y_m)]),
                                  np.vstack([np.broadcast_to(free[G.meas], y_m.shape), -s[:, G.meas]]))
        expect = _mean_rows(res)
        a, b = _mean_residual_terms(G, y, s, free)
        assert np.concatenate([a, b]).tobytes() == expect.tobytes(), case


@pytest.mark.parametrize("correction", [False, True])
def test_only_the_frames_measurements_are_read(correction):
    """The estimate reads y at its frames only: with use_first_frame off, the exposure at k = 0 is no
    frame, and another value there (or at two stages of different patterns) changes nothing."""
    rng = np.random.default_rng(3)
    est = Estimator(_params(use_first_frame=False, beta_correction=correction))
    u = rng.uniform(2, 6, (2, 300))
    y = np.full((2, 301), np.nan)
    y[:, ::10] = rng.normal(20, 3, (2, 31))
    y[1, 50] = np.nan                      # two sampling patterns
    base = est.run(u, y, 1.1)
    y2 = y.copy()
    y2[:, 0] = [1e6, -3.0]
    other = est.run(u, y2, 1.1)
    for field in ("x_smooth", "x_filt", "beta", "mean_residual"):
        assert getattr(base, field).tobytes() == getattr(other, field).tobytes(), field
    y3 = y.copy()
    y3[0, 10] += 1.0                       # a frame's value is read
    assert not np.array_equal(est.run(u, y3, 1.1).x_smooth, base.x_smooth)


def test_one_stage_and_several_note_a_skipped_search_alike_for_a_nan_gain():
    """A mean input whose gain g(u_avg) is NaN (1e308 V overflows the polynomial) skips the search with
    its note, for one stage (the float passes) as for each of several (the arrays)."""
    est = Estimator(_params(beta_correction=True))
    y = np.array([[np.nan, 1.0, 2.0]])
    with np.errstate(all="ignore"):
        one = est.run(np.array([[1e308, 1e308]]), y, 1.0)
        two = est.run(np.array([[1e308, 1e308], [1e308, 1e308]]), np.vstack([y, y]), 1.0)
    assert one.notes[0].startswith("beta search skipped") and one.notes[0] == two.notes[0] == two.notes[1]
    assert one.beta[0] == 1.0 and one.passes[0] == 0
