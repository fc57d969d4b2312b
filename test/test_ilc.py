import numpy as np
import pytest

from mems_ilc_ros.core import ilc
from mems_ilc_ros.core.learner import Learner
from mems_ilc_ros.core.metrics import trial_metrics
from mems_ilc_ros.core.plant import static_map


def test_convergence_bound():
    r = np.linspace(0, 30, 100)[None, :]
    assert ilc.convergence_check(0.1, r, 10.0).ok           # gamma h' < 1.75 up to 30 um
    bad = ilc.convergence_check(0.12, np.linspace(0, 60, 10)[None, :], 10.0)
    assert not bad.ok and bad.hi > 2 and "VIOLATED" in bad.text()


def test_learner_refuses_or_warns_on_the_bound(experiments_dir):
    from mems_ilc_ros.core.params import load_experiment
    p = load_experiment(f"{experiments_dir}/paper_b_sine4hz_10hz.yaml")["ilc_node"]
    p["gamma"] = 0.2
    with pytest.raises(ilc.ConvergenceError, match="gamma h'"):
        Learner.from_params(p)
    p["bound_policy"] = "warn"
    said = []
    Learner.from_params(p, warn=said.append)
    assert said and "VIOLATED" in said[0]


def test_update_estimator_mode_is_eq5_with_forward_shift():
    u = np.full((1, 4), 2.0)
    e = np.array([[9.0, 1.0, 2.0, 3.0, 4.0]])
    upd = ilc.update_estimator(u, e, 0.5, 10.0)
    np.testing.assert_allclose(upd.u_next, [[2.5, 3.0, 3.5, 4.0]])
    assert upd.clipped == 0
    upd2 = ilc.update_estimator(u, e * 10, 0.5, 10.0)
    np.testing.assert_allclose(upd2.u_next, [[7.0, 10.0, 10.0, 10.0]])
    assert upd2.clipped == 3


def test_update_measurement_mode_holds_between_frames_and_skips_missing():
    u = np.zeros((1, 6))
    e = np.array([[5.0, 1.0, np.nan, 3.0]])  # frames at k = 0, 2, 4, 6
    upd = ilc.update_measurement(u, e, 2, 0.1, 10.0)
    np.testing.assert_allclose(upd.u_next, [[0.1, 0.1, 0.0, 0.0, 0.3, 0.3]])


def test_first_input_inverse_tracks_static_reference():
    r = np.full((1, 11), 30.0)
    u = ilc.first_input(r, "inverse", 10.0, "estimator", 1)
    np.testing.assert_allclose(static_map(u), 30.0, atol=1e-2)
    um = ilc.first_input(r, "inverse", 10.0, "measurement", 5)
    assert um.shape == (1, 10) and np.all(um == um[0, 0])
    assert not ilc.first_input(r, "zero", 10.0, "estimator", 1).any()


def test_model_inverse_first_input_puts_the_model_on_the_reference_after_its_start():
    from mems_ilc_ros.core.model import Model
    from mems_ilc_ros.core.plant import simulate_first_order
    dt = 1e-3
    t = np.arange(2001) * dt
    r = (25.0 + 9.5 * np.sin(2 * np.pi * 4.0 * t))[None, :]
    slow = Model((0.9 * 2.0, 0.5), 60.0, (0.0, 10.0))  # any model: g(u) = 1.8 u + 0.5
    for model in (slow, ilc.PAPER):
        u = ilc.first_input(r, "model_inverse", 10.0, "estimator", 100, model, dt)
        a_d, b_d = model.discretize(dt)
        x = simulate_first_order(model.static_map(u), a_d, b_d)
        saturated = np.flatnonzero(u[0] >= 10.0 - 1e-12)
        assert 0 < saturated.size < 10 and saturated.max() < 10  # 25 um from rest: a few steps at v_max
        np.testing.assert_allclose(x[0, saturated.max() + 2:], r[0, saturated.max() + 2:], atol=1e-4)  # h^-1 on a grid
        assert x[0, saturated.max() + 1] < r[0, saturated.max() + 1]  # the last step at v_max still falls short
    with pytest.raises(ValueError, match="needs the control period"):
        ilc.first_input(r, "model_inverse", 10.0, "estimator", 100, slow)


def test_metrics_never_score_k0_and_skip_rejected_frames():
    r = np.zeros((1, 201))
    x = np.zeros((1, 201))
    x[0, 0] = 100.0  # k = 0 is not scored
    x[0, 10] = 1.0
    y = np.zeros((1, 3))
    y[0, 0] = 50.0
    y[0, 2] = np.nan
    m = trial_metrics(r, x, y, 100, 10)[0]
    assert m["rms_10hz_um"] == 0.0
    assert m["rms_100hz_um"] == pytest.approx(np.sqrt(1 / 20))
    assert m["max_abs_100hz_um"] == 1.0 and m["rms_estimator_um"] is None


def test_norm_optimal_step_solves_the_lifted_least_squares():
    from mems_ilc_ros.core.plant import discretize
    a, b = discretize(1e-3)
    k = 120
    T = np.array([[b * a ** (i - m) if i >= m else 0.0 for m in range(k)] for i in range(k)])
    e = np.random.default_rng(0).standard_normal(k)
    lam = 0.05
    dense = np.linalg.solve(T.T @ T + lam * np.eye(k), T.T @ e)
    np.testing.assert_allclose(ilc.norm_optimal_step(e, a, b, lam), dense, atol=1e-8)
    # weighted penalty: the weights are T's column energies over the first column's
    w = ilc.column_weights(k, a)
    np.testing.assert_allclose(w, (T ** 2).sum(axis=0) / (T[:, 0] ** 2).sum(), rtol=1e-12)
    dense_w = np.linalg.solve(T.T @ T + lam * np.diag(w), T.T @ e)
    np.testing.assert_allclose(ilc.norm_optimal_step(e, a, b, lam, weights=w), dense_w, atol=1e-8)


