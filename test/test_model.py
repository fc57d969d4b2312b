"""The stage model as parameters (core/model.py): the paper's eq. 1-2 by default, any order, a file."""
import numpy as np
import pytest

from mems_ilc_ros.core import ilc, model as model_mod, plant
from mems_ilc_ros.core.estimator import EstimatorParams
from mems_ilc_ros.core.model import PAPER, Model, ModelError
from mems_ilc_ros.core.params import ParamError, defaults, from_schema, load_experiment

D = "config/experiments/paper_d_sine4hz_kf_beta.yaml"


def _model_file(tmp_path, m: Model, name="m.yaml"):
    path = tmp_path / name
    m.write(str(path), "test model")
    return path


def test_the_paper_model_is_eq_1_2_and_its_keys_give_it_back():
    assert PAPER.gain_poly == (-0.000144, 0.00532, -0.0634, 0.268, 0.00588, -0.125, 0.0237)
    assert PAPER.pole_rad_s == 85.0 and PAPER.v_valid == (0.0, 10.0)
    # the branch start is h's last minimum (0.4499 V) rounded up to 10 mV: the paper's 0.45 V
    assert PAPER.branch_start_v == 0.45 == plant.U_MONOTONIC
    rebuilt = model_mod.from_values(defaults("stage_node"))
    assert rebuilt == PAPER and rebuilt.branch_start_v == 0.45
    assert model_mod.from_params(defaults("ilc_node")) == PAPER
    u = np.linspace(0, 10, 101)
    np.testing.assert_allclose(plant.static_map(u), np.polyval(np.append(PAPER.gain_poly, 0.0), u), rtol=1e-12,
                               atol=1e-12)
    assert plant.discretize(1e-3) == plant.discretize(1e-3, 85.0) == PAPER.discretize(1e-3)


def test_the_gain_at_one_voltage_is_polyvals_number_bit_for_bit():
    """Model.gain_at (the estimator's one-stage beta step, eq. 21's g(u_avg)) against np.polyval."""
    other = Model(gain_poly=(0.004, -0.07, 0.31, 0.2), pole_rad_s=60.0, v_valid=(0.0, 12.0))
    u = np.concatenate([np.linspace(-3.0, 15.0, 4001), np.random.default_rng(0).uniform(0.0, 10.0, 4000), [-0.0]])
    for m in (PAPER, other):
        assert [m.gain_at(float(v)) for v in u] == m.gain(u).tolist()


def test_a_model_of_any_order_drives_every_function_of_the_plant():
    lin = Model((2.0,), 40.0, (0.0, 8.0))          # g = 2 um/V: h = 2 u, increasing everywhere
    assert lin.branch_start_v == 0.0 and lin.monotonic_limit_v() == np.inf
    np.testing.assert_allclose(plant.static_map([1.0, 3.0], lin), [2.0, 6.0])
    np.testing.assert_allclose(plant.static_slope([1.0, 3.0], lin), [2.0, 2.0])
    quad = Model((1.0, 0.0), 40.0, (0.0, 8.0))     # g = u: h = u^2, h' = 2 u
    np.testing.assert_allclose(plant.static_slope([1.0, 3.0], quad), [2.0, 6.0])
    np.testing.assert_allclose(plant.inverse_static_map([2.0, 6.0, 18.0], 8.0, lin), [1.0, 3.0, 8.0], atol=1e-3)
    assert plant.gain(5.0, lin) == 2.0
    a_d, b_d = plant.discretize(1e-3, lin, beta=0.5)
    assert a_d == pytest.approx(np.exp(-0.04)) and b_d == pytest.approx((1 - a_d) * 0.5)
    fold = Model((-1.0, 10.0), 85.0, (0.0, 4.0))   # h = 10 u - u^2: h' = 10 - 2 u turns at 5 V
    assert fold.monotonic_limit_v() == pytest.approx(5.0)
    assert plant.monotonic_limit_v(fold) == fold.monotonic_limit_v()
    x = plant.NominalModel(1e-3, lin).simulate(np.full((1, 2000), 3.0))
    assert x[0, -1] == pytest.approx(6.0, rel=1e-6)


@pytest.mark.parametrize("args, match", [
    (((), 85.0, (0.0, 10.0)), "at least one finite coefficient"),
    (((1.0, float("nan")), 85.0, (0.0, 10.0)), "at least one finite coefficient"),
    (((1.0,), 0.0, (0.0, 10.0)), "pole must be > 0"),
    (((1.0,), 85.0, (5.0, 2.0)), "valid range must be 0 <= lo < hi"),
    (((1.0,), 85.0, (-1.0, 2.0)), "valid range must be 0 <= lo < hi"),
    (((-1.0,), 85.0, (0.0, 10.0)), "does not increase inside the valid range"),
    ((("a",), 85.0, (0.0, 10.0)), "must be numbers"),
])
def test_a_model_that_cannot_be_used_is_refused_with_the_reason(args, match):
    with pytest.raises(ModelError, match=match):
        Model(*args)


def test_a_model_file_round_trips_and_is_the_one_source_when_named(tmp_path):
    m = Model((0.5, 1.0), 60.0, (0.0, 9.0))
    path = _model_file(tmp_path, m)
    assert model_mod.from_params({"model_file": str(path)}) == m
    exp = tmp_path / "exp.yaml"
    exp.write_text(f"/**:\n  ros__parameters:\n    model_file: {path.name}\n    v_max_v: 9.0\n")
    p = load_experiment(str(exp))
    assert all(p[n]["model_file"] == str(path) for n in p)  # relative to the experiment file
    assert from_schema(EstimatorParams, p["estimator_node"]).model == m
    both = tmp_path / "both.yaml"
    both.write_text(f"/**:\n  ros__parameters:\n    model_file: {path}\n    model_pole_rad_s: 70.0\n")
    with pytest.raises(ParamError, match="model_file .* is set, and so is model_pole_rad_s: give the model in one"):
        load_experiment(str(both))
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    model_pole_rad_s: 70.0\n    model_extra: 1.0\n")
    gone = tmp_path / "gone.yaml"
    for target, match in ((bad, "unknown keys"), (gone, "cannot read model file")):
        exp.write_text(f"/**:\n  ros__parameters:\n    model_file: {target}\n")
        with pytest.raises(ParamError, match=match):
            load_experiment(str(exp))


