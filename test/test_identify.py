"""The paper's identification (section II) with only the 10 Hz camera (core/identify.py)."""
import json
import os

import numpy as np
import pytest

from mems_ilc_ros.core import identify as idf
from mems_ilc_ros.core.model import PAPER, Model
from mems_ilc_ros.core.params import load_experiment
from mems_ilc_ros.core.plant import exposure_times
from mems_ilc_ros.core.stage_sim import StageSim

DEVICE_B = "config/experiments/device_b_d_sine4hz_kf_beta.yaml"
DEVICE_B_ID = "config/experiments/device_b_d_sine4hz_kf_beta_identified.yaml"
SMALL = idf.Tests(n_ramps=3, offsets_v=(2.0, 6.0), frequencies_hz=(1.1, 7.9, 21.1, 31.9), ramp_s=5.0, record_s=2.0)


def _noise_free_frames(sp, u, pole):
    sim = StageSim.from_params(dict(sp, duration_s=len(u) * 1e-3, contact_spread=0.0, wear_per_trial=0.0,
                                    true_pole_rad_s=pole))
    truth = sim.run(u[None, :], 1)
    return np.array([sim.exposure(truth, 1, f)[0].mean() for f in range(len(sim.rates.frame_steps))])


def test_the_chain_response_is_what_the_10hz_frames_of_the_simulated_stage_see():
    """A small sine far above the camera's Nyquist rate, undersampled: the fitted response equals the
    exact ZOH-stage-exposure response times the local slope of the device's static map."""
    slope = 0.9 * (PAPER.static_slope(5.0) * (1 + 0.03 * 0.5) + PAPER.static_map(5.0) * 0.03)
    t = np.arange(46) * 0.1
    w = 2 * np.pi * 31.9
    for exposure_s, samples in ((1e-3, 5), (4e-3, 8)):
        sp = dict(load_experiment(DEVICE_B)["stage_node"], exposure_s=exposure_s, exposure_samples=samples)
        tau = exposure_times(0.0, exposure_s, samples)
        for f in (1.1, 13.7, 31.9):
            w = 2 * np.pi * f
            y = _noise_free_frames(sp, 5.0 + 0.01 * np.sin(w * np.arange(4500) * 1e-3), 60.0)
            h, cond = idf.fit_sine(t[5:-1], y[5:-1], w, 0.01)  # the exposure at k = K outlasts the input
            want = slope * idf.chain_response(w, 60.0, 1e-3, tau)[0]
            assert abs(h - want) < 2e-3 * abs(want), (exposure_s, f)
            assert cond < 3
    # a plain first order would miss the phase by what the 4 ms exposure (2 ms to its middle) leads
    # the 0.5 ms of the hold: 1.5 ms at 31.9 Hz, 0.3 rad (with 1 ms the two cancel)
    naive = slope * 60.0 / (1j * w + 60.0)
    assert np.angle(h / naive) == pytest.approx(w * 1.5e-3, rel=0.1)


def test_frequencies_whose_aliases_meet_are_refused():
    p = load_experiment(DEVICE_B)
    assert idf.alias_hz([1.1, 13.7, 31.9, 10.0, 5.0], 10.0) == pytest.approx([1.1, 3.7, 1.9, 0.0, 5.0])
    for freqs in ((10.0,), (10.0 / 3,), (5.0,)):  # alias 0; 2f folds onto f; 2f at 0
        with pytest.raises(idf.IdentifyError, match="aliases"):
            idf.identify(p, idf.Tests(frequencies_hz=freqs, n_ramps=1))
    with pytest.raises(idf.IdentifyError, match=r"leaves \[0, 10.0\] V"):
        idf.identify(p, idf.Tests(offsets_v=(9.8,)))
    with pytest.raises(idf.IdentifyError, match="whole number of frame periods"):
        idf.identify(p, idf.Tests(record_s=2.05))


def test_the_fits_recover_known_values():
    rng = np.random.default_rng(0)
    t = np.arange(40) * 0.1
    w = 2 * np.pi * 21.1
    y = 3.0 + 2.0 * np.cos(w * t) - 1.5 * np.sin(w * t) + 0.2 * np.cos(2 * w * t) + rng.normal(0, 1e-3, t.size)
    h, _ = idf.fit_sine(t, y, w, 0.5)
    assert h == pytest.approx((-1.5 + 2.0j) / 0.5, abs=0.01)
    tau = exposure_times(0.0, 1e-3, 5)
    sines = [idf.SineFit(a, f, 0, complex(k * idf.chain_response(2 * np.pi * f, 47.0, 1e-3, tau)[0]), 1.0, 40)
             for a, k in ((2.0, 3.0), (6.0, 20.0)) for f in (1.1, 7.9, 21.1)]
    pole, gains = idf.fit_pole(sines, 1e-3, tau)
    assert pole == pytest.approx(47.0, rel=1e-6) and gains == pytest.approx({2.0: 3.0, 6.0: 20.0})
    u = np.linspace(0, 10, 300)
    poly = idf.fit_gain_poly(u, PAPER.static_map(u), 6, 10.0)
    np.testing.assert_allclose(poly, PAPER.gain_poly, rtol=1e-6, atol=1e-9)