def test_column_weights_let_the_end_of_the_trial_converge():
    """Uniform input weights leave the last samples' error converging at a crawl; column weights do not."""
    from mems_ilc_ros.core.plant import NominalModel, discretize
    m = NominalModel(1e-3)
    a, b = discretize(1e-3)
    t = np.arange(1001) * 1e-3
    r = (25 + 9.5 * np.sin(2 * np.pi * 4 * t))[None, :]
    end = {}
    for weighting in ("uniform", "column"):
        u = np.zeros((1, 1000))
        for _ in range(10):
            u = ilc.update_norm_optimal(u, r - m.simulate(u), a, b, 0.1, 10.0, weighting).u_next
        e = (r - m.simulate(u))[0]
        end[weighting] = abs(e[-1])
        assert np.sqrt(np.mean(e[20:-20] ** 2)) < 0.05
    assert end["uniform"] > 0.5 and end["column"] < 0.01 * end["uniform"], end


def test_norm_optimal_ilc_converges_fast_on_the_model_and_q_filter_smooths():
    from mems_ilc_ros.core.plant import NominalModel, discretize
    m = NominalModel(1e-3)
    a, b = discretize(1e-3)
    t = np.arange(1001) * 1e-3
    r = (25 + 9.5 * np.sin(2 * np.pi * 4 * t))[None, :]
    u = np.full((1, 1000), 4.5)
    errs = []
    for _ in range(4):
        e = r - m.simulate(u)
        errs.append(np.sqrt(np.mean(e[0, 20:] ** 2)))
        u = ilc.update_norm_optimal(u, e, a, b, 0.01, 10.0).u_next
    assert errs[1] < 0.05 * errs[0] and errs[3] < errs[1]
    noisy = np.full((1, 1000), 4.0) + 0.2 * np.random.default_rng(1).standard_normal((1, 1000))
    q = ilc.update_q_filtered(noisy, np.zeros((1, 1001)), 0.07, 10.0, 50.0, 1000.0).u_next
    assert np.std(np.diff(q)) < 0.1 * np.std(np.diff(noisy))
    assert "monotonic" in ilc.norm_optimal_report(a, b, 0.1)
    assert "at the last sample" in ilc.norm_optimal_report(a, b, 0.1, "uniform")


def test_a_snapshot_shares_the_trials_measured_rms_read_only(experiments_dir):
    """snapshot() hands on the trials' measured RMS without copying each (three snapshots a trial made a
    trial's cost grow with the trials before it), so they are read-only: neither the learner's nor a
    snapshot's can be changed, and restore() and the state file take them as before."""
    from mems_ilc_ros.core.learner import state_of_snapshot
    from mems_ilc_ros.core.params import load_experiment
    p = load_experiment(f"{experiments_dir}/paper_d_sine4hz_kf_beta.yaml")["ilc_node"]
    learner = Learner.from_params(p)
    frames = learner.rates.frame_steps
    u = learner.first_input()
    for shift in (0.5, 0.3, 0.2):
        y = learner.reference[:, frames] + shift
        learner.step(u, y, learner.reference + shift)
    snap = learner.snapshot()
    assert len(snap["measured"]) == 3 and all(a is b for a, b in zip(snap["measured"], learner.measured))
    with pytest.raises(ValueError, match="read-only"):
        snap["measured"][0][0] = 0.0
    with pytest.raises(ValueError):  # nor made writeable by a holder of a snapshot
        snap["measured"][0].setflags(write=True)
    np.testing.assert_allclose([m[0] for m in snap["measured"]], [0.5, 0.3, 0.2])
    again = Learner.from_params(p)
    again.restore(state_of_snapshot(snap))
    assert [m.tolist() for m in again.measured] == [m.tolist() for m in learner.measured]
    assert not again.measured[0].flags.writeable


def test_the_oscillation_guards_best_before_is_the_whole_historys_minimum(experiments_dir):
    """_best_before keeps the least RMS of the trials before the guard's window from call to call (the whole
    history was scanned every trial): the same minimum as a scan, per stage, as the trials grow, for a
    window moved back, and after restore() replaced the history."""
    from mems_ilc_ros.core.learner import _frozen_copy
    from mems_ilc_ros.core.params import load_experiment
    p = load_experiment(f"{experiments_dir}/array_d_4stages_beta.yaml")["ilc_node"]
    learner = Learner.from_params(p)
    rng = np.random.default_rng(3)
    for count in range(1, 300):
        learner.measured.append(_frozen_copy(rng.uniform(0.1, 10.0, 4)))
        c = int(rng.integers(1, count + 1)) if count % 7 == 0 else count  # now and then a window further back
        expect = np.min(np.array(learner.measured[:c]), axis=0)
        assert np.array_equal(learner._best_before(c), expect), count
    state = learner.state()
    learner._best_before(299)
    state["measured"] = [list(rng.uniform(5.0, 6.0, 4)) for _ in range(400)]  # another, longer history, higher
    learner.restore(state)
    assert np.array_equal(learner._best_before(350), np.min(np.array(learner.measured[:350]), axis=0))
