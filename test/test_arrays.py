"""Arrays of stages: each device is the same device run alone (first_stage_index), its learning its own."""
import numpy as np
import pytest

from conftest import small_params
from mems_ilc_ros.arrays import (agreement_table, compare, max_difference, noise_off, per_stage, single_stage,
                                 with_shared, with_values)
from mems_ilc_ros.core.learner import Learner
from mems_ilc_ros.core.runner import run_core


def array_params(n=3, law="p_type", model="affine", trials=4, seed=3):
    p = with_shared(small_params(trials=trials, duration_s=0.5, seed=seed), n_stages=n)
    return with_values(p, {
        "stage_node": {"stage_gain_spread": 0.03, "stage_shape_spread_per_v": 0.005, "stage_wear_spread": 0.5,
                       "wear_per_trial": 0.001},
        "ilc_node": {"reference_phase_step_rad": 0.8, "ilc_law": law, "norm_lambda": 0.1},
        "camera_node": {"width_px": 1280, "height_px": 320},
        "estimator_node": {"beta_model": model}})


@pytest.mark.parametrize("law,model", [("p_type", "scalar"), ("norm_optimal", "affine")])
def test_noise_off_every_device_of_an_array_equals_the_device_alone(law, model):
    p = noise_off(array_params(law=law, model=model))
    arr = run_core(p, progress=lambda _l: None)
    singles = [run_core(single_stage(p, i), progress=lambda _l: None) for i in range(3)]
    assert max_difference(arr, singles) <= 1e-6
    # the devices do differ from each other (own gain, shape, wear, reference phase)
    finals = [per_stage(arr, i)[-1]["rms_100hz_um"] for i in range(3)]
    assert len(set(np.round(finals, 6))) == 3


def test_noise_on_the_array_agrees_with_the_devices_alone_within_the_noise():
    p = array_params(n=2, trials=3)
    cmp = compare(p, [0, 1, 2], run=lambda q: run_core(q, progress=lambda _l: None))
    text, ok = agreement_table(cmp)
    assert ok, text
    # the pixel noise around device 1 differs between the two frames: close, not equal
    assert cmp["array"][0][1]["rms_100hz_um"] != cmp["single"][0][1]["rms_100hz_um"]
    with pytest.raises(ValueError, match="2 or more seeds"):
        agreement_table(dict(cmp, seeds=[0], array=cmp["array"][:1], single=cmp["single"][:1]))


def test_a_diverging_device_stops_alone_and_replays_its_best_input():
    ip = with_shared(small_params(), n_stages=2)["ilc_node"]
    ip.update(divergence_trials=2, mode="measurement")
    lr = Learner.from_params(ip)
    r = lr.reference[:, lr.rates.frame_steps]
    inputs = [np.full((2, lr.rates.steps), 4.0 + 0.1 * j) for j in range(5)]
    errors = [(1.0, 1.0), (0.5, 0.8), (0.7, 0.6), (1.1, 0.5), (2.0, 0.4)]  # device 0 diverges from trial 2
    for u, (e0, e1) in zip(inputs, errors):
        out = lr.step(u, r - np.array([[e0], [e1]]), None).u_next
    assert lr.frozen_stages[0].startswith("measured RMS grew") and lr.frozen_stages[1] == ""
    assert lr.frozen.startswith("stage 0: measured RMS grew")
    np.testing.assert_array_equal(out[0], inputs[1][0])      # device 0: its best input
    assert not np.array_equal(out[1], inputs[4][1])          # device 1 still learns
    # beta clamped on one device stops that device only
    lr2 = Learner.from_params(ip)
    lr2.step(inputs[0], r - 0.3, None, beta_clamped=np.array([False, True]))
    assert lr2.frozen_stages == ["", "beta left its bounds"]


def test_learner_state_round_trips_and_refuses_another_array_size():
    ip = with_shared(small_params(mode="measurement"), n_stages=2)["ilc_node"]
    lr = Learner.from_params(ip)
    r = lr.reference[:, lr.rates.frame_steps]
    lr.step(np.full((2, lr.rates.steps), 3.0), r - 0.2, None, beta_clamped=np.array([True, False]))
    other = Learner.from_params(ip)
    other.restore(lr.state())
    assert other.state() == lr.state() and other.frozen_stages == ["beta left its bounds", ""]
    with pytest.raises(ValueError, match="2 stages"):
        Learner.from_params(with_shared(small_params(mode="measurement"), n_stages=3)["ilc_node"]).restore(lr.state())


def test_cli_arrays_writes_both_checks(tmp_path, experiments_dir, capsys):
    import os

    from mems_ilc_ros import cli
    text = open(os.path.join(experiments_dir, "array_d_4stages_beta.yaml")).read()
    cfg = tmp_path / "short_array.yaml"
    cfg.write_text(text.replace("trials: 15", "trials: 3").replace("duration_s: 2.0", "duration_s: 0.5"))
    assert cli.main(["arrays", str(cfg), "--seeds", "0,1,2", "--out", str(tmp_path / "out")]) == 0
    md = (tmp_path / "out" / "arrays.md").read_text()
    assert "Noise off: largest difference" in md and md.count("| 3 |") == 2  # device 3 in both tables
    one = tmp_path / "one.yaml"
    one.write_text(text.replace("n_stages: 4", "n_stages: 1"))
    assert cli.main(["arrays", str(one), "--out", str(tmp_path / "o2")]) == 2
    assert "an array has 2 or more" in capsys.readouterr().err
