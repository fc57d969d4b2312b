import numpy as np
import pytest

from mems_ilc_ros.core import plant
from mems_ilc_ros.core.params import from_schema


def test_static_map_matches_calibration_notes():
    # h is about 9 um at 3 V, 22 at 4 V, 39 at 5 V, 59 at 6 V
    np.testing.assert_allclose(plant.static_map([3, 4, 5, 6]), [8.97, 21.59, 38.98, 59.14], atol=0.01)
    # h' about 17.5 / 19.2 / 21.1 um/V at 30 / 40 / 60 um
    u = plant.inverse_static_map([30.0, 40.0, 60.0])
    np.testing.assert_allclose(plant.static_slope(u), [17.5, 19.2, 21.1], atol=0.1)


def test_inverse_static_map_round_trip():
    x = np.linspace(0.5, 200, 50)
    np.testing.assert_allclose(plant.static_map(plant.inverse_static_map(x)), x, atol=1e-3)


def test_discretization_is_exact_against_fine_rk4():
    dt = 1e-3
    a_d, b_d = plant.discretize(dt, 85.0, beta=0.9)
    x, v = 3.0, 20.0
    n = 1000
    h = dt / n
    f = lambda x: 85.0 * (0.9 * v - x)  # noqa: E731
    y = x
    for _ in range(n):
        k1 = f(y); k2 = f(y + h / 2 * k1); k3 = f(y + h / 2 * k2); k4 = f(y + h * k3)
        y += h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert abs((a_d * x + b_d * v) - y) < 1e-9


def test_discretize_rejects_bad_dt():
    for dt in (0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError):
            plant.discretize(dt)


def test_interlock_counts_every_changed_sample():
    u = np.array([[1.0, np.nan, -0.5, 12.0, np.inf, -np.inf, 10.0, 0.0]])
    out, rep = plant.clip_input(u, 10.0)
    np.testing.assert_array_equal(out, [[1.0, 0.0, 0.0, 10.0, 0.0, 0.0, 10.0, 0.0]])
    assert rep.as_dict() == {"nonfinite": 3, "below_zero": 1, "above_v_max": 1, "total": 5}


def test_true_stage_never_sees_out_of_range_input():
    st = plant.TrueStage(1e-3, from_schema(plant.TrueStageParams), seed=1)
    u = np.full((1, 50), 50.0)
    u[0, :10] = np.nan
    tr = st.run(u, 1)
    assert tr.u_applied.max() <= 10.0 and tr.u_applied.min() >= 0.0
    assert tr.clip.total == 50
    assert np.all(np.isfinite(tr.x))


def test_true_stage_fine_grid_matches_control_instants():
    st = plant.TrueStage(1e-3, from_schema(plant.TrueStageParams, pole_rad_s=95.0), seed=2)
    u = np.random.default_rng(0).uniform(2, 6, (1, 200))
    tr = st.run(u, 1)
    t = np.arange(1, 200) * 1e-3
    np.testing.assert_allclose(st.position_at(tr, t, 1)[0], tr.x[0, 1:200], atol=1e-9)
    # halfway through a step the position lies between the two samples
    mid = st.position_at(tr, t[:-1] + 0.5e-3, 1)[0]
    lo = np.minimum(tr.x[0, 1:199], tr.x[0, 2:200]) - 1e-12
    hi = np.maximum(tr.x[0, 1:199], tr.x[0, 2:200]) + 1e-12
    assert np.all((mid >= lo) & (mid <= hi))


def test_true_stage_differs_from_fit_and_wears():
    p = from_schema(plant.TrueStageParams, gain=0.97, shape_slope_per_v=0.02, wear_per_trial=0.01,
                    contact_spread=0.01)
    st = plant.TrueStage(1e-3, p, seed=3)
    g1, g10 = st.trial_gain(1)[0], st.trial_gain(10)[0]
    assert g10 < g1 * 0.95  # nine trials of 1 % wear outweigh a 1 % contact spread
    u = np.full((1, 1), 6.0)
    assert st.static_map(u, 1)[0, 0] != pytest.approx(plant.static_map(6.0))
    # same seed, same stage; another seed, another contact spread
    assert plant.TrueStage(1e-3, p, seed=3).trial_gain(4)[0] == st.trial_gain(4)[0]
    assert plant.TrueStage(1e-3, p, seed=4).trial_gain(4)[0] != st.trial_gain(4)[0]


def test_nominal_model_simulates_eq3():
    m = plant.NominalModel(1e-3)
    u = np.full((1, 2000), 5.0)
    x = m.simulate(u, beta=1.0)
    assert x[0, -1] == pytest.approx(plant.static_map(5.0), rel=1e-6)  # settles to h(u)


def test_array_devices_have_their_own_errors_and_each_is_itself_alone():
    p = from_schema(plant.TrueStageParams, wear_per_trial=0.01, contact_spread=0.01, stage_gain_spread=0.05,
                    stage_shape_spread_per_v=0.01, stage_wear_spread=0.5)
    arr = plant.TrueStage(1e-3, p, n_stages=4, seed=5)
    assert len(set(arr.stage_gain)) == 4 and len(set(arr.stage_slope)) == 4 and len(set(arr.stage_wear)) == 4
    for i in range(4):
        alone = plant.TrueStage(1e-3, p, n_stages=1, seed=5, first_index=i)
        assert alone.stage_gain[0] == arr.stage_gain[i] and alone.stage_slope[0] == arr.stage_slope[i]
        assert alone.trial_gain(7)[0] == arr.trial_gain(7)[i]