def test_model_keys_are_checked_like_any_parameter_and_bound_the_voltage_ceiling(tmp_path):
    exp = tmp_path / "exp.yaml"
    exp.write_text("/**:\n  ros__parameters:\n    model_gain_poly_um_per_v: [-1.0, 10.0]\n"
                   "    model_v_valid_v: [0.0, 4.0]\n    v_max_v: 4.5\n")
    p = load_experiment(str(exp))
    assert model_mod.from_params(p["ilc_node"]) == Model((-1.0, 10.0), 85.0, (0.0, 4.0))
    exp.write_text("/**:\n  ros__parameters:\n    model_gain_poly_um_per_v: [-1.0, 10.0]\n"
                   "    model_v_valid_v: [0.0, 4.0]\n    v_max_v: 6.0\n")
    with pytest.raises(ParamError, match=r"v_max_v must be <= 5, got 6\.0: .*h'\(u\) < 0"):
        load_experiment(str(exp))
    for text, match in (("model_gain_poly_um_per_v: 3.0", "must be a list of numbers"),
                        ("model_gain_poly_um_per_v: [1.0, x]", "must be a list of numbers"),
                        ("model_gain_poly_um_per_v: []", "at least one number"),
                        ("model_v_valid_v: [0.0, 4.0, 5.0]", r"must be \[lo, hi\]"),
                        ("model_pole_rad_s: -3.0", "model_pole_rad_s must be > 0")):
        exp.write_text(f"/**:\n  ros__parameters:\n    {text}\n")
        with pytest.raises(ParamError, match=match):
            load_experiment(str(exp))


def test_the_estimator_the_ilc_laws_and_the_frame_screen_read_the_experiments_model(tmp_path):
    from mems_ilc_ros.core.build import estimator_from_params
    from mems_ilc_ros.core.learner import Learner
    from mems_ilc_ros.core.trial_cycle import reachable_range_um, screen_frames
    double = Model(tuple(2 * c for c in PAPER.gain_poly), 50.0, (0.0, 10.0))
    keys = {"model_gain_poly_um_per_v": list(double.gain_poly), "model_pole_rad_s": 50.0,
            "first_input": "inverse", "ilc_law": "norm_optimal"}
    base, other = load_experiment(D, {"first_input": "inverse", "ilc_law": "norm_optimal"}), load_experiment(D, keys)
    est0, est = estimator_from_params(base["estimator_node"]), estimator_from_params(other["estimator_node"])
    assert est.model == double and est.a_d == pytest.approx(np.exp(-0.05)) and est0.a_d == pytest.approx(np.exp(-0.085))
    u = np.full((1, 300), 5.0)
    np.testing.assert_allclose(est.open_loop_unit(u)[0, -1], 2 * est0.model.static_map(5.0), rtol=1e-5)
    l0 = Learner.from_params(base["ilc_node"], warn=lambda _m: None)
    ln = Learner.from_params(other["ilc_node"], warn=lambda _m: None)
    assert ln.model == double and ln._model() == double.discretize(1e-3)
    # the bound is checked over the voltages the double map needs, with its slope
    assert ln.bound.u_hi == pytest.approx(float(double.inverse_static_map(ln.reference.max(), 10.0)))
    assert ln.bound.u_hi < l0.bound.u_hi - 0.5
    assert ln.bound.hi == pytest.approx(0.07 * double.static_slope(ln.bound.u_hi), rel=0.01)
    # the inverse first input: half the voltage's worth of displacement each, so h_double(u) = r
    r = ln.reference[:, 1:]
    np.testing.assert_allclose(double.static_map(ln.first_input()), r, atol=0.05)
    e = np.zeros_like(ln.reference)
    e[:, 200:] = 1.0
    u1, u2 = l0.learn(l0.first_input(), None, l0.reference - e).u_next, ln.learn(ln.first_input(), None,
                                                                                ln.reference - e).u_next
    assert not np.allclose(u1, u2)  # norm-optimal's inverse map and T are the model's
    assert reachable_range_um(10.0, double)[1] > 1.9 * reachable_range_um(10.0)[1]
    frames = np.array([[0.0, 600.0, 600.0]])
    assert np.isnan(screen_frames(frames, 10.0, PAPER, 1.0)[0, 1])   # beyond the paper's reach
    assert screen_frames(frames, 10.0, double, 1.0)[0, 1] == 600.0    # within the double map's
    assert ilc.convergence_check(0.07, r, 10.0, model=double).hi == pytest.approx(ln.bound.hi)


def test_the_true_stage_keeps_its_own_nominal_map_whatever_model_the_controller_uses():
    tp = from_schema(plant.TrueStageParams, gain=1.0, shape_slope_per_v=0.0)
    paper_dev = plant.TrueStage(1e-3, tp)
    lin_dev = plant.TrueStage(1e-3, tp, nominal=Model((2.0,), 85.0, (0.0, 10.0)))
    u = np.full((1, 1), 4.0)
    assert paper_dev.static_map(u, 1)[0, 0] == pytest.approx(PAPER.static_map(4.0))
    assert lin_dev.static_map(u, 1)[0, 0] == pytest.approx(8.0)