def test_device_b_is_identified_within_the_bounds_from_its_frames():
    """Pole within 5 %, static map within 1 % of its range over the valid range (a short design)."""
    p = load_experiment(DEVICE_B)
    ident = idf.identify(p, SMALL)
    t = idf.compare(ident, p)
    assert t["pole_true_rad_s"] == 60.0 and abs(t["pole_error_pct"]) < 5.0
    assert t["map_error_pct_of_range"] < 1.0
    assert 0.0 < t["fig4_bound_true_um"] < t["fig4_bound_measured_um"] < 3.0
    # the paper's model misses this device by far more than the identified one
    u = np.linspace(0, 10, 501)
    paper_err = np.max(np.abs(PAPER.static_map(u) - idf.true_static_map(p["stage_node"], u))) / t["map_range_um"]
    assert 100 * paper_err > 10 * t["map_error_pct_of_range"]
    assert len(ident.sines) == 8 and len(ident.ramps) == 3 and [r.trial for r in ident.ramps] == [1, 2, 3]
    assert all(s.condition < SMALL.max_condition for s in ident.sines)
    table = idf.report_table(ident)
    assert "| pole (rad/s) | 60.00 |" in table and "% of" in table
    # the same seed gives the same model
    assert idf.identify(p, SMALL).model == ident.model


def test_the_identified_model_file_runs_d_with_beta_near_1(tmp_path):
    from mems_ilc_ros.core.runner import run_core
    p = load_experiment(DEVICE_B)
    ident = idf.identify(p, SMALL)
    path = tmp_path / "device_b.yaml"
    ident.model.write(str(path), "identified in a test")
    exp = tmp_path / "exp.yaml"
    exp.write_text(open(DEVICE_B_ID).read().replace("../models/device_b.yaml", str(path)))
    q = load_experiment(str(exp), {"trials": 4})
    assert q["estimator_node"]["model_file"] == str(path)
    ident_run = run_core(q)["final"]
    paper_run = run_core(load_experiment(DEVICE_B, {"trials": 4}))["final"]
    assert abs(ident_run["beta"] - 1.0) < 0.02 and paper_run["beta"] < 0.92
    assert ident_run["rms_estimator_um"] < 0.3 * paper_run["rms_estimator_um"]


def test_the_shipped_model_file_is_device_bs_and_the_cli_writes_one(tmp_path):
    from mems_ilc_ros.cli import main
    m = load_experiment(DEVICE_B_ID)["ilc_node"]["model_file"]
    assert m.endswith(os.path.join("config", "models", "device_b.yaml"))
    from mems_ilc_ros.core.model import from_params
    shipped = from_params({"model_file": m})
    assert shipped.pole_rad_s == pytest.approx(60.0, rel=0.05) and shipped.v_valid == (0.0, 10.0)
    out = tmp_path / "id"
    rc = main(["identify", DEVICE_B, "--out", str(out), "--ramps", "2", "--offsets-v", "3", "--frequencies-hz",
               "2.3,13.7,31.9", "--ramp-s", "4", "--record-s", "2", "--order", "5"])
    assert rc == 0
    got = from_params({"model_file": str(out / "model.yaml")})
    assert len(got.gain_poly) == 6 and isinstance(got, Model)
    summary = json.loads((out / "identification.json").read_text())
    assert summary["truth"]["pole_true_rad_s"] == 60.0 and len(summary["sines"]) == 3
    for name in ("fig2_bode.png", "fig3_gain_curves.png", "fig4_fit_error.png", "identification.md"):
        assert (out / name).stat().st_size > 1000 or name.endswith(".md")
    assert main(["identify", DEVICE_B, "--out", str(out), "--frequencies-hz", "10"]) == 2


def test_the_paper_table_has_device_bs_rows_with_beta():
    from mems_ilc_ros.paper import DEVICES, config_dir, table
    assert all(os.path.exists(os.path.join(config_dir(), e.config)) for e in DEVICES)
    runs = {e.key: [{"trials": [], "final": {"rms_100hz_um": 0.3 + i, "rms_estimator_um": 0.05, "beta": 0.9 + i / 10}}
                    for i in range(2)] for e in DEVICES}
    runs["D"] = [{"trials": [], "final": {"rms_100hz_um": 0.28, "rms_estimator_um": 0.17, "beta": 0.97}}] * 2
    text, _ok = table(runs, [0, 1])
    head = text.index("| exp | device | model | trial 1's input |")
    assert "| D | paper's | paper's eq. 1-2 | 0 V | 0.280 | 0.170 | 0.9700 |" in text[head:].splitlines()[2]
    rows = [line for line in text.splitlines() if line.startswith("| B-dev")]
    assert len(rows) == 4 and all("| 0.800 | 0.050 | 0.9500 | 0.300 / 1.300 |" in row for row in rows)
    assert "| B | identified (config/models/device_b.yaml) | 0 V |" in rows[1]
    assert "| B | identified (config/models/device_b.yaml) | model inverse |" in rows[3]
    assert "| D model start | paper's | paper's eq. 1-2 | model inverse |" in text
