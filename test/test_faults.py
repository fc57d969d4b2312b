"""Faults and bad input: lost and occluded frames, trigger jitter, repeats, the divergence guard."""
import numpy as np
import pytest

from conftest import small_params
from mems_ilc_ros.core.learner import Learner
from mems_ilc_ros.core.runner import TrialError, run_core
from mems_ilc_ros.core.plant import InputError
from mems_ilc_ros.core.stage_sim import StageSim
from mems_ilc_ros.core.params import from_schema
from mems_ilc_ros.core.vision import Camera, CameraParams
from mems_ilc_ros.graph import run_graph
from test_graph import assert_same


def test_camera_drops_and_occludes_at_the_set_rates_and_never_invents_positions():
    cam = Camera(from_schema(CameraParams, drop_rate=0.1, occlusion_rate=0.05, width_px=400, height_px=160), 1,
                 seed=3)
    dropped = occluded = 0
    for f in range(400):
        img, m = cam.measure(np.full((1, 3), 20.0), 1, f)
        if img is None:
            dropped += 1
            assert m is None
            continue
        if cam.occluded(1, f):
            occluded += 1
            assert not m.accepted[0] and np.isnan(m.x_um[0])  # rejected by score, not a wild position
        else:
            assert m.accepted[0] and abs(m.x_um[0] - 20.0) < 1.5
    assert 25 <= dropped <= 60 and 8 <= occluded <= 35
    # a repeated attempt draws new faults
    assert [cam.dropped(1, f, 2) for f in range(50)] != [cam.dropped(1, f) for f in range(50)]


def test_trigger_jitter_delays_the_exposure():
    p = small_params()["stage_node"]
    sim0 = StageSim.from_params(p)
    p = dict(p, trigger_jitter_s=2e-3)
    sim1 = StageSim.from_params(p)
    u = np.full((1, sim0.rates.steps), 4.0)
    truth = sim0.run(u, 1)
    assert not np.allclose(sim0.exposure(truth, 1, 0), sim1.exposure(truth, 1, 0))  # the rise from rest


def test_stage_sim_refuses_nonfinite_and_with_policy_reject_out_of_range():
    p = small_params()["stage_node"]
    sim = StageSim.from_params(p)
    u = np.full((1, sim.rates.steps), 4.0)
    u[0, 3] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        sim.run(u, 1)
    u[0, 3] = 11.0
    assert sim.run(u, 1).clip.total == 1  # clip and report
    strict = StageSim.from_params(dict(p, interlock_policy="reject"))
    with pytest.raises(InputError, match="policy reject"):
        strict.run(u, 1)


def _faulty(**kw):
    p = small_params(trials=4, seed=2, duration_s=1.0)
    p["camera_node"].update(drop_rate=0.1, occlusion_rate=0.05)
    p["stage_node"]["trigger_jitter_s"] = 5e-4
    p["estimator_node"]["trial_timeout_s"] = 0.3
    p["ilc_node"]["wait_timeout_s"] = 0.5
    for k, v in kw.items():
        node, name = k.split("__")
        p[node][name] = v
    return p


def test_faulty_run_learns_with_the_frames_it_has_and_graph_equals_core(tmp_path):
    p = _faulty()
    core = run_core(p)
    rms = [t["rms_100hz_um"] for t in core["trials"]]
    assert rms[-1] < 0.3 * rms[0]
    assert_same(core, run_graph(p, run_dir=str(tmp_path), record=False))


def test_too_few_good_frames_repeat_the_trial_with_the_same_input(tmp_path):
    p = _faulty(camera_node__drop_rate=0.3, ilc_node__min_good_frames=0.8, ilc_node__max_repeats=10)
    core = run_core(p)
    attempts = [t["attempts"] for t in core["trials"]]
    assert max(attempts) > 1 and len(core["trials"]) == 4
    g = run_graph(p, run_dir=str(tmp_path), record=False)
    assert [t["attempts"] for t in g["trials"]] == attempts
    assert_same(core, g)


def test_repeats_are_bounded():
    p = _faulty(camera_node__drop_rate=0.9, ilc_node__min_good_frames=0.9, ilc_node__max_repeats=2)
    with pytest.raises(TrialError, match="trial 1: .*gave up after 3 attempts"):
        run_core(p)


