import json
import os

import pytest

from conftest import small_params
from mems_ilc_ros import cli
from mems_ilc_ros.core.runner import run_core
from mems_ilc_ros.paper import EXPERIMENTS, TOLERANCE


def test_same_seed_same_numbers_other_seed_other_numbers():
    a = run_core(small_params(seed=1))
    b = run_core(small_params(seed=1))
    c = run_core(small_params(seed=2))
    assert a == b
    assert a["final"]["rms_100hz_um"] != c["final"]["rms_100hz_um"]


def test_a_core_run_plays_every_trial_at_the_same_stack_depth():
    """The core runner plays a trial after the last one's events are handled, not inside them: the stack
    does not grow with the trials (it grew 3 frames a trial, and a run of about 330 trials ended in a
    RecursionError), and 400 trials end as a run."""
    import sys
    depths = []

    def on_trial(_summary):
        frame, n = sys._getframe(), 0
        while frame is not None:
            frame, n = frame.f_back, n + 1
        depths.append(n)
    s = run_core(small_params(trials=400, duration_s=0.1), on_trial=on_trial)
    assert len(s["trials"]) == 400 and "error" not in s
    assert max(depths) - min(depths) <= 2, (depths[:3], depths[-3:])


def test_learning_reduces_the_error():
    s = run_core(small_params(trials=6))
    rms = [t["rms_100hz_um"] for t in s["trials"]]
    assert rms[-1] < 0.2 * rms[0]
    assert s["final"]["beta"] != 1.0


def test_measurement_mode_runs_and_learns():
    s = run_core(small_params(mode="measurement", trials=5))
    assert s["final"]["rms_estimator_um"] is None and s["final"]["beta"] is None
    assert s["trials"][-1]["rms_10hz_um"] < s["trials"][0]["rms_10hz_um"]


def test_array_summary_has_every_stage():
    s = run_core(small_params(trials=2, ilc_node__n_stages=2, stage_node__n_stages=2,
                              camera_node__n_stages=2, estimator_node__n_stages=2))
    assert len(s["final"]["stages"]) == 2


@pytest.mark.parametrize("exp", EXPERIMENTS, ids=[e.key for e in EXPERIMENTS])
def test_defaults_reproduce_the_paper_seed0(exp, experiments_dir):
    """One seed of each experiment lands within the +-35 % band (the mean over 5 seeds is the goal)."""
    from mems_ilc_ros.core.params import load_experiment
    s = run_core(load_experiment(os.path.join(experiments_dir, exp.config), {"seed": 0}))
    for field, _label, paper in exp.figures:
        assert abs(s["final"][field] / paper - 1) <= TOLERANCE, (field, s["final"][field], paper)


def test_cli_run_writes_summary(tmp_path, experiments_dir, capsys):
    cfg = tmp_path / "short.yaml"
    text = open(os.path.join(experiments_dir, "paper_b_sine4hz_10hz.yaml")).read()
    cfg.write_text(text.replace("trials: 10", "trials: 2").replace("duration_s: 2.0", "duration_s: 0.5"))
    out = tmp_path / "run"
    assert cli.main(["run", str(cfg), "--out", str(out), "--seed", "3", "--backend", "core"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["seed"] == 3 and s["backend"] == "core" and len(s["trials"]) == 2
    assert set(s["final"]) == {"trial", "rms_10hz_um", "rms_100hz_um", "max_abs_100hz_um", "rms_estimator_um", "beta",
                               "attempts", "learning", "interlock_clipped"}
    assert (out / "params.yaml").exists()
    printed = capsys.readouterr().out
    assert printed.count("trial ") >= 2


def test_cli_reports_bad_config(tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("ilc_node:\n  ros__parameters:\n    gama: 1\n")
    assert cli.main(["run", str(cfg), "--out", str(tmp_path / "o"), "--backend", "core"]) == 2
    assert "gama" in capsys.readouterr().err
    assert not (tmp_path / "o" / "summary.json").exists()


def test_beta_u_and_norm_optimal_ilc_reach_the_goals_seed0(experiments_dir):
    """Beyond the paper: estimator RMS <= 0.08 um and total RMS <= 0.12 um on D's stage (paper 0.176 / 0.252)."""
    from mems_ilc_ros.core.params import load_experiment
    f = run_core(load_experiment(os.path.join(experiments_dir, "beyond_d_sine4hz_kf_betau_noilc.yaml"),
                                 {"seed": 0}))["final"]
    assert f["rms_estimator_um"] <= 0.08 and f["rms_100hz_um"] <= 0.12


def test_trials_to_final_counts_to_the_converged_level_not_to_one_noisy_trial():
    from mems_ilc_ros.paper import trials_to_final

    def summary(rms):
        return {"trials": [{"trial": j + 1, "rms_100hz_um": r} for j, r in enumerate(rms)]}
    # level = mean of the last 5 = 0.2; trial 3 is the first within 10 % of it, later noise above it is ignored
    assert trials_to_final(summary([5.0, 1.0, 0.21, 0.18, 0.23, 0.19, 0.2, 0.18, 0.2])) == 3
    assert trials_to_final(summary([4.0, 2.0, 1.0, 0.5, 0.5, 0.5, 0.5, 0.5])) == 4


def test_every_experiment_file_loads_and_has_a_row_in_the_paper_table(experiments_dir):
    from mems_ilc_ros.core.params import load_experiment
    from mems_ilc_ros.paper import ARRAYS, BEYOND, DEVICES, table
    listed = {e.config for e in EXPERIMENTS + BEYOND + ARRAYS + DEVICES}
    files = sorted(f for f in os.listdir(experiments_dir) if f.endswith(".yaml"))
    assert set(files) == listed
    for e in ARRAYS:
        assert load_experiment(os.path.join(experiments_dir, e.config))["stage_node"]["n_stages"] >= 4

    def fake(n, rms):
        st = [{"rms_100hz_um": rms * (1 + i), "rms_estimator_um": rms / 2} for i in range(n)]
        return {"trials": [{"trial": 1, "rms_100hz_um": rms}], "final": {"stages": st}}
    text, _ok = table({ARRAYS[0].key: [fake(4, 0.1), fake(4, 0.3)]}, [0, 1])
    row = next(line for line in text.splitlines() if line.startswith(f"| {ARRAYS[0].key} |"))
    # mean over devices and seeds 0.2 * 2.5 = 0.5; worst device 0.2 * 4 = 0.8; estimator 0.1
    assert "| 4 |" in row and "| 0.500 | 0.800 | 0.100 |" in row