def test_position_at_maps_only_the_steps_it_is_asked_for_and_the_values_are_unchanged():
    p = from_schema(plant.TrueStageParams, stage_gain_spread=0.01, stage_shape_spread_per_v=0.005, wear_per_trial=1e-3)
    st = plant.TrueStage(1e-3, p, n_stages=3, seed=2)
    u = 4.4 + np.sin(np.arange(3)[:, None] + np.linspace(0, 40, 20_000)[None, :])
    tr = st.run(u, 4)
    t = np.sort(np.random.default_rng(1).uniform(0, 20.0, 300))
    k = np.clip(np.floor(t / st.dt + 1e-9).astype(int), 0, u.shape[1] - 1)
    x_ss = st.static_map(tr.u_applied, 4)[:, k]   # the whole trial's map, then the steps: as it was done
    expect = x_ss + (tr.x[:, k] - x_ss) * np.exp(-p.pole_rad_s * (t - k * st.dt))
    assert np.array_equal(st.position_at(tr, t, 4), expect)
    calls = []
    real = st.static_map
    st.static_map = lambda v, trial: (calls.append(np.size(v)), real(v, trial))[1]
    st.position_at(tr, t[:5], 4)
    assert calls == [3 * 5]  # 5 instants of 3 devices, not the 20 000 steps of the trial


def test_the_short_recursion_gives_lfilters_numbers_bit_for_bit():
    """simulate_first_order runs short inputs in Python (no scipy.signal import): lfilter's numbers exactly."""
    from scipy.signal import lfilter  # noqa: F401 - from here on simulate_first_order takes lfilter's path
    from mems_ilc_ros.core import plant
    rng = np.random.default_rng(7)
    for case in range(60):
        n, k_len = int(rng.integers(1, 5)) if case % 4 else int(rng.integers(8, 300)), int(rng.integers(1, 2500))
        v = rng.normal(0.0, rng.uniform(0.1, 100.0), (n, k_len)) * (rng.random((n, k_len)) > 0.1)
        a, b = ((float(rng.uniform(0.5, 0.9999)), float(rng.uniform(1e-4, 1.0))) if case % 3 == 0
                else (rng.uniform(0.5, 0.9999, n), rng.uniform(1e-4, 1.0, n)))
        x0 = rng.normal(0.0, 10.0, n) if case % 2 else 0.0
        for recursion in (plant._first_order_loop, plant._first_order_steps):
            loop = np.empty((n, k_len + 1))
            loop[:, 0] = x0
            recursion(loop, v, np.broadcast_to(np.asarray(a, float), (n,)), np.broadcast_to(np.asarray(b, float), (n,)))
            assert np.array_equal(loop, plant.simulate_first_order(v, a, b, x0)), (case, recursion.__name__)


@pytest.mark.parametrize("over", [{"trials": 2}, {"trials": 1, "n_stages": 64}], ids=["D", "64 stages"])
def test_a_run_of_short_trials_does_not_import_scipy_signal(over):
    """scipy.signal (and the scipy.stats it brings) is seconds of a cold start: experiment D does without it,
    and so does an array of 64 stages (128 000 samples a trial: one numpy step of all stages at a time);
    nor does the estimator import scipy.linalg (tens of ms inside trial 1) for its frame recursions."""
    import subprocess
    import sys
    code = ("import sys\nfrom mems_ilc_ros.core.params import load_experiment\n"
            "from mems_ilc_ros.core.runner import run_core\nfrom mems_ilc_ros.paper import config_dir\n"
            f"run_core(load_experiment(config_dir() + '/paper_d_sine4hz_kf_beta.yaml', {over!r}))\n"
            "print(sorted(m for m in ('scipy.signal', 'scipy.stats', 'scipy.linalg') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_from_rest_the_filter_without_its_state_gives_the_same_bits():
    """simulate_first_order from x0 = 0 calls scipy's lfilter without zi (its zero state): the same
    numbers as with zi = a_d x0 = 0, bit for bit; from another x0 it passes the state."""
    import sys

    from scipy.signal import lfilter
    assert "scipy.signal" in sys.modules  # the lfilter path, not the short loop
    rng = np.random.default_rng(3)
    v = rng.standard_normal((3, 5000)) * 1e3
    a, b = 0.918, 0.0813
    want, _ = lfilter([b], [1.0, -a], v, axis=1, zi=np.zeros((3, 1)))
    got = plant.simulate_first_order(v, a, b, 0.0)
    assert np.array_equal(got[:, 1:].view(np.uint64), want.view(np.uint64)) and (got[:, 0] == 0).all()
    want2, _ = lfilter([b], [1.0, -a], v, axis=1, zi=np.full((3, 1), a * 2.5))
    assert np.array_equal(plant.simulate_first_order(v, a, b, 2.5)[:, 1:], want2)