def test_divergence_guard_stops_learning_and_replays_the_best_input():
    p = small_params()["ilc_node"]
    p.update(divergence_trials=2, mode="measurement")
    learner = Learner.from_params(p)
    rates = learner.rates
    r = learner.reference[:, rates.frame_steps]
    u0 = np.full((1, rates.steps), 4.0)
    inputs = [u0 + 0.1 * i for i in range(5)]
    errors = [1.0, 0.5, 0.7, 1.1, 2.0]     # best at the second trial, then growing 2x over two trials
    outs = []
    for u, e in zip(inputs, errors):
        outs.append(learner.step(u, r - e, None).u_next)
    assert learner.frozen.startswith("measured RMS grew for 2 trials in a row")
    np.testing.assert_array_equal(outs[-1], inputs[1])
    assert learner.best_rms[0] == pytest.approx(0.5)
    learner2 = Learner.from_params(p)
    learner2.step(u0, r - 0.3, None, beta_clamped=True)
    assert learner2.frozen == "beta left its bounds"


def test_the_divergence_guard_ignores_growth_at_the_cameras_noise_floor():
    """A converged stage's measured RMS is the camera's noise: 0.15 -> 0.35 um over 3 trials is noise (one
    device of 256 showed it and stopped learning), the same growth above divergence_floor_um is not."""
    p = small_params()["ilc_node"]
    p.update(mode="measurement")
    assert p["divergence_floor_um"] == 1.0
    for scale, stops in ((1.0, False), (10.0, True)):
        learner = Learner.from_params(p)
        r = learner.reference[:, learner.rates.frame_steps]
        u = np.full((1, learner.rates.steps), 4.0)
        for e in (0.2, 0.15, 0.2, 0.28, 0.35):
            learner.step(u, r - scale * e, None)
        assert bool(learner.frozen) is stops, (scale, learner.frozen)


def test_fault_injection_run_loses_nothing_and_applies_nothing_unsafe(tmp_path):
    """Lost and occluded frames, jitter, a malformed burst and ilc_node SIGKILLed and resumed, in one run."""
    from mems_ilc_ros.faults import run_faults
    res = run_faults(str(tmp_path / "faults"), seed=1, progress=lambda _line: None)
    table = res["table"]
    assert res["ok"], table
    assert "| trials lost | 0 |" in table and "| samples applied outside [0, v_max] | 0 |" in table
    assert [e[0] for e in res["events"]] == ["killed", "restarted"]
    assert [t["trial"] for t in res["faulty"]["trials"]] == list(range(1, 16))
    # the faults cost little: final error within 50 % of the fault-free run
    f, g = res["faulty"]["final"], res["fault_free"]["final"]
    assert f["rms_100hz_um"] < 1.5 * g["rms_100hz_um"]
    assert (tmp_path / "faults" / "faults.md").exists()


def test_stage_killed_mid_trial_and_restarted_reruns_that_trial(tmp_path):
    from mems_ilc_ros.faults import run_kill
    r = run_kill(str(tmp_path / "kill"), "stage_node", seed=3, after_trial=3, progress=lambda _line: None)
    assert [e[0] for e in r["events"]] == ["killed", "restarted"]
    assert [t["trial"] for t in r["summary"]["trials"]] == list(range(1, 16)) == r["bag_trials"]
    assert r["mid_trial"]  # the stage was playing trial 4 (each trial lasts 1 s of wall time here)
    # the trial the kill cut short was re-run as a new attempt, not merged
    assert r["attempts"][4] >= 2 and r["summary"]["trials"][3]["attempts"] >= 2


def test_recorder_killed_mid_trial_and_restarted_loses_no_trial_from_the_bag(tmp_path):
    """SIGKILL of trial_recorder: the restarted recorder takes the unfinished bag over, the trial under way
    is played again, and the bag, rescored alone, holds every trial once and equals summary.json."""
    from mems_ilc_ros.faults import run_kill
    out = tmp_path / "kill"
    r = run_kill(str(out), "trial_recorder", seed=3, after_trial=3, progress=lambda _line: None)
    assert [e[0] for e in r["events"]] == ["killed", "restarted"] and r["mid_trial"]
    assert [t["trial"] for t in r["summary"]["trials"]] == list(range(1, 16)) == r["bag_trials"]
    assert r["attempts"][4] >= 2  # the trial under way was played again
    # the bag's attempt of each trial is the one summary.json reports
    trials = r["summary"]["trials"]
    assert [r["attempts"][t["trial"]] for t in trials] == [t["attempts"] for t in trials]
    for a, b in zip(r["summary"]["trials"], r["from_bag"]["trials"]):
        for k in ("rms_10hz_um", "rms_100hz_um", "rms_estimator_um", "beta"):
            assert abs(a[k] - b[k]) <= 1e-9, (a["trial"], k)
    assert (out / "bag" / "metadata.yaml").exists() and not (out / "bag.killed").exists()
    assert "left unfinished" in (out / "logs" / "trial_recorder.log").read_text()
